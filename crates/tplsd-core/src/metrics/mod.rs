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
    /// Ground-truth segments of zero length (kept and scored as the references do: sAP can match
    /// them, LAP counts them as missed, FH rasterises each as one point).
    pub zero_length_gt: usize,
    /// Predicted segments of zero length (kept; they match nothing in LAP, a point in FH).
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
        self.precision.iter().zip(&self.recall).map(|(&p, &r)| f_score(p, r)).fold(0.0, f64::max)
    }

    /// Keeps at most `n` points, evenly spaced along the curve (always the last): enough for a
    /// plot, small in a report. `n = 0` keeps all.
    pub fn thinned(&self, n: usize) -> PrCurve {
        let idx = sample_indices(self.precision.len(), n);
        PrCurve {
            precision: idx.iter().map(|&i| self.precision[i]).collect(),
            recall: idx.iter().map(|&i| self.recall[i]).collect(),
            score: idx.iter().map(|&i| self.score[i]).collect(),
        }
    }
}

/// `n` indices evenly spaced over `0..len`, first and last included (all when `n` is 0 or >= len).
fn sample_indices(len: usize, n: usize) -> Vec<usize> {
    if n == 0 || len <= n {
        return (0..len).collect();
    }
    if n == 1 {
        return vec![len - 1];
    }
    (0..n).map(|i| i * (len - 1) / (n - 1)).collect()
}

/// `2PR / (P + R)`, 0 when both are 0.
fn f_score(p: f64, r: f64) -> f64 {
    if p + r > 0.0 { 2.0 * p * r / (p + r) } else { 0.0 }
}

/// [`ap_envelope`] after sorting recall ascending and precision descending independently, as
/// TP-LSD's LAP and L-CNN's `eval-APH.py` do (the same as [`ap_envelope`] on a monotone curve).
pub fn ap_sorted_independently(recall: &[f64], precision: &[f64]) -> f64 {
    let mut rec = recall.to_vec();
    rec.sort_by(f64::total_cmp);
    let mut prec = precision.to_vec();
    prec.sort_by(|a, b| b.total_cmp(a));
    ap_envelope(&rec, &prec)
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

/// The pooled ranking of all predictions as `(image, rank)` pairs: descending score, ties by
/// filename, then by rank within the image.
fn pooled_order(images: &[ImageResult]) -> Vec<(u32, u32)> {
    let mut by_name: Vec<usize> = (0..images.len()).collect();
    by_name.sort_by(|&a, &b| images[a].filename.cmp(&images[b].filename));
    // Key: the score's bits in descending total order, then the position in (filename, rank)
    // order. Keys are unique, so the unstable sort is deterministic and equals a stable one.
    let mut keyed: Vec<(u64, u32, u32)> = Vec::with_capacity(images.iter().map(|r| r.scores.len()).sum());
    for &i in &by_name {
        for (j, &s) in images[i].scores.iter().enumerate() {
            let b = s.to_bits();
            let ordered = if b >> 63 == 1 { !b } else { b | (1 << 63) };
            keyed.push((!ordered, i as u32, j as u32));
        }
    }
    let mut pos: Vec<(u64, u32)> = keyed.iter().enumerate().map(|(p, k)| (k.0, p as u32)).collect();
    pos.par_sort_unstable();
    pos.into_iter().map(|(_, p)| (keyed[p as usize].1, keyed[p as usize].2)).collect()
}

/// Precision and recall after the first `k + 1` ranked predictions, `ctp` of them true.
#[inline]
fn pr_at(ctp: usize, k: usize, n: f64) -> (f64, f64) {
    let (t, f) = (ctp as f64 / n, (k + 1 - ctp) as f64 / n);
    (t / (t + f).max(1e-9), t)
}

/// A pooled ranking's true-positive flags, with the numbers derived from them.
struct Ranked {
    tp: Vec<bool>,
    n_gt: usize,
}

impl Ranked {
    fn new(
        order: &[(u32, u32)],
        images: &[ImageResult],
        tp_of: impl Fn(&ImageResult, usize) -> bool,
        n_gt: usize,
    ) -> Self {
        Ranked { tp: order.iter().map(|&(i, j)| tp_of(&images[i as usize], j as usize)).collect(), n_gt }
    }

    fn true_positives(&self) -> usize {
        self.tp.iter().filter(|&&t| t).count()
    }

    /// [`ap_envelope`] of the curve without building it: recall only rises at true positives,
    /// by `t_k - t_(k-1)`, and there the envelope is the largest precision from `k` on.
    fn ap(&self) -> f64 {
        let n = self.n_gt.max(1) as f64;
        let mut ctp = self.true_positives();
        let (mut best, mut sum) = (0.0f64, 0.0);
        for k in (0..self.tp.len()).rev() {
            let (p, t) = pr_at(ctp, k, n);
            best = best.max(p);
            if self.tp[k] {
                sum += (t - (ctp - 1) as f64 / n) * best;
                ctp -= 1;
            }
        }
        sum
    }

    /// The best F-score along the curve.
    fn best_f(&self) -> f64 {
        let n = self.n_gt.max(1) as f64;
        let (mut ctp, mut best) = (0, 0.0f64);
        for (k, &hit) in self.tp.iter().enumerate() {
            ctp += hit as usize;
            let (p, r) = pr_at(ctp, k, n);
            best = best.max(f_score(p, r));
        }
        best
    }

    /// The curve at `points` evenly spaced ranks (the last included; 0: every rank).
    fn curve(&self, order: &[(u32, u32)], images: &[ImageResult], points: usize) -> PrCurve {
        let idx = sample_indices(self.tp.len(), points);
        let mut next = idx.iter().peekable();
        let n = self.n_gt.max(1) as f64;
        let mut c = PrCurve::default();
        let mut ctp = 0;
        for (k, &hit) in self.tp.iter().enumerate() {
            ctp += hit as usize;
            if next.next_if_eq(&&k).is_some() {
                let (p, r) = pr_at(ctp, k, n);
                let (i, j) = order[k];
                c.precision.push(p);
                c.recall.push(r);
                c.score.push(images[i as usize].scores[j as usize]);
            }
        }
        c
    }
}

/// Indices of an image's predictions in rank order: descending score, equal scores in input order.
fn rank_order(scores: &[f64]) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..scores.len()).collect();
    idx.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
    idx
}

/// A checked copy of one image's input, predictions in rank order.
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
        // Kept, as the references keep them: sAP can match one (L-CNN), LAP counts it as a
        // positive no prediction can score on (TP-LSD), FH rasterises it as one point.
        w.zero_length_gt += (l[0] == l[2] && l[1] == l[3]) as usize;
        gt.push(*l);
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

/// A uniform grid of points (ground-truth endpoints or midpoints) for candidate look-ups: the
/// metrics only need the ground truth near a prediction, and exactness is kept by evaluating
/// every candidate exactly, in ascending index order.
pub(crate) struct PointGrid {
    cell: f64,
    x0: f64,
    y0: f64,
    nx: usize,
    ny: usize,
    buckets: Vec<Vec<u32>>,
    stamp: Vec<u32>,
    round: u32,
}

impl PointGrid {
    /// A grid over `points` (id = index / per_id) with square cells of side `cell`.
    pub(crate) fn new(points: &[[f64; 2]], per_id: usize, cell: f64) -> Self {
        let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for p in points {
            x0 = x0.min(p[0]);
            y0 = y0.min(p[1]);
            x1 = x1.max(p[0]);
            y1 = y1.max(p[1]);
        }
        // Cells are capped (4096 per side); coarser cells only mean more candidates.
        let cell = cell.max((x1 - x0).max(y1 - y0) / 4096.0).max(1e-9);
        let (nx, ny) =
            if points.is_empty() { (1, 1) } else { (((x1 - x0) / cell) as usize + 1, ((y1 - y0) / cell) as usize + 1) };
        let mut g = PointGrid {
            cell,
            x0,
            y0,
            nx,
            ny,
            buckets: vec![Vec::new(); nx * ny],
            stamp: vec![0; points.len() / per_id.max(1)],
            round: 0,
        };
        for (i, p) in points.iter().enumerate() {
            let (cx, cy) = g.cell_of(p[0], p[1]);
            let id = (i / per_id) as u32;
            let b = &mut g.buckets[cy * nx + cx];
            if b.last() != Some(&id) {
                b.push(id);
            }
        }
        g
    }

    fn cell_of(&self, x: f64, y: f64) -> (usize, usize) {
        let cx = ((x - self.x0) / self.cell).floor().clamp(0.0, (self.nx - 1) as f64) as usize;
        let cy = ((y - self.y0) / self.cell).floor().clamp(0.0, (self.ny - 1) as f64) as usize;
        (cx, cy)
    }

    /// Ids with a point in the box `[x0, x1] x [y0, y1]` (and possibly a few more), ascending.
    pub(crate) fn query(&mut self, x0: f64, y0: f64, x1: f64, y1: f64, out: &mut Vec<u32>) {
        out.clear();
        if self.stamp.is_empty() {
            return;
        }
        self.round = self.round.wrapping_add(1);
        if self.round == 0 {
            self.stamp.fill(0);
            self.round = 1;
        }
        let (cx0, cy0) = self.cell_of(x0, y0);
        let (cx1, cy1) = self.cell_of(x1, y1);
        for cy in cy0..=cy1 {
            for cx in cx0..=cx1 {
                for &id in &self.buckets[cy * self.nx + cx] {
                    if self.stamp[id as usize] != self.round {
                        self.stamp[id as usize] = self.round;
                        out.push(id);
                    }
                }
            }
        }
        out.sort_unstable();
    }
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
            let t_max = cfg.sap.thresholds.iter().copied().fold(0.0, f64::max);
            let nearest = sap::nearest(&pred_f, &gt_f, t_max);
            cfg.sap.thresholds.iter().map(|&t| sap::tp_at(&nearest, gt_f.len(), t)).collect()
        } else {
            Vec::new()
        };
        let lap_tp = if cfg.metrics.lap { lap::image_tp(&pred_f, &gt_f, &cfg.lap) } else { Vec::new() };
        let heat = cfg.metrics.fh.then(|| heatmap::image_counts(&c, &cfg.heatmap)).transpose()?;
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
        let order = if cfg.metrics.sap || cfg.metrics.lap { pooled_order(&self.images) } else { Vec::new() };
        let images = &self.images;
        if cfg.metrics.sap {
            let results: Vec<sap::SapResult> = (0..cfg.sap.thresholds.len())
                .into_par_iter()
                .map(|k| {
                    let ranked = Ranked::new(&order, images, |r, j| r.sap_tp[k][j], n_gt);
                    sap::SapResult {
                        threshold: cfg.sap.thresholds[k],
                        ap: 100.0 * ranked.ap(),
                        f: 100.0 * ranked.best_f(),
                        tp: ranked.true_positives(),
                        curve: ranked.curve(&order, images, cfg.curve_points),
                    }
                })
                .collect();
            for r in results {
                report.sap.insert(r.threshold.round() as u32, r);
            }
        }
        if cfg.metrics.lap {
            let ranked = Ranked::new(&order, images, |r, j| r.lap_tp[j], n_gt);
            // The reference's AP sorts the full precision array, so this one is built whole.
            let mut result = lap::summarize(&ranked.tp, ranked.curve(&order, images, 0), n_gt);
            result.curve = ranked.curve(&order, images, cfg.curve_points);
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
    /// Ground-truth segments (zero-length ones included).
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
        assert_eq!(c.gt.len(), 2);
        let w = c.warnings;
        assert_eq!((w.zero_length_gt, w.zero_length_pred, w.outside_image, w.score_out_of_range), (1, 1, 1, 1));
    }
}
