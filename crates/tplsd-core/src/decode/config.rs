//! The decoder's settings and their ranges.

use serde::{Deserialize, Deserializer, Serialize};

use crate::{Error, Result};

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
    /// When positive, rank short segments lower (not in the paper): each score is multiplied by
    /// `1 - exp(-length / length_scale)`, the length in map pixels from the displacements (a
    /// segment `length_scale` long keeps 63% of its score, one three times as long 95%). Segments
    /// are then re-ranked, and `threshold` applies to this score. 0 disables it (TP-LSD, M-LSD).
    pub length_scale: f32,
    /// When positive, drop a segment whose two endpoints both lie within this many map pixels of
    /// a higher-scored segment kept: a duplicate, or a piece of it. For models trained with
    /// displacement targets along the whole segment (`EncodeConfig::along_radius`), whose roots
    /// away from the midpoint repeat the segment. 0 disables it (TP-LSD, M-LSD).
    pub dedupe: f32,
    /// Refinements of each segment on the line map and merging, applied after the length filter
    /// in a fixed order (align, snap, extend, trim; then `dedupe`; then merge; then, in image
    /// pixels, edge and edge extend); all off by default.
    pub refine: Refine,
    /// Map-to-image scale `[sx, sy]`: image coordinate = map coordinate * scale. Deserialises
    /// from a pair or from one number for both axes.
    #[serde(deserialize_with = "number_or_pair")]
    pub scale: [f32; 2],
    /// Clip segments to the image `[0, W_map * sx] x [0, H_map * sy]`, keeping their direction;
    /// a segment with no part in it (both displacements pointing out of the image) is dropped.
    pub clip: bool,
    /// Put endpoints in canonical order (start = left-most; for vertical segments the upper one).
    pub canonical_order: bool,
}

/// The refinements, in the order they run. The names carry their units: `_px` are map pixels,
/// `_min_line` are line-map values (probabilities, in [0, 1]), `merge_weight` is a weight in
/// [0, 1]. `align_px`, `snap_px`, `extend_min_line` and `trim_min_line` need a line map,
/// `edge_px` and `edge_extend_px` the image. TP-LSD and M-LSD use none of them ([`Refine::OFF`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Refine {
    /// When positive, turn and move each segment onto the principal axis of the line map around
    /// it: the line map is sampled on a grid over the segment's middle 80% and this many map
    /// pixels either side of it, and the axis of the samples' second moments (weighted by the
    /// squared line-map value) gives the new direction; the midpoint moves across the segment to
    /// the samples' weighted mean, and the length does not change. A segment shorter than 2 map
    /// pixels, one whose band holds no line or no axis (the moments the same in every direction),
    /// and one the axis would turn by more than 15 degrees are left as they are. 0 disables it.
    pub align_px: f32,
    /// When positive, move each segment sideways onto the ridge of the line map, at most this many
    /// map pixels at either end: the ridge's offset across the segment, found at points along its
    /// middle 70% (to a sub-pixel peak), is fitted with a straight line (weighted by the line
    /// map's value there), and each end moves across the segment by the fit's value there; the
    /// extent along the segment does not change. 0 disables it.
    pub snap_px: f32,
    /// When positive, grow each end of a segment (after snapping) straight on while the line
    /// map's ridge continues ahead of it: in steps of one map pixel, the highest line-map value
    /// across the segment within 1.5 map pixels must exceed this value and lie inside that range,
    /// not at its edge. The end stops at the last such step, less 1.5 map pixels (about the
    /// half-width of the ridge of a line it meets). 0 disables it.
    pub extend_min_line: f32,
    /// When positive, pull back each end of a segment (after snapping and extending) that
    /// overshoots the line map's ridge: stepping inward from the end one map pixel at a time, over
    /// at most a third of the segment's length, the end moves to one map pixel short of the first
    /// point that passes the extension's ridge test with this value; unchanged when none does.
    /// Meant to follow `snap_px`, which puts the segment on the ridge first. 0 disables it.
    pub trim_min_line: f32,
    /// When positive, merge each segment (after all the above) into a better one it lies along:
    /// both its ends within this many map pixels of that segment, or of that segment's line with
    /// their directions within 3 degrees and their extents along it overlapping (the better one
    /// then grows to cover both). A long line found at several roots comes out once, whole, and
    /// ranked higher than a line found at one: see `merge_weight`. 0 disables it.
    pub merge_px: f32,
    /// How much each segment merged into another raises that one's score `s`: the merged score is
    /// `1 - (1 - s) * prod(1 - merge_weight * s_i)` over the merged segments' scores `s_i` (all
    /// read as probabilities, clamped to [0, 1]); a segment nothing merges into keeps its score.
    /// In [0, 1]; 0 merges without changing scores.
    pub merge_weight: f32,
    /// When positive, turn and move each segment (after all the above, in image pixels) onto the
    /// image's own edge, at most this many map pixels either side of it (along its normal, at the
    /// map-to-image scale): the full-resolution image sees an edge more finely than the maps do,
    /// which matters most for the angle of a short segment. At 9 points over the segment's middle
    /// 80%, the gray image's profile across it is smoothed (a Gaussian of 1 image pixel) and
    /// differentiated, and the edge is its highest derivative of the segment's own polarity (the
    /// sign of the derivatives summed over the segment), to a sub-sample peak; a straight line is
    /// fitted through those points (weighted by the squared derivative), and the segment is put
    /// on it with its length unchanged. A segment shorter than 2 map pixels, one where fewer than
    /// 3 points find an edge inside the reach, and one the fit would turn by more than 15 degrees
    /// are left as they are. A reach over [`EDGE_MAX_PX`](super::EDGE_MAX_PX) (4) acts as 4.
    /// Needs the image ([`Maps::with_image`](super::Maps::with_image); `Detector` passes it).
    /// 0 disables it.
    pub edge_px: f32,
    /// When positive, then grow each end straight on, at most this many map pixels (along the
    /// segment, at the map-to-image scale), while the image's edge continues: the derivative
    /// across the segment (a derivative of Gaussian of 1 image pixel, of the segment's own
    /// polarity) is followed from this far inside each end outward in steps of half an image
    /// pixel, and the end goes where it first falls under half the median of the segment's own
    /// (at 9 points over its middle 80%). An end never moves inward, nor when the edge is already
    /// weaker than that at the innermost point. Segments shorter than 2 map pixels are left as
    /// they are; a reach over 4 acts as 4. Needs the image, as `edge_px`. 0 disables it.
    pub edge_extend_px: f32,
}

impl Refine {
    /// No refinement (TP-LSD's and M-LSD's decoding); `merge_weight` 0.2 for when merging is on.
    pub const OFF: Refine = Refine {
        align_px: 0.0,
        snap_px: 0.0,
        extend_min_line: 0.0,
        trim_min_line: 0.0,
        merge_px: 0.0,
        merge_weight: 0.2,
        edge_px: 0.0,
        edge_extend_px: 0.0,
    };
}

impl Default for Refine {
    fn default() -> Self {
        Self::OFF
    }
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
            length_scale: 0.0,
            dedupe: 0.0,
            refine: Refine::OFF,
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

    /// The first setting that is on and needs a line map (`refine.align_px`, `refine.snap_px`,
    /// `refine.extend_min_line`, `refine.trim_min_line`), with its value.
    pub fn needs_line_map(&self) -> Option<(&'static str, f32)> {
        let r = &self.refine;
        [
            ("refine.align_px", r.align_px),
            ("refine.snap_px", r.snap_px),
            ("refine.extend_min_line", r.extend_min_line),
            ("refine.trim_min_line", r.trim_min_line),
        ]
        .into_iter()
        .find(|&(_, v)| v > 0.0)
    }

    /// The first setting that is on and needs the image (`refine.edge_px`,
    /// `refine.edge_extend_px`), with its value.
    pub fn needs_image(&self) -> Option<(&'static str, f32)> {
        let r = &self.refine;
        [("refine.edge_px", r.edge_px), ("refine.edge_extend_px", r.edge_extend_px)].into_iter().find(|&(_, v)| v > 0.0)
    }

    /// Checks every field's range.
    pub fn validate(&self) -> Result<()> {
        if self.nms_kernel == 0 || self.nms_kernel.is_multiple_of(2) {
            return Err(Error::InvalidValue(format!("nms_kernel must be odd and >= 1, got {}", self.nms_kernel)));
        }
        let non_negative = |name: &str, v: f32| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(Error::InvalidValue(format!("{name} must be finite and >= 0, got {v}")))
            }
        };
        non_negative("alpha", self.alpha)?;
        if self.threshold.is_nan() {
            return Err(Error::InvalidValue("threshold is NaN".into()));
        }
        non_negative("min_length", self.min_length)?;
        non_negative("length_scale", self.length_scale)?;
        non_negative("dedupe", self.dedupe)?;
        let r = &self.refine;
        non_negative("refine.align_px", r.align_px)?;
        non_negative("refine.snap_px", r.snap_px)?;
        non_negative("refine.extend_min_line", r.extend_min_line)?;
        non_negative("refine.trim_min_line", r.trim_min_line)?;
        non_negative("refine.merge_px", r.merge_px)?;
        non_negative("refine.edge_px", r.edge_px)?;
        non_negative("refine.edge_extend_px", r.edge_extend_px)?;
        if !(0.0..=1.0).contains(&r.merge_weight) {
            return Err(Error::InvalidValue(format!("refine.merge_weight must be in [0, 1], got {}", r.merge_weight)));
        }
        if !self.scale.iter().all(|s| s.is_finite() && *s > 0.0) {
            return Err(Error::InvalidValue(format!("scale must be finite and > 0, got {:?}", self.scale)));
        }
        Ok(())
    }
}

fn number_or_pair<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<[f32; 2], D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged, expecting = "a number or a pair of numbers")]
    enum Scale {
        One(f32),
        Two([f32; 2]),
    }
    Ok(match Scale::deserialize(d)? {
        Scale::One(s) => [s, s],
        Scale::Two(p) => p,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_out_of_range_setting_is_an_error_naming_it() {
        let base = DecodeConfig::tplsd();
        let bad = [
            ("nms_kernel", DecodeConfig { nms_kernel: 4, ..base.clone() }),
            ("nms_kernel", DecodeConfig { nms_kernel: 0, ..base.clone() }),
            ("alpha", DecodeConfig { alpha: -1.0, ..base.clone() }),
            ("threshold", DecodeConfig { threshold: f32::NAN, ..base.clone() }),
            ("min_length", DecodeConfig { min_length: f32::INFINITY, ..base.clone() }),
            ("length_scale", DecodeConfig { length_scale: -1.0, ..base.clone() }),
            ("length_scale", DecodeConfig { length_scale: f32::NAN, ..base.clone() }),
            ("dedupe", DecodeConfig { dedupe: -0.5, ..base.clone() }),
            ("refine.align_px", DecodeConfig { refine: Refine { align_px: -1.0, ..Refine::OFF }, ..base.clone() }),
            ("refine.snap_px", DecodeConfig { refine: Refine { snap_px: f32::NAN, ..Refine::OFF }, ..base.clone() }),
            (
                "refine.extend_min_line",
                DecodeConfig { refine: Refine { extend_min_line: -1.0, ..Refine::OFF }, ..base.clone() },
            ),
            (
                "refine.trim_min_line",
                DecodeConfig { refine: Refine { trim_min_line: -1.0, ..Refine::OFF }, ..base.clone() },
            ),
            (
                "refine.merge_px",
                DecodeConfig { refine: Refine { merge_px: f32::NEG_INFINITY, ..Refine::OFF }, ..base.clone() },
            ),
            ("refine.edge_px", DecodeConfig { refine: Refine { edge_px: -0.5, ..Refine::OFF }, ..base.clone() }),
            (
                "refine.edge_extend_px",
                DecodeConfig { refine: Refine { edge_extend_px: f32::NAN, ..Refine::OFF }, ..base.clone() },
            ),
            (
                "refine.merge_weight",
                DecodeConfig { refine: Refine { merge_weight: 1.5, ..Refine::OFF }, ..base.clone() },
            ),
            ("scale", DecodeConfig { scale: [1.0, 0.0], ..base.clone() }),
        ];
        for (name, cfg) in bad {
            let e = cfg.validate().unwrap_err();
            assert!(matches!(e, Error::InvalidValue(_)) && e.to_string().contains(name), "{name}: {e}");
        }
        base.validate().unwrap();
        DecodeConfig::mlsd().validate().unwrap();
        assert_eq!(DecodeConfig::preset("mlsd").unwrap(), DecodeConfig::mlsd());
        assert!(DecodeConfig::preset("nope").unwrap_err().to_string().contains("nope"));
        assert_eq!(DecodeConfig::mlsd().needs_line_map(), None);
        let extend = DecodeConfig { refine: Refine { extend_min_line: 0.5, ..Refine::OFF }, ..base.clone() };
        assert_eq!(extend.needs_line_map(), Some(("refine.extend_min_line", 0.5)));
        let align = DecodeConfig { refine: Refine { align_px: 1.5, ..Refine::OFF }, ..base };
        assert_eq!(align.needs_line_map(), Some(("refine.align_px", 1.5)));
    }

    #[test]
    fn deserialises_from_its_fields_with_scale_as_one_number_or_two() {
        let c: DecodeConfig = serde_json::from_str(r#"{"threshold": 0.5, "scale": 2}"#).unwrap();
        assert_eq!((c.threshold, c.scale, c.nms_kernel), (0.5, [2.0, 2.0], 5));
        let c: DecodeConfig = serde_json::from_str(r#"{"scale": [1.5, 3]}"#).unwrap();
        assert_eq!(c.scale, [1.5, 3.0]);
        let back: DecodeConfig = serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
        assert_eq!(back, c);
        let e = serde_json::from_str::<DecodeConfig>(r#"{"scale": "x"}"#).unwrap_err().to_string();
        assert!(e.contains("a number or a pair of numbers"), "{e}");
        let e = serde_json::from_str::<DecodeConfig>(r#"{"treshold": 0.5}"#).unwrap_err().to_string();
        assert!(e.contains("unknown field `treshold`"), "{e}");
    }

    #[test]
    fn refinements_deserialise_as_a_group_whose_missing_fields_are_off() {
        let c: DecodeConfig = serde_json::from_str(r#"{"refine": {"merge_px": 1.5}}"#).unwrap();
        assert_eq!(c.refine, Refine { merge_px: 1.5, ..Refine::OFF });
        assert_eq!(c, DecodeConfig { refine: Refine { merge_px: 1.5, ..Refine::OFF }, ..DecodeConfig::tplsd() });
        // in the order they run
        let json = serde_json::to_string(&Refine::OFF).unwrap();
        assert_eq!(
            json,
            r#"{"align_px":0.0,"snap_px":0.0,"extend_min_line":0.0,"trim_min_line":0.0,"merge_px":0.0,"merge_weight":0.2,"edge_px":0.0,"edge_extend_px":0.0}"#
        );
        // the names before the group are not read as it
        let e = serde_json::from_str::<DecodeConfig>(r#"{"snap": 1.0}"#).unwrap_err().to_string();
        assert!(e.contains("unknown field `snap`") && e.contains("refine"), "{e}");
        let e = serde_json::from_str::<DecodeConfig>(r#"{"refine": {"merge": 1.0}}"#).unwrap_err().to_string();
        assert!(e.contains("unknown field `merge`") && e.contains("merge_px"), "{e}");
    }
}
