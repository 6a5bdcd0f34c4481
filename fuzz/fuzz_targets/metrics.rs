//! The evaluator: random records (NaN, inf, zero-length, outside the image, odd sizes, scores
//! out of range) give a report whose numbers are finite and in range, or an error.
#![no_main]
use libfuzzer_sys::fuzz_target;
use tplsd_core::metrics::{EvalConfig, Sample, evaluate};

include!("bytes.rs");

fuzz_target!(|data: &[u8]| {
    let mut b = Bytes(data);
    let images = 1 + b.u8() as usize % 4;
    let names: Vec<String> = (0..images).map(|i| format!("img{}", i + b.u8() as usize % 2)).collect();
    let mut owned = Vec::new();
    for _ in 0..images {
        // FH's cost grows with the image area (a legitimate 10^8-pixel image takes seconds): sizes
        // past 4096 are tested once each (a huge one is refused), not fuzzed at length.
        let size = |v: f32| if v.abs() * 16.0 > 4096.0 && v.is_finite() { (v as f64).signum() * 1e12 } else { v as f64 * 16.0 };
        let (w, h) = (size(b.value()), size(b.value()));
        let line = |b: &mut Bytes| [0; 4].map(|_| b.value() as f64 * 8.0);
        let gt: Vec<[f64; 4]> = (0..b.u8() % 6).map(|_| line(&mut b)).collect();
        let pred: Vec<[f64; 4]> = (0..b.u8() % 8).map(|_| line(&mut b)).collect();
        let scores: Vec<f64> = pred.iter().map(|_| b.value() as f64).collect();
        owned.push((w, h, gt, pred, scores));
    }
    let samples: Vec<Sample> = owned
        .iter()
        .zip(&names)
        .map(|((w, h, gt, pred, scores), n)| Sample { filename: n, width: *w, height: *h, gt, pred, scores })
        .collect();
    let mut cfg = EvalConfig::default();
    cfg.heatmap.thresholds = vec![0.1, 0.5];
    if let Ok(r) = evaluate(&samples, &cfg) {
        for s in r.sap.values() {
            assert!((0.0..=100.0).contains(&s.ap), "sAP {}", s.ap);
        }
        if let Some(l) = &r.lap {
            assert!((0.0..=100.0 + 1e-9).contains(&l.ap_reference), "LAP {}", l.ap_reference);
        }
        if let Some(f) = &r.heatmap {
            assert!((0.0..=1.0).contains(&f.fh), "FH {}", f.fh);
        }
    }
});
