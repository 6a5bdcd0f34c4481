//! The pretrained M-LSD tiny model through our Detector and decoder, checked against the same model
//! with M-LSD's own decoding baked into its graph (`*_decoded.onnx`), on all 49 Wireframe images.

#![cfg(feature = "infer")]

mod common;

use tplsd_core::infer::{Detector, ModelSpec, open_image};
use tplsd_core::{DecodeConfig, Maps, peaks};

#[test]
fn peaks_and_segments_match_the_models_own_decoding() {
    let Some(shared) = common::shared() else {
        return;
    };
    if !common::init_ort() {
        return;
    }
    let models = shared.join("models/mlsd");
    let maps_model = Detector::builder(models.join("mlsd_tiny_512_maps.onnx")).spec(ModelSpec::mlsd()).build().unwrap();
    // The decoded graph has other outputs: Identity (200 peaks, (y, x)), Identity_1 (scores), Identity_2 (displacements).
    let decoded_spec =
        ModelSpec { root_output: "Identity_1".into(), disp_output: "Identity_2".into(), ..ModelSpec::mlsd() };
    let decoded_model =
        Detector::builder(models.join("mlsd_tiny_512_decoded.onnx")).spec(decoded_spec).build().unwrap();

    let mut images: Vec<_> =
        std::fs::read_dir(shared.join("data/wireframe/images")).unwrap().map(|e| e.unwrap().path()).collect();
    images.sort();
    assert_eq!(images.len(), 49);
    let all_peaks = DecodeConfig { threshold: f32::NEG_INFINITY, min_length: 0.0, ..DecodeConfig::mlsd() };
    let mut total_segments = 0;
    for path in &images {
        let img = open_image(path).unwrap();
        let ours = maps_model.run(&img).unwrap();
        let theirs = decoded_model.run(&img).unwrap();
        let maps = Maps::from_dyn(ours["scores"].view(), ours["offsets"].view(), None).unwrap();
        let p = peaks(&maps, &all_peaks).unwrap();
        let (pos, score) = (&theirs["Identity"], &theirs["Identity_1"]);
        assert_eq!(p.len(), 200, "{}", path.display());
        for (i, q) in p.iter().enumerate() {
            assert_eq!((q.row as f32, q.col as f32), (pos[[0, i, 0]], pos[[0, i, 1]]), "{} peak {i}", path.display());
            assert_eq!(q.score, score[[0, i]], "{} peak {i}", path.display());
        }

        // M-LSD's pred_lines on the decoded outputs, written out plainly.
        let (w, h) = (img.width() as f32, img.height() as f32);
        let disp = &theirs["Identity_2"];
        let mut expected = Vec::new();
        for i in 0..200 {
            let (y, x, s) = (pos[[0, i, 0]] as usize, pos[[0, i, 1]] as usize, score[[0, i]]);
            let d: Vec<f32> = (0..4).map(|c| disp[[0, y, x, c]]).collect();
            let dist = ((d[0] - d[2]).powi(2) + (d[1] - d[3]).powi(2)).sqrt();
            if s > 0.1 && dist > 20.0 {
                let (x, y) = (x as f32, y as f32);
                expected.push([
                    (x + d[0]) * 2.0 * (w / 512.0),
                    (y + d[1]) * 2.0 * (h / 512.0),
                    (x + d[2]) * 2.0 * (w / 512.0),
                    (y + d[3]) * 2.0 * (h / 512.0),
                ]);
            }
        }
        let cfg = DecodeConfig { clip: false, canonical_order: false, ..DecodeConfig::mlsd() };
        let got: Vec<[f32; 4]> = maps_model.detect_with(&img, &cfg).unwrap().iter().map(|s| s.to_array()).collect();
        assert_eq!(got.len(), expected.len(), "{}", path.display());
        for (g, e) in got.iter().zip(&expected) {
            for k in 0..4 {
                assert!((g[k] - e[k]).abs() <= 1e-4 * e[k].abs().max(1.0), "{}: {g:?} vs {e:?}", path.display());
            }
        }
        total_segments += got.len();
    }
    assert!(total_segments > 49 * 20, "only {total_segments} segments on 49 images");
}

#[test]
fn model_without_spec_metadata_is_a_clear_error() {
    let Some(shared) = common::shared() else {
        return;
    };
    if !common::init_ort() {
        return;
    }
    let e = Detector::builder(shared.join("models/mlsd/mlsd_tiny_320_maps.onnx")).build().unwrap_err();
    assert!(e.to_string().contains("tplsd_spec"), "{e}");
    let bad = ModelSpec { root_output: "heatmap".into(), ..ModelSpec::mlsd() };
    let e = Detector::builder(shared.join("models/mlsd/mlsd_tiny_320_maps.onnx")).spec(bad).build().unwrap_err();
    assert!(e.to_string().contains("\"heatmap\" not found") && e.to_string().contains("scores"), "{e}");
    let wrong = ModelSpec { layout: tplsd_core::infer::Layout::Nchw, ..ModelSpec::mlsd() };
    assert!(Detector::builder(shared.join("models/mlsd/mlsd_tiny_320_maps.onnx")).spec(wrong).build().is_err());
    let e = Detector::builder("/no/model.onnx").spec(ModelSpec::mlsd()).build().unwrap_err();
    assert!(e.to_string().contains("/no/model.onnx"), "{e}");
    // A spec built in code is held to what a spec file is.
    let zero_std = ModelSpec {
        normalize: tplsd_core::infer::Normalize::MeanStd { mean: [0.5; 3], std: [0.5, 0.0, 0.5] },
        ..ModelSpec::mlsd()
    };
    let e = Detector::builder(shared.join("models/mlsd/mlsd_tiny_320_maps.onnx")).spec(zero_std).build().unwrap_err();
    assert!(e.to_string().contains("mlsd_tiny_320_maps.onnx: normalize") && e.to_string().contains("std > 0"), "{e}");
}
