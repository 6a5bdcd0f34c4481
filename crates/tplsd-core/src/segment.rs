//! The line segment type and the coordinate convention used everywhere in tplsd.
//!
//! **Coordinates.** The origin is the top-left corner of the image, x points right, y points down,
//! units are pixels of the image the coordinates refer to. An image of width `W` and height `H`
//! spans `[0, W] x [0, H]`. A map pixel at row `r`, column `c` has map coordinate `(c, r)`
//! (no half-pixel offset, as in the TP-LSD and M-LSD reference decoders), and map coordinates become
//! image coordinates by multiplying with the map-to-image scale `(sx, sy)`.

use glam::Vec2;
use serde::{Deserialize, Serialize};

/// A line segment with a confidence score.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Segment {
    /// First endpoint. After canonical ordering: the left-most one; for a vertical segment, the upper one.
    pub start: Vec2,
    /// Second endpoint.
    pub end: Vec2,
    /// Confidence; larger is more confident.
    pub score: f32,
}

impl Segment {
    /// A segment from `(x1, y1, x2, y2)` and a score.
    pub fn new(x1: f32, y1: f32, x2: f32, y2: f32, score: f32) -> Self {
        Segment { start: Vec2::new(x1, y1), end: Vec2::new(x2, y2), score }
    }

    /// Euclidean length.
    pub fn length(&self) -> f32 {
        self.start.distance(self.end)
    }

    /// Midpoint (TP-LSD's root point).
    pub fn midpoint(&self) -> Vec2 {
        (self.start + self.end) * 0.5
    }

    /// Distance from `p` to the nearest point of the segment (its endpoints included).
    pub fn distance_to_point(&self, p: Vec2) -> f32 {
        let d = self.end - self.start;
        let len2 = d.length_squared();
        let t = if len2 > 0.0 { ((p - self.start).dot(d) / len2).clamp(0.0, 1.0) } else { 0.0 };
        p.distance(self.start + d * t)
    }

    /// `[x1, y1, x2, y2]`.
    pub fn to_array(&self) -> [f32; 4] {
        [self.start.x, self.start.y, self.end.x, self.end.y]
    }

    /// The same segment with TP-LSD's endpoint order: start is the left-most endpoint; when both
    /// have the same x, start is the upper one (smaller y).
    pub fn canonical(self) -> Self {
        let swap = self.end.x < self.start.x || (self.end.x == self.start.x && self.end.y < self.start.y);
        if swap { Segment { start: self.end, end: self.start, score: self.score } } else { self }
    }

    /// Clips the segment to the rectangle `[0, w] x [0, h]`, keeping its direction (Liang-Barsky).
    /// Returns `None` when no part of it lies inside.
    pub fn clipped(self, w: f32, h: f32) -> Option<Self> {
        let d = self.end - self.start;
        if !d.is_finite() && self.start.is_finite() && self.end.is_finite() {
            // Endpoints near f32's limits on opposite sides overflow `d` (inf * 0 then gave a NaN
            // endpoint; found by fuzzing). Clipping is scale-invariant and halving is exact, so
            // clip the half-size segment in the half-size box.
            let half = Segment { start: self.start * 0.5, end: self.end * 0.5, score: self.score };
            return half.clipped(w * 0.5, h * 0.5).map(|c| Segment { start: c.start * 2.0, end: c.end * 2.0, ..c });
        }
        // Both ends beyond the same side of the box: nothing inside. Tested exactly here, because
        // the parameters below round: with one endpoint far away, a segment left of the box all
        // along met it at t = 1 (found by fuzzing).
        let (least, most) = (self.start.min(self.end), self.start.max(self.end));
        if most.x < 0.0 || most.y < 0.0 || least.x > w || least.y > h {
            return None;
        }
        let (mut t0, mut t1) = (0.0f32, 1.0f32);
        for (p, q) in [(-d.x, self.start.x), (d.x, w - self.start.x), (-d.y, self.start.y), (d.y, h - self.start.y)] {
            if p == 0.0 {
                if q < 0.0 {
                    return None;
                }
            } else {
                let t = q / p;
                if p < 0.0 {
                    t0 = t0.max(t);
                } else {
                    t1 = t1.min(t);
                }
            }
        }
        if t0 > t1 {
            return None;
        }
        // Every endpoint is clamped to the box, which rounding can make one miss (an ulp for
        // ordinary segments, far more near f32's limits); one inside keeps its exact value.
        let (lo, hi) = (Vec2::ZERO, Vec2::new(w, h));
        let start = if t0 > 0.0 { self.start + d * t0 } else { self.start }.clamp(lo, hi);
        let end = if t1 < 1.0 { self.start + d * t1 } else { self.end }.clamp(lo, hi);
        Some(Segment { start, end, score: self.score })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn canonical_order() {
        let s = Segment::new(5.0, 1.0, 2.0, 3.0, 0.5).canonical();
        assert_eq!(s.to_array(), [2.0, 3.0, 5.0, 1.0]);
        let v = Segment::new(4.0, 9.0, 4.0, 2.0, 0.5).canonical();
        assert_eq!(v.to_array(), [4.0, 2.0, 4.0, 9.0]);
    }

    #[test]
    fn clipping_endpoints_near_the_f32_limits_gives_finite_endpoints() {
        // Found by fuzz/fuzz_targets/decode.rs: the endpoints' difference overflowed to infinity.
        // At that scale f32 cannot place the crossing (an ulp of 3e38 is 2e31), so what is asserted
        // is a finite segment inside the box on the same vertical line.
        let s = Segment::new(31.0, 3e38, 31.0, -3e38, 1.0).clipped(62.0, 62.0).unwrap();
        let [x1, y1, x2, y2] = s.to_array();
        assert_eq!((x1, x2), (31.0, 31.0));
        assert!((0.0..=62.0).contains(&y1) && (0.0..=62.0).contains(&y2), "{s:?}");
        let d = Segment::new(-3e38, -3e38, 3e38, 3e38, 1.0).clipped(10.0, 10.0).unwrap();
        assert!(d.to_array().iter().all(|v| (0.0..=10.0).contains(v)), "{d:?}");
        assert!(Segment::new(-3e38, 20.0, 3e38, 20.0, 1.0).clipped(10.0, 10.0).is_none());
    }

    #[test]
    fn clipping_a_segment_wholly_outside_gives_none_despite_rounding() {
        // Found by fuzz/fuzz_targets/decode.rs: left of the box all along, but with its far start
        // the crossing parameter rounded to 1, so the segment was kept with its end outside.
        let s = Segment::new(-421157000000.0, 1.6485294, -3.7019608, 0.0, 0.0);
        assert_eq!(s.clipped(0.4627451, 0.69411767), None);
        // a point inside stays
        assert_eq!(
            Segment::new(1.0, 1.0, 1.0, 1.0, 0.5).clipped(4.0, 4.0),
            Some(Segment::new(1.0, 1.0, 1.0, 1.0, 0.5))
        );
    }

    #[test]
    fn clipping_keeps_direction() {
        let s = Segment::new(-10.0, 5.0, 10.0, 5.0, 1.0).clipped(8.0, 8.0).unwrap();
        assert_eq!(s.to_array(), [0.0, 5.0, 8.0, 5.0]);
        let d = Segment::new(-2.0, -2.0, 4.0, 4.0, 1.0).clipped(10.0, 10.0).unwrap();
        assert_eq!(d.to_array(), [0.0, 0.0, 4.0, 4.0]);
        assert!(Segment::new(-5.0, -5.0, -1.0, -1.0, 1.0).clipped(10.0, 10.0).is_none());
        let inside = Segment::new(1.0, 2.0, 3.0, 4.0, 1.0);
        assert_eq!(inside.clipped(10.0, 10.0), Some(inside));
    }
}
