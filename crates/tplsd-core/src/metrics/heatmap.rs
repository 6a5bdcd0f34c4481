//! Pixel-based F-score (FH) and AP (APH), the Wireframe benchmark's definition (L-CNN's
//! `eval-APH.py` with `matlab/eval_release.m`).
//!
//! For each score threshold `t`, the predictions with score > `t` and the ground truth are drawn
//! as binary maps at the original image size: `ceil(length)` points per segment spaced evenly from
//! start to end (MATLAB's `linspace`), each marking the pixel that contains it (`floor(x)`,
//! `floor(y)`, clamped into the image). Predicted and ground-truth pixels are then matched
//! one-to-one when at most `max_dist * diagonal` apart. The reference uses BSDS
//! `correspondPixels` (a randomised min-cost matching); here the matching is an exact
//! maximum-cardinality bipartite matching (Hopcroft-Karp), deterministic.
//!
//! Dataset mode (default, L-CNN's): `P = sum matched / sum predicted pixels`,
//! `R = sum matched / sum ground-truth pixels` over all images. Per-image mode (the original
//! Wireframe code): the means of each image's `matched / (predicted + 1e-15)` and
//! `matched / (ground truth + 1e-15)`. FH is the best `2PR / (P + R)` over the thresholds; APH is
//! the all-point AP of the threshold points with recall sorted ascending and precision descending,
//! as `eval-APH.py` computes it, in percent.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use super::{Checked, PrCurve, ap_sorted_independently};
use crate::{Error, Result};

/// FH/APH settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct HeatmapConfig {
    /// Score thresholds; a prediction is kept at `t` when its score is > `t`.
    /// Default 0.05, 0.10, ..., 0.95.
    pub thresholds: Vec<f64>,
    /// Matching radius as a fraction of the image diagonal (0.01).
    pub max_dist: f64,
    /// Average precision and recall per image (the original Wireframe code) instead of summing
    /// pixel counts over the dataset (L-CNN's convention, default).
    pub per_image: bool,
}

impl Default for HeatmapConfig {
    fn default() -> Self {
        HeatmapConfig { thresholds: (1..=19).map(|i| i as f64 * 0.05).collect(), max_dist: 0.01, per_image: false }
    }
}

impl HeatmapConfig {
    /// Checks the ranges.
    pub fn validate(&self) -> Result<()> {
        // A prediction is kept iff score > t; scores lie in [0, 1], so a threshold of 1 or more
        // keeps nothing and FH would read 0 without saying why.
        if self.thresholds.is_empty() || self.thresholds.iter().any(|t| !(0.0..1.0).contains(t)) {
            return Err(Error::InvalidValue(format!(
                "FH thresholds must be a non-empty list of numbers in [0, 1) (a segment is kept iff its score is \
                 above one), got {:?}",
                self.thresholds
            )));
        }
        if !(self.max_dist > 0.0 && self.max_dist < 1.0) {
            return Err(Error::InvalidValue(format!("FH max_dist must be in (0, 1), got {}", self.max_dist)));
        }
        Ok(())
    }
}

/// FH and APH over a set of images.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct HeatmapResult {
    /// Best F-score over the thresholds, a fraction.
    pub fh: f64,
    /// AP over the threshold points, percent.
    pub aph: f64,
    /// Precision, recall and threshold at each point, in the order of the configured thresholds.
    pub curve: PrCurve,
    /// Matched, predicted and ground-truth pixels summed over images, per threshold.
    pub matched: Vec<usize>,
    /// Predicted pixels per threshold.
    pub pred_pixels: Vec<usize>,
    /// Ground-truth pixels.
    pub gt_pixels: usize,
    /// Whether precision and recall are per-image means.
    pub per_image: bool,
}

/// One image's pixel counts, per threshold (configured order).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ImageCounts {
    /// Ground-truth pixels.
    pub gt_pixels: usize,
    /// Predicted pixels.
    pub pred_pixels: Vec<usize>,
    /// Matched pixel pairs.
    pub matched: Vec<usize>,
}

const NONE: u32 = u32::MAX;

/// Marks the pixels of each segment, MATLAB-style: `ceil(length)` evenly spaced points from start
/// to end (one point: the end), each at pixel `(floor(x), floor(y))` clamped into the image.
/// Calls `mark(pixel_index, segment_index)`, once per point for a segment shorter than about twice
/// the image's perimeter; a longer one (reaching far outside the image) marks the same pixels with
/// some of them marked once for many points.
pub fn rasterize(lines: &[[f64; 4]], w: usize, h: usize, mut mark: impl FnMut(usize, usize)) {
    // Found by fuzz/fuzz_targets/metrics.rs: a segment 1e35 pixels long took forever point by point.
    let limit = 2 * (w + h) + 16;
    for (k, l) in lines.iter().enumerate() {
        rasterize_one(l, w, h, limit, &mut |p| mark(p, k));
    }
}

/// One segment; points are visited one by one where a stretch of them is at most `limit` long.
fn rasterize_one(l: &[f64; 4], w: usize, h: usize, limit: usize, mark: &mut impl FnMut(usize)) {
    let (dx, dy) = (l[2] - l[0], l[3] - l[1]);
    // ceil(length) points, as MATLAB's linspace; a zero-length segment is its one point.
    let n = ((dx.powi(2) + dy.powi(2)).sqrt().ceil() as usize).max(1);
    let m = n.saturating_sub(1).max(1) as f64;
    let pixel = |j: usize| {
        let t = if n == 1 { 1.0 } else { j as f64 / m };
        let (x, y) = (l[0] + dx * t, l[1] + dy * t);
        ((x.floor().max(0.0) as usize).min(w - 1), (y.floor().max(0.0) as usize).min(h - 1))
    };
    let index = |j: usize| {
        let (x, y) = pixel(j);
        y * w + x
    };
    if n <= limit {
        (0..n).for_each(|j| mark(index(j)));
        return;
    }
    // Split the points where the line crosses the image's borders: within a stretch each axis is
    // either clamped or inside the image throughout. Consecutive points are at most a pixel and a
    // bit apart, so a stretch inside on both axes, or inside on one with steps of over a pixel on
    // it, has fewer than `limit` points; a longer stretch is clamped on one axis (or both) and
    // moves by under a pixel a point on the other: it marks every pixel between its ends.
    let mut cuts = vec![0.0, 1.0];
    for (a, d, border) in [(l[0], dx, 0.0), (l[0], dx, w as f64), (l[1], dy, 0.0), (l[1], dy, h as f64)] {
        let t = (border - a) / d;
        if t > 0.0 && t < 1.0 {
            cuts.push(t);
        }
    }
    cuts.sort_by(f64::total_cmp);
    for c in cuts.windows(2) {
        // One point of slack each side against rounding: every point visited is a real one.
        let first = ((c[0] * m).floor() as usize).saturating_sub(1);
        let last = ((c[1] * m).ceil() as usize).saturating_add(1).min(n - 1);
        if last - first <= limit {
            (first..=last).for_each(|j| mark(index(j)));
            continue;
        }
        (first..first + 3).chain(last - 2..=last).for_each(|j| mark(index(j)));
        let ((x0, y0), (x1, y1)) = (pixel(first + 3), pixel(last - 3));
        if y0 == y1 {
            (x0.min(x1)..=x0.max(x1)).for_each(|x| mark(y0 * w + x));
        } else if x0 == x1 {
            (y0.min(y1)..=y0.max(y1)).for_each(|y| mark(y * w + x0));
        } else {
            // Not reachable by the argument above; the ends are still real points.
            mark(y0 * w + x0);
            mark(y1 * w + x1);
        }
    }
}

/// A growing bipartite matching between predicted pixels (left, added in batches) and
/// ground-truth pixels (right), kept maximum by Hopcroft-Karp after every batch.
struct Matching {
    /// Left vertices' neighbours (ground-truth pixel ids, nearest first), CSR.
    adj_start: Vec<usize>,
    adj: Vec<u32>,
    mate_left: Vec<u32>,
    mate_right: Vec<u32>,
    /// Left vertices with at least one neighbour that are not matched.
    free: Vec<u32>,
    size: usize,
}

impl Matching {
    fn new(n_right: usize) -> Self {
        Matching {
            adj_start: vec![0],
            adj: Vec::new(),
            mate_left: Vec::new(),
            mate_right: vec![NONE; n_right],
            free: Vec::new(),
            size: 0,
        }
    }

    fn neighbours(&self, u: u32) -> &[u32] {
        &self.adj[self.adj_start[u as usize]..self.adj_start[u as usize + 1]]
    }

    /// Adds a left vertex with its neighbours; matches it greedily to the nearest free one.
    fn add(&mut self, neighbours: impl Iterator<Item = u32>) {
        let u = self.mate_left.len() as u32;
        self.adj.extend(neighbours);
        self.adj_start.push(self.adj.len());
        let mate = self.neighbours(u).iter().copied().find(|&g| self.mate_right[g as usize] == NONE);
        match mate {
            Some(g) => {
                self.mate_right[g as usize] = u;
                self.mate_left.push(g);
                self.size += 1;
            }
            None => {
                self.mate_left.push(NONE);
                if !self.neighbours(u).is_empty() {
                    self.free.push(u);
                }
            }
        }
    }

    /// Augments until maximum (Hopcroft-Karp phases: BFS layers from all free left vertices,
    /// then vertex-disjoint shortest augmenting paths by iterative DFS).
    fn maximize(&mut self) {
        let n = self.mate_left.len();
        let mut dist = vec![u32::MAX; n];
        let mut queue = VecDeque::new();
        loop {
            self.free.retain(|&u| self.mate_left[u as usize] == NONE);
            if self.free.is_empty() {
                return;
            }
            dist.iter_mut().for_each(|d| *d = u32::MAX);
            queue.clear();
            for &u in &self.free {
                dist[u as usize] = 0;
                queue.push_back(u);
            }
            let mut limit = u32::MAX;
            while let Some(u) = queue.pop_front() {
                let du = dist[u as usize];
                if du >= limit {
                    continue;
                }
                for &g in self.neighbours(u) {
                    let v = self.mate_right[g as usize];
                    if v == NONE {
                        limit = limit.min(du + 1);
                    } else if dist[v as usize] == u32::MAX {
                        dist[v as usize] = du + 1;
                        queue.push_back(v);
                    }
                }
            }
            if limit == u32::MAX {
                return;
            }
            let mut augmented = 0;
            let free = std::mem::take(&mut self.free);
            for &u in &free {
                if self.augment(u, &mut dist, limit) {
                    augmented += 1;
                }
            }
            self.free = free;
            self.size += augmented;
            if augmented == 0 {
                return;
            }
        }
    }

    /// One shortest augmenting path from free `u0` along the BFS layers, if any.
    fn augment(&mut self, u0: u32, dist: &mut [u32], limit: u32) -> bool {
        // (left vertex, next neighbour to try, right vertex taken to go deeper)
        let mut stack: Vec<(u32, usize, u32)> = vec![(u0, 0, NONE)];
        while let Some(&(u, k, _)) = stack.last() {
            let du = dist[u as usize];
            let nb = self.neighbours(u);
            let mut next = None;
            for (i, &g) in nb.iter().enumerate().skip(k) {
                let v = self.mate_right[g as usize];
                if v == NONE {
                    if du + 1 == limit {
                        next = Some((i, g, None));
                        break;
                    }
                } else if dist[v as usize] == du + 1 {
                    next = Some((i, g, Some(v)));
                    break;
                }
            }
            match next {
                Some((i, g, None)) => {
                    // Free right vertex reached: flip the path.
                    let top = stack.len() - 1;
                    stack[top].1 = i + 1;
                    stack[top].2 = g;
                    for &(lu, _, rg) in &stack {
                        self.mate_left[lu as usize] = rg;
                        self.mate_right[rg as usize] = lu;
                    }
                    return true;
                }
                Some((i, g, Some(v))) => {
                    let top = stack.len() - 1;
                    stack[top].1 = i + 1;
                    stack[top].2 = g;
                    stack.push((v, 0, NONE));
                }
                None => {
                    dist[u as usize] = u32::MAX; // dead end for this phase
                    stack.pop();
                }
            }
        }
        false
    }
}

/// The largest image FH rasterises (width x height), as for decoding an image file
/// (`infer::DEFAULT_MAX_IMAGE_PIXELS`): the rasters take about 9 bytes a pixel.
pub const MAX_PIXELS: f64 = 178_956_970.0;

/// One image's matched and drawn pixel counts at every threshold.
pub(crate) fn image_counts(c: &Checked, cfg: &HeatmapConfig) -> Result<ImageCounts> {
    let (w, h) = (c.width.round().max(1.0), c.height.round().max(1.0));
    // Found by fuzz/fuzz_targets/metrics.rs: a huge claimed size overflowed the raster's allocation.
    if w * h > MAX_PIXELS {
        return Err(Error::InvalidValue(format!(
            "{}: image size {}x{} is over the {MAX_PIXELS} pixels FH rasterises",
            c.filename, c.width, c.height
        )));
    }
    let (w, h) = (w as usize, h as usize);
    let mut gt = vec![false; w * h];
    rasterize(&c.gt, w, h, |p, _| gt[p] = true);
    // Predicted pixels with the best score of the segments drawn through them.
    let mut best = vec![f64::NEG_INFINITY; w * h];
    rasterize(&c.pred, w, h, |p, k| best[p] = best[p].max(c.scores[k]));
    let pred: Vec<(f64, usize)> =
        best.iter().enumerate().filter(|(_, s)| s.is_finite()).map(|(p, &s)| (s, p)).collect();
    Ok(count_matches(&gt, pred, w, h, cfg.max_dist, &cfg.thresholds))
}

/// The size of a maximum one-to-one matching between the set pixels of two binary maps (row-major,
/// `w x h`), pairing pixels at most `max_dist * diagonal` apart. What BSDS `correspondPixels`
/// approximates.
pub fn match_pixels(pred: &[bool], gt: &[bool], w: usize, h: usize, max_dist: f64) -> Result<usize> {
    if pred.len() != w * h || gt.len() != w * h {
        return Err(Error::Shape(format!("maps of {} and {} pixels for a {w}x{h} image", pred.len(), gt.len())));
    }
    let p: Vec<(f64, usize)> = pred.iter().enumerate().filter(|(_, v)| **v).map(|(i, _)| (1.0, i)).collect();
    Ok(count_matches(gt, p, w, h, max_dist, &[0.0]).matched[0])
}

/// Matched pixels at each threshold: predicted pixels `(score, index)` are added from the highest
/// threshold down (score > t), and the matching is kept maximum after each addition.
fn count_matches(
    gt: &[bool],
    mut pred: Vec<(f64, usize)>,
    w: usize,
    h: usize,
    max_dist: f64,
    thresholds: &[f64],
) -> ImageCounts {
    let mut grid = vec![NONE; w * h];
    let mut n_gt = 0u32;
    for (g, &on) in grid.iter_mut().zip(gt) {
        if on {
            *g = n_gt;
            n_gt += 1;
        }
    }
    pred.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
    let r = max_dist * ((w * w + h * h) as f64).sqrt();
    let ri = r.floor() as i64;
    let mut disk: Vec<(i64, i64)> = Vec::new();
    for dy in -ri..=ri {
        for dx in -ri..=ri {
            if ((dx * dx + dy * dy) as f64) <= r * r {
                disk.push((dx, dy));
            }
        }
    }
    // Nearest first: the greedy start then pairs close pixels, and few augmentations remain.
    disk.sort_by_key(|&(dx, dy)| (dx * dx + dy * dy, dy, dx));

    let mut m = Matching::new(n_gt as usize);
    let mut order: Vec<usize> = (0..thresholds.len()).collect();
    order.sort_by(|&a, &b| thresholds[b].total_cmp(&thresholds[a]));
    let (mut matched, mut drawn) = (vec![0; thresholds.len()], vec![0; thresholds.len()]);
    let mut next = 0;
    for &ti in &order {
        while next < pred.len() && pred[next].0 > thresholds[ti] {
            let p = pred[next].1;
            let (x, y) = ((p % w) as i64, (p / w) as i64);
            let neighbours = disk.iter().filter_map(|&(dx, dy)| {
                let (xx, yy) = (x + dx, y + dy);
                let inside = xx >= 0 && yy >= 0 && (xx as usize) < w && (yy as usize) < h;
                inside.then(|| grid[yy as usize * w + xx as usize]).filter(|&g| g != NONE)
            });
            m.add(neighbours);
            next += 1;
        }
        m.maximize();
        matched[ti] = m.size;
        drawn[ti] = next;
    }
    ImageCounts { gt_pixels: n_gt as usize, pred_pixels: drawn, matched }
}

/// FH and APH from per-image counts.
pub(crate) fn summarize(images: &[&ImageCounts], cfg: &HeatmapConfig) -> HeatmapResult {
    let k = cfg.thresholds.len();
    let mut matched = vec![0usize; k];
    let mut pred_pixels = vec![0usize; k];
    let gt_pixels: usize = images.iter().map(|c| c.gt_pixels).sum();
    for c in images {
        for i in 0..k {
            matched[i] += c.matched[i];
            pred_pixels[i] += c.pred_pixels[i];
        }
    }
    let mut curve = PrCurve { score: cfg.thresholds.clone(), ..PrCurve::default() };
    for i in 0..k {
        let (p, r) = if cfg.per_image {
            let n = images.len().max(1) as f64;
            let p: f64 = images.iter().map(|c| c.matched[i] as f64 / (c.pred_pixels[i] as f64 + 1e-15)).sum();
            let r: f64 = images.iter().map(|c| c.matched[i] as f64 / (c.gt_pixels as f64 + 1e-15)).sum();
            (p / n, r / n)
        } else {
            (matched[i] as f64 / (pred_pixels[i] as f64).max(1e-9), matched[i] as f64 / (gt_pixels as f64).max(1e-9))
        };
        curve.precision.push(p);
        curve.recall.push(r);
    }
    HeatmapResult {
        fh: curve.best_f(),
        aph: 100.0 * ap_sorted_independently(&curve.recall, &curve.precision),
        curve,
        matched,
        pred_pixels,
        gt_pixels,
        per_image: cfg.per_image,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Maximum matching by brute force (Kuhn's algorithm, recursive, on an explicit graph).
    fn kuhn(adj: &[Vec<u32>], n_right: usize) -> usize {
        fn try_k(u: usize, adj: &[Vec<u32>], seen: &mut [bool], mate: &mut [usize]) -> bool {
            for &g in &adj[u] {
                let g = g as usize;
                if !seen[g] {
                    seen[g] = true;
                    if mate[g] == usize::MAX || try_k(mate[g], adj, seen, mate) {
                        mate[g] = u;
                        return true;
                    }
                }
            }
            false
        }
        let mut mate = vec![usize::MAX; n_right];
        (0..adj.len()).filter(|&u| try_k(u, adj, &mut vec![false; n_right], &mut mate)).count()
    }

    #[test]
    fn hopcroft_karp_is_maximum_where_greedy_is_not() {
        // Greedy takes 0-0 and leaves 1 unmatched; the maximum is 2 (0-1, 1-0).
        let adj = vec![vec![0u32, 1], vec![0u32]];
        let mut m = Matching::new(2);
        for a in &adj {
            m.add(a.iter().copied());
        }
        assert_eq!(m.size, 1);
        m.maximize();
        assert_eq!(m.size, 2);
    }

    #[test]
    fn incremental_matching_equals_brute_force_on_random_graphs() {
        let mut s = 42u64;
        let mut rnd = |n: u64| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (s >> 33) % n
        };
        for _ in 0..200 {
            let (nl, nr) = (1 + rnd(30) as usize, 1 + rnd(30) as usize);
            let adj: Vec<Vec<u32>> = (0..nl).map(|_| (0..rnd(5)).map(|_| rnd(nr as u64) as u32).collect()).collect();
            let mut m = Matching::new(nr);
            // Added in two batches, as thresholds do.
            let cut = rnd(nl as u64 + 1) as usize;
            for a in &adj[..cut] {
                m.add(a.iter().copied());
            }
            m.maximize();
            assert_eq!(m.size, kuhn(&adj[..cut], nr));
            for a in &adj[cut..] {
                m.add(a.iter().copied());
            }
            m.maximize();
            assert_eq!(m.size, kuhn(&adj, nr));
            // A valid matching: mates agree.
            for (u, &g) in m.mate_left.iter().enumerate() {
                if g != NONE {
                    assert_eq!(m.mate_right[g as usize], u as u32);
                    assert!(adj[u].contains(&g));
                }
            }
        }
    }

    #[test]
    fn a_huge_claimed_image_size_is_an_error_not_an_allocation_failure() {
        // Found by fuzz/fuzz_targets/metrics.rs.
        let gt = [[0.0, 0.0, 5.0, 5.0]];
        let s = crate::metrics::Sample { filename: "big", width: 1e12, height: 1e12, gt: &gt, ..Default::default() };
        let e = crate::metrics::evaluate(&[s], &crate::metrics::EvalConfig::default()).unwrap_err();
        assert!(e.to_string().contains("big: image size"), "{e}");
    }

    #[test]
    fn rasterize_like_matlab_linspace() {
        let mut px = Vec::new();
        // Length 3: ceil(3) = 3 points at x = 0.5, 2.0, 3.5; pixel 1 gets none, as in MATLAB.
        rasterize(&[[0.5, 0.5, 3.5, 0.5]], 10, 10, |p, _| px.push(p));
        assert_eq!(px, vec![0, 2, 3]);
        px.clear();
        rasterize(&[[-5.0, 20.0, -5.0, 20.5]], 10, 10, |p, _| px.push(p));
        assert_eq!(px, vec![90]); // one point, clamped into the corner
    }

    #[test]
    fn a_segment_reaching_far_outside_marks_what_point_by_point_marks() {
        let mut next = crate::test_util::uniform(7);
        let (w, h) = (13, 9);
        let mut long_paths = 0;
        for i in 0..3000 {
            // Ends up to 10^4 pixels out (brute force stays cheap), some inside, some axis-aligned.
            let reach = [20.0, 300.0, 1e4][i % 3];
            let mut l = [0.0; 4].map(|_| (next() - 0.5) * 2.0 * reach);
            if i % 5 == 0 {
                l[0] = next() * w as f64;
                l[1] = next() * h as f64;
            }
            if i % 7 == 0 {
                l[2] = l[0] + (next() - 0.5) * 0.5;
            }
            let limit = 2 * (w + h) + 16;
            let (mut fast, mut brute) = (vec![false; w * h], vec![false; w * h]);
            rasterize_one(&l, w, h, limit, &mut |p| fast[p] = true);
            rasterize_one(&l, w, h, usize::MAX, &mut |p| brute[p] = true);
            assert_eq!(fast, brute, "{l:?}");
            long_paths += usize::from(((l[2] - l[0]).hypot(l[3] - l[1])).ceil() as usize > limit);
        }
        assert!(long_paths > 1500, "{long_paths}");
    }

    #[test]
    fn a_segment_1e35_pixels_long_is_rasterised_at_once() {
        // Found by fuzz/fuzz_targets/metrics.rs (it never returned).
        let mut px = std::collections::BTreeSet::new();
        rasterize(&[[15.0, -3.2e35, 0.0, 0.0], [1.5, -1e30, 1.6, 1e30]], 3, 3, |p, _| {
            px.insert(p);
        });
        // The first one runs down the clamped top row from x = 15 towards 0: x clamps to column 2
        // (pixel 2) and then moves under a pixel a point, through columns 2, 1, 0.
        assert_eq!(px.into_iter().collect::<Vec<_>>(), vec![0, 1, 2, 4, 7]);
    }
}
