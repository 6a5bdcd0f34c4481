//! Tri-point decoding: from a root-point map, an optional line map and a displacement map to
//! line segments.
//!
//! The pipeline, per image:
//! 1. score = f(root) * f(line)^alpha (PFM; `f` is the sigmoid when the maps are logits);
//! 2. a pixel is a peak when its score equals the maximum of the `k x k` window around it
//!    (max-pool NMS; the window is cut at the map border, as with PyTorch's `max_pool2d` padding);
//! 3. peaks with score > `threshold` are ranked by descending score, ties by ascending row-major
//!    index, and the first `top_k` kept;
//! 4. each peak `(c, r)` gives `start = (c, r) + disp[0..2]`, `end = (c, r) + disp[2..4]` in map
//!    pixels; segments not longer than `min_length` map pixels are dropped;
//! 5. with a line map and `snap`, `extend` or `trim` on (not in the paper), each segment is moved
//!    sideways onto the line map's ridge, its ends grown along the ridge, and ends past the ridge
//!    pulled back, in that order;
//! 6. with `dedupe > 0` (not in the paper), a segment whose two endpoints both lie within `dedupe`
//!    map pixels of a better segment already kept is dropped as a duplicate or a piece of it;
//! 7. with `merge > 0` (not in the paper), the segments left are merged in score order: one that
//!    lies along a better one (both ends within `merge` map pixels of it, or of its line at an
//!    angle under 3 degrees with their extents overlapping) is joined to it, which grows to cover
//!    both and gains confidence: its score becomes `1 - (1 - s) * prod(1 - merge_weight * s_i)`
//!    over the segments joined to it; the segments are then re-ranked by these scores;
//! 8. coordinates are scaled to the image, clipped to it and put in canonical endpoint order.
//!
//! See [`crate::segment`] for the coordinate convention.

use ndarray::{ArrayView2, ArrayView3, ArrayViewD, Axis, Ix2, Ix3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::{Error, Result, Segment};

/// Decoder settings. [`Default`] is [`DecodeConfig::tplsd`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DecodeConfig {
    /// PFM exponent: score = root * line^alpha. 0 disables PFM; ignored without a line map.
    pub alpha: f32,
    /// Whether the root and line maps are logits (the sigmoid is applied) or probabilities.
    pub logits: bool,
    /// NMS window size in map pixels; odd, at least 1 (1 keeps every pixel).
    pub nms_kernel: usize,
    /// A peak is kept when its score is strictly greater than this.
    pub threshold: f32,
    /// Keep at most this many peaks (the highest scores), before the length filter.
    pub top_k: Option<usize>,
    /// When positive, drop segments whose length in map pixels is not greater than this.
    pub min_length: f32,
    /// When positive, drop a segment whose two endpoints both lie within this many map pixels of
    /// a higher-scored segment kept: a duplicate, or a piece of it. For models trained with
    /// displacement targets along the whole segment (`EncodeConfig::along_radius`), whose roots
    /// away from the midpoint repeat the segment. 0 disables it (TP-LSD, M-LSD).
    pub dedupe: f32,
    /// When positive, move each segment sideways onto the ridge of the line map, at most this many
    /// map pixels at either end: the ridge's offset across the segment, found at points along its
    /// middle 70% (to a sub-pixel peak), is fitted with a straight line (weighted by the line
    /// map's value there), and each end moves across the segment by the fit's value there; the
    /// extent along the segment does not change. Needs a line map. 0 disables it (TP-LSD, M-LSD).
    pub snap: f32,
    /// When positive, grow each end of a segment (after `snap`) straight on while the line map's
    /// ridge continues ahead of it: in steps of one map pixel, the highest line-map value across
    /// the segment within 1.5 map pixels must exceed `extend` and lie inside that range, not at
    /// its edge. The end stops at the last such step, less 1.5 map pixels (about the half-width
    /// of the ridge of a line it meets). Needs a line map. 0 disables it (TP-LSD, M-LSD).
    pub extend: f32,
    /// When positive, pull back each end of a segment (after `snap` and `extend`) that overshoots
    /// the line map's ridge: stepping inward from the end one map pixel at a time, over at most a
    /// third of the segment's length, the end moves to one map pixel short of the first point
    /// that passes `extend`'s ridge test with this threshold; unchanged when none does. Meant to
    /// follow `snap`, which puts the segment on the ridge first. Needs a line map. 0 disables it
    /// (TP-LSD, M-LSD).
    pub trim: f32,
    /// When positive, merge each segment (after all the above) into a better one it lies along:
    /// both its ends within this many map pixels of that segment, or of that segment's line with
    /// their directions within 3 degrees and their extents along it overlapping (the better one
    /// then grows to cover both). A long line found at several roots comes out once, whole, and
    /// ranked higher than a line found at one: see `merge_weight`. 0 disables it (TP-LSD, M-LSD).
    pub merge: f32,
    /// How much each segment merged into another raises that one's score `s`: the merged score is
    /// `1 - (1 - s) * prod(1 - merge_weight * s_i)` over the merged segments' scores `s_i` (all
    /// read as probabilities, clamped to [0, 1]); a segment nothing merges into keeps its score.
    /// In [0, 1]; 0 merges without changing scores.
    pub merge_weight: f32,
    /// Map-to-image scale `[sx, sy]`: image coordinate = map coordinate * scale.
    pub scale: [f32; 2],
    /// Clip segments to the image `[0, W_map * sx] x [0, H_map * sy]`, keeping their direction.
    pub clip: bool,
    /// Put endpoints in canonical order (start = left-most; for vertical segments the upper one).
    pub canonical_order: bool,
}

impl Default for DecodeConfig {
    fn default() -> Self {
        Self::tplsd()
    }
}

impl DecodeConfig {
    /// TP-LSD's decoding (authors' demo): PFM alpha 0.5, probabilities, 5x5 NMS, threshold 0.25,
    /// no top-K, no length filter.
    pub fn tplsd() -> Self {
        DecodeConfig {
            alpha: 0.5,
            logits: false,
            nms_kernel: 5,
            threshold: 0.25,
            top_k: None,
            min_length: 0.0,
            dedupe: 0.0,
            snap: 0.0,
            extend: 0.0,
            trim: 0.0,
            merge: 0.0,
            merge_weight: 0.2,
            scale: [1.0, 1.0],
            clip: true,
            canonical_order: true,
        }
    }

    /// M-LSD's own decoding: no line map, probabilities (its graph applies the sigmoid), 3x3 NMS,
    /// top-200 peaks, threshold 0.1, segments longer than 20 map pixels.
    pub fn mlsd() -> Self {
        DecodeConfig { alpha: 0.0, nms_kernel: 3, threshold: 0.1, top_k: Some(200), min_length: 20.0, ..Self::tplsd() }
    }

    /// The preset of a model family by name: `"tplsd"` or `"mlsd"`.
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "tplsd" => Ok(Self::tplsd()),
            "mlsd" => Ok(Self::mlsd()),
            other => {
                Err(Error::InvalidValue(format!("unknown decoder preset {other:?}; expected \"tplsd\" or \"mlsd\"")))
            }
        }
    }

    /// The first setting that is on and needs a line map (`snap`, `extend`, `trim`), with its value.
    pub fn needs_line_map(&self) -> Option<(&'static str, f32)> {
        [("snap", self.snap), ("extend", self.extend), ("trim", self.trim)].into_iter().find(|&(_, v)| v > 0.0)
    }

    /// Checks every field's range.
    pub fn validate(&self) -> Result<()> {
        if self.nms_kernel == 0 || self.nms_kernel.is_multiple_of(2) {
            return Err(Error::InvalidValue(format!("nms_kernel must be odd and >= 1, got {}", self.nms_kernel)));
        }
        if !(self.alpha.is_finite() && self.alpha >= 0.0) {
            return Err(Error::InvalidValue(format!("alpha must be finite and >= 0, got {}", self.alpha)));
        }
        if self.threshold.is_nan() {
            return Err(Error::InvalidValue("threshold is NaN".into()));
        }
        if !(self.min_length.is_finite() && self.min_length >= 0.0) {
            return Err(Error::InvalidValue(format!("min_length must be finite and >= 0, got {}", self.min_length)));
        }
        if !(self.dedupe.is_finite() && self.dedupe >= 0.0) {
            return Err(Error::InvalidValue(format!("dedupe must be finite and >= 0, got {}", self.dedupe)));
        }
        if !(self.snap.is_finite() && self.snap >= 0.0) {
            return Err(Error::InvalidValue(format!("snap must be finite and >= 0, got {}", self.snap)));
        }
        if !(self.extend.is_finite() && self.extend >= 0.0) {
            return Err(Error::InvalidValue(format!("extend must be finite and >= 0, got {}", self.extend)));
        }
        if !(self.trim.is_finite() && self.trim >= 0.0) {
            return Err(Error::InvalidValue(format!("trim must be finite and >= 0, got {}", self.trim)));
        }
        if !(self.merge.is_finite() && self.merge >= 0.0) {
            return Err(Error::InvalidValue(format!("merge must be finite and >= 0, got {}", self.merge)));
        }
        if !(0.0..=1.0).contains(&self.merge_weight) {
            return Err(Error::InvalidValue(format!("merge_weight must be in [0, 1], got {}", self.merge_weight)));
        }
        if !self.scale.iter().all(|s| s.is_finite() && *s > 0.0) {
            return Err(Error::InvalidValue(format!("scale must be finite and > 0, got {:?}", self.scale)));
        }
        Ok(())
    }
}

/// The maps of one image, as views of any layout: `root` and `line` are `(H, W)`,
/// `disp` is `(4, H, W)` with channels `(dx_start, dy_start, dx_end, dy_end)` in map pixels.
/// An NHWC displacement map `(H, W, 4)` becomes `(4, H, W)` without a copy through
/// `view.permuted_axes([2, 0, 1])`, or use [`Maps::from_dyn`].
#[derive(Clone, Debug)]
pub struct Maps<'a> {
    /// Root-point (center) map.
    pub root: ArrayView2<'a, f32>,
    /// Displacement map, channels first.
    pub disp: ArrayView3<'a, f32>,
    /// Optional line segmentation map, for PFM.
    pub line: Option<ArrayView2<'a, f32>>,
}

impl<'a> Maps<'a> {
    /// Checks that the shapes agree.
    pub fn new(
        root: ArrayView2<'a, f32>,
        disp: ArrayView3<'a, f32>,
        line: Option<ArrayView2<'a, f32>>,
    ) -> Result<Self> {
        let (h, w) = root.dim();
        if disp.dim() != (4, h, w) {
            return Err(Error::Shape(format!(
                "displacement map has shape {:?}, expected (4, {h}, {w}) to match the root map",
                disp.shape()
            )));
        }
        if let Some(l) = &line
            && l.dim() != (h, w)
        {
            return Err(Error::Shape(format!(
                "line map has shape {:?}, expected ({h}, {w}) to match the root map",
                l.shape()
            )));
        }
        Ok(Maps { root, disp, line })
    }

    /// Accepts the layouts models produce: root and line as `(H, W)`, `(1, H, W)`, `(1, 1, H, W)`,
    /// `(H, W, 1)` or `(1, H, W, 1)`; displacement as `(4, H, W)` or `(H, W, 4)`, with or without a
    /// leading batch axis of size 1. No data is copied.
    pub fn from_dyn(
        root: ArrayViewD<'a, f32>,
        disp: ArrayViewD<'a, f32>,
        line: Option<ArrayViewD<'a, f32>>,
    ) -> Result<Self> {
        let root = squeeze_score_map(root, "root")?;
        let line = line.map(|l| squeeze_score_map(l, "line")).transpose()?;
        let (h, w) = root.dim();
        let mut d = disp;
        while d.ndim() > 3 && d.shape()[0] == 1 {
            d = d.index_axis_move(Axis(0), 0);
        }
        let shape = d.shape().to_vec();
        let disp = match shape.as_slice() {
            [4, a, b] if (*a, *b) == (h, w) => d.into_dimensionality::<Ix3>().expect("checked ndim"),
            [a, b, 4] if (*a, *b) == (h, w) => {
                d.into_dimensionality::<Ix3>().expect("checked ndim").permuted_axes([2, 0, 1])
            }
            _ => {
                return Err(Error::Shape(format!(
                    "displacement map has shape {shape:?}; expected (4, {h}, {w}) or ({h}, {w}, 4) to match the root map"
                )));
            }
        };
        Maps::new(root, disp, line)
    }

    /// Map height and width.
    pub fn dim(&self) -> (usize, usize) {
        self.root.dim()
    }
}

fn squeeze_score_map<'a>(mut a: ArrayViewD<'a, f32>, name: &str) -> Result<ArrayView2<'a, f32>> {
    let original = a.shape().to_vec();
    while a.ndim() > 2 && a.shape()[0] == 1 {
        a = a.index_axis_move(Axis(0), 0);
    }
    if a.ndim() == 3 && a.shape()[2] == 1 {
        a = a.index_axis_move(Axis(2), 0);
    }
    a.into_dimensionality::<Ix2>().map_err(|_| {
        Error::Shape(format!(
            "{name} map has shape {original:?}; expected (H, W), (1, H, W), (1, 1, H, W) or (1, H, W, 1)"
        ))
    })
}

/// A root point kept by NMS and the threshold.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Peak {
    /// Map row.
    pub row: usize,
    /// Map column.
    pub col: usize,
    /// Fused score (after sigmoid and PFM).
    pub score: f32,
}

#[inline]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// Row `y` of the fused score map, `f(root) * f(line)^alpha`, into `out`. Errors on NaN.
fn score_row(maps: &Maps, cfg: &DecodeConfig, y: usize, out: &mut [f32]) -> Result<()> {
    let f = |v: f32| if cfg.logits { sigmoid(v) } else { v };
    let root = maps.root.row(y);
    match root.as_slice() {
        Some(s) if !cfg.logits => out.copy_from_slice(s),
        _ => out.iter_mut().zip(root.iter()).for_each(|(o, &v)| *o = f(v)),
    }
    if let Some(line) = maps.line.as_ref().filter(|_| cfg.alpha != 0.0) {
        let line = line.row(y);
        let gate = |l: f32| {
            let l = f(l);
            // sqrt for the common alpha = 0.5: exact, and what numpy and torch compute for it.
            if cfg.alpha == 0.5 {
                l.sqrt()
            } else if cfg.alpha == 1.0 {
                l
            } else {
                l.powf(cfg.alpha)
            }
        };
        match line.as_slice() {
            Some(ls) => out.iter_mut().zip(ls).for_each(|(s, &l)| *s *= gate(l)),
            None => out.iter_mut().zip(line.iter()).for_each(|(s, &l)| *s *= gate(l)),
        }
    }
    // NaN or infinity in either map shows up in the product (a score of inf would rank above
    // every real one). A branch-free count first (it vectorises).
    if out.iter().map(|v| !v.is_finite() as u32).sum::<u32>() > 0 {
        let x = out.iter().position(|v| !v.is_finite()).expect("a non-finite score was counted");
        let r = maps.root[[y, x]];
        let (which, v) =
            if !f(r).is_finite() { ("root", r) } else { ("line", maps.line.as_ref().map_or(r, |l| l[[y, x]])) };
        return Err(Error::NonFinite(format!("{which} map is {v} at row {y}, column {x}")));
    }
    Ok(())
}

#[inline(always)]
fn fmax(a: f32, b: f32) -> f32 {
    // Inputs hold no NaN here; this form compiles to a plain vector max.
    if a > b { a } else { b }
}

/// Appends the [`rank_key`]s of a row's pixels with score > `threshold` that equal `pooled`.
/// The comparison runs as a vectorised byte mask, scanned 8 pixels at a time: peaks are sparse
/// and random, so a per-pixel branch would mispredict.
fn push_peaks(keys: &mut Vec<u64>, row: &[f32], pooled: &[f32], threshold: f32, offset: usize, mask: &mut Vec<u8>) {
    mask.clear();
    mask.extend(row.iter().zip(pooled).map(|(&s, &p)| ((s > threshold) & (s == p)) as u8));
    let chunks = mask.chunks_exact(8);
    let tail = chunks.remainder().len();
    for (c, chunk) in chunks.enumerate() {
        let mut bits = u64::from_le_bytes(chunk.try_into().expect("8 bytes"));
        while bits != 0 {
            let x = c * 8 + (bits.trailing_zeros() / 8) as usize;
            keys.push(rank_key(row[x], offset + x));
            bits &= bits - 1; // clear the lowest set bit (its byte holds a single 1)
        }
    }
    for x in row.len() - tail..row.len() {
        if mask[x] != 0 {
            keys.push(rank_key(row[x], offset + x));
        }
    }
}

/// `out[x] = max(src[x], ..., src[x + k - 1])`, one pass. `K` fixes the common window sizes at
/// compile time so the loop vectorises with the window in registers; `K = 0` reads `k`.
fn window_max<const K: usize>(out: &mut [f32], src: &[f32], k: usize) {
    let k = if K > 0 { K } else { k };
    for (x, o) in out.iter_mut().enumerate() {
        *o = src[x..x + k].iter().fold(f32::NEG_INFINITY, |m, &v| fmax(m, v));
    }
}

/// Per-thread buffers of the streaming NMS, reused from image to image.
#[derive(Default)]
struct Scratch {
    /// Ring of the last `k` score rows.
    scores: Vec<f32>,
    /// Ring of the last `k` row-max rows.
    rowmax: Vec<f32>,
    /// One padded source row, then one pooled row.
    padded: Vec<f32>,
    pooled: Vec<f32>,
    mask: Vec<u8>,
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::new(Scratch::default());
}

/// The peaks of the fused score map under `k x k` max-pool NMS (the window cut at the border,
/// as PyTorch's `max_pool2d` with `-inf` padding), with score > `threshold`, as [`rank_key`]s in
/// row-major order.
///
/// Streaming and separable: score rows are computed as they are needed into a ring of `k` rows,
/// each gets its row max (ring of `k` rows), and row `y` is compared with the column max of the
/// ring once row `y + k/2` is in. Only `k` rows are ever held, so the work stays in cache.
fn nms_keys(maps: &Maps, cfg: &DecodeConfig) -> Result<Vec<u64>> {
    let (h, w) = maps.dim();
    let k = cfg.nms_kernel;
    let r = k / 2;
    let mut keys = Vec::new();
    SCRATCH.with_borrow_mut(|Scratch { scores, rowmax, padded, pooled, mask }| {
        scores.resize(k * w, 0.0);
        rowmax.resize(k * w, 0.0);
        padded.clear();
        padded.resize(w + 2 * r, f32::NEG_INFINITY);
        pooled.resize(w, 0.0);
        for y_in in 0..h + r {
            if y_in < h {
                let slot = (y_in % k) * w;
                score_row(maps, cfg, y_in, &mut scores[slot..slot + w])?;
                padded[r..r + w].copy_from_slice(&scores[slot..slot + w]);
                let out = &mut rowmax[slot..slot + w];
                match k {
                    1 => out.copy_from_slice(&padded[..w]),
                    3 => window_max::<3>(out, padded, k),
                    5 => window_max::<5>(out, padded, k),
                    7 => window_max::<7>(out, padded, k),
                    _ => window_max::<0>(out, padded, k),
                }
            }
            let Some(y) = y_in.checked_sub(r) else { continue };
            let (y0, y1) = (y.saturating_sub(r), (y + r).min(h - 1));
            pooled.copy_from_slice(&rowmax[(y0 % k) * w..][..w]);
            for yy in y0 + 1..=y1 {
                for (o, &v) in pooled.iter_mut().zip(&rowmax[(yy % k) * w..][..w]) {
                    *o = fmax(*o, v);
                }
            }
            let slot = (y % k) * w;
            push_peaks(&mut keys, &scores[slot..slot + w], pooled, cfg.threshold, y * w, mask);
        }
        Ok(keys)
    })
}

/// A sort key: descending score, then ascending flat index, as one integer.
#[inline]
fn rank_key(score: f32, index: usize) -> u64 {
    // Map the float's bits to an unsigned order (IEEE total order), then invert for descending.
    let b = score.to_bits();
    let ordered = if b >> 31 == 1 { !b } else { b | 0x8000_0000 };
    ((!ordered as u64) << 32) | index as u64
}

/// The score a [`rank_key`] was made from.
#[inline]
fn key_score(key: u64) -> f32 {
    let ordered = !((key >> 32) as u32);
    f32::from_bits(if ordered >> 31 == 1 { ordered & 0x7FFF_FFFF } else { !ordered })
}

#[inline]
fn key_index(key: u64) -> usize {
    (key & 0xFFFF_FFFF) as usize
}

/// The [`rank_key`]s of the kept peaks and whether they are still in row-major order (they are,
/// unless `top_k` selected some of them).
fn select(maps: &Maps, cfg: &DecodeConfig) -> Result<(Vec<u64>, bool)> {
    cfg.validate()?;
    let (h, w) = maps.dim();
    if h == 0 || w == 0 {
        return Ok((Vec::new(), true));
    }
    if h * w > u32::MAX as usize {
        return Err(Error::Shape(format!("map of {h}x{w} pixels is too large (at most 2^32 pixels)")));
    }
    let mut keys = nms_keys(maps, cfg)?;
    if let Some(k) = cfg.top_k {
        if k == 0 {
            keys.clear();
        } else if k < keys.len() {
            keys.select_nth_unstable(k - 1);
            keys.truncate(k);
            return Ok((keys, false));
        }
    }
    Ok((keys, true))
}

/// Sorts keys. When they were pushed in ascending order of their low 32 bits, a stable sort on
/// the high 32 bits (the score) gives the same order as a full sort; an LSD radix sort does it in
/// at most four linear passes, skipping a pass whose digit is the same for every key.
fn sort_keys(keys: &mut Vec<u64>, low_bits_ascending: bool) {
    let n = keys.len();
    if !low_bits_ascending || n < 256 {
        keys.sort_unstable();
        return;
    }
    let mut hist = [[0usize; 256]; 4];
    for &k in keys.iter() {
        let hi = (k >> 32) as u32;
        for (d, h) in hist.iter_mut().enumerate() {
            h[((hi >> (8 * d)) & 0xFF) as usize] += 1;
        }
    }
    let mut tmp = vec![0u64; n];
    for (d, h) in hist.iter().enumerate() {
        if h.contains(&n) {
            continue;
        }
        let mut next = [0usize; 256];
        let mut acc = 0;
        for (b, &c) in h.iter().enumerate() {
            next[b] = acc;
            acc += c;
        }
        for &k in keys.iter() {
            let b = ((k >> (32 + 8 * d)) & 0xFF) as usize;
            tmp[next[b]] = k;
            next[b] += 1;
        }
        std::mem::swap(keys, &mut tmp);
    }
}

/// The root points of one image: NMS peaks with score > threshold, best first (ties: lower
/// row-major index first), at most `top_k`.
pub fn peaks(maps: &Maps, cfg: &DecodeConfig) -> Result<Vec<Peak>> {
    let (mut keys, row_major) = select(maps, cfg)?;
    sort_keys(&mut keys, row_major);
    let w = maps.dim().1;
    Ok(keys.into_iter().map(|k| Peak { row: key_index(k) / w, col: key_index(k) % w, score: key_score(k) }).collect())
}

/// Decodes one image's maps into segments sorted by descending score.
///
/// ```
/// use ndarray::{Array2, Array3};
/// use tplsd_core::decode::{decode, DecodeConfig, Maps};
///
/// let mut root = Array2::<f32>::zeros((8, 8));
/// root[[4, 3]] = 0.9; // a root point at x = 3, y = 4
/// let mut disp = Array3::<f32>::zeros((4, 8, 8));
/// disp[[0, 4, 3]] = -2.0; // start = (1, 4)
/// disp[[2, 4, 3]] = 2.0; // end = (5, 4)
/// let maps = Maps::new(root.view(), disp.view(), None).unwrap();
/// let segments = decode(&maps, &DecodeConfig { scale: [2.0, 2.0], ..DecodeConfig::tplsd() }).unwrap();
/// assert_eq!(segments[0].to_array(), [2.0, 8.0, 10.0, 8.0]);
/// ```
pub fn decode(maps: &Maps, cfg: &DecodeConfig) -> Result<Vec<Segment>> {
    let (h, w) = maps.dim();
    let (bw, bh) = (w as f32 * cfg.scale[0], h as f32 * cfg.scale[1]);
    let (mut keys, row_major) = select(maps, cfg)?;
    sort_keys(&mut keys, row_major);
    if let (None, Some((name, v))) = (&maps.line, cfg.needs_line_map()) {
        return Err(Error::InvalidValue(format!("{name} = {v} needs a line map; these maps have none")));
    }
    let channels = [0, 1, 2, 3].map(|c| maps.disp.index_axis(Axis(0), c));
    let reach_limit = 2.0 * ((w * w + h * h) as f32).sqrt();
    let mut kept: Vec<Segment> = Vec::with_capacity(keys.len()); // in map pixels, best first
    for &key in &keys {
        let (row, col) = (key_index(key) / w, key_index(key) % w);
        let d = channels.each_ref().map(|ch| ch[[row, col]]);
        if !d.iter().all(|v| v.is_finite()) {
            return Err(Error::NonFinite(format!("displacement at row {row}, column {col} is {d:?}")));
        }
        // Length from the displacements, as M-LSD computes it, so that the filter matches exactly.
        if cfg.min_length > 0.0 && ((d[0] - d[2]).powi(2) + (d[1] - d[3]).powi(2)).sqrt() <= cfg.min_length {
            continue;
        }
        let (x, y) = (col as f32, row as f32);
        let mut m = Segment::new(x + d[0], y + d[1], x + d[2], y + d[3], key_score(key)); // map pixels
        // The refinements sample along the segment, so their time grows with its length: one
        // longer than twice the map's diagonal cannot follow the map's ridge and is left as it is
        // (a displacement of 1e7 took seconds in snap, found by fuzzing).
        let refinable = m.length() <= reach_limit;
        if let Some(line) = maps.line.as_ref().filter(|_| refinable) {
            if cfg.snap > 0.0 {
                // The reach is sampled across the segment: beyond the map's size it finds nothing
                // more (and a reach of 1e30 never returned; found by fuzzing).
                m = snap(m, line, cfg.logits, cfg.snap.min(reach_limit));
            }
            if cfg.extend > 0.0 {
                m = extend(m, line, cfg.logits, cfg.extend);
            }
            if cfg.trim > 0.0 {
                m = trim(m, line, cfg.logits, cfg.trim);
            }
        }
        if cfg.dedupe > 0.0 {
            let covered =
                |k: &Segment| k.distance_to_point(m.start) <= cfg.dedupe && k.distance_to_point(m.end) <= cfg.dedupe;
            if kept.iter().any(covered) {
                continue;
            }
        }
        kept.push(m);
    }
    if cfg.merge > 0.0 {
        kept = merge(&kept, cfg.merge, cfg.merge_weight);
    }
    let [sx, sy] = cfg.scale;
    let inside = |v: glam::Vec2| v.x >= 0.0 && v.y >= 0.0 && v.x <= bw && v.y <= bh;
    kept.into_iter()
        .map(|m| {
            let mut s = Segment::new(m.start.x * sx, m.start.y * sy, m.end.x * sx, m.end.y * sy, m.score);
            // Finite displacements can still overflow f32 once added and scaled (found by fuzzing).
            if !(s.start.is_finite() && s.end.is_finite()) {
                return Err(Error::NonFinite(format!(
                    "a segment's endpoints overflow: {:?} to {:?} map pixels at scale {:?}",
                    m.start, m.end, cfg.scale
                )));
            }
            if cfg.clip && !(inside(s.start) && inside(s.end)) {
                // The root point lies inside the image, so some part of the segment always does
                // (and a merged segment contains its best piece, which has a root inside).
                s = s.clipped(bw, bh).unwrap_or(s);
            }
            Ok(if cfg.canonical_order { s.canonical() } else { s })
        })
        .collect()
}

/// Directions within this angle count as collinear for [`merge`], in degrees.
const MERGE_ANGLE_DEG: f64 = 3.0;

/// Grid cells that a merged segment's reach may cover before [`merge`] tests it against every
/// segment instead (a segment with far-flung ends, say).
const MERGE_MAX_CELLS: f64 = 4096.0;

/// `merge` (step 7): `segs` best first; returns the merged segments best first by their new
/// scores (ties in the order of their best pieces). Each segment is tested against the merged
/// segments so far, best first, and joins the first that takes it. A grid of the merged
/// segments' reaches keeps this near linear: a segment is only tested against those whose reach
/// meets its bounding box, since the others cannot take it.
fn merge(segs: &[Segment], tol: f32, weight: f32) -> Vec<Segment> {
    use glam::DVec2;
    struct Merged {
        best: Segment,
        best_len: f64,
        origin: DVec2,
        dir: DVec2,
        // extent along `dir` from `origin`
        lo: f64,
        hi: f64,
        // prod(1 - weight * s_i) times (1 - s) of the best piece: 1 - score
        miss: f64,
        // whether any segment was merged into it (else it keeps its score exactly)
        joined: bool,
        // the bounding box of `ends()`, grown by the tolerance: a quick first test
        reach: (DVec2, DVec2),
    }
    impl Merged {
        fn ends(&self) -> (DVec2, DVec2) {
            (self.origin + self.dir * self.lo, self.origin + self.dir * self.hi)
        }
        fn set_reach(&mut self, tol: f64) {
            let (a, b) = self.ends();
            // A little over `tol`, so that rounding never rejects what the exact tests accept.
            let pad = DVec2::splat(tol * (1.0 + 1e-9) + 1e-9);
            self.reach = (a.min(b) - pad, a.max(b) + pad);
        }
    }
    let near = |(a, b): (DVec2, DVec2), p: DVec2| {
        let d = b - a;
        let t = if d.length_squared() > 0.0 { ((p - a).dot(d) / d.length_squared()).clamp(0.0, 1.0) } else { 0.0 };
        (a + d * t).distance(p)
    };
    let (tol, weight, cos_tol) = (tol as f64, weight as f64, MERGE_ANGLE_DEG.to_radians().cos());
    let mut index = ReachGrid::new((4.0 * tol).max(8.0));
    let mut out: Vec<Merged> = Vec::new();
    let mut candidates: Vec<usize> = Vec::new();
    for s in segs {
        let (a, b) = (s.start.as_dvec2(), s.end.as_dvec2());
        let len = a.distance(b);
        let dir = if len > 0.0 { (b - a) / len } else { DVec2::X };
        let p = (s.score as f64).clamp(0.0, 1.0);
        let (bmin, bmax) = (a.min(b), a.max(b));
        let joins = |m: &Merged| -> Option<(f64, f64)> {
            // Either test below needs a point of the segment within `tol` of the merged one.
            if bmax.x < m.reach.0.x || bmax.y < m.reach.0.y || bmin.x > m.reach.1.x || bmin.y > m.reach.1.y {
                return None;
            }
            let ends = m.ends();
            if near(ends, a) <= tol && near(ends, b) <= tol {
                return Some((m.lo, m.hi)); // covered: no growth
            }
            let n = m.dir.perp();
            if dir.dot(m.dir).abs() < cos_tol || (a - m.origin).dot(n).abs() > tol || (b - m.origin).dot(n).abs() > tol
            {
                return None;
            }
            let (ta, tb) = ((a - m.origin).dot(m.dir), (b - m.origin).dot(m.dir));
            let (lo, hi) = (ta.min(tb), ta.max(tb));
            (lo <= m.hi && hi >= m.lo).then(|| (m.lo.min(lo), m.hi.max(hi)))
        };
        index.candidates((bmin, bmax), out.len(), &mut candidates);
        match candidates.iter().find_map(|&i| joins(&out[i]).map(|ext| (i, ext))) {
            Some((i, (lo, hi))) => {
                let m = &mut out[i];
                if (lo, hi) != (m.lo, m.hi) {
                    (m.lo, m.hi) = (lo, hi);
                    m.set_reach(tol);
                    index.register(i, m.reach);
                }
                m.miss *= 1.0 - weight * p;
                m.joined = true;
            }
            None => {
                let zero = (DVec2::ZERO, DVec2::ZERO);
                let (lo, hi, miss) = (0.0, len, 1.0 - p);
                let mut m =
                    Merged { best: *s, best_len: len, origin: a, dir, lo, hi, miss, joined: false, reach: zero };
                m.set_reach(tol);
                index.register(out.len(), m.reach);
                out.push(m);
            }
        }
    }
    let mut merged: Vec<Segment> = out
        .iter()
        .map(|m| {
            let score = if m.joined { (1.0 - m.miss) as f32 } else { m.best.score };
            if m.lo == 0.0 && m.hi == m.best_len {
                Segment { score, ..m.best } // unchanged geometry, exactly
            } else {
                let (a, b) = m.ends();
                Segment::new(a.x as f32, a.y as f32, b.x as f32, b.y as f32, score)
            }
        })
        .collect();
    merged.sort_by(|x, y| y.score.total_cmp(&x.score)); // stable
    merged
}

/// [`merge`]'s index: which merged segments' reaches (boxes) cover each cell of a square grid.
struct ReachGrid {
    cell: f64,
    cells: std::collections::HashMap<(i64, i64), Vec<usize>>,
    // segments whose reach spans more than MERGE_MAX_CELLS cells: candidates everywhere
    everywhere: Vec<usize>,
    // the cells `[x0, y0, x1, y1]` each segment is listed in, by index
    listed: Vec<Option<[i64; 4]>>,
}

impl ReachGrid {
    fn new(cell: f64) -> Self {
        ReachGrid { cell, cells: Default::default(), everywhere: Vec::new(), listed: Vec::new() }
    }

    /// The cells `[x0, y0, x1, y1]` a box covers, or None when they are too many.
    fn cells_of(&self, (lo, hi): (glam::DVec2, glam::DVec2)) -> Option<[i64; 4]> {
        let span = ((hi.x - lo.x) / self.cell + 2.0) * ((hi.y - lo.y) / self.cell + 2.0);
        // finite and small here, so the casts are exact
        (span <= MERGE_MAX_CELLS).then(|| [lo.x, lo.y, hi.x, hi.y].map(|v| (v / self.cell).floor() as i64))
    }

    /// Lists segment `i` (the next index, or one listed before whose reach has grown) in the
    /// cells of `reach` it is not listed in yet.
    fn register(&mut self, i: usize, reach: (glam::DVec2, glam::DVec2)) {
        if i == self.listed.len() {
            self.listed.push(None);
        }
        let Some(now) = self.cells_of(reach) else {
            if !self.everywhere.contains(&i) {
                self.everywhere.push(i);
            }
            return;
        };
        let before = self.listed[i];
        for cy in now[1]..=now[3] {
            for cx in now[0]..=now[2] {
                if !before.is_some_and(|b| (b[0]..=b[2]).contains(&cx) && (b[1]..=b[3]).contains(&cy)) {
                    self.cells.entry((cx, cy)).or_default().push(i);
                }
            }
        }
        self.listed[i] = Some(now);
    }

    /// Into `out`, ascending (best first): every segment whose reach may meet the box `b`; all
    /// `n` when `b` spans too many cells.
    fn candidates(&self, b: (glam::DVec2, glam::DVec2), n: usize, out: &mut Vec<usize>) {
        out.clear();
        let Some(c) = self.cells_of(b) else {
            out.extend(0..n);
            return;
        };
        for cy in c[1]..=c[3] {
            for cx in c[0]..=c[2] {
                out.extend(self.cells.get(&(cx, cy)).into_iter().flatten());
            }
        }
        out.extend(&self.everywhere);
        out.sort_unstable();
        out.dedup();
    }
}

/// Spacing of the offsets [`snap`] tries across a segment, in map pixels.
const SNAP_STEP: f64 = 0.25;
/// The share of a segment's length at each end that [`snap`] leaves out: near a junction the
/// ridge of the other line would pull the fit.
const SNAP_MARGIN: f64 = 0.15;

/// The line map at `p` (map coordinates), bilinear; pixels outside the map count as 0.
fn bilinear(line: &ArrayView2<f32>, p: glam::DVec2, logits: bool) -> f64 {
    let (h, w) = line.dim();
    let (x0, y0) = (p.x.floor(), p.y.floor());
    let (fx, fy) = (p.x - x0, p.y - y0);
    let mut v = 0.0;
    // This order of the four terms is the reference's (tests/reference.py), for equal sums.
    for (dx, dy, wt) in
        [(0, 0, (1.0 - fx) * (1.0 - fy)), (1, 0, fx * (1.0 - fy)), (0, 1, (1.0 - fx) * fy), (1, 1, fx * fy)]
    {
        let (xi, yi) = (x0 as i64 + dx, y0 as i64 + dy);
        if xi >= 0 && yi >= 0 && (xi as usize) < w && (yi as usize) < h {
            let l = line[[yi as usize, xi as usize]];
            v += wt * (if logits { sigmoid(l) } else { l }) as f64;
        }
    }
    v
}

/// The line map's highest value across a segment at `p` (unit normal `n`), over the offsets
/// `-reach + j * step` for `j` in `0..=last`: `(j, value)`, the first one on ties.
fn peak_across(
    line: &ArrayView2<f32>,
    p: glam::DVec2,
    n: glam::DVec2,
    reach: f64,
    step: f64,
    last: usize,
    logits: bool,
) -> (usize, f64) {
    let (mut jm, mut vm) = (0, f64::NEG_INFINITY);
    for j in 0..=last {
        let v = bilinear(line, p + n * (-reach + j as f64 * step), logits);
        if v > vm {
            (jm, vm) = (j, v);
        }
    }
    (jm, vm)
}

/// `seg` (map pixels) moved sideways onto the line map's ridge; see [`DecodeConfig::snap`].
/// Unchanged when the segment is shorter than 4 map pixels, when fewer than 3 of its sample
/// points see a ridge inside the reach (a maximum that is not at either end of the offsets), or
/// when the fit would move an end by more than `reach`.
fn snap(seg: Segment, line: &ArrayView2<f32>, logits: bool, reach: f32) -> Segment {
    let (a, b) = (seg.start.as_dvec2(), seg.end.as_dvec2());
    let len = a.distance(b);
    let reach = reach as f64;
    let last = (2.0 * reach / SNAP_STEP + 1e-6).floor() as usize; // offsets 0..=last
    if len < 4.0 || last < 2 {
        return seg;
    }
    let u = (b - a) / len;
    let n = glam::DVec2::new(-u.y, u.x);
    let k = ((len / 2.0).floor() as usize).max(6);
    let (t0, t1) = (SNAP_MARGIN * len, (1.0 - SNAP_MARGIN) * len);
    // Weighted least squares of offset = c0 + c1 t: sums of w, w t, w t^2, w o, w t o (w = value^2).
    let (mut sw, mut st, mut stt, mut so, mut sto, mut count) = (0.0, 0.0, 0.0, 0.0, 0.0, 0);
    for i in 0..k {
        let t = t0 + i as f64 * (t1 - t0) / (k - 1) as f64;
        let p = a + u * t;
        let (jm, vm) = peak_across(line, p, n, reach, SNAP_STEP, last, logits);
        if jm == 0 || jm == last {
            continue; // the map rises toward the edge of the reach: no ridge within it
        }
        // Sub-pixel peak: a parabola through the values one map pixel either side of it.
        let om = -reach + jm as f64 * SNAP_STEP;
        let c = p + n * om;
        let (y0, y1, y2) = (bilinear(line, c - n, logits), vm, bilinear(line, c + n, logits));
        let den = y0 - 2.0 * y1 + y2;
        let frac = if den.abs() > 1e-12 { (0.5 * (y0 - y2) / den).clamp(-0.5, 0.5) } else { 0.0 };
        let o = om + frac;
        let wt = y1 * y1;
        sw += wt;
        st += wt * t;
        stt += wt * t * t;
        so += wt * o;
        sto += wt * t * o;
        count += 1;
    }
    let det = sw * stt - st * st;
    if count < 3 || det.is_nan() || det <= 0.0 {
        return seg;
    }
    let c1 = (sw * sto - st * so) / det;
    let c0 = (so - c1 * st) / sw;
    let (s0, s1) = (c0, c0 + c1 * len);
    if s0.is_nan() || s1.is_nan() || s0.abs() > reach || s1.abs() > reach {
        return seg;
    }
    let (p, q) = ((a + n * s0).as_vec2(), (b + n * s1).as_vec2());
    Segment::new(p.x, p.y, q.x, q.y, seg.score)
}

/// How far across a segment [`extend`] looks for the ridge, and in what steps (map pixels).
const EXTEND_REACH: f64 = 1.5;
const EXTEND_STEP: f64 = 0.5;
/// How far [`extend`] moves an end back from the last step on the ridge (map pixels).
const EXTEND_BACKOFF: f64 = 1.5;

/// Whether `q` (map pixels, inside the map) lies on a ridge of the line map running along the unit
/// direction whose normal is `n`: the highest value across, within [`EXTEND_REACH`], exceeds `tau`
/// and lies inside that range, not at its edge. The test of [`extend`] and [`trim`].
fn on_ridge(line: &ArrayView2<f32>, q: glam::DVec2, n: glam::DVec2, tau: f32, logits: bool) -> bool {
    let (h, w) = line.dim();
    if !(q.x >= 0.0 && q.y >= 0.0 && q.x <= (w - 1) as f64 && q.y <= (h - 1) as f64) {
        return false;
    }
    let last = (2.0 * EXTEND_REACH / EXTEND_STEP).round() as usize; // offsets 0..=last
    let (jm, vm) = peak_across(line, q, n, EXTEND_REACH, EXTEND_STEP, last, logits);
    vm > tau as f64 && jm > 0 && jm < last
}

/// `seg` (map pixels) with each end `e` moved to `f(e, outward, normal, length)`, `outward` the
/// unit direction away from the other end and `normal` the segment's unit normal; unchanged when
/// it is shorter than 4 map pixels. The frame of [`extend`] and [`trim`].
fn move_ends(seg: Segment, f: impl Fn(glam::DVec2, glam::DVec2, glam::DVec2, f64) -> glam::DVec2) -> Segment {
    let (a, b) = (seg.start.as_dvec2(), seg.end.as_dvec2());
    let len = a.distance(b);
    if len < 4.0 {
        return seg;
    }
    let u = (b - a) / len;
    let n = glam::DVec2::new(-u.y, u.x);
    let (p, q) = (f(a, -u, n, len).as_vec2(), f(b, u, n, len).as_vec2());
    Segment::new(p.x, p.y, q.x, q.y, seg.score)
}

/// `seg` (map pixels) with each end grown along the line map's ridge; see [`DecodeConfig::extend`].
fn extend(seg: Segment, line: &ArrayView2<f32>, logits: bool, tau: f32) -> Segment {
    move_ends(seg, |e, out, n, _| {
        let mut k = 0usize;
        while on_ridge(line, e + out * (k + 1) as f64, n, tau, logits) {
            k += 1;
        }
        e + out * (k as f64 - EXTEND_BACKOFF).max(0.0)
    })
}

/// `seg` (map pixels) with each end that overshoots the line map's ridge pulled back onto it; see
/// [`DecodeConfig::trim`].
fn trim(seg: Segment, line: &ArrayView2<f32>, logits: bool, tau: f32) -> Segment {
    move_ends(seg, |e, out, n, len| {
        let reach = (len / 3.0).floor() as usize;
        let first = (0..=reach).find(|&k| on_ridge(line, e - out * k as f64, n, tau, logits));
        first.map_or(e, |k| e - out * k.saturating_sub(1) as f64)
    })
}

/// Decodes many images in parallel (rayon). The result for image `i` is at index `i`.
pub fn decode_batch(maps: &[Maps], cfg: &DecodeConfig) -> Result<Vec<Vec<Segment>>> {
    cfg.validate()?;
    maps.par_iter()
        .enumerate()
        .map(|(i, m)| decode(m, cfg).map_err(|e| Error::InvalidValue(format!("image {i}: {e}"))))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{Array2, Array3};

    fn maps_with(root: &Array2<f32>, disp: &Array3<f32>) -> Vec<Peak> {
        let m = Maps::new(root.view(), disp.view(), None).unwrap();
        peaks(&m, &DecodeConfig { threshold: 0.0, ..DecodeConfig::tplsd() }).unwrap()
    }

    #[test]
    fn plateau_keeps_every_equal_pixel_and_orders_by_index() {
        let mut root = Array2::<f32>::zeros((6, 6));
        root[[2, 2]] = 0.5;
        root[[2, 3]] = 0.5;
        let p = maps_with(&root, &Array3::zeros((4, 6, 6)));
        assert_eq!(p.iter().map(|p| (p.row, p.col)).collect::<Vec<_>>(), vec![(2, 2), (2, 3)]);
    }

    #[test]
    fn radix_sort_equals_full_sort_on_row_major_keys() {
        let mut state = 7u64;
        for n in [0, 1, 255, 256, 3000] {
            // Scores from a few levels (many ties) and a wide range, pushed by ascending index.
            let mut keys: Vec<u64> = (0..n)
                .map(|i| {
                    state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    let score = [0.0f32, 0.25, 0.5, 1.0, 1e-30, 7.5, f32::INFINITY][(state >> 60) as usize % 7];
                    rank_key(score, i * 3)
                })
                .collect();
            let mut want = keys.clone();
            want.sort_unstable();
            sort_keys(&mut keys, true);
            assert_eq!(keys, want, "n = {n}");
            assert!(keys.iter().all(|&k| [0.0f32, 0.25, 0.5, 1.0, 1e-30, 7.5, f32::INFINITY].contains(&key_score(k))));
        }
    }

    #[test]
    fn a_segment_far_longer_than_the_map_is_not_refined() {
        // Found by fuzzing: snap sampled the whole length of a 2e7-pixel segment (seconds; 1e30
        // never ended). Such a segment is left as decoded.
        let mut root = Array2::<f32>::zeros((8, 8));
        root[[4, 4]] = 0.9;
        let line = Array2::<f32>::from_elem((8, 8), 0.9);
        let mut disp = Array3::<f32>::zeros((4, 8, 8));
        disp[[0, 4, 4]] = -1e30;
        disp[[2, 4, 4]] = 1e30;
        let m = Maps::new(root.view(), disp.view(), Some(line.view())).unwrap();
        let cfg =
            DecodeConfig { threshold: 0.5, snap: 3.0, extend: 0.5, trim: 0.5, clip: false, ..DecodeConfig::tplsd() };
        let got = decode(&m, &cfg).unwrap(); // without the limit, this call does not return
        assert_eq!(got[0].start.x, 4.0 - 1e30);
        // A snap reach far beyond the map is the map's size (1e30 never returned either).
        let mut disp = Array3::<f32>::zeros((4, 8, 8));
        disp[[0, 4, 4]] = -3.0;
        disp[[2, 4, 4]] = 3.0;
        let m = Maps::new(root.view(), disp.view(), Some(line.view())).unwrap();
        let huge = DecodeConfig { threshold: 0.5, snap: 1e30, ..DecodeConfig::tplsd() };
        let within = DecodeConfig { snap: 2.0 * 128f32.sqrt(), ..huge.clone() };
        assert_eq!(decode(&m, &huge).unwrap(), decode(&m, &within).unwrap());
    }

    #[test]
    fn endpoints_that_overflow_f32_are_an_error() {
        // Found by fuzz/fuzz_targets/decode.rs: finite, huge displacements times the scale.
        let mut root = Array2::<f32>::zeros((4, 4));
        root[[1, 1]] = 0.9;
        let mut disp = Array3::<f32>::zeros((4, 4, 4));
        disp[[1, 1, 1]] = 3.0e38;
        let m = Maps::new(root.view(), disp.view(), None).unwrap();
        let cfg = DecodeConfig { scale: [8.0, 16.0], clip: false, ..DecodeConfig::tplsd() };
        assert!(matches!(decode(&m, &cfg), Err(Error::NonFinite(e)) if e.contains("overflow")));
    }

    #[test]
    fn nan_is_an_error_not_a_panic() {
        let mut root = Array2::<f32>::zeros((4, 4));
        root[[1, 2]] = f32::NAN;
        let disp = Array3::zeros((4, 4, 4));
        let m = Maps::new(root.view(), disp.view(), None).unwrap();
        let e = decode(&m, &DecodeConfig::tplsd()).unwrap_err();
        assert!(e.to_string().contains("row 1, column 2"), "{e}");
    }

    #[test]
    fn nan_displacement_at_a_peak_is_an_error() {
        let mut root = Array2::<f32>::zeros((4, 4));
        root[[1, 1]] = 0.9;
        let mut disp = Array3::zeros((4, 4, 4));
        disp[[3, 1, 1]] = f32::INFINITY;
        let m = Maps::new(root.view(), disp.view(), None).unwrap();
        assert!(matches!(decode(&m, &DecodeConfig::tplsd()), Err(Error::NonFinite(_))));
    }

    #[test]
    fn empty_maps_give_no_segments() {
        let root = Array2::<f32>::zeros((0, 5));
        let disp = Array3::zeros((4, 0, 5));
        let m = Maps::new(root.view(), disp.view(), None).unwrap();
        assert!(decode(&m, &DecodeConfig::tplsd()).unwrap().is_empty());
    }

    #[test]
    fn bad_config_and_shapes_are_errors() {
        let root = Array2::<f32>::zeros((4, 4));
        let disp = Array3::zeros((4, 4, 5));
        assert!(Maps::new(root.view(), disp.view(), None).is_err());
        let disp = Array3::zeros((4, 4, 4));
        let m = Maps::new(root.view(), disp.view(), None).unwrap();
        assert!(decode(&m, &DecodeConfig { nms_kernel: 4, ..Default::default() }).is_err());
        assert!(DecodeConfig::preset("nope").is_err());
    }

    #[test]
    fn from_dyn_reads_nhwc_without_copy() {
        let root = ndarray::Array4::<f32>::zeros((1, 5, 6, 1));
        let disp = ndarray::Array4::<f32>::zeros((1, 5, 6, 4));
        let m = Maps::from_dyn(root.view().into_dyn(), disp.view().into_dyn(), None).unwrap();
        assert_eq!(m.disp.dim(), (4, 5, 6));
        assert_eq!(m.disp.as_ptr(), disp.as_ptr());
    }

    #[test]
    fn top_k_zero_and_length_filter() {
        let mut root = Array2::<f32>::zeros((8, 8));
        root[[1, 1]] = 0.9;
        root[[6, 6]] = 0.8;
        let mut disp = Array3::<f32>::zeros((4, 8, 8));
        disp[[2, 6, 6]] = 5.0; // long segment at the second peak only
        let m = Maps::new(root.view(), disp.view(), None).unwrap();
        let cfg = DecodeConfig { min_length: 1.0, ..DecodeConfig::tplsd() };
        let s = decode(&m, &cfg).unwrap();
        assert_eq!(s.len(), 1);
        assert_eq!(s[0].score, 0.8);
        assert!(decode(&m, &DecodeConfig { top_k: Some(0), ..cfg }).unwrap().is_empty());
    }

    /// The straightforward reference: decode without `dedupe`, then drop, in score order, every
    /// segment both of whose endpoints lie within `d` of a segment kept before it.
    fn dedupe_reference(all: &[Segment], d: f32) -> Vec<Segment> {
        let mut kept: Vec<Segment> = Vec::new();
        for s in all {
            let near = |k: &Segment, p: glam::Vec2| {
                let (a, b) = (k.start, k.end);
                let t = ((p - a).dot(b - a) / (b - a).length_squared().max(1e-12)).clamp(0.0, 1.0);
                (a + (b - a) * t - p).length() <= d
            };
            if !kept.iter().any(|k| near(k, s.start) && near(k, s.end)) {
                kept.push(*s);
            }
        }
        kept
    }

    #[test]
    fn dedupe_drops_covered_segments_like_the_reference() {
        // A horizontal segment from x = 2 to 14 on row 8, found at three roots along it, and a
        // crossing vertical one: the pieces go, the crossing segment stays.
        let mut root = Array2::<f32>::zeros((16, 16));
        let mut disp = Array3::<f32>::zeros((4, 16, 16));
        for (col, score) in [(8usize, 0.9f32), (4, 0.8), (12, 0.7)] {
            root[[8, col]] = score;
            disp[[0, 8, col]] = 2.0 - col as f32 + 0.3;
            disp[[2, 8, col]] = 14.0 - col as f32 - 0.2;
        }
        root[[3, 6]] = 0.6;
        disp[[1, 3, 6]] = -2.0;
        disp[[3, 3, 6]] = 9.0;
        let m = Maps::new(root.view(), disp.view(), None).unwrap();
        let all = decode(&m, &DecodeConfig::tplsd()).unwrap();
        assert_eq!(all.len(), 4);
        let got = decode(&m, &DecodeConfig { dedupe: 1.0, ..DecodeConfig::tplsd() }).unwrap();
        assert_eq!(got.iter().map(|s| s.score).collect::<Vec<_>>(), vec![0.9, 0.6]);
        assert!(decode(&m, &DecodeConfig { dedupe: -1.0, ..DecodeConfig::tplsd() }).is_err());

        // Random maps, where `dedupe` acts in map pixels (scale 1).
        let mut state = 5u64;
        let mut rnd = move || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 11) as f32 / (1u64 << 53) as f32
        };
        for _ in 0..20 {
            let root = Array2::from_shape_fn((24, 24), |_| rnd());
            let disp = Array3::from_shape_fn((4, 24, 24), |_| (rnd() - 0.5) * 12.0);
            let m = Maps::new(root.view(), disp.view(), None).unwrap();
            let cfg = DecodeConfig { nms_kernel: 1, threshold: 0.3, clip: false, ..DecodeConfig::tplsd() };
            let all = decode(&m, &DecodeConfig { canonical_order: false, ..cfg.clone() }).unwrap();
            let want = dedupe_reference(&all, 2.0);
            let got = decode(&m, &DecodeConfig { dedupe: 2.0, canonical_order: false, ..cfg }).unwrap();
            assert!(want.len() < all.len());
            assert_eq!(got, want);
        }
    }

    #[test]
    fn snap_moves_a_segment_sideways_onto_the_line_maps_ridge() {
        let (h, w) = (64, 96);
        // A ridge along y = 30.6 + 0.05 (x - 48); the decoded segment runs along y = 31.
        let line = Array2::from_shape_fn((h, w), |(y, x)| {
            let d = (y as f32 - (30.6 + 0.05 * (x as f32 - 48.0))) / 1.2;
            (-0.5 * d * d).exp()
        });
        let mut root = Array2::<f32>::zeros((h, w));
        root[[32, 48]] = 0.9;
        let mut disp = Array3::<f32>::zeros((4, h, w));
        for (c, v) in [-30.0, -1.0, 30.0, -1.0].into_iter().enumerate() {
            disp[[c, 32, 48]] = v;
        }
        let maps = Maps::new(root.view(), disp.view(), Some(line.view())).unwrap();
        let at = |snap: f32| decode(&maps, &DecodeConfig { snap, ..DecodeConfig::tplsd() }).unwrap()[0].to_array();
        assert_eq!(at(0.0), [18.0, 31.0, 78.0, 31.0]);
        let [x1, y1, x2, y2] = at(3.0);
        assert_eq!((x1, x2), (18.0, 78.0)); // across the segment only
        assert!((y1 - 29.1).abs() < 0.05 && (y2 - 32.1).abs() < 0.05, "{y1} {y2}");
        assert_eq!(at(1.0), at(0.0)); // the ridge is out of reach at the left end
        let none = Maps::new(root.view(), disp.view(), None).unwrap();
        let e = decode(&none, &DecodeConfig { snap: 3.0, ..DecodeConfig::tplsd() }).unwrap_err();
        assert!(e.to_string().contains("needs a line map"), "{e}");
    }

    #[test]
    fn extend_grows_a_segment_along_its_line_and_stops_short_of_a_corner() {
        let (h, w) = (64, 96);
        let mut line = Array2::<f32>::zeros((h, w));
        for x in 10..81 {
            line[[29, x]] = 0.6;
            line[[30, x]] = 1.0;
            line[[31, x]] = 0.6;
        }
        for y in 10..50 {
            line[[y, 79]] = 0.6;
            line[[y, 80]] = 1.0;
            line[[y, 81]] = 0.6;
        }
        let mut root = Array2::<f32>::zeros((h, w));
        root[[30, 40]] = 0.9;
        let mut disp = Array3::<f32>::zeros((4, h, w));
        disp[[0, 30, 40]] = -10.0;
        disp[[2, 30, 40]] = 10.0;
        let maps = Maps::new(root.view(), disp.view(), Some(line.view())).unwrap();
        let at = |extend: f32| decode(&maps, &DecodeConfig { extend, ..DecodeConfig::tplsd() }).unwrap()[0].to_array();
        assert_eq!(at(0.0), [30.0, 30.0, 50.0, 30.0]);
        // to the line's end at x = 10, and to x = 78 before the crossing ridge, each less 1.5
        assert_eq!(at(0.5), [11.5, 30.0, 76.5, 30.0]);
        assert_eq!(at(1.0), at(0.0));
    }

    #[test]
    fn trim_pulls_back_ends_past_the_line_within_a_third_of_the_length() {
        let (h, w) = (64, 96);
        // A ridge along y = 30 over x = from..=to; the decoded segment runs from x = 10 to 70.
        let maps_at = |from: usize, to: usize| {
            let mut line = Array2::<f32>::zeros((h, w));
            for x in from..=to {
                line[[29, x]] = 0.6;
                line[[30, x]] = 1.0;
                line[[31, x]] = 0.6;
            }
            line
        };
        let mut root = Array2::<f32>::zeros((h, w));
        root[[30, 40]] = 0.9;
        let mut disp = Array3::<f32>::zeros((4, h, w));
        disp[[0, 30, 40]] = -30.0;
        disp[[2, 30, 40]] = 30.0;
        let at = |line: &Array2<f32>, trim: f32| {
            let maps = Maps::new(root.view(), disp.view(), Some(line.view())).unwrap();
            decode(&maps, &DecodeConfig { trim, ..DecodeConfig::tplsd() }).unwrap()[0].to_array()
        };
        let line = maps_at(20, 60);
        assert_eq!(at(&line, 0.0), [10.0, 30.0, 70.0, 30.0]);
        // to one map pixel short of where the ridge starts and ends
        assert_eq!(at(&line, 0.5), [19.0, 30.0, 61.0, 30.0]);
        assert_eq!(at(&line, 1.0), at(&line, 0.0)); // no point passes the threshold
        // The ridge starts 25 px in from the left end: more than a third of 60 px.
        assert_eq!(at(&maps_at(35, 60), 0.5), [10.0, 30.0, 61.0, 30.0]);
        // Ends on the ridge stay.
        assert_eq!(at(&maps_at(0, 90), 0.5), [10.0, 30.0, 70.0, 30.0]);
    }

    #[test]
    fn merge_joins_overlapping_pieces_of_a_line_and_raises_its_score() {
        let (h, w) = (32, 64);
        let mut root = Array2::<f32>::zeros((h, w));
        let mut disp = Array3::<f32>::zeros((4, h, w));
        let mut put = |r: usize, c: usize, score: f32, [x1, y1, x2, y2]: [f32; 4]| {
            root[[r, c]] = score;
            for (ch, v) in [x1 - c as f32, y1 - r as f32, x2 - c as f32, y2 - r as f32].into_iter().enumerate() {
                disp[[ch, r, c]] = v;
            }
        };
        put(10, 20, 0.55, [10.0, 10.0, 30.0, 10.0]); // three overlapping pieces of a line along y = 10
        put(10, 35, 0.4, [25.0, 10.5, 45.0, 10.5]);
        put(10, 50, 0.3, [44.0, 10.0, 56.0, 10.0]);
        put(20, 30, 0.6, [20.0, 20.0, 40.0, 20.0]); // another line, found once
        put(10, 60, 0.1, [58.0, 10.0, 62.0, 10.0]); // collinear, 2 px past the end: stays apart
        let m = Maps::new(root.view(), disp.view(), None).unwrap();
        let cfg = DecodeConfig { threshold: 0.0, nms_kernel: 1, merge: 1.5, ..DecodeConfig::tplsd() };
        let got = decode(&m, &cfg).unwrap();
        let want = (1.0 - (1.0 - 0.55f64) * (1.0 - 0.2 * 0.4) * (1.0 - 0.2 * 0.3)) as f32;
        assert_eq!(got.len(), 3);
        assert!((got[0].score - want).abs() < 1e-6 && want > 0.6, "{got:?}");
        let ends = got[0].to_array();
        assert!(ends.iter().zip([10.0, 10.0, 56.0, 10.0]).all(|(a, b)| (a - b).abs() < 1e-5), "{ends:?}");
        assert_eq!(got[1], Segment::new(20.0, 20.0, 40.0, 20.0, 0.6));
        assert_eq!(got[2].to_array(), [58.0, 10.0, 62.0, 10.0]);
        let unscored = decode(&m, &DecodeConfig { merge_weight: 0.0, ..cfg.clone() }).unwrap();
        assert_eq!(unscored.iter().map(|s| s.score).collect::<Vec<_>>(), vec![0.6, 0.55, 0.1]);
        for bad in [DecodeConfig { merge: -1.0, ..cfg.clone() }, DecodeConfig { merge_weight: 1.5, ..cfg }] {
            assert!(decode_batch(std::slice::from_ref(&m), &bad).unwrap_err().to_string().contains("merge"));
        }
    }
}
