//! Line-matching AP (LAP) and the line matching score (LMS), TP-LSD's definition
//! (`Metrics/LAP/lib/Evaluator_line.py`).
//!
//! LMS(pred, gt), in the 128 x 128 frame: both segments are translated by the ground truth's
//! midpoint and their endpoints lifted to `(x / f, y / f, 1)`; `theta` is the angle between the
//! normals of the two planes through the origin, folded to at most 90 degrees. The prediction is
//! projected onto the ground truth's direction and clipped to it (the covered length). With
//! `r_gt = covered / len_gt` and `r_pred = |covered / cos(phi)| / len_pred` (`phi` the angle
//! between the segments), `LMS = (1 - theta / eta_theta) * clip((r_gt + r_pred) / 2, 0, 1)` when
//! `theta < eta_theta`, the overlap is positive and both ratios are at least `eta_l`; else 0.
//!
//! Each prediction takes its highest-LMS ground truth (the first on ties); in the pooled ranking
//! it is a true positive iff that LMS is at least `lms_threshold` and the segment is unused.

use serde::{Deserialize, Serialize};

use super::{PrCurve, ap_envelope, ap_sorted_independently};
use crate::{Error, Result};

/// LAP settings (the reference's values by default).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LapConfig {
    /// Angle limit eta_theta, degrees.
    pub eta_theta: f64,
    /// Length ratio limit eta_l.
    pub eta_l: f64,
    /// Virtual focal length f.
    pub focal: f64,
    /// A prediction is a true positive when its LMS is at least this.
    pub lms_threshold: f64,
}

impl Default for LapConfig {
    fn default() -> Self {
        LapConfig { eta_theta: 10.0, eta_l: 0.5, focal: 24.0, lms_threshold: 0.5 }
    }
}

impl LapConfig {
    /// Checks the ranges.
    pub fn validate(&self) -> Result<()> {
        let ok = self.eta_theta > 0.0
            && self.eta_theta <= 90.0
            && self.eta_l >= 0.0
            && self.focal > 0.0
            && self.lms_threshold > 0.0;
        if !ok {
            return Err(Error::InvalidValue(format!("LAP settings out of range: {self:?}")));
        }
        Ok(())
    }
}

/// LAP over a set of images.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LapResult {
    /// AP in percent as the reference computes it: recall and precision arrays sorted
    /// independently (recall ascending, precision descending) before all-point interpolation.
    pub ap_reference: f64,
    /// Standard all-point AP in percent, on the curve in ranking order.
    pub ap_standard: f64,
    /// True positives.
    pub tp: usize,
    /// False positives.
    pub fp: usize,
    /// Ground-truth segments.
    pub npos: usize,
    /// The pooled precision-recall curve (ranking order).
    pub curve: PrCurve,
}

fn unit_normal(l: &[f64; 4], cx: f64, cy: f64, f: f64) -> [f64; 3] {
    let a = [(l[0] - cx) / f, (l[1] - cy) / f, 1.0];
    let b = [(l[2] - cx) / f, (l[3] - cy) / f, 1.0];
    let n = [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
    let norm = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
    n.map(|v| v / norm)
}

/// The line matching score of a prediction against one ground-truth segment (frame coordinates).
pub fn lms(pred: &[f64; 4], gt: &[f64; 4], cfg: &LapConfig) -> f64 {
    let (cx, cy) = ((gt[0] + gt[2]) / 2.0, (gt[1] + gt[3]) / 2.0);
    let (ng, np) = (unit_normal(gt, cx, cy, cfg.focal), unit_normal(pred, cx, cy, cfg.focal));
    let dot = (ng[0] * np[0] + ng[1] * np[1] + ng[2] * np[2]).clamp(-1.0, 1.0);
    let mut theta = dot.acos().to_degrees();
    if theta > 90.0 {
        theta = 180.0 - theta;
    }
    // NaN (a zero-length prediction) fails this test too.
    if theta.is_nan() || theta >= cfg.eta_theta {
        return 0.0;
    }
    let (gx, gy) = (gt[2] - gt[0], gt[3] - gt[1]);
    let len_gt = (gx * gx + gy * gy).sqrt();
    let (ux, uy) = (gx / len_gt, gy / len_gt);
    let t1 = (pred[0] - gt[0]) * ux + (pred[1] - gt[1]) * uy;
    let t2 = (pred[2] - gt[0]) * ux + (pred[3] - gt[1]) * uy;
    let (lo, hi) = if t1 > t2 { (t2, t1) } else { (t1, t2) };
    let (lo, hi) = (lo.clamp(0.0, len_gt), hi.clamp(0.0, len_gt));
    if lo >= len_gt || hi <= 0.0 {
        return 0.0;
    }
    let covered = (hi - lo).abs();
    let r_gt = covered / len_gt;
    if r_gt < cfg.eta_l {
        return 0.0;
    }
    let (px, py) = (pred[2] - pred[0], pred[3] - pred[1]);
    let len_pred = (px * px + py * py).sqrt();
    let cos_phi = ((px * gx + py * gy) / len_pred / len_gt).clamp(-1.0, 1.0);
    // cos(acos(.)), as the reference computes it.
    let r_pred = (covered / cos_phi.acos().cos()).abs() / len_pred;
    if r_pred.is_nan() || r_pred < cfg.eta_l {
        return 0.0;
    }
    (1.0 - theta / cfg.eta_theta) * ((r_gt + r_pred) / 2.0).clamp(0.0, 1.0)
}

/// The best-LMS ground truth of a prediction: `(index, lms)`, `None` when every LMS is 0.
pub fn best_match(pred: &[f64; 4], gt: &[[f64; 4]], cfg: &LapConfig) -> Option<(usize, f64)> {
    let mut best: Option<(usize, f64)> = None;
    for (j, g) in gt.iter().enumerate() {
        let s = lms(pred, g, cfg);
        if s > best.map_or(0.0, |(_, b)| b) {
            best = Some((j, s));
        }
    }
    best
}

/// The best-LMS ground truth of each prediction, looking only at ground truth that can score
/// above 0. LMS > 0 needs the two normals within `eta_theta`, which puts the prediction's line
/// within `f * tan(eta_theta)` of the ground truth's midpoint and its direction within
/// `eta_theta` of the ground truth's; and coverage of at least half the ground truth, so the
/// covered part contains that midpoint. The prediction segment therefore passes within
/// `f * tan(eta_theta) / cos(eta_theta)` of the midpoint: only midpoints that close are candidates.
pub fn best_matches(pred: &[[f64; 4]], gt: &[[f64; 4]], cfg: &LapConfig) -> Vec<Option<(usize, f64)>> {
    let eta = cfg.eta_theta.to_radians();
    // A little margin over the bound keeps rounding on the safe side.
    let r = cfg.focal * eta.tan() / eta.cos() * 1.01 + 1e-6;
    let mids: Vec<[f64; 2]> = gt.iter().map(|g| [(g[0] + g[2]) / 2.0, (g[1] + g[3]) / 2.0]).collect();
    let mut grid = super::PointGrid::new(&mids, 1, r);
    let mut cand = Vec::new();
    pred.iter()
        .map(|p| {
            grid.query(p[0].min(p[2]) - r, p[1].min(p[3]) - r, p[0].max(p[2]) + r, p[1].max(p[3]) + r, &mut cand);
            let mut best: Option<(usize, f64)> = None;
            for &j in &cand {
                let (m, g) = (mids[j as usize], &gt[j as usize]);
                if point_segment_distance(m, p) > r {
                    continue;
                }
                let s = lms(p, g, cfg);
                if s > best.map_or(0.0, |(_, b)| b) {
                    best = Some((j as usize, s));
                }
            }
            best
        })
        .collect()
}

fn point_segment_distance(m: [f64; 2], l: &[f64; 4]) -> f64 {
    let (dx, dy) = (l[2] - l[0], l[3] - l[1]);
    let len2 = dx * dx + dy * dy;
    let t = if len2 > 0.0 { (((m[0] - l[0]) * dx + (m[1] - l[1]) * dy) / len2).clamp(0.0, 1.0) } else { 0.0 };
    ((l[0] + t * dx - m[0]).powi(2) + (l[1] + t * dy - m[1]).powi(2)).sqrt()
}

/// True-positive flags of one image's predictions (rank order, frame coordinates).
pub fn image_tp(pred: &[[f64; 4]], gt: &[[f64; 4]], cfg: &LapConfig) -> Vec<bool> {
    let mut used = vec![false; gt.len()];
    best_matches(pred, gt, cfg)
        .into_iter()
        .map(|m| match m {
            Some((j, s)) if s >= cfg.lms_threshold && !used[j] => {
                used[j] = true;
                true
            }
            _ => false,
        })
        .collect()
}

/// LAP from the pooled true-positive flags and curve.
pub fn summarize(tp: &[bool], curve: PrCurve, npos: usize) -> LapResult {
    let ap_standard = 100.0 * ap_envelope(&curve.recall, &curve.precision);
    let ntp = tp.iter().filter(|&&t| t).count();
    LapResult {
        ap_reference: 100.0 * ap_sorted_independently(&curve.recall, &curve.precision),
        ap_standard,
        tp: ntp,
        fp: tp.len() - ntp,
        npos,
        curve,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn symmetric_in_endpoint_order() {
        let cfg = LapConfig::default();
        let g = [20.0, 64.0, 100.0, 64.0];
        let p = [22.0, 63.0, 90.0, 65.5];
        let flip = |l: [f64; 4]| [l[2], l[3], l[0], l[1]];
        let s = lms(&p, &g, &cfg);
        assert!(s > 0.0);
        for (a, b) in [(flip(p), g), (p, flip(g)), (flip(p), flip(g))] {
            assert!((lms(&a, &b, &cfg) - s).abs() < 1e-12);
        }
        assert_eq!(lms(&[5.0, 5.0, 5.0, 5.0], &g, &cfg), 0.0);
    }

    #[test]
    fn culled_matching_equals_brute_force() {
        let mut rnd = crate::test_util::uniform(3);
        for cfg in [LapConfig::default(), LapConfig { eta_theta: 30.0, focal: 60.0, ..LapConfig::default() }] {
            for _ in 0..40 {
                let gt: Vec<[f64; 4]> =
                    (0..30).map(|_| [rnd() * 128.0, rnd() * 128.0, rnd() * 128.0, rnd() * 128.0]).collect();
                let mut pred: Vec<[f64; 4]> = gt
                    .iter()
                    .map(|g| {
                        let k = 0.3 + rnd() * 1.2; // partial to longer copies, shifted and tilted
                        [
                            g[0] + rnd() * 4.0 - 2.0,
                            g[1] + rnd() * 4.0 - 2.0,
                            g[0] + (g[2] - g[0]) * k + rnd() * 6.0 - 3.0,
                            g[1] + (g[3] - g[1]) * k + rnd() * 6.0 - 3.0,
                        ]
                    })
                    .collect();
                pred.extend((0..30).map(|_| [rnd() * 128.0, rnd() * 128.0, rnd() * 128.0, rnd() * 128.0]));
                let fast = best_matches(&pred, &gt, &cfg);
                for (p, f) in pred.iter().zip(&fast) {
                    assert_eq!(*f, best_match(p, &gt, &cfg), "{p:?}");
                }
                assert!(fast.iter().filter(|m| m.is_some()).count() > 5);
            }
        }
    }
}
