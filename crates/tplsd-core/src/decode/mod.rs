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
//!    pixels; segments not longer than `min_length` map pixels are dropped; with `length_scale > 0`
//!    (not in the paper) each score is multiplied by `1 - exp(-length / length_scale)`, those not
//!    above `threshold` are dropped and the rest re-ranked (stable: ties keep the peaks' order);
//! 5. with a line map and [`Refine`]'s `align_px`, `snap_px`, `extend_min_line` or `trim_min_line`
//!    on (not in the paper), each segment is turned and moved onto the principal axis of the line
//!    map around it, moved sideways onto the line map's ridge, its ends grown along the ridge, and
//!    ends past the ridge pulled back, in that order;
//! 6. with `dedupe > 0` (not in the paper), a segment whose two endpoints both lie within `dedupe`
//!    map pixels of a better segment already kept is dropped as a duplicate or a piece of it;
//! 7. with `refine.merge_px > 0` (not in the paper), the segments left are merged in score order:
//!    one that lies along a better one (both ends within `merge_px` map pixels of it, or of its line at an
//!    angle under 3 degrees with their extents overlapping) is joined to it, which grows to cover
//!    both and gains confidence: its score becomes `1 - (1 - s) * prod(1 - merge_weight * s_i)`
//!    over the segments joined to it; the segments are then re-ranked by these scores;
//! 8. coordinates are scaled to the image; with the image ([`Maps::with_image`]; not in the
//!    paper), `refine.edge_px > 0` turns and moves each segment onto the image's own edge at full
//!    resolution and `refine.edge_extend_px > 0` then grows its ends along that edge; segments
//!    are clipped to the image (one with no part in it is dropped) and put in canonical endpoint
//!    order.
//!

mod config;
mod maps;
mod merge;
mod peaks;
mod refine;

use ndarray::Axis;
use rayon::prelude::*;

pub use config::{DecodeConfig, Refine};
pub use maps::Maps;
pub use peaks::{Peak, peaks};

use crate::{Error, Result, Segment};
use merge::merge;
use peaks::{key_index, key_score, select, sort_keys};
use refine::{Gray, align, edge, edge_extend, extend, snap, trim};

/// The largest reach of [`Refine::edge_px`] and [`Refine::edge_extend_px`], in map pixels: a
/// larger one acts as this.
pub const EDGE_MAX_PX: f32 = 4.0;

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
    if let (None, Some((name, v))) = (&maps.image, cfg.needs_image()) {
        return Err(Error::InvalidValue(format!(
            "{name} = {v} needs the image (Maps::with_image; tplsd.decode(..., image=...)); these maps have none"
        )));
    }
    let channels = [0, 1, 2, 3].map(|c| maps.disp.index_axis(Axis(0), c));
    let reach_limit = 2.0 * ((w * w + h * h) as f32).sqrt();
    let mut found: Vec<Segment> = Vec::with_capacity(keys.len()); // map pixels, peak order (re-ranked below)
    for &key in &keys {
        let (row, col) = (key_index(key) / w, key_index(key) % w);
        let d = channels.each_ref().map(|ch| ch[[row, col]]);
        if !d.iter().all(|v| v.is_finite()) {
            return Err(Error::NonFinite(format!("displacement at row {row}, column {col} is {d:?}")));
        }
        // Length from the displacements, as M-LSD computes it, so that the filter matches exactly.
        let length = ((d[0] - d[2]).powi(2) + (d[1] - d[3]).powi(2)).sqrt();
        if cfg.min_length > 0.0 && length <= cfg.min_length {
            continue;
        }
        let mut score = key_score(key);
        if cfg.length_scale > 0.0 {
            // In f64, so that the reference's numpy gives the same f32 (its f32 exp may differ by an ulp).
            score = (score as f64 * -(-(length as f64) / cfg.length_scale as f64).exp_m1()) as f32;
            if score <= cfg.threshold {
                continue;
            }
        }
        let (x, y) = (col as f32, row as f32);
        found.push(Segment::new(x + d[0], y + d[1], x + d[2], y + d[3], score)); // map pixels
    }
    if cfg.length_scale > 0.0 {
        found.sort_by(|a, b| b.score.total_cmp(&a.score)); // stable
    }
    let mut kept: Vec<Segment> = Vec::with_capacity(found.len()); // in map pixels, best first
    for mut m in found {
        // The refinements sample along the segment, so their time grows with its length: one
        // longer than twice the map's diagonal cannot follow the map's ridge and is left as it is
        // (a displacement of 1e7 took seconds in snap, found by fuzzing).
        let refinable = m.length() <= reach_limit;
        if let Some(line) = maps.line.as_ref().filter(|_| refinable) {
            let r = &cfg.refine;
            if r.align_px > 0.0 {
                m = align(m, line, cfg.logits, r.align_px);
            }
            if r.snap_px > 0.0 {
                // The reach is sampled across the segment: beyond the map's size it finds nothing
                // more (and a reach of 1e30 never returned; found by fuzzing).
                m = snap(m, line, cfg.logits, r.snap_px.min(reach_limit));
            }
            if r.extend_min_line > 0.0 {
                m = extend(m, line, cfg.logits, r.extend_min_line);
            }
            if r.trim_min_line > 0.0 {
                m = trim(m, line, cfg.logits, r.trim_min_line);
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
    if cfg.refine.merge_px > 0.0 {
        kept = merge(&kept, cfg.refine.merge_px, cfg.refine.merge_weight);
    }
    let [sx, sy] = cfg.scale;
    // The image in row-major order, when a refinement samples it.
    let standard = maps.image.as_ref().filter(|_| cfg.needs_image().is_some()).map(|v| v.as_standard_layout());
    let gray = standard.as_ref().map(|g| Gray {
        data: g.as_slice().expect("a standard layout array is one slice"),
        width: g.ncols(),
        height: g.nrows(),
    });
    let inside = |v: glam::Vec2| v.x >= 0.0 && v.y >= 0.0 && v.x <= bw && v.y <= bh;
    // On the image: the reaches, map pixels across and along the segment, in image pixels (their
    // time grows with them, and beyond a few map pixels the edge is another line's).
    let on_image = |image: Gray, m: &Segment, mut s: Segment| -> Segment {
        let len = m.length();
        if !(2.0..=reach_limit).contains(&len) {
            return s;
        }
        let u = glam::DVec2::new((m.end.x - m.start.x) as f64, (m.end.y - m.start.y) as f64) / len as f64;
        let to_image = |v: glam::DVec2| glam::DVec2::new(v.x * sx as f64, v.y * sy as f64).length();
        let r = &cfg.refine;
        if r.edge_px > 0.0 {
            s = edge(s, image, r.edge_px.min(EDGE_MAX_PX) as f64 * to_image(glam::DVec2::new(-u.y, u.x)));
        }
        if r.edge_extend_px > 0.0 {
            s = edge_extend(s, image, r.edge_extend_px.min(EDGE_MAX_PX) as f64 * to_image(u));
        }
        s
    };
    let mut out = Vec::with_capacity(kept.len());
    // One after another: in parallel (rayon), the image refinements made Detector slower beside
    // ONNX Runtime's threads, which spin for a while after each run.
    for m in kept {
        let mut s = Segment::new(m.start.x * sx, m.start.y * sy, m.end.x * sx, m.end.y * sy, m.score);
        // Finite displacements can still overflow f32 once added and scaled (found by fuzzing).
        if !(s.start.is_finite() && s.end.is_finite()) {
            return Err(Error::NonFinite(format!(
                "a segment's endpoints overflow: {:?} to {:?} map pixels at scale {:?}",
                m.start, m.end, cfg.scale
            )));
        }
        if let Some(image) = gray {
            s = on_image(image, &m, s);
        }
        if cfg.clip && !(inside(s.start) && inside(s.end)) {
            // The root point lies inside the image, but both displacements can point out of it.
            match s.clipped(bw, bh) {
                Some(c) => s = c,
                None => continue, // no part of it in the image
            }
        }
        out.push(if cfg.canonical_order { s.canonical() } else { s });
    }
    Ok(out)
}

/// Decodes many images in parallel (rayon). The result for image `i` is at index `i`; an error
/// keeps its kind and names the image (`"image 3: ..."`).
pub fn decode_batch(maps: &[Maps], cfg: &DecodeConfig) -> Result<Vec<Vec<Segment>>> {
    cfg.validate()?;
    maps.par_iter().enumerate().map(|(i, m)| decode(m, cfg).map_err(|e| e.context(&format!("image {i}")))).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{Array2, Array3};

    #[test]
    fn clipping_drops_a_segment_with_no_part_in_the_image() {
        // Both displacements of the root at (3, 1) point above the image: nothing of it is inside.
        let mut root = Array2::<f32>::zeros((8, 8));
        root[[1, 3]] = 0.9;
        root[[5, 4]] = 0.8; // and one that crosses the right edge
        let mut disp = Array3::<f32>::zeros((4, 8, 8));
        for (c, v) in [-2.0, -4.0, 2.0, -3.0].into_iter().enumerate() {
            disp[[c, 1, 3]] = v;
        }
        for (c, v) in [-2.0, 0.0, 6.0, 0.0].into_iter().enumerate() {
            disp[[c, 5, 4]] = v;
        }
        let maps = Maps::new(root.view(), disp.view(), None).unwrap();
        let cfg = |clip| DecodeConfig { clip, canonical_order: false, ..DecodeConfig::tplsd() };
        let all = decode(&maps, &cfg(false)).unwrap();
        assert_eq!(
            all.iter().map(|s| s.to_array()).collect::<Vec<_>>(),
            [[1.0, -3.0, 5.0, -2.0], [2.0, 5.0, 10.0, 5.0]]
        );
        let clipped = decode(&maps, &cfg(true)).unwrap();
        assert_eq!(clipped.iter().map(|s| s.to_array()).collect::<Vec<_>>(), [[2.0, 5.0, 8.0, 5.0]]);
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
        let refine = Refine { snap_px: 3.0, extend_min_line: 0.5, trim_min_line: 0.5, ..Refine::OFF };
        let cfg = DecodeConfig { threshold: 0.5, refine, clip: false, ..DecodeConfig::tplsd() };
        let got = decode(&m, &cfg).unwrap(); // without the limit, this call does not return
        assert_eq!(got[0].start.x, 4.0 - 1e30);
        // A snap reach far beyond the map is the map's size (1e30 never returned either).
        let mut disp = Array3::<f32>::zeros((4, 8, 8));
        disp[[0, 4, 4]] = -3.0;
        disp[[2, 4, 4]] = 3.0;
        let m = Maps::new(root.view(), disp.view(), Some(line.view())).unwrap();
        let snap = |snap_px| DecodeConfig {
            threshold: 0.5,
            refine: Refine { snap_px, ..Refine::OFF },
            ..DecodeConfig::tplsd()
        };
        let (huge, within) = (snap(1e30), snap(2.0 * 128f32.sqrt()));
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
    fn a_batch_error_keeps_its_kind_and_names_the_image() {
        let root = Array2::<f32>::zeros((4, 4));
        let mut bad = root.clone();
        bad[[2, 3]] = f32::NAN;
        let disp = Array3::zeros((4, 4, 4));
        let ok = Maps::new(root.view(), disp.view(), None).unwrap();
        let nan = Maps::new(bad.view(), disp.view(), None).unwrap();
        let e = decode_batch(&[ok.clone(), ok, nan], &DecodeConfig::tplsd()).unwrap_err();
        assert!(
            matches!(&e, Error::NonFinite(m) if m.starts_with("image 2: ") && m.contains("row 2, column 3")),
            "{e}"
        );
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
    fn length_scale_ranks_short_segments_lower_and_thresholds_the_new_score() {
        // A 2-pixel segment scored 0.9 and a 10-pixel one scored 0.8: with length_scale 2 their
        // scores are 0.9 * (1 - e^-1) = 0.569 and 0.8 * (1 - e^-5) = 0.795, so the long one comes
        // first, and a threshold of 0.6 drops the short one.
        let mut root = Array2::<f32>::zeros((16, 16));
        root[[4, 4]] = 0.9;
        root[[10, 8]] = 0.8;
        let mut disp = Array3::<f32>::zeros((4, 16, 16));
        (disp[[0, 4, 4]], disp[[2, 4, 4]]) = (-1.0, 1.0);
        (disp[[0, 10, 8]], disp[[2, 10, 8]]) = (-5.0, 5.0);
        let m = Maps::new(root.view(), disp.view(), None).unwrap();
        let cfg = DecodeConfig { threshold: 0.1, ..DecodeConfig::tplsd() };
        let plain = decode(&m, &cfg).unwrap();
        assert_eq!(plain.iter().map(|s| s.score).collect::<Vec<_>>(), [0.9, 0.8]);
        let weighted = decode(&m, &DecodeConfig { length_scale: 2.0, ..cfg.clone() }).unwrap();
        let want = [0.8 * (1.0 - (-5.0f64).exp()), 0.9 * (1.0 - (-1.0f64).exp())].map(|v| v as f32);
        assert_eq!(weighted.iter().map(|s| s.score).collect::<Vec<_>>(), want);
        assert_eq!((weighted[0].start, weighted[1].start), (plain[1].start, plain[0].start));
        let strict = decode(&m, &DecodeConfig { length_scale: 2.0, threshold: 0.6, ..cfg }).unwrap();
        assert_eq!(strict, weighted[..1]);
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
}
