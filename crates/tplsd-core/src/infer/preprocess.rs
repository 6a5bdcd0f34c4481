//! Image to input tensor: resampling, colour order and normalisation, all in Rust.

use image::DynamicImage;
use ndarray::{Array4, ArrayView3};

use super::spec::{Color, Layout, ModelSpec, Normalize, Resize};

/// Per-axis resampling taps: for each output index, `(first source index, weights)`.
struct Taps {
    start: Vec<usize>,
    weights: Vec<Vec<f32>>,
}

fn bilinear_taps(src: usize, dst: usize) -> Taps {
    let scale = src as f64 / dst as f64;
    let mut t = Taps { start: Vec::with_capacity(dst), weights: Vec::with_capacity(dst) };
    for d in 0..dst {
        let x = ((d as f64 + 0.5) * scale - 0.5).clamp(0.0, (src - 1) as f64);
        let x0 = x.floor() as usize;
        let f = (x - x0 as f64) as f32;
        if x0 + 1 < src && f > 0.0 {
            t.start.push(x0);
            t.weights.push(vec![1.0 - f, f]);
        } else {
            t.start.push(x0);
            t.weights.push(vec![1.0]);
        }
    }
    t
}

fn area_taps(src: usize, dst: usize) -> Taps {
    if dst >= src {
        return bilinear_taps(src, dst);
    }
    let scale = src as f64 / dst as f64;
    let mut t = Taps { start: Vec::with_capacity(dst), weights: Vec::with_capacity(dst) };
    for d in 0..dst {
        let (a, b) = (d as f64 * scale, ((d + 1) as f64 * scale).min(src as f64));
        let first = a.floor() as usize;
        let last = (b.ceil() as usize).min(src);
        let w: Vec<f32> = (first..last).map(|i| ((b.min(i as f64 + 1.0) - a.max(i as f64)) / scale) as f32).collect();
        t.start.push(first);
        t.weights.push(w);
    }
    t
}

/// Resamples an interleaved image with `ch` channels (the first three, or one replicated, are
/// used) to `dw x dh` RGB, values mapped by `conv`. Output: HWC f32, 0..255.
fn resample<T: Copy>(
    src: &[T],
    [w, h, ch]: [usize; 3],
    [dw, dh]: [usize; 2],
    method: Resize,
    conv: impl Fn(T) -> f32,
) -> Vec<f32> {
    let taps = |s, d| match method {
        Resize::Bilinear => bilinear_taps(s, d),
        Resize::Area => area_taps(s, d),
    };
    let (tx, ty) = (taps(w, dw), taps(h, dh));
    let rgb = |i: usize| -> [f32; 3] {
        let p = &src[i * ch..];
        if ch >= 3 { [conv(p[0]), conv(p[1]), conv(p[2])] } else { [conv(p[0]); 3] }
    };
    // Horizontal pass over the source rows that the vertical taps use.
    let mut rows = vec![0f32; h * dw * 3];
    for y in 0..h {
        for x in 0..dw {
            let mut acc = [0f32; 3];
            for (k, wt) in tx.weights[x].iter().enumerate() {
                let p = rgb(y * w + tx.start[x] + k);
                for c in 0..3 {
                    acc[c] += wt * p[c];
                }
            }
            rows[(y * dw + x) * 3..][..3].copy_from_slice(&acc);
        }
    }
    let mut out = vec![0f32; dh * dw * 3];
    for y in 0..dh {
        for (k, wt) in ty.weights[y].iter().enumerate() {
            let src_row = &rows[(ty.start[y] + k) * dw * 3..][..dw * 3];
            for (o, s) in out[y * dw * 3..][..dw * 3].iter_mut().zip(src_row) {
                *o += wt * s;
            }
        }
    }
    out
}

/// The image resized to `dw x dh`, RGB, HWC, f32 in 0..255. Any bit depth and channel count.
pub fn resize_rgb(img: &DynamicImage, dw: usize, dh: usize, method: Resize) -> Vec<f32> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    match img {
        DynamicImage::ImageRgb8(b) => resample(b.as_raw(), [w, h, 3], [dw, dh], method, |v| v as f32),
        DynamicImage::ImageRgba8(b) => resample(b.as_raw(), [w, h, 4], [dw, dh], method, |v| v as f32),
        DynamicImage::ImageLuma8(b) => resample(b.as_raw(), [w, h, 1], [dw, dh], method, |v| v as f32),
        DynamicImage::ImageLumaA8(b) => resample(b.as_raw(), [w, h, 2], [dw, dh], method, |v| v as f32),
        DynamicImage::ImageRgb16(b) => resample(b.as_raw(), [w, h, 3], [dw, dh], method, |v| v as f32 / 257.0),
        DynamicImage::ImageRgba16(b) => resample(b.as_raw(), [w, h, 4], [dw, dh], method, |v| v as f32 / 257.0),
        DynamicImage::ImageLuma16(b) => resample(b.as_raw(), [w, h, 1], [dw, dh], method, |v| v as f32 / 257.0),
        DynamicImage::ImageLumaA16(b) => resample(b.as_raw(), [w, h, 2], [dw, dh], method, |v| v as f32 / 257.0),
        DynamicImage::ImageRgb32F(b) => resample(b.as_raw(), [w, h, 3], [dw, dh], method, |v| v * 255.0),
        DynamicImage::ImageRgba32F(b) => resample(b.as_raw(), [w, h, 4], [dw, dh], method, |v| v * 255.0),
        other => {
            let b = other.to_rgb32f();
            resample(b.as_raw(), [w, h, 3], [dw, dh], method, |v| v * 255.0)
        }
    }
}

/// Separable 5x5 Gaussian (sigma 3) with OpenCV's default border (reflect-101), in place.
fn gaussian5(v: &mut [f32], w: usize, h: usize) {
    let g: Vec<f32> = (-2i32..=2).map(|i| (-(i * i) as f32 / (2.0 * 9.0)).exp()).collect();
    let sum: f32 = g.iter().sum();
    let g: Vec<f32> = g.iter().map(|x| x / sum).collect();
    let reflect = |i: isize, n: usize| -> usize {
        let n = n as isize;
        if n == 1 {
            return 0;
        }
        let mut i = i;
        while i < 0 || i >= n {
            i = if i < 0 { -i } else { 2 * n - 2 - i };
        }
        i as usize
    };
    let mut tmp = vec![0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            tmp[y * w + x] = (0..5).map(|k| g[k] * v[y * w + reflect(x as isize + k as isize - 2, w)]).sum();
        }
    }
    for y in 0..h {
        for x in 0..w {
            v[y * w + x] = (0..5).map(|k| g[k] * tmp[reflect(y as isize + k as isize - 2, h) * w + x]).sum();
        }
    }
}

/// TP-LSD's lighting normalisation on an RGB HWC 0..255 buffer, in place: the HSV value channel
/// `V = max(R, G, B)` becomes `clip(V - blur(V) + 127.5, 0, 255)`, hue and saturation unchanged.
/// `blur` = shrink by 4, Gaussian, enlarge back, Gaussian (both 5x5, sigma 3).
pub fn tplsd_lighting(rgb: &mut [f32], w: usize, h: usize) {
    let v: Vec<f32> = rgb.chunks_exact(3).map(|p| p[0].max(p[1]).max(p[2])).collect();
    let (sw, sh) = ((w / 4).max(1), (h / 4).max(1));
    // resample returns RGB; the three channels are equal here, keep one.
    let mut small: Vec<f32> =
        resample(&v, [w, h, 1], [sw, sh], Resize::Bilinear, |x| x).into_iter().step_by(3).collect();
    gaussian5(&mut small, sw, sh);
    let mut blur: Vec<f32> =
        resample(&small, [sw, sh, 1], [w, h], Resize::Bilinear, |x| x).into_iter().step_by(3).collect();
    gaussian5(&mut blur, w, h);
    for ((p, &vv), &b) in rgb.chunks_exact_mut(3).zip(&v).zip(&blur) {
        let nv = (vv - b + 127.5).clamp(0.0, 255.0);
        if vv > 0.0 {
            let k = nv / vv;
            p.iter_mut().for_each(|c| *c *= k);
        } else {
            p.fill(nv);
        }
    }
}

/// The input tensor `[1, C, H, W]` or `[1, H, W, C]` for `img` under `spec`, at `[h, w]`.
pub fn to_tensor(img: &DynamicImage, spec: &ModelSpec, [h, w]: [usize; 2]) -> Array4<f32> {
    let mut rgb = resize_rgb(img, w, h, spec.resize);
    if spec.normalize == Normalize::TplsdLighting {
        tplsd_lighting(&mut rgb, w, h);
    }
    let src = ArrayView3::from_shape((h, w, 3), &rgb).expect("buffer has h*w*3 values");
    let c = spec.channels();
    let order: [usize; 3] = if spec.color == Color::Bgr { [2, 1, 0] } else { [0, 1, 2] };
    let value = |y: usize, x: usize, ch: usize| -> f32 {
        if ch == 3 {
            return 1.0; // the ones channel of RgbOnes
        }
        let v = src[[y, x, order[ch]]];
        match spec.normalize {
            Normalize::None => v,
            Normalize::Unit | Normalize::TplsdLighting => v / 255.0,
            Normalize::MeanStd { mean, std } => (v / 255.0 - mean[ch]) / std[ch],
        }
    };
    match spec.layout {
        Layout::Nchw => Array4::from_shape_fn((1, c, h, w), |(_, ch, y, x)| value(y, x, ch)),
        Layout::Nhwc => Array4::from_shape_fn((1, h, w, c), |(_, y, x, ch)| value(y, x, ch)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{GrayImage, Luma, Rgb, RgbImage};

    #[test]
    fn area_shrink_averages_blocks() {
        let img = RgbImage::from_fn(4, 2, |x, _| if x < 2 { Rgb([0, 0, 0]) } else { Rgb([200, 100, 50]) });
        let out = resize_rgb(&DynamicImage::ImageRgb8(img), 2, 1, Resize::Area);
        assert_eq!(out, vec![0.0, 0.0, 0.0, 200.0, 100.0, 50.0]);
    }

    #[test]
    fn bilinear_matches_pixel_centre_convention() {
        // Doubling [0, 100]: OpenCV gives 0, 25, 75, 100.
        let img = GrayImage::from_fn(2, 1, |x, _| Luma([if x == 0 { 0 } else { 100 }]));
        let out = resize_rgb(&DynamicImage::ImageLuma8(img), 4, 1, Resize::Bilinear);
        let r: Vec<f32> = out.chunks(3).map(|p| p[0]).collect();
        assert_eq!(r, vec![0.0, 25.0, 75.0, 100.0]);
    }

    #[test]
    fn one_pixel_image_resizes() {
        let img = DynamicImage::ImageRgb8(RgbImage::from_pixel(1, 1, Rgb([10, 20, 30])));
        for m in [Resize::Area, Resize::Bilinear] {
            let out = resize_rgb(&img, 5, 3, m);
            assert!(out.chunks(3).all(|p| p == [10.0, 20.0, 30.0]));
        }
    }

    #[test]
    fn lighting_of_a_flat_image_is_mid_grey_value() {
        let mut rgb = vec![80.0f32; 16 * 12 * 3];
        tplsd_lighting(&mut rgb, 16, 12);
        assert!(rgb.iter().all(|v| (v - 127.5).abs() < 1e-3), "{:?}", &rgb[..6]);
    }

    #[test]
    fn tensor_layouts_and_ones_channel() {
        let img = DynamicImage::ImageRgb8(RgbImage::from_pixel(3, 3, Rgb([10, 20, 30])));
        let t = to_tensor(&img, &ModelSpec::mlsd(), [2, 2]);
        assert_eq!(t.shape(), &[1, 2, 2, 4]);
        assert_eq!(t.slice(ndarray::s![0, 0, 0, ..]).to_vec(), vec![10.0, 20.0, 30.0, 1.0]);
        let spec = ModelSpec { normalize: Normalize::Unit, ..ModelSpec::tplsd() };
        let t = to_tensor(&img, &spec, [2, 2]);
        assert_eq!(t.shape(), &[1, 3, 2, 2]);
        assert_eq!(t[[0, 0, 0, 0]], 30.0 / 255.0); // BGR: blue first
    }
}
