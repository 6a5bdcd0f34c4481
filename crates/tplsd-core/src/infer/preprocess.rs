//! Image to input tensor: resampling, colour order and normalisation, all in Rust.

use image::DynamicImage;
use ndarray::{Array2, Array4};

use super::spec::{Color, Layout, ModelSpec, Normalize, Resize};

/// Per-axis resampling taps: for each output index, `(first source index, weights)`.
struct Taps {
    start: Vec<usize>,
    weights: Vec<Vec<f32>>,
}

/// OpenCV's two-tap coefficients along one axis (`cv::resize`, INTER_LINEAR, and INTER_AREA's
/// linear fallback when an axis grows): for each output index, the first source index (which may
/// lie outside `0..src`; rows are clamped when read) and the weight `f` of the second tap, in f32
/// as OpenCV computes them. `clamp` applies OpenCV's horizontal rule: an index before the first
/// or at/after the last pixel moves onto it with `f = 0`.
fn cv_linear(src: usize, dst: usize, area: bool, clamp: bool) -> Vec<(isize, f32)> {
    let inv = dst as f64 / src as f64;
    let scale = 1.0 / inv;
    (0..dst)
        .map(|d| {
            let (mut sx, mut fx) = if area {
                let sx = (d as f64 * scale).floor() as isize;
                let fx = ((d + 1) as f64 - (sx + 1) as f64 * inv) as f32;
                (sx, if fx <= 0.0 { 0.0 } else { fx - fx.floor() })
            } else {
                let fx = ((d as f64 + 0.5) * scale - 0.5) as f32;
                let sx = fx.floor();
                (sx as isize, fx - sx)
            };
            if clamp && sx < 0 {
                (sx, fx) = (0, 0.0);
            }
            if clamp && sx >= src as isize - 1 {
                (sx, fx) = (src as isize - 1, 0.0);
            }
            (sx, fx)
        })
        .collect()
}

/// OpenCV's area weights along one axis when it shrinks (`computeResizeAreaTab`): for each
/// output index, `(first source index, weights)` in f32.
fn cv_area(src: usize, dst: usize) -> Taps {
    let scale = 1.0 / (dst as f64 / src as f64);
    let mut t = Taps { start: Vec::with_capacity(dst), weights: Vec::with_capacity(dst) };
    for d in 0..dst {
        let (f1, f2) = (d as f64 * scale, d as f64 * scale + scale);
        let cell = scale.min(src as f64 - f1);
        let s2 = (f2.floor() as usize).min(src - 1);
        let s1 = (f1.ceil() as usize).min(s2);
        let mut w = Vec::new();
        let mut first = s1;
        if s1 as f64 - f1 > 1e-3 {
            first = s1 - 1;
            w.push(((s1 as f64 - f1) / cell) as f32);
        }
        w.extend((s1..s2).map(|_| (1.0 / cell) as f32));
        if f2 - s2 as f64 > 1e-3 {
            w.push(((f2 - s2 as f64).min(1.0).min(cell) / cell) as f32);
        }
        t.start.push(first);
        t.weights.push(w);
    }
    t
}

/// Whether OpenCV's INTER_AREA averages (both axes shrink or keep their size) rather than
/// falling back to its linear path.
fn area_shrinks([w, h]: [usize; 2], [dw, dh]: [usize; 2]) -> bool {
    dw <= w && dh <= h
}

/// Float taps (16-bit and float images): OpenCV's sampling positions and weights, without its
/// fixed-point rounding.
fn float_taps(src: usize, dst: usize, method: Resize, shrink: bool, vertical: bool) -> Taps {
    if method == Resize::Area && shrink {
        return cv_area(src, dst);
    }
    let mut t = Taps { start: Vec::with_capacity(dst), weights: Vec::with_capacity(dst) };
    for (sx, f) in cv_linear(src, dst, method == Resize::Area, !vertical) {
        let (a, b) = (sx.clamp(0, src as isize - 1) as usize, (sx + 1).clamp(0, src as isize - 1) as usize);
        if a == b || f == 0.0 {
            t.start.push(if f == 0.0 { a } else { b });
            t.weights.push(vec![1.0]);
        } else {
            t.start.push(a);
            t.weights.push(vec![1.0 - f, f]);
        }
    }
    t
}

/// `cv2.resize` of an 8-bit image with `ch` interleaved channels to `dw x dh`, bit-exact:
/// INTER_LINEAR (`Resize::Bilinear`) and INTER_AREA (`Resize::Area`: area averaging when
/// shrinking, with OpenCV's integer-scale fast path, else its linear path with INTER_AREA's
/// coefficients). The linear paths use OpenCV's 11-bit fixed-point weights and the rounding of
/// its vectorised vertical pass. Checked against opencv-python-headless in tests/test_resize.py.
pub fn resize_u8(src: &[u8], [w, h, ch]: [usize; 3], [dw, dh]: [usize; 2], method: Resize) -> Vec<u8> {
    if method == Resize::Area && area_shrinks([w, h], [dw, dh]) {
        return area_u8(src, [w, h, ch], [dw, dh]);
    }
    let area = method == Resize::Area;
    let fixed = |f: f32| [((1.0 - f) * 2048.0).round_ties_even() as i32, (f * 2048.0).round_ties_even() as i32];
    let xs: Vec<(usize, usize, [i32; 2])> = cv_linear(w, dw, area, true)
        .into_iter()
        .map(|(sx, f)| (sx as usize, (sx as usize + 1).min(w - 1), fixed(f)))
        .collect();
    let ys: Vec<(usize, usize, [i32; 2])> = cv_linear(h, dh, area, false)
        .into_iter()
        .map(|(sy, f)| {
            let row = |i: isize| i.clamp(0, h as isize - 1) as usize;
            (row(sy), row(sy + 1), fixed(f))
        })
        .collect();
    // Horizontal pass: exact integer sums, one buffer row per source row.
    let mut rows = vec![0i32; h * dw * ch];
    for y in 0..h {
        let s = &src[y * w * ch..][..w * ch];
        for (x, &(a, b, [wa, wb])) in xs.iter().enumerate() {
            for c in 0..ch {
                rows[(y * dw + x) * ch + c] = s[a * ch + c] as i32 * wa + s[b * ch + c] as i32 * wb;
            }
        }
    }
    // Vertical pass as OpenCV's SIMD kernel rounds it: ((S0 >> 4) * b0 >> 16) + ((S1 >> 4) * b1 >> 16),
    // then (v + 2) >> 2.
    let mut out = vec![0u8; dh * dw * ch];
    for (y, &(a, b, [wa, wb])) in ys.iter().enumerate() {
        let (r0, r1) = (&rows[a * dw * ch..][..dw * ch], &rows[b * dw * ch..][..dw * ch]);
        for ((o, &s0), &s1) in out[y * dw * ch..][..dw * ch].iter_mut().zip(r0).zip(r1) {
            let v = (((s0 >> 4) * wa) >> 16) + (((s1 >> 4) * wb) >> 16);
            *o = ((v + 2) >> 2).clamp(0, 255) as u8;
        }
    }
    out
}

/// `v.round_ties_even()` for `|v| < 2^22` without a call into libm (which it is without SSE4.1):
/// adding and taking away 1.5 * 2^23 leaves the integer that f32's rounding (to nearest, ties
/// to even) picks.
fn round_even(v: f32) -> f32 {
    const SHIFT: f32 = 12_582_912.0;
    (v + SHIFT) - SHIFT
}

/// OpenCV's INTER_AREA shrink of an 8-bit image (`resizeAreaFast_` for integer scales,
/// `resizeArea_` otherwise, with its f32 sums and round-half-to-even).
fn area_u8(src: &[u8], [w, h, ch]: [usize; 3], [dw, dh]: [usize; 2]) -> Vec<u8> {
    let (sx, sy) = (1.0 / (dw as f64 / w as f64), 1.0 / (dh as f64 / h as f64));
    let (ix, iy) = (sx.round(), sy.round());
    let mut out = vec![0u8; dh * dw * ch];
    if (sx - ix).abs() < f64::EPSILON && (sy - iy).abs() < f64::EPSILON {
        let (kx, ky) = (ix as usize, iy as usize);
        let inv = 1.0f32 / (kx * ky) as f32;
        for y in 0..dh {
            for x in 0..dw {
                for c in 0..ch {
                    let mut sum = 0i32;
                    for j in 0..ky {
                        for i in 0..kx {
                            sum += src[((y * ky + j) * w + x * kx + i) * ch + c] as i32;
                        }
                    }
                    out[(y * dw + x) * ch + c] = if kx == 2 && ky == 2 {
                        ((sum + 2) >> 2) as u8 // the SIMD kernel of the 2 x 2 case
                    } else {
                        round_even((sum as f32 * inv).clamp(0.0, 255.0)) as u8
                    };
                }
            }
        }
        return out;
    }
    let (tx, ty) = (cv_area(w, dw), cv_area(h, dh));
    // OpenCV sums each source row horizontally once per vertical tap. Two output rows share at most
    // one source row (the last of one, the first of the next), and it gives the same f32 sums both
    // times, so the last row's sums are kept for the next output row (same values, same order of
    // additions: bit-exact).
    let horizontal = |sy: usize, buf: &mut [f32]| {
        buf.fill(0.0);
        let s = &src[sy * w * ch..][..w * ch];
        for (b, (&start, weights)) in buf.chunks_exact_mut(ch).zip(tx.start.iter().zip(&tx.weights)) {
            for (i, &alpha) in weights.iter().enumerate() {
                for (o, &v) in b.iter_mut().zip(&s[(start + i) * ch..][..ch]) {
                    *o += v as f32 * alpha;
                }
            }
        }
    };
    let (mut last_row, mut last) = (usize::MAX, vec![0f32; dw * ch]);
    let mut cur = vec![0f32; dw * ch];
    let mut sum = vec![0f32; dw * ch];
    for y in 0..dh {
        sum.fill(0.0);
        let taps = ty.weights[y].len();
        for (j, &beta) in ty.weights[y].iter().enumerate() {
            let sy = ty.start[y] + j;
            let reused = sy == last_row;
            if !reused {
                horizontal(sy, &mut cur);
            }
            for (o, b) in sum.iter_mut().zip(if reused { &last } else { &cur }) {
                *o += beta * b;
            }
            if j + 1 == taps && !reused {
                std::mem::swap(&mut cur, &mut last);
                last_row = sy;
            }
        }
        for (o, v) in out[y * dw * ch..][..dw * ch].iter_mut().zip(&sum) {
            *o = round_even(v.clamp(0.0, 255.0)) as u8;
        }
    }
    out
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
    let shrink = area_shrinks([w, h], [dw, dh]);
    let (tx, ty) = (float_taps(w, dw, method, shrink, false), float_taps(h, dh, method, shrink, true));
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

/// The first three channels of an interleaved 8-bit image (or its one grey channel, repeated),
/// resized with [`resize_u8`], as RGB.
fn resize_u8_rgb(src: &[u8], [w, h, ch]: [usize; 3], [dw, dh]: [usize; 2], method: Resize) -> Vec<u8> {
    let keep = if ch >= 3 { 3 } else { 1 };
    let packed: std::borrow::Cow<[u8]> = if ch == keep {
        src.into()
    } else {
        src.chunks_exact(ch).flat_map(|p| p[..keep].iter().copied()).collect::<Vec<u8>>().into()
    };
    let out = resize_u8(&packed, [w, h, keep], [dw, dh], method);
    if keep == 3 { out } else { out.into_iter().flat_map(|v| [v; 3]).collect() }
}

/// An 8-bit image resized as [`resize_rgb`] does, kept in 8 bits; `None` for other depths.
fn resize_rgb8(img: &DynamicImage, dw: usize, dh: usize, method: Resize) -> Option<Vec<u8>> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let (raw, ch) = match img {
        DynamicImage::ImageRgb8(b) => (b.as_raw(), 3),
        DynamicImage::ImageRgba8(b) => (b.as_raw(), 4),
        DynamicImage::ImageLuma8(b) => (b.as_raw(), 1),
        DynamicImage::ImageLumaA8(b) => (b.as_raw(), 2),
        _ => return None,
    };
    Some(resize_u8_rgb(raw, [w, h, ch], [dw, dh], method))
}

/// The image resized to `dw x dh`, RGB, HWC, f32 in 0..255. Any bit depth and channel count.
/// 8-bit images are resized exactly as `cv2.resize` does ([`resize_u8`]); 16-bit and float images
/// with the same sampling positions and weights in f32, without OpenCV's rounding (16-bit values
/// divided by 257, floats times 255).
pub fn resize_rgb(img: &DynamicImage, dw: usize, dh: usize, method: Resize) -> Vec<f32> {
    if let Some(rgb) = resize_rgb8(img, dw, dh, method) {
        return rgb.into_iter().map(f32::from).collect();
    }
    let (w, h) = (img.width() as usize, img.height() as usize);
    match img {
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

/// The gray image `(H, W)` of `image`: the mean of its red, green and blue values, 0 to 255
/// (alpha ignored), what [`Refine::edge_px`](crate::Refine::edge_px) and
/// [`Refine::edge_extend_px`](crate::Refine::edge_extend_px) look for edges in.
pub fn gray(image: &DynamicImage) -> Array2<f32> {
    let (w, h) = (image.width() as usize, image.height() as usize);
    let mean_of = |raw: &[u8], c: usize| -> Array2<f32> {
        // The mean of three 8-bit values by their sum (0 to 765, exact in f32): a table, not a division per pixel.
        let third: Vec<f32> = (0..=765u16).map(|s| s as f32 / 3.0).collect();
        let px = raw
            .chunks_exact(c)
            .map(|p| if c >= 3 { third[(p[0] as u16 + p[1] as u16 + p[2] as u16) as usize] } else { p[0] as f32 });
        Array2::from_shape_vec((h, w), px.collect()).expect("w * h pixels")
    };
    match image {
        DynamicImage::ImageRgb8(b) => mean_of(b.as_raw(), 3),
        DynamicImage::ImageRgba8(b) => mean_of(b.as_raw(), 4),
        DynamicImage::ImageLuma8(b) => mean_of(b.as_raw(), 1),
        DynamicImage::ImageLumaA8(b) => mean_of(b.as_raw(), 2),
        other => {
            let b = other.to_rgb32f();
            let px = b.as_raw().chunks_exact(3).map(|p| (p[0] + p[1] + p[2]) * (255.0 / 3.0));
            Array2::from_shape_vec((h, w), px.collect()).expect("w * h pixels")
        }
    }
}

/// The input tensor `[1, C, H, W]` or `[1, H, W, C]` for `img` under `spec`, at `[h, w]`.
pub fn to_tensor(img: &DynamicImage, spec: &ModelSpec, [h, w]: [usize; 2]) -> Array4<f32> {
    // 8-bit images stay in 8 bits until their values are normalised (one buffer fewer).
    if spec.normalize != Normalize::TplsdLighting
        && let Some(rgb) = resize_rgb8(img, w, h, spec.resize)
    {
        return normalized(&rgb, spec, [h, w]);
    }
    let mut rgb = resize_rgb(img, w, h, spec.resize);
    if spec.normalize == Normalize::TplsdLighting {
        tplsd_lighting(&mut rgb, w, h);
    }
    normalized(&rgb, spec, [h, w])
}

/// An RGB HWC buffer (0..255) as the spec's input tensor: colour order, normalisation, layout.
fn normalized<T: Copy + Into<f32>>(rgb: &[T], spec: &ModelSpec, [h, w]: [usize; 2]) -> Array4<f32> {
    let c = spec.channels();
    let order: [usize; 3] = if spec.color == Color::Bgr { [2, 1, 0] } else { [0, 1, 2] };
    let px = |v: T| -> f32 { v.into() };
    // The normalisation is matched once, so that each layout loop is compiled for it.
    match spec.normalize {
        Normalize::None => lay_out(rgb, spec.layout, c, [h, w], order, |v, _| px(v)),
        Normalize::Unit | Normalize::TplsdLighting => lay_out(rgb, spec.layout, c, [h, w], order, |v, _| px(v) / 255.0),
        Normalize::MeanStd { mean, std } => {
            lay_out(rgb, spec.layout, c, [h, w], order, |v, ch| (px(v) / 255.0 - mean[ch]) / std[ch])
        }
    }
}

/// An RGB HWC buffer as the model's `c`-channel tensor, each value `norm(value, channel)`, channel
/// 3 (RgbOnes) all ones.
fn lay_out<T: Copy>(
    rgb: &[T],
    layout: Layout,
    c: usize,
    [h, w]: [usize; 2],
    order: [usize; 3],
    norm: impl Fn(T, usize) -> f32,
) -> Array4<f32> {
    let mut out = Vec::with_capacity(c * h * w);
    let shape = match layout {
        Layout::Nchw => {
            // One channel plane after another, each read straight through the interleaved buffer.
            for ch in 0..c {
                if ch == 3 {
                    out.resize(out.len() + h * w, 1.0);
                } else {
                    out.extend(rgb.chunks_exact(3).map(|p| norm(p[order[ch]], ch)));
                }
            }
            (1, c, h, w)
        }
        Layout::Nhwc => {
            for p in rgb.chunks_exact(3) {
                out.extend((0..c).map(|ch| if ch == 3 { 1.0 } else { norm(p[order[ch]], ch) }));
            }
            (1, h, w, c)
        }
    };
    Array4::from_shape_vec(shape, out).expect("c * h * w values")
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{GrayImage, Luma, Rgb, RgbImage};

    #[test]
    fn gray_is_the_mean_of_red_green_and_blue_for_every_8_bit_layout() {
        // One pixel for each sum of the three values, 0 to 765.
        let split = |s: u32| {
            let r = s.min(255);
            let g = (s - r).min(255);
            Rgb([r as u8, g as u8, (s - r - g) as u8])
        };
        let rgb = RgbImage::from_fn(766, 1, |x, _| split(x));
        let expected = Array2::from_shape_fn((1, 766), |(_, c)| {
            let p = rgb.get_pixel(c as u32, 0);
            (p[0] as f32 + p[1] as f32 + p[2] as f32) / 3.0
        });
        let img = DynamicImage::ImageRgb8(rgb);
        assert_eq!(gray(&img), expected);
        assert_eq!(gray(&DynamicImage::ImageRgba8(img.to_rgba8())), expected);
        let wide = gray(&DynamicImage::ImageRgb16(img.to_rgb16()));
        assert!(wide.iter().zip(&expected).all(|(a, b)| (a - b).abs() < 1e-3), "16-bit images differ");
        let la = DynamicImage::ImageLuma8(GrayImage::from_fn(4, 1, |x, _| Luma([60 * x as u8]))).to_luma_alpha8();
        assert_eq!(gray(&DynamicImage::ImageLumaA8(la)).row(0).to_vec(), vec![0.0, 60.0, 120.0, 180.0]);
    }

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
