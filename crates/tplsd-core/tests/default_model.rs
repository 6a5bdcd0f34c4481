//! The embedded default model (cargo feature `default-model`) on the project's example scene.
//! Run with `cargo test -p tplsd-core --features default-model --test default_model`.
#![cfg(feature = "default-model")]

mod common;

use std::path::PathBuf;

use tplsd_core::DecodeConfig;
use tplsd_core::infer::{DEFAULT_MODEL, Detector, open_image};
use tplsd_core::metrics::{EvalConfig, Sample, evaluate};

#[test]
fn embedded_model_finds_the_example_scene_lines() {
    if !common::init_ort() {
        return;
    }
    assert!(DEFAULT_MODEL.len() < 10_000_000, "the default model must stay under 10 MB");
    let det = Detector::default_builder().build().unwrap();
    assert_eq!(det.input_size(), [352, 352]);
    assert_eq!(det.spec().family, "tplsd-default");
    // The decoding chosen on the validation split (MODEL_CARD.md, "Decoding").
    let d = &det.spec().decode;
    assert_eq!((d.alpha, d.nms_kernel, d.refine.align_px), (0.0, 3, 1.5));
    assert_eq!((d.refine.edge_px, d.refine.edge_extend_px), (0.4, 1.5));

    let examples = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../examples");
    let image = open_image(examples.join("room.png")).unwrap();
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(examples.join("room.json")).unwrap()).unwrap();
    let gt: Vec<[f64; 4]> = json[0]["lines"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| {
            let v: Vec<f64> = l.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
            [v[0], v[1], v[2], v[3]]
        })
        .collect();

    // With the spec's own threshold: a usable set of segments.
    let kept = det.detect(&image).unwrap();
    assert!(kept.len() >= 20, "only {} segments", kept.len());
    // The whole ranking for sAP.
    let all = det.detect_with(&image, &DecodeConfig { threshold: 0.01, ..det.spec().decode.clone() }).unwrap();
    let pred: Vec<[f64; 4]> =
        all.iter().map(|s| [s.start.x as f64, s.start.y as f64, s.end.x as f64, s.end.y as f64]).collect();
    let scores: Vec<f64> = all.iter().map(|s| s.score as f64).collect();
    let sample = Sample { filename: "room.png", width: 480.0, height: 360.0, gt: &gt, pred: &pred, scores: &scores };
    let report = evaluate(&[sample], &EvalConfig::default()).unwrap();
    let sap10 = report.sap[&10].ap;
    assert!(sap10 > 58.0, "sAP10 {sap10:.1} on the example scene (61.4 when the model was made)");
}
