//! Line detection metrics: structural AP ([`sap`]), line-matching AP ([`lap`]) and the pixel-based
//! F-score and AP ([`heatmap`]: FH, APH), each reproducing its reference evaluator.
//!
//! All three take the same input, one [`Sample`] per image: ground truth and predictions as
//! `[x1, y1, x2, y2]` in image pixels (see [`crate::segment`]), prediction scores, and the
//! image size. [`Evaluator`] accumulates images (in parallel with rayon) and summarises them into
//! a [`Report`]; [`evaluate`] does both in one call.
//!
//! **Ranking.** Within an image, predictions are ranked by descending score; equal scores keep
//! their input order. Across images, the pooled ranking is by descending score, ties broken by
//! filename, then by the rank within the image, so results do not depend on the order images
//! are given in. (L-CNN's script matches in array order, which is score order for its own
//! outputs.)

pub mod heatmap;
pub mod lap;
pub mod sap;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// One image: its ground truth and predictions.
#[derive(Clone, Debug, Default)]
pub struct Sample<'a> {
    /// Image name; ties in the pooled ranking are broken by it.
    pub filename: &'a str,
    /// Image width in pixels.
    pub width: f64,
    /// Image height in pixels.
    pub height: f64,
    /// Ground-truth segments `[x1, y1, x2, y2]`.
    pub gt: &'a [[f64; 4]],
    /// Predicted segments `[x1, y1, x2, y2]`.
    pub pred: &'a [[f64; 4]],
    /// One score per prediction.
    pub scores: &'a [f64],
}

/// Which metrics to compute.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Metrics {
    /// Structural AP.
    pub sap: bool,
    /// Line-matching AP.
    pub lap: bool,
    /// Pixel-based FH and APH.
    pub fh: bool,
}

impl Default for Metrics {
    fn default() -> Self {
        Metrics { sap: true, lap: true, fh: true }
    }
}

/// Settings of all metrics. The defaults are the reference evaluators' own.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct EvalConfig {
    /// Which metrics to compute.
    pub metrics: Metrics,
    /// sAP and LAP frame: coordinates are rescaled to `frame x frame` (128, L-CNN's).
    pub frame: f64,
    /// sAP settings.
    pub sap: sap::SapConfig,
    /// LAP settings.
    pub lap: lap::LapConfig,
    /// FH/APH settings.
    pub heatmap: heatmap::HeatmapConfig,
    /// Points kept per PR curve in the report (evenly spaced; APs use every point). 0 keeps all.
    pub curve_points: usize,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            metrics: Metrics::default(),
            frame: 128.0,
            sap: sap::SapConfig::default(),
            lap: lap::LapConfig::default(),
            heatmap: heatmap::HeatmapConfig::default(),
            curve_points: 1000,
        }
    }
}

/// Counts of questionable input, reported rather than silently absorbed.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Warnings {
    /// Ground-truth segments of zero length (dropped: no metric can match them).
    pub zero_length_gt: usize,
    /// Predicted segments of zero length (kept; they match nothing in LAP).
    pub zero_length_pred: usize,
    /// Segments with an endpoint more than a pixel outside the image (kept; FH clamps them).
    pub outside_image: usize,
    /// Scores outside [0, 1] (kept; the FH thresholds assume [0, 1]).
    pub score_out_of_range: usize,
    /// Images with predictions but no ground truth (their predictions are false positives).
    pub images_without_gt: usize,
}

impl Warnings {
    fn add(&mut self, o: &Warnings) {
        self.zero_length_gt += o.zero_length_gt;
        self.zero_length_pred += o.zero_length_pred;
        self.outside_image += o.outside_image;
        self.score_out_of_range += o.score_out_of_range;
        self.images_without_gt += o.images_without_gt;
    }
}

/// A precision-recall curve.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PrCurve {
    /// Precision at each point.
    pub precision: Vec<f64>,
    /// Recall at each point.
    pub recall: Vec<f64>,
    /// The score (or threshold) at each point.
    pub score: Vec<f64>,
}

impl PrCurve {
    /// Best F-score on the curve, `max 2PR / (P + R)` (0 for an empty curve).
    pub fn best_f(&self) -> f64 {
        self.precision
            .iter()
            .zip(&self.recall)
            .map(|(&p, &r)| if p + r > 0.0 { 2.0 * p * r / (p + r) } else { 0.0 })
            .fold(0.0, f64::max)
    }

    /// Keeps at most `n` points, evenly spaced along the curve (always the last): enough for a
    /// plot, small in a report.
    pub fn thinned(&self, n: usize) -> PrCurve {
        let len = self.precision.len();
        if len <= n || n < 2 {
            return self.clone();
        }
        let idx: Vec<usize> = (0..n).map(|i| i * (len - 1) / (n - 1)).collect();
        PrCurve {
            precision: idx.iter().map(|&i| self.precision[i]).collect(),
            recall: idx.iter().map(|&i| self.recall[i]).collect(),
            score: idx.iter().map(|&i| self.score[i]).collect(),
        }
    }
}

/// All-point interpolated AP (VOC 2010, L-CNN's `metric.ap`): recall `[0, r..., 1]`, precision
/// `[0, p..., 0]` made non-increasing from the right, summed over the points where recall changes.
pub fn ap_envelope(recall: &[f64], precision: &[f64]) -> f64 {
    let mut r = Vec::with_capacity(recall.len() + 2);
    r.push(0.0);
    r.extend_from_slice(recall);
    r.push(1.0);
    let mut p = Vec::with_capacity(precision.len() + 2);
    p.push(0.0);
    p.extend_from_slice(precision);
    p.push(0.0);
    for i in (1..p.len()).rev() {
        p[i - 1] = p[i - 1].max(p[i]);
    }
    (0..r.len() - 1).filter(|&i| r[i + 1] != r[i]).map(|i| (r[i + 1] - r[i]) * p[i + 1]).sum()
}

/// Pooled ranking of per-image results: TP flags in the order of descending score, ties by
/// filename, then by rank within the image. `images` holds `(filename, scores, tp)` with each
/// image's predictions already in its own rank order.
fn pooled_curve(images: &[(&str, &[f64], &[bool])], n_gt: usize) -> (Vec<bool>, PrCurve) {
    let mut order: Vec<(usize, usize)> = Vec::new();
    let mut by_name: Vec<usize> = (0..images.len()).collect();
    by_name.sort_by(|&a, &b| images[a].0.cmp(images[b].0));
    for &i in &by_name {
        order.extend((0..images[i].1.len()).map(|j| (i, j)));
    }
    // Stable: equal scores keep the (filename, rank) order built above.
    order.sort_by(|&(a, i), &(b, j)| images[b].1[j].total_cmp(&images[a].1[i]));
    let tp: Vec<bool> = order.iter().map(|&(i, j)| images[i].2[j]).collect();
    let n = n_gt.max(1) as f64;
    let mut curve = PrCurve::default();
    let (mut ctp, mut cfp) = (0usize, 0usize);
    for (k, &(i, j)) in order.iter().enumerate() {
        if tp[k] {
            ctp += 1;
        } else {
            cfp += 1;
        }
        let (t, f) = (ctp as f64 / n, cfp as f64 / n);
        curve.recall.push(t);
        curve.precision.push(t / (t + f).max(1e-9));
        curve.score.push(images[i].1[j]);
    }
    (tp, curve)
}

/// Indices of an image's predictions in rank order: descending score, equal scores in input order.
fn rank_order(scores: &[f64]) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..scores.len()).collect();
    idx.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
    idx
}

/// A checked copy of one image's input, in rank order, with zero-length GT dropped.
#[derive(Clone, Debug)]
pub(crate) struct Checked {
    pub filename: String,
    pub width: f64,
    pub height: f64,
    pub gt: Vec<[f64; 4]>,
    /// Predictions in rank order.
    pub pred: Vec<[f64; 4]>,
    pub scores: Vec<f64>,
    pub warnings: Warnings,
}

fn check(s: &Sample) -> Result<Checked> {
    let name = if s.filename.is_empty() { "<unnamed image>" } else { s.filename };
    if !(s.width.is_finite() && s.height.is_finite() && s.width >= 1.0 && s.height >= 1.0) {
        return Err(Error::InvalidValue(format!("{name}: image size {}x{} is not a positive size", s.width, s.height)));
    }
    if s.pred.len() != s.scores.len() {
        return Err(Error::Shape(format!("{name}: {} predicted lines but {} scores", s.pred.len(), s.scores.len())));
    }
    let mut w = Warnings::default();
    let outside = |l: &[f64; 4]| {
        l[0] < -1.0
            || l[2] < -1.0
            || l[1] < -1.0
            || l[3] < -1.0
            || l[0] > s.width + 1.0
            || l[2] > s.width + 1.0
            || l[1] > s.height + 1.0
            || l[3] > s.height + 1.0
    };
    let mut gt = Vec::with_capacity(s.gt.len());
    for (i, l) in s.gt.iter().enumerate() {
        if !l.iter().all(|v| v.is_finite()) {
            return Err(Error::NonFinite(format!("{name}: ground-truth line {i} is {l:?}")));
        }
        w.outside_image += outside(l) as usize;
        if l[0] == l[2] && l[1] == l[3] {
            w.zero_length_gt += 1;
        } else {
            gt.push(*l);
        }
    }
    for (i, (l, sc)) in s.pred.iter().zip(s.scores).enumerate() {
        if !l.iter().all(|v| v.is_finite()) {
            return Err(Error::NonFinite(format!("{name}: predicted line {i} is {l:?}")));
        }
        if sc.is_nan() {
            return Err(Error::NonFinite(format!("{name}: the score of predicted line {i} is NaN")));
        }
        w.outside_image += outside(l) as usize;
        w.zero_length_pred += (l[0] == l[2] && l[1] == l[3]) as usize;
        w.score_out_of_range += !(0.0..=1.0).contains(sc) as usize;
    }
    w.images_without_gt += (gt.is_empty() && !s.pred.is_empty()) as usize;
    let order = rank_order(s.scores);
    Ok(Checked {
        filename: s.filename.to_string(),
        width: s.width,
        height: s.height,
        gt,
        pred: order.iter().map(|&i| s.pred[i]).collect(),
        scores: order.iter().map(|&i| s.scores[i]).collect(),
        warnings: w,
    })
}

/// Rescales lines to the `frame x frame` frame: `x * frame / W`, `y * frame / H`.
fn to_frame(lines: &[[f64; 4]], w: f64, h: f64, frame: f64) -> Vec<[f64; 4]> {
    let (sx, sy) = (frame / w, frame / h);
    lines.iter().map(|l| [l[0] * sx, l[1] * sy, l[2] * sx, l[3] * sy]).collect()
}

/// Per-image results of every metric.
#[derive(Clone, Debug)]
struct ImageResult {
    filename: String,
    scores: Vec<f64>,
    n_gt: usize,
    n_pred: usize,
    sap_tp: Vec<Vec<bool>>,
    lap_tp: Vec<bool>,
    heat: Option<heatmap::ImageCounts>,
    warnings: Warnings,
}

/// Accumulates images, then summarises every metric. Feed it per image or per batch, e.g. from a
/// validation loop, without keeping the images themselves.
///
/// ```
/// use tplsd_core::metrics::{EvalConfig, Evaluator, Sample};
///
/// let gt = [[10.0, 10.0, 100.0, 10.0]];
/// let pred = [[10.0, 11.0, 100.0, 11.0]];
/// let mut ev = Evaluator::new(EvalConfig::default());
/// ev.update(&Sample { filename: "a.png", width: 128.0, height: 128.0, gt: &gt, pred: &pred, scores: &[0.9] })?;
/// let report = ev.summarize();
/// assert_eq!(report.sap[&10].ap, 100.0);
/// # Ok::<(), tplsd_core::Error>(())
/// ```
#[derive(Clone, Debug)]
pub struct Evaluator {
    cfg: EvalConfig,
    images: Vec<ImageResult>,
}

impl Evaluator {
    /// An empty evaluator.
    pub fn new(cfg: EvalConfig) -> Self {
        Evaluator { cfg, images: Vec::new() }
    }

    /// The settings.
    pub fn config(&self) -> &EvalConfig {
        &self.cfg
    }

    /// Number of images added.
    pub fn len(&self) -> usize {
        self.images.len()
    }

    /// Whether no image was added.
    pub fn is_empty(&self) -> bool {
        self.images.is_empty()
    }

    fn compute(&self, s: &Sample) -> Result<ImageResult> {
        let c = check(s)?;
        let cfg = &self.cfg;
        let (gt_f, pred_f) =
            (to_frame(&c.gt, c.width, c.height, cfg.frame), to_frame(&c.pred, c.width, c.height, cfg.frame));
        let sap_tp = if cfg.metrics.sap {
            let nearest = sap::nearest(&pred_f, &gt_f);
            cfg.sap.thresholds.iter().map(|&t| sap::tp_at(&nearest, gt_f.len(), t)).collect()
        } else {
            Vec::new()
        };
        let lap_tp = if cfg.metrics.lap { lap::image_tp(&pred_f, &gt_f, &cfg.lap) } else { Vec::new() };
        let heat = cfg.metrics.fh.then(|| heatmap::image_counts(&c, &cfg.heatmap));
        Ok(ImageResult {
            filename: c.filename,
            n_gt: c.gt.len(),
            n_pred: c.pred.len(),
            scores: c.scores,
            sap_tp,
            lap_tp,
            heat,
            warnings: c.warnings,
        })
    }

    /// Adds one image.
    pub fn update(&mut self, s: &Sample) -> Result<()> {
        self.cfg.validate()?;
        let r = self.compute(s)?;
        self.images.push(r);
        Ok(())
    }

    /// Adds many images, computed in parallel. On an error nothing is added.
    pub fn update_batch(&mut self, samples: &[Sample]) -> Result<()> {
        self.cfg.validate()?;
        let results: Vec<ImageResult> = samples.par_iter().map(|s| self.compute(s)).collect::<Result<_>>()?;
        self.images.extend(results);
        Ok(())
    }

    /// The report over every image added so far.
    pub fn summarize(&self) -> Report {
        let cfg = &self.cfg;
        let n_gt: usize = self.images.iter().map(|r| r.n_gt).sum();
        let mut warnings = Warnings::default();
        self.images.iter().for_each(|r| warnings.add(&r.warnings));
        let mut report = Report {
            n_images: self.images.len(),
            n_gt,
            n_pred: self.images.iter().map(|r| r.n_pred).sum(),
            warnings,
            config: cfg.clone(),
            ..Report::default()
        };
        if cfg.metrics.sap {
            for (k, &t) in cfg.sap.thresholds.iter().enumerate() {
                let per: Vec<(&str, &[f64], &[bool])> = self
                    .images
                    .iter()
                    .map(|r| (r.filename.as_str(), r.scores.as_slice(), r.sap_tp[k].as_slice()))
                    .collect();
                let (tp, curve) = pooled_curve(&per, n_gt);
                let ap = 100.0 * ap_envelope(&curve.recall, &curve.precision);
                let entry = sap::SapResult {
                    threshold: t,
                    ap,
                    f: 100.0 * curve.best_f(),
                    tp: tp.iter().filter(|&&x| x).count(),
                    curve,
                };
                report.sap.insert(t.round() as u32, entry);
            }
        }
        if cfg.metrics.lap {
            let per: Vec<(&str, &[f64], &[bool])> =
                self.images.iter().map(|r| (r.filename.as_str(), r.scores.as_slice(), r.lap_tp.as_slice())).collect();
            let (tp, curve) = pooled_curve(&per, n_gt);
            let mut result = lap::summarize(&tp, curve, n_gt);
            result.curve = thin(result.curve, cfg.curve_points);
            report.lap = Some(result);
        }
        if cfg.metrics.fh {
            let per: Vec<&heatmap::ImageCounts> = self.images.iter().filter_map(|r| r.heat.as_ref()).collect();
            report.heatmap = Some(heatmap::summarize(&per, &cfg.heatmap));
        }
        report
    }
}

impl EvalConfig {
    /// Checks every setting's range.
    pub fn validate(&self) -> Result<()> {
        if !(self.frame.is_finite() && self.frame > 0.0) {
            return Err(Error::InvalidValue(format!("frame must be positive, got {}", self.frame)));
        }
        if self.sap.thresholds.iter().any(|t| !(t.is_finite() && *t > 0.0)) {
            return Err(Error::InvalidValue(format!("sAP thresholds must be positive, got {:?}", self.sap.thresholds)));
        }
        self.lap.validate()?;
        self.heatmap.validate()
    }
}

/// Every metric over a set of images. Top-level numbers as the papers print them: AP values in
/// percent, FH as a fraction.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Report {
    /// Images evaluated.
    pub n_images: usize,
    /// Ground-truth segments (zero-length ones excluded).
    pub n_gt: usize,
    /// Predicted segments.
    pub n_pred: usize,
    /// sAP per distance threshold (key: the threshold, rounded).
    pub sap: std::collections::BTreeMap<u32, sap::SapResult>,
    /// LAP.
    pub lap: Option<lap::LapResult>,
    /// FH and APH.
    pub heatmap: Option<heatmap::HeatmapResult>,
    /// Counts of questionable input.
    pub warnings: Warnings,
    /// The settings used.
    pub config: EvalConfig,
}

fn thin(curve: PrCurve, n: usize) -> PrCurve {
    if n == 0 { curve } else { curve.thinned(n) }
}

/// Evaluates all samples in one call (in parallel).
pub fn evaluate(samples: &[Sample], cfg: &EvalConfig) -> Result<Report> {
    let mut ev = Evaluator::new(cfg.clone());
    ev.update_batch(samples)?;
    Ok(ev.summarize())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ap_envelope_examples() {
        // TP, FP, TP against 3 GT (standard all-point): 55.56%.
        let (r, p) = ([1.0 / 3.0, 1.0 / 3.0, 2.0 / 3.0], [1.0, 0.5, 2.0 / 3.0]);
        assert!((ap_envelope(&r, &p) - 5.0 / 9.0).abs() < 1e-12);
        assert_eq!(ap_envelope(&[], &[]), 0.0);
        assert_eq!(ap_envelope(&[1.0], &[1.0]), 1.0);
    }

    #[test]
    fn bad_input_is_named() {
        let gt = [[0.0, 0.0, f64::NAN, 1.0]];
        let s = Sample { filename: "x.png", width: 10.0, height: 10.0, gt: &gt, ..Default::default() };
        let e = check(&s).unwrap_err().to_string();
        assert!(e.contains("x.png") && e.contains("ground-truth line 0"), "{e}");
        let s = Sample { filename: "y.png", width: 0.0, height: 10.0, ..Default::default() };
        assert!(check(&s).unwrap_err().to_string().contains("y.png"));
        let pred = [[0.0; 4]];
        let s = Sample { filename: "z.png", width: 10.0, height: 10.0, pred: &pred, scores: &[], ..Default::default() };
        assert!(matches!(check(&s), Err(Error::Shape(_))));
    }

    #[test]
    fn warnings_are_counted() {
        let gt = [[1.0, 1.0, 1.0, 1.0], [0.0, 0.0, 5.0, 5.0]];
        let pred = [[2.0, 2.0, 2.0, 2.0], [0.0, 0.0, 50.0, 5.0]];
        let s = Sample { filename: "a", width: 10.0, height: 10.0, gt: &gt, pred: &pred, scores: &[1.5, 0.5] };
        let c = check(&s).unwrap();
        assert_eq!(c.gt.len(), 1);
        let w = c.warnings;
        assert_eq!((w.zero_length_gt, w.zero_length_pred, w.outside_image, w.score_out_of_range), (1, 1, 1, 1));
    }
}
