//! Steps 1 to 3: the fused score (PFM), max-pool NMS, the threshold and the ranking.

use serde::{Deserialize, Serialize};

use super::{DecodeConfig, Maps};
use crate::{Error, Result};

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
pub(super) fn sigmoid(x: f32) -> f32 {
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
pub(super) fn rank_key(score: f32, index: usize) -> u64 {
    // Map the float's bits to an unsigned order (IEEE total order), then invert for descending.
    let b = score.to_bits();
    let ordered = if b >> 31 == 1 { !b } else { b | 0x8000_0000 };
    ((!ordered as u64) << 32) | index as u64
}

/// The score a [`rank_key`] was made from.
#[inline]
pub(super) fn key_score(key: u64) -> f32 {
    let ordered = !((key >> 32) as u32);
    f32::from_bits(if ordered >> 31 == 1 { ordered & 0x7FFF_FFFF } else { !ordered })
}

#[inline]
pub(super) fn key_index(key: u64) -> usize {
    (key & 0xFFFF_FFFF) as usize
}

/// The [`rank_key`]s of the kept peaks and whether they are still in row-major order (they are,
/// unless `top_k` selected some of them).
pub(super) fn select(maps: &Maps, cfg: &DecodeConfig) -> Result<(Vec<u64>, bool)> {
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
pub(super) fn sort_keys(keys: &mut Vec<u64>, low_bits_ascending: bool) {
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
}
