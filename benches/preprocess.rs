//! Preprocessing speed: an image to the model's input tensor (`infer::preprocess::to_tensor`):
//! a 640 x 480 RGB image (Wireframe's size) to 352 x 352 (the default model) and to 320 x 320
//! (M-LSD tiny 320), with INTER_AREA resizing; a 1920 x 1080 frame to 352; and a 352 x 352 image
//! at its own size (no resampling, only the layout and normalisation).

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use image::{DynamicImage, RgbImage};
use std::hint::black_box;
use tplsd_core::infer::ModelSpec;
use tplsd_core::infer::preprocess::to_tensor;

/// A deterministic noisy gradient (every pixel differs, as in a photo).
fn image(w: u32, h: u32) -> DynamicImage {
    let mut s = 0x9E37_79B9_7F4A_7C15u64;
    DynamicImage::ImageRgb8(RgbImage::from_fn(w, h, |x, y| {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        let n = (s >> 58) as u32;
        image::Rgb([((x + n) % 256) as u8, ((y + n) % 256) as u8, ((x + y) % 256) as u8])
    }))
}

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("preprocess");
    for (spec, (w, h), size) in [
        ("mobile", (640, 480), 352),
        ("mlsd", (640, 480), 320),
        ("mobile", (1920, 1080), 352),
        ("mobile", (352, 352), 352),
    ] {
        let spec = ModelSpec::from_name_or_file(spec).unwrap();
        let img = image(w, h);
        let id = BenchmarkId::new(format!("{}_{w}x{h}", spec.family), size);
        g.bench_with_input(id, &img, |b, img| b.iter(|| to_tensor(black_box(img), &spec, [size, size])));
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
