//! Metric speed: sAP, LAP and FH/APH on synthetic images shaped like the Wireframe test set
//! (640 x 480, ~75 ground-truth segments, 1000 predictions per image: noisy copies plus clutter).

use criterion::{Criterion, criterion_group, criterion_main};
use std::hint::black_box;
use tplsd_core::metrics::{EvalConfig, Metrics, Sample, evaluate};

const W: f64 = 640.0;
const H: f64 = 480.0;

struct Image {
    gt: Vec<[f64; 4]>,
    pred: Vec<[f64; 4]>,
    scores: Vec<f64>,
}

fn images(n: usize) -> Vec<Image> {
    let mut s = 0x2545F4914F6CDD1Du64;
    let mut rnd = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    let clamp = |l: [f64; 4]| [l[0].clamp(0.0, W), l[1].clamp(0.0, H), l[2].clamp(0.0, W), l[3].clamp(0.0, H)];
    let segment = |len_lo: f64, len_hi: f64, rnd: &mut dyn FnMut() -> f64| {
        let (mx, my) = (rnd() * W, rnd() * H);
        let (a, half) = (rnd() * std::f64::consts::PI, (len_lo + rnd() * (len_hi - len_lo)) / 2.0);
        clamp([mx - half * a.cos(), my - half * a.sin(), mx + half * a.cos(), my + half * a.sin()])
    };
    (0..n)
        .map(|_| {
            let gt: Vec<[f64; 4]> = (0..75).map(|_| segment(10.0, 150.0, &mut rnd)).collect();
            let mut pred: Vec<[f64; 4]> =
                (0..600).map(|k| clamp(gt[k % gt.len()].map(|v| v + (rnd() - 0.5) * 4.0))).collect();
            pred.extend((0..400).map(|_| segment(5.0, 60.0, &mut rnd)));
            let scores = (0..pred.len()).map(|_| rnd()).collect();
            Image { gt, pred, scores }
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let data = images(462);
    let names: Vec<String> = (0..data.len()).map(|i| format!("{i:06}.png")).collect();
    let samples: Vec<Sample> = data
        .iter()
        .zip(&names)
        .map(|(im, name)| Sample {
            filename: name,
            width: W,
            height: H,
            gt: &im.gt,
            pred: &im.pred,
            scores: &im.scores,
        })
        .collect();
    let only = |sap, lap, fh| EvalConfig { metrics: Metrics { sap, lap, fh }, ..EvalConfig::default() };
    let mut g = c.benchmark_group("metrics_462x1000");
    g.sample_size(10);
    g.bench_function("sap", |b| b.iter(|| evaluate(black_box(&samples), &only(true, false, false)).unwrap()));
    g.bench_function("lap", |b| b.iter(|| evaluate(black_box(&samples), &only(false, true, false)).unwrap()));
    g.finish();
    // FH/APH on 24 images (12 thresholds); multiply by ~19 for the full set.
    let mut fh = only(false, false, true);
    fh.heatmap.thresholds = vec![0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.97, 0.99, 0.995, 0.999, 0.9995, 0.9999];
    let mut g = c.benchmark_group("metrics_24x1000");
    g.sample_size(10);
    g.bench_function("fh_12_thresholds", |b| b.iter(|| evaluate(black_box(&samples[..24]), &fh).unwrap()));
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
