//! Step 5: turning and moving segments onto the line map's principal axis around them (`align`),
//! moving them sideways onto its ridge (`snap`), growing their ends along it (`extend`) and
//! pulling back ends past it (`trim`).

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
