//! Structural AP (sAP^t), L-CNN's definition (`lcnn/metric.py`, `eval-sAP.py`).
//!
//! In the 128 x 128 frame, each prediction (in rank order) takes its single nearest ground-truth
//! segment by `d = min(|p1-g1|^2 + |p2-g2|^2, |p1-g2|^2 + |p2-g1|^2)` (first index on ties). It is
//! a true positive iff `d < t` (strict; squared distances, no square root) and that segment is
//! not matched yet; otherwise a false positive, with no fallback to the second nearest.
//! Predictions of all images are pooled into one ranking; AP is the all-point envelope
//! ([`super::ap_envelope`]), in percent.

use serde::{Deserialize, Serialize};

use super::PrCurve;

/// sAP settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SapConfig {
    /// Distance thresholds t (squared distances in the 128 frame): 5, 10, 15.
    pub thresholds: Vec<f64>,
}

impl Default for SapConfig {
    fn default() -> Self {
        SapConfig { thresholds: vec![5.0, 10.0, 15.0] }
    }
}

/// sAP at one threshold.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SapResult {
    /// The distance threshold.
    pub threshold: f64,
    /// AP in percent.
    pub ap: f64,
    /// Best F-score on the curve (sF), in percent.
    pub f: f64,
    /// True positives over the whole ranking.
    pub tp: usize,
    /// The pooled precision-recall curve.
    pub curve: PrCurve,
}

/// The endpoint-pair distance `d` of L-CNN: both endpoint orders, the smaller sum of squares.
#[inline]
pub fn distance(p: &[f64; 4], g: &[f64; 4]) -> f64 {
    let d2 = |ax: f64, ay: f64, bx: f64, by: f64| (ax - bx) * (ax - bx) + (ay - by) * (ay - by);
    let same = d2(p[0], p[1], g[0], g[1]) + d2(p[2], p[3], g[2], g[3]);
    let swap = d2(p[0], p[1], g[2], g[3]) + d2(p[2], p[3], g[0], g[1]);
    same.min(swap)
}

/// For each prediction, its nearest ground truth and the distance `d` (first index on ties),
/// among the ground truth with `d < t_max`; `None` when there is none. With `t_max` the largest
/// threshold this decides every true positive exactly as the full nearest search does: a farther
/// nearest segment makes the prediction a false positive at every threshold either way.
pub fn nearest(pred: &[[f64; 4]], gt: &[[f64; 4]], t_max: f64) -> Vec<Option<(usize, f64)>> {
    // d < t_max needs one ground-truth endpoint within sqrt(t_max) of the first predicted endpoint.
    let r = t_max.sqrt();
    let ends: Vec<[f64; 2]> = gt.iter().flat_map(|g| [[g[0], g[1]], [g[2], g[3]]]).collect();
    let mut grid = super::PointGrid::new(&ends, 2, r);
    let mut cand = Vec::new();
    pred.iter()
        .map(|p| {
            grid.query(p[0] - r, p[1] - r, p[0] + r, p[1] + r, &mut cand);
            let mut best: Option<(usize, f64)> = None;
            for &j in &cand {
                let d = distance(p, &gt[j as usize]);
                if d < t_max && best.is_none_or(|(_, b)| d < b) {
                    best = Some((j as usize, d));
                }
            }
            best
        })
        .collect()
}

/// True-positive flags at threshold `t`, predictions in rank order.
pub fn tp_at(nearest: &[Option<(usize, f64)>], n_gt: usize, t: f64) -> Vec<bool> {
    let mut hit = vec![false; n_gt];
    nearest
        .iter()
        .map(|m| match *m {
            Some((j, d)) if d < t && !hit[j] => {
                hit[j] = true;
                true
            }
            _ => false,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strict_threshold_and_no_fallback() {
        let gt = [[0.0, 0.0, 10.0, 0.0], [0.0, 3.0, 10.0, 3.0]];
        // d = 1 + 1 = 2 to the first GT; the second prediction has the same nearest GT.
        let pred = [[0.0, 1.0, 10.0, 1.0], [0.0, 1.0, 10.0, 1.0]];
        let n = nearest(&pred, &gt, 15.0);
        assert_eq!(n[0], Some((0, 2.0)));
        assert_eq!(tp_at(&n, 2, 2.0), vec![false, false]);
        assert_eq!(tp_at(&n, 2, 2.5), vec![true, false]);
        assert_eq!(nearest(&pred, &[], 15.0), vec![None, None]);
    }

    #[test]
    fn culled_search_equals_brute_force() {
        let mut uniform = crate::test_util::uniform(1);
        let mut rnd = || uniform() * 128.0;
        for _ in 0..50 {
            let gt: Vec<[f64; 4]> = (0..40).map(|_| [rnd(), rnd(), rnd(), rnd()]).collect();
            // Predictions near ground truth (and a few far), plus exact duplicates for ties.
            let mut pred: Vec<[f64; 4]> = gt.iter().map(|g| g.map(|v| v + rnd() / 40.0 - 1.6)).collect();
            pred.extend((0..20).map(|_| [rnd(), rnd(), rnd(), rnd()]));
            pred.push(gt[3]);
            let mut gt = gt;
            gt.push(gt[3]);
            for t in [5.0, 10.0, 15.0] {
                let fast = nearest(&pred, &gt, t);
                for (p, f) in pred.iter().zip(&fast) {
                    let mut best: Option<(usize, f64)> = None;
                    for (j, g) in gt.iter().enumerate() {
                        let d = distance(p, g);
                        if best.is_none_or(|(_, b)| d < b) {
                            best = Some((j, d));
                        }
                    }
                    assert_eq!(*f, best.filter(|&(_, d)| d < t));
                }
            }
        }
    }
}
