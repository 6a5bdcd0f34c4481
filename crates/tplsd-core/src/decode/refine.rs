//! Step 5: turning and moving segments onto the line map's principal axis around them (`align`),
//! moving them sideways onto its ridge (`snap`), growing their ends along it (`extend`) and
//! pulling back ends past it (`trim`); and step 8's turning and moving of segments onto the
//! image's own edge, at its full resolution (`edge`).

use ndarray::ArrayView2;

use super::peaks::sigmoid;
use crate::Segment;

/// The share of a segment's length either side of its midpoint that [`align`] samples (its middle
/// 80%): near the ends, the lines it meets would pull the axis.
const ALIGN_SPAN: f64 = 0.4;
/// The grid [`align`] samples: points along the segment, and offsets across it.
const ALIGN_ALONG: usize = 9;
const ALIGN_ACROSS: usize = 7;
/// The largest turn [`align`] makes, in degrees: beyond it the axis is another line's.
const ALIGN_MAX_TURN_DEG: f64 = 15.0;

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

/// `seg` (map pixels) turned and moved onto the principal axis of the line map within `half` map
/// pixels of it; see [`Refine::align_px`](super::Refine::align_px).
pub(super) fn align(seg: Segment, line: &ArrayView2<f32>, logits: bool, half: f32) -> Segment {
    let (a, b) = (seg.start.as_dvec2(), seg.end.as_dvec2());
    let len = a.distance(b);
    if len < 2.0 || half <= 0.0 {
        return seg;
    }
    let (u, half) = ((b - a) / len, half as f64);
    let n = glam::DVec2::new(-u.y, u.x);
    let m = (a + b) / 2.0;
    // Weighted moments in the segment's own frame: t along it, o across it, from the midpoint.
    let (mut sw, mut st, mut so, mut stt, mut sto, mut soo) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for i in 0..ALIGN_ALONG {
        let t = (2.0 * i as f64 / (ALIGN_ALONG - 1) as f64 - 1.0) * ALIGN_SPAN * len;
        for j in 0..ALIGN_ACROSS {
            let o = (2.0 * j as f64 / (ALIGN_ACROSS - 1) as f64 - 1.0) * half;
            let v = bilinear(line, m + u * t + n * o, logits);
            let w = v * v;
            sw += w;
            st += w * t;
            so += w * o;
            stt += w * t * t;
            sto += w * t * o;
            soo += w * o * o;
        }
    }
    if sw.is_nan() || sw <= 1e-12 {
        return seg; // no line in the band
    }
    let (mt, mo) = (st / sw, so / sw);
    let (ctt, cto, coo) = (stt / sw - mt * mt, sto / sw - mt * mo, soo / sw - mo * mo);
    // No axis when the covariance is isotropic (e.g. all the weight at one sample).
    let spread = ((ctt - coo).powi(2) + 4.0 * cto * cto).sqrt();
    if spread.is_nan() || spread <= 1e-12 {
        return seg;
    }
    // The major axis of the covariance, as an angle from the segment's direction.
    let turn = 0.5 * (2.0 * cto).atan2(ctt - coo);
    if turn.is_nan() || turn.abs() > ALIGN_MAX_TURN_DEG.to_radians() {
        return seg;
    }
    let d = u * turn.cos() + n * turn.sin();
    let c = m + n * mo;
    let (p, q) = ((c - d * (len / 2.0)).as_vec2(), (c + d * (len / 2.0)).as_vec2());
    Segment::new(p.x, p.y, q.x, q.y, seg.score)
}

/// Weighted least squares of offset `o = c0 + c1 t` across a segment at points `t` along it: the
/// fit [`snap`] and [`edge`] put a segment on.
#[derive(Default)]
struct LineFit {
    sw: f64,
    st: f64,
    stt: f64,
    so: f64,
    sto: f64,
    count: usize,
}

impl LineFit {
    fn add(&mut self, t: f64, o: f64, w: f64) {
        self.sw += w;
        self.st += w * t;
        self.stt += w * t * t;
        self.so += w * o;
        self.sto += w * t * o;
        self.count += 1;
    }

    /// `(c0, c1)`; `None` from fewer than 3 points, or when the sums' determinant is NaN or not
    /// above `min_det` (the points' `t` too close together to give a slope).
    fn solve(&self, min_det: f64) -> Option<(f64, f64)> {
        let det = self.sw * self.stt - self.st * self.st;
        if self.count < 3 || self.sw.is_nan() || self.sw <= 0.0 || det.is_nan() || det <= min_det {
            return None;
        }
        let c1 = (self.sw * self.sto - self.st * self.so) / det;
        Some(((self.so - c1 * self.st) / self.sw, c1))
    }
}

/// `seg` (map pixels) moved sideways onto the line map's ridge; see [`DecodeConfig::snap`].
/// Unchanged when the segment is shorter than 4 map pixels, when fewer than 3 of its sample
/// points see a ridge inside the reach (a maximum that is not at either end of the offsets), or
/// when the fit would move an end by more than `reach`.
pub(super) fn snap(seg: Segment, line: &ArrayView2<f32>, logits: bool, reach: f32) -> Segment {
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
    let mut fit = LineFit::default(); // weighted by the ridge's value squared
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
        fit.add(t, om + frac, y1 * y1);
    }
    let Some((c0, c1)) = fit.solve(0.0) else { return seg };
    let (s0, s1) = (c0, c0 + c1 * len);
    if s0.is_nan() || s1.is_nan() || s0.abs() > reach || s1.abs() > reach {
        return seg;
    }
    let (p, q) = ((a + n * s0).as_vec2(), (b + n * s1).as_vec2());
    Segment::new(p.x, p.y, q.x, q.y, seg.score)
}

/// The share of a segment's length either side of its midpoint that [`edge`] samples, and at how
/// many points (as [`align`]).
const EDGE_SPAN: f64 = 0.4;
const EDGE_ALONG: usize = 9;
/// Spacing of the intensity profile [`edge`] samples across a segment, in image pixels.
const EDGE_STEP: f64 = 0.25;
/// The standard deviation of the Gaussian [`edge`] smooths each profile with, in image pixels:
/// without it, noise and the blocks of an upscaled image move the peaks.
const EDGE_SIGMA: f64 = 1.0;
/// The largest turn [`edge`] makes, in degrees.
const EDGE_MAX_TURN_DEG: f64 = 15.0;

/// The normalised Gaussian (standard deviation [`EDGE_SIGMA`]) [`edge`] smooths each profile
/// with: `2 ext - 1` taps [`EDGE_STEP`] apart, `ext = ceil(3 sigma / step) + 1`. Made once, not
/// per segment.
static EDGE_KERNEL: std::sync::LazyLock<Vec<f64>> = std::sync::LazyLock::new(|| {
    let ext = (3.0 * EDGE_SIGMA / EDGE_STEP).ceil() as usize + 1;
    let k: Vec<f64> = (0..2 * ext - 1)
        .map(|i| (-0.5 * ((i as f64 - (ext - 1) as f64) * EDGE_STEP / EDGE_SIGMA).powi(2)).exp())
        .collect();
    let sum: f64 = k.iter().sum();
    k.into_iter().map(|v| v / sum).collect()
});

/// A gray image in row-major order, for [`edge`] and [`edge_extend`]'s many bilinear samples.
#[derive(Clone, Copy)]
pub(super) struct Gray<'a> {
    pub data: &'a [f32],
    pub width: usize,
    pub height: usize,
}

impl Gray<'_> {
    /// The image at `p` (image pixels; pixel `(c, r)` is the value at its centre
    /// `(c + 0.5, r + 0.5)`), bilinear, with points outside the pixel centres' span taking the
    /// nearest border value.
    fn at(&self, p: glam::DVec2) -> f64 {
        let (w, h) = (self.width, self.height);
        let x = (p.x - 0.5).clamp(0.0, (w - 1) as f64);
        let y = (p.y - 0.5).clamp(0.0, (h - 1) as f64);
        let (x0, y0) = (x as usize, y as usize); // non-negative: truncation is floor
        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
        let (fx, fy) = (x - x0 as f64, y - y0 as f64);
        let v = |r: usize, c: usize| self.data[r * w + c] as f64;
        (1.0 - fy) * ((1.0 - fx) * v(y0, x0) + fx * v(y0, x1)) + fy * ((1.0 - fx) * v(y1, x0) + fx * v(y1, x1))
    }
}

/// `seg` (image pixels) turned and moved onto the edge of `image` (gray, image pixels) within
/// `reach` image pixels across it (rounded to [`EDGE_STEP`]; under half a step does nothing);
/// see [`Refine::edge_px`](super::Refine::edge_px). At each of [`EDGE_ALONG`] points over the
/// segment's middle 80%, the intensity profile across it is smoothed with a Gaussian of
/// [`EDGE_SIGMA`] and differentiated; the edge is the highest derivative of the segment's own
/// polarity (the sign of the derivatives' sum over all points: a dark-to-light edge stays one),
/// to a sub-sample peak. A straight line is fitted through the edge points (weighted by the
/// squared derivative there), and the segment is put on it with its length unchanged.
/// Unchanged when fewer than 3 points find a peak inside the reach (not at its ends), when there
/// is no polarity (a flat image), and when the fit would turn it by more than 15 degrees.
pub(super) fn edge(seg: Segment, image: Gray, reach: f64) -> Segment {
    let (a, b) = (seg.start.as_dvec2(), seg.end.as_dvec2());
    let len = a.distance(b);
    let (h, w) = (image.height, image.width);
    // Edge offsets (j - half) * step, j in 0..=last: the reach rounded to the step, so that a
    // reach a rounding below a whole number of steps samples the same offsets as that number.
    let half = (reach / EDGE_STEP).round();
    if h == 0 || w == 0 || len.is_nan() || len <= 0.0 || half.is_nan() || half < 1.0 {
        return seg;
    }
    let (half, last) = (half as usize, 2 * half as usize);
    let u = (b - a) / len;
    let n = glam::DVec2::new(-u.y, u.x);
    let m = (a + b) / 2.0;
    // The profile reaches `ext` steps further either side, so that the smoothing and the
    // derivative at the reach's ends see only sampled values.
    let kernel: &[f64] = &EDGE_KERNEL;
    let ext = kernel.len().div_ceil(2);
    let count = last + 1 + 2 * ext; // profile offsets (k - half - ext) * step
    let mut profile = vec![0.0; count];
    let mut smooth = vec![0.0; count - 2 * (ext - 1)]; // smooth[i] is at profile index i + ext - 1
    let mut grads = Vec::with_capacity(EDGE_ALONG * (last + 1)); // derivatives, point by point
    let mut ts = [0.0; EDGE_ALONG];
    for (i, t) in ts.iter_mut().enumerate() {
        *t = (2.0 * i as f64 / (EDGE_ALONG - 1) as f64 - 1.0) * EDGE_SPAN * len;
        for (k, v) in profile.iter_mut().enumerate() {
            let o = (k as f64 - (half + ext) as f64) * EDGE_STEP;
            let p = m + n * o + u * *t;
            *v = image.at(p);
        }
        for (s, out) in smooth.iter_mut().enumerate() {
            *out = kernel.iter().zip(&profile[s..s + kernel.len()]).map(|(k, v)| k * v).sum();
        }
        // The derivative at edge offset j (profile index ext + j) from the smoothed values either side.
        for j in 0..=last {
            grads.push((smooth[j + 2] - smooth[j]) / (2.0 * EDGE_STEP));
        }
    }
    let total: f64 = grads.iter().sum();
    if total.is_nan() || total == 0.0 {
        return seg; // flat, or NaN in the image
    }
    let sign = total.signum();
    let mut fit = LineFit::default(); // weighted by the derivative squared
    for (i, &t) in ts.iter().enumerate() {
        let g = |j: usize| (grads[i * (last + 1) + j] * sign).max(0.0);
        let mut jm = 0;
        for j in 1..=last {
            if g(j) > g(jm) {
                jm = j;
            }
        }
        if jm == 0 || jm == last {
            continue; // the edge lies beyond the reach, or there is none
        }
        let (y0, y1, y2) = (g(jm - 1), g(jm), g(jm + 1));
        let den = y0 - 2.0 * y1 + y2;
        if den.is_nan() || den >= 0.0 {
            continue; // no peak (a plateau)
        }
        fit.add(t, (jm as f64 - half as f64) * EDGE_STEP + 0.5 * (y0 - y2) / den * EDGE_STEP, y1 * y1);
    }
    let Some((offset, slope)) = fit.solve(1e-9) else { return seg };
    let turn = slope.atan();
    if !turn.is_finite() || !offset.is_finite() || turn.abs() > EDGE_MAX_TURN_DEG.to_radians() {
        return seg;
    }
    let d = u * turn.cos() + n * turn.sin();
    let c = m + n * offset;
    let (p, q) = ((c - d * (len / 2.0)).as_vec2(), (c + d * (len / 2.0)).as_vec2());
    Segment::new(p.x, p.y, q.x, q.y, seg.score)
}

/// Spacing of the points [`edge_extend`] tests beyond each end of a segment, in image pixels.
const EDGE_EXTEND_STEP: f64 = 0.5;
/// The share of a segment's own edge strength that the image's edge must keep for
/// [`edge_extend`] to grow an end over it.
const EDGE_EXTEND_SHARE: f64 = 0.5;
/// Spacing of the samples across a segment that [`derivative_weights`] weighs, in image pixels.
const DERIVATIVE_STEP: f64 = 0.5;

/// Derivative-of-Gaussian weights (standard deviation [`EDGE_SIGMA`]) at offsets `(k - e) *`
/// [`DERIVATIVE_STEP`] for `k` in `0..=2e`, `e = 3 sigma / step`, scaled so that a ramp of slope 1
/// gives 1.
fn derivative_weights() -> Vec<f64> {
    let e = (3.0 * EDGE_SIGMA / DERIVATIVE_STEP).round() as i64;
    let w: Vec<f64> = (-e..=e)
        .map(|k| {
            let o = k as f64 * DERIVATIVE_STEP;
            o * (-0.5 * (o / EDGE_SIGMA).powi(2)).exp()
        })
        .collect();
    let norm: f64 = (-e..=e).zip(&w).map(|(k, v)| v * k as f64 * DERIVATIVE_STEP).sum();
    w.into_iter().map(|v| v / norm).collect()
}

/// [`derivative_weights`], made once, not per segment.
static DERIVATIVE_WEIGHTS: std::sync::LazyLock<Vec<f64>> = std::sync::LazyLock::new(derivative_weights);

/// The image's derivative across a segment (unit normal `n`) at `p`, from `weights`
/// ([`derivative_weights`]).
fn derivative_across(image: Gray, p: glam::DVec2, n: glam::DVec2, weights: &[f64]) -> f64 {
    let e = (weights.len() / 2) as f64;
    weights.iter().enumerate().map(|(k, w)| w * image.at(p + n * ((k as f64 - e) * DERIVATIVE_STEP))).sum()
}

/// `seg` (image pixels) with each end grown straight on while the edge of `image` continues, at
/// most `reach` image pixels (rounded to [`EDGE_EXTEND_STEP`]); see
/// [`Refine::edge_extend_px`](super::Refine::edge_extend_px). The edge's strength is the
/// derivative across the segment ([`derivative_weights`]) of the segment's own polarity (the sign
/// of its sum over [`EDGE_ALONG`] points of the middle 80%), clipped at 0. From `reach` inside
/// each end outward, in steps of [`EDGE_EXTEND_STEP`], the end goes to the first point where the
/// strength falls under [`EDGE_EXTEND_SHARE`] of the median over those points (to the crossing,
/// linearly), or to `reach` beyond it when it never does. An end never moves inward, nor when the
/// strength is already under the share at the innermost point; a segment without polarity or
/// strength is unchanged.
pub(super) fn edge_extend(seg: Segment, image: Gray, reach: f64) -> Segment {
    let (a, b) = (seg.start.as_dvec2(), seg.end.as_dvec2());
    let len = a.distance(b);
    let half = (reach / EDGE_EXTEND_STEP).round();
    if image.width == 0 || image.height == 0 || len.is_nan() || len <= 0.0 || half.is_nan() || half < 1.0 {
        return seg;
    }
    let half = half as usize;
    let u = (b - a) / len;
    let n = glam::DVec2::new(-u.y, u.x);
    let m = (a + b) / 2.0;
    let weights: &[f64] = &DERIVATIVE_WEIGHTS;
    let mut inside = [0.0; EDGE_ALONG];
    for (i, d) in inside.iter_mut().enumerate() {
        let t = (2.0 * i as f64 / (EDGE_ALONG - 1) as f64 - 1.0) * EDGE_SPAN * len;
        *d = derivative_across(image, m + u * t, n, weights);
    }
    let total: f64 = inside.iter().sum();
    if total.is_nan() || total == 0.0 {
        return seg;
    }
    let sign = total.signum();
    let mut strengths = inside.map(|d| (d * sign).max(0.0));
    strengths.sort_by(f64::total_cmp);
    let level = EDGE_EXTEND_SHARE * strengths[EDGE_ALONG / 2];
    if level.is_nan() || level <= 0.0 {
        return seg;
    }
    let grown = |end: glam::DVec2, out: glam::DVec2| -> glam::DVec2 {
        let at = |k: usize| (k as f64 - half as f64) * EDGE_EXTEND_STEP;
        let strength = |k: usize| (derivative_across(image, end + out * at(k), n, weights) * sign).max(0.0);
        let mut before = strength(0);
        if before < level {
            return end;
        }
        for k in 1..=2 * half {
            let now = strength(k);
            if now < level {
                let s = at(k - 1) + EDGE_EXTEND_STEP * (before - level) / (before - now);
                return end + out * s.max(0.0);
            }
            before = now;
        }
        end + out * at(2 * half)
    };
    let (p, q) = (grown(a, -u).as_vec2(), grown(b, u).as_vec2());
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
pub(super) fn extend(seg: Segment, line: &ArrayView2<f32>, logits: bool, tau: f32) -> Segment {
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
pub(super) fn trim(seg: Segment, line: &ArrayView2<f32>, logits: bool, tau: f32) -> Segment {
    move_ends(seg, |e, out, n, len| {
        let reach = (len / 3.0).floor() as usize;
        let first = (0..=reach).find(|&k| on_ridge(line, e - out * k as f64, n, tau, logits));
        first.map_or(e, |k| e - out * k.saturating_sub(1) as f64)
    })
}

#[cfg(test)]
mod tests {
    use crate::decode::{DecodeConfig, Maps, Refine, decode};
    use ndarray::{Array2, Array3};

    /// Root and displacement maps (`h x w`) of one segment: a root of 0.9 at `(row, col)` with
    /// displacements `d`.
    fn one_segment(h: usize, w: usize, (row, col): (usize, usize), d: [f32; 4]) -> (Array2<f32>, Array3<f32>) {
        let mut root = Array2::<f32>::zeros((h, w));
        root[[row, col]] = 0.9;
        let mut disp = Array3::<f32>::zeros((4, h, w));
        for (c, v) in d.into_iter().enumerate() {
            disp[[c, row, col]] = v;
        }
        (root, disp)
    }

    /// A line map with a ridge along y = 30.6 + 0.05 (x - 48), `sigma` map pixels wide.
    fn tilted_ridge(h: usize, w: usize, sigma: f32) -> Array2<f32> {
        Array2::from_shape_fn((h, w), |(y, x)| {
            let d = (y as f32 - (30.6 + 0.05 * (x as f32 - 48.0))) / sigma;
            (-0.5 * d * d).exp()
        })
    }

    #[test]
    fn snap_moves_a_segment_sideways_onto_the_line_maps_ridge() {
        let (h, w) = (64, 96);
        // The decoded segment runs along y = 31.
        let line = tilted_ridge(h, w, 1.2);
        let (root, disp) = one_segment(h, w, (32, 48), [-30.0, -1.0, 30.0, -1.0]);
        let maps = Maps::new(root.view(), disp.view(), Some(line.view())).unwrap();
        let cfg = |snap_px| DecodeConfig { refine: Refine { snap_px, ..Refine::OFF }, ..DecodeConfig::tplsd() };
        let at = |snap_px: f32| decode(&maps, &cfg(snap_px)).unwrap()[0].to_array();
        assert_eq!(at(0.0), [18.0, 31.0, 78.0, 31.0]);
        let [x1, y1, x2, y2] = at(3.0);
        assert_eq!((x1, x2), (18.0, 78.0)); // across the segment only
        assert!((y1 - 29.1).abs() < 0.05 && (y2 - 32.1).abs() < 0.05, "{y1} {y2}");
        assert_eq!(at(1.0), at(0.0)); // the ridge is out of reach at the left end
        let none = Maps::new(root.view(), disp.view(), None).unwrap();
        let e = decode(&none, &cfg(3.0)).unwrap_err();
        assert!(e.to_string().contains("needs a line map"), "{e}");
    }

    #[test]
    fn align_turns_and_moves_a_segment_onto_the_line_maps_axis() {
        let (h, w) = (64, 96);
        // The decoded segment runs along y = 31.
        let line = tilted_ridge(h, w, 0.8);
        let (root, disp) = one_segment(h, w, (32, 48), [-20.0, -1.0, 20.0, -1.0]);
        let maps = Maps::new(root.view(), disp.view(), Some(line.view())).unwrap();
        // PFM off: the score is the root's alone, also where the line map is 0
        let cfg =
            |align_px| DecodeConfig { alpha: 0.0, refine: Refine { align_px, ..Refine::OFF }, ..DecodeConfig::tplsd() };
        let at = |align_px: f32| decode(&maps, &cfg(align_px)).unwrap()[0].to_array();
        assert_eq!(at(0.0), [28.0, 31.0, 68.0, 31.0]);
        let [x1, y1, x2, y2] = at(2.0);
        // onto the ridge: its slope, through its point at the midpoint's x, the same length
        let slope = (y2 - y1) / (x2 - x1);
        assert!((slope - 0.05).abs() < 0.01, "slope {slope}");
        assert!(((y1 + y2) / 2.0 - 30.6).abs() < 0.1, "{y1} {y2}");
        assert!((((x2 - x1).powi(2) + (y2 - y1).powi(2)).sqrt() - 40.0).abs() < 1e-3);
        // a band with no line in it leaves the segment as it is
        let flat = Array2::<f32>::zeros((h, w));
        let none = Maps::new(root.view(), disp.view(), Some(flat.view())).unwrap();
        assert_eq!(decode(&none, &cfg(2.0)).unwrap()[0].to_array(), at(0.0));
        // a line across the segment (over 15 degrees away) does not turn it
        let across = Array2::from_shape_fn((h, w), |(_, x)| (-0.5 * ((x as f32 - 48.0) / 0.8).powi(2)).exp());
        let maps = Maps::new(root.view(), disp.view(), Some(across.view())).unwrap();
        assert_eq!(decode(&maps, &cfg(2.0)).unwrap()[0].to_array(), at(0.0));
    }

    #[test]
    fn edge_turns_and_moves_a_segment_onto_the_images_edge_at_full_resolution() {
        // A dark-to-light step along y = 61.3 + 0.04 (x - 96) in a 192 x 128 image; maps at a quarter of it.
        let image = Array2::from_shape_fn((128, 192), |(r, c)| {
            let (x, y) = (c as f32 + 0.5, r as f32 + 0.5);
            (40.0 + 160.0 / (1.0 + (-(y - (61.3 + 0.04 * (x - 96.0))) / 0.8).exp())).round()
        });
        let (root, disp) = one_segment(32, 48, (15, 24), [-8.0, 0.3, 8.0, 0.3]); // (64, 61.2) - (128, 61.2)
        let cfg = |edge_px| DecodeConfig {
            alpha: 0.0,
            scale: [4.0, 4.0],
            refine: Refine { edge_px, ..Refine::OFF },
            ..DecodeConfig::tplsd()
        };
        let plain = Maps::new(root.view(), disp.view(), None).unwrap();
        let with_image = plain.clone().with_image(image.view()).unwrap();
        let before = decode(&plain, &cfg(0.0)).unwrap()[0].to_array();
        let [x1, y1, x2, y2] = decode(&with_image, &cfg(0.4)).unwrap()[0].to_array();
        let slope = (y2 - y1) / (x2 - x1);
        assert!((slope - 0.04).abs() < 0.004, "slope {slope}");
        assert!(((y1 + y2) / 2.0 - 61.3).abs() < 0.05, "{y1} {y2}");
        assert!((((x2 - x1).powi(2) + (y2 - y1).powi(2)).sqrt() - 64.0).abs() < 1e-3);
        // light-to-dark, the same edge is found
        let inverted = image.mapv(|v| 255.0 - v);
        let maps = plain.clone().with_image(inverted.view()).unwrap();
        let [a1, b1, a2, b2] = decode(&maps, &cfg(0.4)).unwrap()[0].to_array();
        assert!((a1 - x1).abs() < 1e-3 && (b1 - y1).abs() < 1e-3 && (a2 - x2).abs() < 1e-3 && (b2 - y2).abs() < 1e-3);
        // a flat image has no edge: the segment stays
        let flat = Array2::<f32>::from_elem((128, 192), 90.0);
        assert_eq!(decode(&plain.clone().with_image(flat.view()).unwrap(), &cfg(0.4)).unwrap()[0].to_array(), before);
        // without the image it is an error naming the setting, not a silent skip
        let e = decode(&plain, &cfg(0.4)).unwrap_err().to_string();
        assert!(e.contains("refine.edge_px = 0.4 needs the image"), "{e}");
        let empty = Array2::<f32>::zeros((0, 5));
        assert!(plain.with_image(empty.view()).unwrap_err().to_string().contains("at least one pixel"));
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
        let (root, disp) = one_segment(h, w, (30, 40), [-10.0, 0.0, 10.0, 0.0]);
        let maps = Maps::new(root.view(), disp.view(), Some(line.view())).unwrap();
        let at = |extend_min_line: f32| {
            let cfg = DecodeConfig { refine: Refine { extend_min_line, ..Refine::OFF }, ..DecodeConfig::tplsd() };
            decode(&maps, &cfg).unwrap()[0].to_array()
        };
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
        let (root, disp) = one_segment(h, w, (30, 40), [-30.0, 0.0, 30.0, 0.0]);
        let at = |line: &Array2<f32>, trim_min_line: f32| {
            let maps = Maps::new(root.view(), disp.view(), Some(line.view())).unwrap();
            let cfg = DecodeConfig { refine: Refine { trim_min_line, ..Refine::OFF }, ..DecodeConfig::tplsd() };
            decode(&maps, &cfg).unwrap()[0].to_array()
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
}
