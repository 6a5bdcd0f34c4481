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
    /// Map-to-image scale `[sx, sy]`: image coordinate = map coordinate * scale. Deserialises
    /// from a pair or from one number for both axes.
    #[serde(deserialize_with = "number_or_pair")]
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
        non_negative("dedupe", self.dedupe)?;
        non_negative("snap", self.snap)?;
        non_negative("extend", self.extend)?;
        non_negative("trim", self.trim)?;
        non_negative("merge", self.merge)?;
        if !(0.0..=1.0).contains(&self.merge_weight) {
            return Err(Error::InvalidValue(format!("merge_weight must be in [0, 1], got {}", self.merge_weight)));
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
            ("dedupe", DecodeConfig { dedupe: -0.5, ..base.clone() }),
            ("snap", DecodeConfig { snap: f32::NAN, ..base.clone() }),
            ("extend", DecodeConfig { extend: -1.0, ..base.clone() }),
            ("trim", DecodeConfig { trim: -1.0, ..base.clone() }),
            ("merge", DecodeConfig { merge: f32::NEG_INFINITY, ..base.clone() }),
            ("merge_weight", DecodeConfig { merge_weight: 1.5, ..base.clone() }),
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
        assert_eq!(DecodeConfig { extend: 0.5, ..base }.needs_line_map(), Some(("extend", 0.5)));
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
}
