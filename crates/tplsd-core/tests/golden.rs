//! sAP, LAP and LMS against the values of the reference evaluators in ../shared/golden.

mod common;

use serde_json::Value;
use tplsd_core::metrics::{EvalConfig, Metrics, Sample, evaluate, lap};

fn lines(v: &Value) -> Vec<[f64; 4]> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|l| {
            let a: Vec<f64> = l.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
            [a[0], a[1], a[2], a[3]]
        })
        .collect()
}

/// (width, height, ground truth, predictions, scores)
type Image = (f64, f64, Vec<[f64; 4]>, Vec<[f64; 4]>, Vec<f64>);

struct Case {
    name: String,
    images: Vec<Image>,
}

fn cases(v: &Value) -> Vec<(Case, Value)> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|c| {
            let images = c["images"]
                .as_array()
                .unwrap()
                .iter()
                .map(|im| {
                    let scores = im["score"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
                    (
                        im["width"].as_f64().unwrap(),
                        im["height"].as_f64().unwrap(),
                        lines(&im["gt"]),
                        lines(&im["pred"]),
                        scores,
                    )
                })
                .collect();
            (Case { name: c["name"].as_str().unwrap().to_string(), images }, c.clone())
        })
        .collect()
}

fn run(case: &Case, metrics: Metrics) -> tplsd_core::metrics::Report {
    let names: Vec<String> = (0..case.images.len()).map(|i| format!("{i:04}")).collect();
    let samples: Vec<Sample> = case
        .images
        .iter()
        .zip(&names)
        .map(|((w, h, gt, pred, scores), name)| Sample { filename: name, width: *w, height: *h, gt, pred, scores })
        .collect();
    evaluate(&samples, &EvalConfig { metrics, ..EvalConfig::default() }).unwrap()
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-6
}

#[test]
fn sap_matches_the_reference_evaluator() {
    let Some(shared) = common::shared() else { return };
    let golden: Value =
        serde_json::from_str(&std::fs::read_to_string(shared.join("golden/sap_cases.json")).unwrap()).unwrap();
    let all = cases(&golden["cases"]);
    assert!(all.len() >= 4);
    for (case, raw) in all {
        let report = run(&case, Metrics { sap: true, lap: false, fh: false });
        // We rank each image's predictions by score; the reference matches in array order, so
        // where the two differ the golden file gives the sorted value separately.
        let expected = raw.get("expected_sAP_sorted").unwrap_or(&raw["expected_sAP"]);
        for (t, want) in expected.as_object().unwrap() {
            let got = report.sap[&t.parse::<u32>().unwrap()].ap;
            assert!(close(got, want.as_f64().unwrap()), "{}: sAP{t} = {got}, reference {want}", case.name);
        }
    }
}

#[test]
fn lap_and_lms_match_the_reference_evaluator() {
    let Some(shared) = common::shared() else { return };
    let golden: Value =
        serde_json::from_str(&std::fs::read_to_string(shared.join("golden/lap_cases.json")).unwrap()).unwrap();
    for (case, raw) in cases(&golden["lap_cases"]) {
        let r = run(&case, Metrics { sap: false, lap: true, fh: false }).lap.unwrap();
        if let Some(want) = raw.get("expected_LAP") {
            assert!(close(r.ap_reference, want.as_f64().unwrap()), "{}: LAP {} vs {want}", case.name, r.ap_reference);
        }
        if let Some(want) = raw.get("expected_LAP_reference") {
            assert!(close(r.ap_reference, want.as_f64().unwrap()), "{}: LAP {} vs {want}", case.name, r.ap_reference);
        }
        if let Some(want) = raw.get("expected_LAP_standard") {
            assert!(
                close(r.ap_standard, want.as_f64().unwrap()),
                "{}: standard LAP {} vs {want}",
                case.name,
                r.ap_standard
            );
        }
        if let Some(c) = raw.get("expected_counts") {
            assert_eq!(
                (r.tp as u64, r.fp as u64, r.npos as u64),
                (c["tp"].as_u64().unwrap(), c["fp"].as_u64().unwrap(), c["npos"].as_u64().unwrap()),
                "{}",
                case.name
            );
        }
    }
    let lms = &golden["lms_cases"];
    let g = lines(&Value::Array(vec![lms["gt"].clone()]))[0];
    let cfg = lap::LapConfig::default();
    for c in lms["cases"].as_array().unwrap() {
        let p = lines(&Value::Array(vec![c["pred"].clone()]))[0];
        let got = lap::lms(&p, &g, &cfg);
        assert!(close(got, c["lms"].as_f64().unwrap()), "LMS {}: {got} vs {}", c["what"], c["lms"]);
    }
}
