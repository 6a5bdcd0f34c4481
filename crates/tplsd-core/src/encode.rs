//! Training targets from ground-truth segments, TP-LSD's tri-point encoding (the paper, section 3):
//!
//! - root map: each midpoint marked at its nearest map pixel and smoothed by a Gaussian truncated
//!   to a `window x window` square, peak 1 (overlapping Gaussians combine by maximum); with
//!   [`encode_scored`] and [`EncodeConfig::score_full`] > 0, a segment's peak is its score divided
//!   by `score_full`, at most 1 (a teacher's confidence as a soft target; not in the paper);
//! - displacement map: `(start - p, end - p)` at every pixel `p` of the window around a midpoint,
//!   with a mask of those pixels (where windows overlap, the segment whose Gaussian is higher there,
//!   then the earlier one, owns the pixel); with `along_radius > 0`, also at every other pixel
//!   within that distance of a segment (the nearest segment, then the earlier one, owns it), so
//!   that a root found away from the midpoint still points at both endpoints;
//! - line map: the segments drawn on a zero map (1 on the nearest pixel of points every half pixel
//!   along each segment, and always on its root pixel, which PFM gates by this map).
//!
//! Endpoints are put in the canonical order first (start = left-most; vertical: the upper one).
//! Coordinates follow [`crate::segment`]: a map pixel `(c, r)` sits at map coordinate `(c, r)`, so
//! [`crate::decode()`] with `scale = image size / map size` inverts this encoding.

use ndarray::{Array2, Array3};
use serde::{Deserialize, Serialize};

use crate::{Error, Result, Segment};

/// Encoder settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EncodeConfig {
    /// Map `[height, width]` (TP-LSD: the 320 x 320 input; Lite: 160 x 160).
    pub map_size: [usize; 2],
    /// Gaussian sigma in map pixels (1.0).
    pub sigma: f32,
    /// Odd window size of the root Gaussian and the displacement targets (5).
    pub window: usize,
    /// Also give displacement targets to every pixel within this many map pixels of a segment
    /// (0.0: only the root windows, as in TP-LSD). Root-window pixels keep their own targets.
    pub along_radius: f32,
    /// The `disp_mask` value of those extra pixels: their weight in the displacement loss (1.0).
    pub along_weight: f32,
    /// With scores ([`encode_scored`]): the score at and above which a segment's root peak is 1;
    /// below it the peak is `score / score_full` (0.0: every peak 1, scores ignored).
    pub score_full: f32,
}

impl Default for EncodeConfig {
    fn default() -> Self {
        EncodeConfig {
            map_size: [320, 320],
            sigma: 1.0,
            window: 5,
            along_radius: 0.0,
            along_weight: 1.0,
            score_full: 0.0,
        }
    }
}

/// The targets of one image.
#[derive(Clone, Debug)]
pub struct Targets {
    /// Root-point map `(H, W)`, values in [0, 1].
    pub root: Array2<f32>,
    /// Displacements `(4, H, W)`: `dx_start, dy_start, dx_end, dy_end` in map pixels.
    pub disp: Array3<f32>,
    /// The loss weight of each pixel's `disp` target `(H, W)`: 1 on the root windows,
    /// `along_weight` on the pixels near a segment, 0 where there is no target.
    pub disp_mask: Array2<f32>,
    /// Line segmentation map `(H, W)`, 0 or 1.
    pub line: Array2<f32>,
    /// Segments kept (in map coordinates, canonical order), each with its root peak as its score;
    /// ones whose midpoint lies outside the map's span `[0, W] x [0, H]` are dropped.
    pub segments: Vec<Segment>,
}

/// Encodes segments given in image pixels of an image `image_size = [width, height]`, every root
/// peak 1.
pub fn encode(lines: &[[f32; 4]], image_size: [f32; 2], cfg: &EncodeConfig) -> Result<Targets> {
    encode_scored(lines, None, image_size, cfg)
}

/// [`encode`] with a score in [0, 1] per segment (a teacher's confidence), which sets its root
/// peak when `cfg.score_full > 0`. Where Gaussians overlap, the higher value owns the pixel.
pub fn encode_scored(
    lines: &[[f32; 4]],
    scores: Option<&[f32]>,
    image_size: [f32; 2],
    cfg: &EncodeConfig,
) -> Result<Targets> {
    let [h, w] = cfg.map_size;
    if h == 0
        || w == 0
        || cfg.window == 0
        || cfg.window.is_multiple_of(2)
        || !(cfg.sigma > 0.0 && cfg.sigma.is_finite())
        || !(cfg.along_radius >= 0.0 && cfg.along_radius.is_finite())
        || !(cfg.along_weight > 0.0 && cfg.along_weight.is_finite())
        || !(cfg.score_full >= 0.0 && cfg.score_full.is_finite())
    {
        return Err(Error::InvalidValue(format!("encoder settings out of range: {cfg:?}")));
    }
    if let Some(sc) = scores {
        if sc.len() != lines.len() {
            return Err(Error::Shape(format!("{} scores for {} lines", sc.len(), lines.len())));
        }
        if let Some((i, v)) = sc.iter().enumerate().find(|(_, v)| !(**v >= 0.0 && **v <= 1.0)) {
            return Err(Error::InvalidValue(format!("score {i} is {v}; scores lie in [0, 1]")));
        }
    }
    if !image_size.iter().all(|v| v.is_finite() && *v > 0.0) {
        return Err(Error::InvalidValue(format!("image size {image_size:?} is not positive")));
    }
    let (sx, sy) = (w as f32 / image_size[0], h as f32 / image_size[1]);
    let mut root = Array2::<f32>::zeros((h, w));
    let mut disp = Array3::<f32>::zeros((4, h, w));
    let mut mask = Array2::<f32>::zeros((h, w));
    let mut line = Array2::<f32>::zeros((h, w));
    let mut segments = Vec::with_capacity(lines.len());
    let r = (cfg.window / 2) as isize;
    for (i, l) in lines.iter().enumerate() {
        if !l.iter().all(|v| v.is_finite()) {
            return Err(Error::NonFinite(format!("line {i} is {l:?}")));
        }
        let peak = match scores {
            Some(sc) if cfg.score_full > 0.0 => (sc[i] / cfg.score_full).min(1.0),
            _ => 1.0,
        };
        let s = Segment::new(l[0] * sx, l[1] * sy, l[2] * sx, l[3] * sy, peak).canonical();
        let m = s.midpoint();
        // The map spans [0, w] x [0, h] (crate::segment): a midpoint on it whose nearest pixel
        // lies past the last column or row (x > w - 0.5) belongs to that last column or row, and
        // its displacements still reach the true endpoints. Midpoints off the span are dropped.
        if !(m.x >= 0.0 && m.y >= 0.0 && m.x <= w as f32 && m.y <= h as f32) {
            continue;
        }
        let cx = (m.x.round() as isize).min(w as isize - 1);
        let cy = (m.y.round() as isize).min(h as isize - 1);
        segments.push(s);
        for dy in -r..=r {
            for dx in -r..=r {
                let (x, y) = (cx + dx, cy + dy);
                if x < 0 || y < 0 || x >= w as isize || y >= h as isize {
                    continue;
                }
                let (xu, yu) = (x as usize, y as usize);
                let g = peak * (-((dx * dx + dy * dy) as f32) / (2.0 * cfg.sigma * cfg.sigma)).exp();
                // A free pixel, or a strictly higher Gaussian: so on equal values the earlier
                // segment keeps the pixel. (root > 0 only where the mask is set.)
                if mask[[yu, xu]] == 0.0 || g > root[[yu, xu]] {
                    let (px, py) = (x as f32, y as f32);
                    disp[[0, yu, xu]] = s.start.x - px;
                    disp[[1, yu, xu]] = s.start.y - py;
                    disp[[2, yu, xu]] = s.end.x - px;
                    disp[[3, yu, xu]] = s.end.y - py;
                    mask[[yu, xu]] = 1.0;
                    root[[yu, xu]] = g;
                }
            }
        }
        draw_line(&mut line, &s);
        // The root pixel is on the line, whatever the sampling: PFM gates the root by this map.
        line[[cy as usize, cx as usize]] = 1.0;
    }
    if cfg.along_radius > 0.0 {
        encode_along(&segments, cfg, &mut disp, &mut mask);
    }
    Ok(Targets { root, disp, disp_mask: mask, line, segments })
}

/// Displacement targets on the pixels within `along_radius` of each segment, outside the root
/// windows (already set in `mask`); the nearest segment owns a pixel, on ties the earlier one.
fn encode_along(segments: &[Segment], cfg: &EncodeConfig, disp: &mut Array3<f32>, mask: &mut Array2<f32>) {
    let (h, w) = mask.dim();
    let window = mask.mapv(|v| v > 0.0);
    let mut best = Array2::<f32>::from_elem((h, w), f32::INFINITY);
    let r = cfg.along_radius;
    for s in segments {
        let lo = |a: f32| (a - r).floor().max(0.0) as usize;
        let (x0, y0) = (lo(s.start.x.min(s.end.x)), lo(s.start.y.min(s.end.y)));
        let x1 = ((s.start.x.max(s.end.x) + r).ceil().max(0.0) as usize).min(w.saturating_sub(1));
        let y1 = ((s.start.y.max(s.end.y) + r).ceil().max(0.0) as usize).min(h.saturating_sub(1));
        for y in y0..=y1 {
            for x in x0..=x1 {
                let p = glam::Vec2::new(x as f32, y as f32);
                let d = s.distance_to_point(p);
                if window[[y, x]] || d > r || d >= best[[y, x]] {
                    continue;
                }
                best[[y, x]] = d;
                disp[[0, y, x]] = s.start.x - p.x;
                disp[[1, y, x]] = s.start.y - p.y;
                disp[[2, y, x]] = s.end.x - p.x;
                disp[[3, y, x]] = s.end.y - p.y;
                mask[[y, x]] = cfg.along_weight;
            }
        }
    }
}

/// Marks every pixel the segment passes through (samples every half pixel, nearest pixel).
fn draw_line(map: &mut Array2<f32>, s: &Segment) {
    let (h, w) = map.dim();
    let n = (s.length() * 2.0).ceil().max(1.0) as usize;
    for k in 0..=n {
        let p = s.start + (s.end - s.start) * (k as f32 / n as f32);
        let (x, y) = (p.x.round(), p.y.round());
        if x >= 0.0 && y >= 0.0 && (x as usize) < w && (y as usize) < h {
            map[[y as usize, x as usize]] = 1.0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{DecodeConfig, Maps, decode};

    #[test]
    fn decode_inverts_encode_on_separated_scenes() {
        let mut s = 11u64;
        let mut rnd = move || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (s >> 11) as f32 / (1u64 << 53) as f32
        };
        let cfg = EncodeConfig { map_size: [96, 128], ..EncodeConfig::default() };
        let image = [512.0f32, 384.0];
        for _ in 0..30 {
            // Midpoints at least 3 map pixels apart (checked in map coordinates).
            let mut lines: Vec<[f32; 4]> = Vec::new();
            let mut mids: Vec<(f32, f32)> = Vec::new();
            while lines.len() < 40 {
                let (mx, my) = (8.0 + rnd() * 112.0, 8.0 + rnd() * 80.0);
                if mids.iter().any(|&(a, b)| (a - mx).hypot(b - my) < 3.0) {
                    continue;
                }
                let (a, half) = (rnd() * std::f32::consts::PI, 2.0 + rnd() * 6.0);
                let (dx, dy) = (half * a.cos(), half * a.sin());
                mids.push((mx, my));
                lines.push([(mx - dx) * 4.0, (my - dy) * 4.0, (mx + dx) * 4.0, (my + dy) * 4.0]);
            }
            let t = encode(&lines, image, &cfg).unwrap();
            assert_eq!(t.segments.len(), lines.len());
            let maps = Maps::new(t.root.view(), t.disp.view(), Some(t.line.view())).unwrap();
            let dc = DecodeConfig { threshold: 0.5, scale: [4.0, 4.0], ..DecodeConfig::tplsd() };
            let got = decode(&maps, &dc).unwrap();
            assert_eq!(got.len(), lines.len());
            for l in &lines {
                let want = Segment::new(l[0], l[1], l[2], l[3], 1.0).canonical();
                let hit = got.iter().any(|g| g.start.distance(want.start) < 0.5 && g.end.distance(want.end) < 0.5);
                assert!(hit, "segment {l:?} not recovered");
            }
        }
    }

    #[test]
    fn targets_have_the_documented_values() {
        let cfg = EncodeConfig { map_size: [16, 16], ..EncodeConfig::default() };
        let t = encode(&[[12.0, 8.0, 4.0, 8.0]], [16.0, 16.0], &cfg).unwrap();
        assert_eq!(t.root[[8, 8]], 1.0);
        assert!((t.root[[8, 9]] - (-0.5f32).exp()).abs() < 1e-6);
        assert_eq!(t.root[[8, 11]], 0.0); // outside the 5x5 window
        assert_eq!(t.disp_mask.sum(), 25.0);
        // Canonical order: the start is the left end.
        assert_eq!([t.disp[[0, 8, 8]], t.disp[[1, 8, 8]], t.disp[[2, 8, 8]], t.disp[[3, 8, 8]]], [-4.0, 0.0, 4.0, 0.0]);
        assert_eq!([t.disp[[0, 6, 10]], t.disp[[1, 6, 10]]], [-6.0, 2.0]);
        assert_eq!(t.line.row(8).iter().filter(|&&v| v == 1.0).count(), 9);
        assert!(encode(&[[f32::NAN, 0.0, 1.0, 1.0]], [16.0, 16.0], &cfg).is_err());
        assert!(encode(&[], [16.0, 16.0], &EncodeConfig { window: 4, ..cfg.clone() }).is_err());
        // A midpoint outside the map is dropped, not wrapped.
        assert!(encode(&[[20.0, 20.0, 30.0, 30.0]], [16.0, 16.0], &cfg).unwrap().segments.is_empty());
    }

    #[test]
    fn scores_set_the_root_peaks_and_the_higher_peak_owns_a_pixel() {
        let cfg = EncodeConfig { map_size: [16, 16], score_full: 0.5, ..EncodeConfig::default() };
        // Two horizontal segments whose midpoints (8, 8) and (9, 8) share most of their windows.
        let lines = [[4.0, 8.0, 12.0, 8.0], [6.0, 8.0, 12.0, 8.0]];
        let t = encode_scored(&lines, Some(&[0.2, 0.9]), [16.0, 16.0], &cfg).unwrap();
        assert_eq!(t.root[[8, 9]], 1.0);
        assert_eq!([t.segments[0].score, t.segments[1].score], [0.4, 1.0]);
        // (8, 8): the second segment's Gaussian there (exp(-0.5) = 0.61) beats the first's peak 0.4.
        assert!((t.root[[8, 8]] - (-0.5f32).exp()).abs() < 1e-6);
        assert_eq!(t.disp[[0, 8, 8]], -2.0);
        // (7, 8): the first's 0.4 exp(-0.5) = 0.24 beats the second's exp(-2) = 0.14.
        assert!((t.root[[8, 7]] - 0.4 * (-0.5f32).exp()).abs() < 1e-6);
        assert_eq!(t.disp[[0, 8, 7]], -3.0);
        // Without score_full, or without scores, every peak is 1, as in `encode`.
        let plain = encode(&lines, [16.0, 16.0], &EncodeConfig { score_full: 0.0, ..cfg.clone() }).unwrap();
        let off =
            encode_scored(&lines, Some(&[0.2, 0.9]), [16.0, 16.0], &EncodeConfig { score_full: 0.0, ..cfg.clone() });
        assert_eq!(off.unwrap().root, plain.root);
        assert_eq!(encode_scored(&lines, None, [16.0, 16.0], &cfg).unwrap().root, plain.root);
        assert!(encode_scored(&lines, Some(&[0.5]), [16.0, 16.0], &cfg).is_err());
        assert!(encode_scored(&lines, Some(&[0.5, 1.5]), [16.0, 16.0], &cfg).is_err());
        assert!(encode_scored(&lines, Some(&[0.5, f32::NAN]), [16.0, 16.0], &cfg).is_err());
        assert!(encode(&lines, [16.0, 16.0], &EncodeConfig { score_full: -1.0, ..cfg }).is_err());
    }

    #[test]
    fn border_segments_survive_encode_then_decode() {
        // Segments along all four borders and through the corners of a 640 x 480 image, at map
        // scales 1, 2 and 2.5: a root past the last column or row belongs to the last one.
        let (w, h) = (640.0f32, 480.0f32);
        let lines = [
            [639.0, 20.0, 639.0, 300.0],
            [100.0, 479.0, 400.0, 479.0],
            [640.0, 40.0, 640.0, 200.0],
            [30.0, 480.0, 500.0, 480.0],
            [0.0, 10.0, 0.0, 400.0],
            [20.0, 0.0, 600.0, 0.0],
            [0.0, 0.0, 640.0, 480.0],
            [640.0, 0.0, 0.0, 480.0],
            [600.0, 479.5, 640.0, 440.0],
        ];
        for scale in [1.0f32, 2.0, 2.5] {
            let map = [(h / scale).round() as usize, (w / scale).round() as usize];
            let (sx, sy) = (w / map[1] as f32, h / map[0] as f32);
            for l in &lines {
                let cfg = EncodeConfig { map_size: map, ..EncodeConfig::default() };
                let t = encode(&[*l], [w, h], &cfg).unwrap();
                assert_eq!(t.segments.len(), 1, "{l:?} at scale {scale}");
                let maps = Maps::new(t.root.view(), t.disp.view(), Some(t.line.view())).unwrap();
                let dc = DecodeConfig { threshold: 0.5, scale: [sx, sy], ..DecodeConfig::tplsd() };
                let got = decode(&maps, &dc).unwrap();
                let want = Segment::new(l[0], l[1], l[2], l[3], 1.0).canonical();
                assert!(
                    got.iter().any(|g| g.start.distance(want.start) < 0.5 && g.end.distance(want.end) < 0.5),
                    "{l:?} at scale {scale}: got {got:?}"
                );
            }
        }
    }

    #[test]
    fn along_targets_cover_the_segment_and_the_nearest_segment_owns_a_pixel() {
        let cfg = EncodeConfig { map_size: [32, 32], along_radius: 1.0, along_weight: 0.5, ..EncodeConfig::default() };
        // A long horizontal segment on row 8 and a vertical one on column 20 crossing it.
        let lines = [[2.0, 8.0, 28.0, 8.0], [20.0, 2.0, 20.0, 30.0]];
        let t = encode(&lines, [32.0, 32.0], &cfg).unwrap();
        let plain = encode(&lines, [32.0, 32.0], &EncodeConfig { along_radius: 0.0, ..cfg.clone() }).unwrap();
        assert_eq!(t.root, plain.root);
        assert_eq!(t.line, plain.line);
        for ((y, x), &m) in t.disp_mask.indexed_iter() {
            let p = glam::Vec2::new(x as f32, y as f32);
            let near: Vec<f32> = t.segments.iter().map(|s| s.distance_to_point(p)).collect();
            if plain.disp_mask[[y, x]] > 0.0 {
                // The root windows keep their targets and weight.
                assert_eq!(m, 1.0);
                assert_eq!(t.disp.slice(ndarray::s![.., y, x]), plain.disp.slice(ndarray::s![.., y, x]));
                continue;
            }
            let owner = if near[0] <= near[1] { 0 } else { 1 };
            if near[owner] > 1.0 {
                assert_eq!(m, 0.0, "pixel ({x}, {y})");
                continue;
            }
            assert_eq!(m, 0.5, "pixel ({x}, {y})");
            let s = t.segments[owner];
            let d = [s.start.x - p.x, s.start.y - p.y, s.end.x - p.x, s.end.y - p.y];
            for (c, want) in d.iter().enumerate() {
                assert_eq!(t.disp[[c, y, x]], *want, "pixel ({x}, {y}) channel {c}");
            }
        }
        // Every pixel of the horizontal segment away from both roots now points at its ends.
        assert!((3..=27).filter(|x| !(13..=17).contains(x)).all(|x| t.disp_mask[[8, x]] > 0.0));
        let bad = EncodeConfig { along_radius: f32::NAN, ..cfg.clone() };
        assert!(encode(&lines, [32.0, 32.0], &bad).is_err());
        assert!(encode(&lines, [32.0, 32.0], &EncodeConfig { along_weight: 0.0, ..cfg }).is_err());
    }
}
