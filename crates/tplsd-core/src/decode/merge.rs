//! Step 7: merging segments that lie along a better one.

use crate::Segment;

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
pub(super) fn merge(segs: &[Segment], tol: f32, weight: f32) -> Vec<Segment> {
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

#[cfg(test)]
mod tests {
    use crate::Segment;
    use crate::decode::{DecodeConfig, Maps, Refine, decode, decode_batch};
    use ndarray::{Array2, Array3};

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
        let refine = Refine { merge_px: 1.5, ..Refine::OFF };
        let cfg = DecodeConfig { threshold: 0.0, nms_kernel: 1, refine, ..DecodeConfig::tplsd() };
        let got = decode(&m, &cfg).unwrap();
        let want = (1.0 - (1.0 - 0.55f64) * (1.0 - 0.2 * 0.4) * (1.0 - 0.2 * 0.3)) as f32;
        assert_eq!(got.len(), 3);
        assert!((got[0].score - want).abs() < 1e-6 && want > 0.6, "{got:?}");
        let ends = got[0].to_array();
        assert!(ends.iter().zip([10.0, 10.0, 56.0, 10.0]).all(|(a, b)| (a - b).abs() < 1e-5), "{ends:?}");
        assert_eq!(got[1], Segment::new(20.0, 20.0, 40.0, 20.0, 0.6));
        assert_eq!(got[2].to_array(), [58.0, 10.0, 62.0, 10.0]);
        let unscored =
            decode(&m, &DecodeConfig { refine: Refine { merge_weight: 0.0, ..refine }, ..cfg.clone() }).unwrap();
        assert_eq!(unscored.iter().map(|s| s.score).collect::<Vec<_>>(), vec![0.6, 0.55, 0.1]);
        let bad_refine = [Refine { merge_px: -1.0, ..refine }, Refine { merge_weight: 1.5, ..refine }];
        for bad in bad_refine.map(|refine| DecodeConfig { refine, ..cfg.clone() }) {
            assert!(decode_batch(std::slice::from_ref(&m), &bad).unwrap_err().to_string().contains("merge"));
        }
    }
}
