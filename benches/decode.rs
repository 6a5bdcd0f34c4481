//! Decoding speed: one image at 256, 320 and 512 map sizes (also with every refinement on the line map:
//! `refine` with align_px 1.5, snap_px 3, extend_min_line 0.5, trim_min_line 0.5 and merge_px 1.5; and with
//! `edge_px` 0.4 on an image twice the map's size, `edge`), and a batch of 64 with rayon.
//! Maps mimic a model's output: mostly near zero, with a few thousand local peaks.

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use ndarray::{Array2, Array3};
use std::hint::black_box;
use tplsd_core::{DecodeConfig, Maps, Refine, decode, decode_batch};

/// Deterministic pseudo-random maps (xorshift), skewed towards zero like a sigmoid heatmap.
fn maps(n: usize, seed: u64) -> (Array2<f32>, Array2<f32>, Array3<f32>) {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut next = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 40) as f32 / (1u64 << 24) as f32
    };
    let root = Array2::from_shape_simple_fn((n, n), || next().powi(6));
    let line = Array2::from_shape_simple_fn((n, n), &mut next);
    let disp = Array3::from_shape_simple_fn((4, n, n), || next() * 40.0 - 20.0);
    (root, line, disp)
}

fn bench(c: &mut Criterion) {
    let cfg = DecodeConfig::tplsd();
    let mut g = c.benchmark_group("decode");
    for n in [256, 320, 512] {
        let (root, line, disp) = maps(n, n as u64);
        let m = Maps::new(root.view(), disp.view(), Some(line.view())).unwrap();
        g.throughput(Throughput::Elements(1));
        g.bench_with_input(BenchmarkId::new("single", n), &m, |b, m| b.iter(|| decode(black_box(m), &cfg).unwrap()));
        let refine = DecodeConfig {
            refine: Refine {
                align_px: 1.5,
                snap_px: 3.0,
                extend_min_line: 0.5,
                trim_min_line: 0.5,
                merge_px: 1.5,
                ..Refine::OFF
            },
            ..cfg.clone()
        };
        g.bench_with_input(BenchmarkId::new("single_refine", n), &m, |b, m| {
            b.iter(|| decode(black_box(m), &refine).unwrap())
        });
        // an image of steps and noise, twice the map's size
        let image = Array2::from_shape_fn((2 * n, 2 * n), |(r, c)| {
            (if (r / 7 + c / 11) % 2 == 0 { 60.0 } else { 180.0 }) + line[[r / 2, c / 2]] * 20.0
        });
        let with_image = m.clone().with_image(image.view()).unwrap();
        let edge = DecodeConfig { scale: [2.0, 2.0], refine: Refine { edge_px: 0.4, ..Refine::OFF }, ..cfg.clone() };
        g.bench_with_input(BenchmarkId::new("single_edge", n), &with_image, |b, m| {
            b.iter(|| decode(black_box(m), &edge).unwrap())
        });
    }
    for n in [256, 320, 512] {
        let data: Vec<_> = (0..64).map(|i| maps(n, i)).collect();
        let batch: Vec<Maps> =
            data.iter().map(|(r, l, d)| Maps::new(r.view(), d.view(), Some(l.view())).unwrap()).collect();
        g.throughput(Throughput::Elements(64));
        g.bench_with_input(BenchmarkId::new("batch64", n), &batch, |b, batch| {
            b.iter(|| decode_batch(black_box(batch), &cfg).unwrap())
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
