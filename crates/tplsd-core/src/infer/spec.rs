//! What a model needs around it: input size, layout, colour order, normalisation, output names and
//! decoder defaults.

use std::path::Path;

use serde::{Deserialize, Deserializer, Serialize};

use crate::decode::DecodeConfig;
use crate::{Error, Result};

/// The ONNX metadata key under which `tplsd export` stores a model's spec as JSON.
pub const METADATA_KEY: &str = "tplsd_spec";

/// Axis order of the input tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Layout {
    /// `[1, C, H, W]`.
    Nchw,
    /// `[1, H, W, C]`.
    Nhwc,
}

/// Channels of the input tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Color {
    /// Red, green, blue.
    Rgb,
    /// Blue, green, red (OpenCV order; TP-LSD's).
    Bgr,
    /// Red, green, blue and a fourth channel of ones (M-LSD's).
    RgbOnes,
}

/// Pixel normalisation, applied after resizing.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Normalize {
    /// Values stay in 0..255 (M-LSD).
    None,
    /// Values divided by 255.
    Unit,
    /// TP-LSD's lighting normalisation of the HSV value channel,
    /// `V' = clip(V - blur(V) + 127.5, 0, 255)`, then division by 255.
    TplsdLighting,
    /// `(v / 255 - mean) / std` per channel, in the tensor's channel order.
    MeanStd {
        /// Per-channel mean.
        mean: [f32; 3],
        /// Per-channel standard deviation.
        std: [f32; 3],
    },
}

/// Resampling used to bring the image to the input size (aspect ratio is not kept).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Resize {
    /// Bilinear with pixel-centre alignment (OpenCV's `INTER_LINEAR`; bit-exact for 8-bit images).
    Bilinear,
    /// OpenCV's `INTER_AREA`: pixel-area averaging when both axes shrink, else its linear path
    /// (bit-exact for 8-bit images).
    Area,
}

/// Everything a detector needs to know about a model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSpec {
    /// Model family or name, for messages and reports.
    pub family: String,
    /// Input name; `None` takes the model's first input.
    #[serde(default)]
    pub input_name: Option<String>,
    /// Input `[height, width]`; `None` reads it from the model's (static) input shape.
    #[serde(default)]
    pub input_size: Option<[usize; 2]>,
    /// Input axis order.
    pub layout: Layout,
    /// Input channels.
    pub color: Color,
    /// Pixel normalisation.
    pub normalize: Normalize,
    /// Resampling to the input size.
    pub resize: Resize,
    /// Output holding the root-point (center) map.
    pub root_output: String,
    /// Output holding the 4-channel displacement map.
    pub disp_output: String,
    /// Output holding the line segmentation map, if the model has one.
    #[serde(default)]
    pub line_output: Option<String>,
    /// Decoder defaults; `scale` is ignored (the detector sets it from the image and map sizes).
    /// Files written before the refinements were grouped (`snap`, `extend`, `trim`, `merge` and
    /// `merge_weight` beside the other settings) are read into [`crate::Refine`].
    #[serde(default, deserialize_with = "decode_with_old_names")]
    pub decode: DecodeConfig,
}

impl ModelSpec {
    /// Checks decoder settings for this model: their ranges, and that what they need exists
    /// (`refine.align_px`, `refine.snap_px`, `refine.extend_min_line` and `refine.trim_min_line` need
    /// a line output).
    pub fn check_decode(&self, cfg: &DecodeConfig) -> Result<()> {
        cfg.validate()?;
        match (&self.line_output, cfg.needs_line_map()) {
            (None, Some((name, v))) => Err(Error::InvalidValue(format!(
                "{name} = {v} needs a line map, and this model's spec names no line output"
            ))),
            _ => Ok(()),
        }
    }

    /// TP-LSD as published: BGR, NCHW, lighting normalisation, bilinear resize, outputs
    /// `root`, `disp`, `line` (the names `tplsd export` writes), TP-LSD decoding.
    pub fn tplsd() -> Self {
        ModelSpec {
            family: "tplsd".into(),
            input_name: None,
            input_size: None,
            layout: Layout::Nchw,
            color: Color::Bgr,
            normalize: Normalize::TplsdLighting,
            resize: Resize::Bilinear,
            root_output: "root".into(),
            disp_output: "disp".into(),
            line_output: Some("line".into()),
            decode: DecodeConfig::tplsd(),
        }
    }

    /// M-LSD's `*_maps.onnx`: RGB plus ones, 0..255, NHWC, area resize, outputs `scores` and
    /// `offsets`, M-LSD's own decoding.
    pub fn mlsd() -> Self {
        ModelSpec {
            family: "mlsd".into(),
            layout: Layout::Nhwc,
            color: Color::RgbOnes,
            normalize: Normalize::None,
            resize: Resize::Area,
            root_output: "scores".into(),
            disp_output: "offsets".into(),
            line_output: None,
            decode: DecodeConfig::mlsd(),
            ..Self::tplsd()
        }
    }

    /// tplsd's `mobile` networks (on M-LSD tiny's MobileNetV2 encoder): RGB, NCHW, `x / 127.5 - 1`,
    /// OpenCV area resize as M-LSD, outputs `root`, `disp`, `line`, TP-LSD decoding.
    pub fn mobile() -> Self {
        ModelSpec {
            family: "mobile".into(),
            color: Color::Rgb,
            normalize: Normalize::MeanStd { mean: [0.5; 3], std: [0.5; 3] },
            resize: Resize::Area,
            ..Self::tplsd()
        }
    }

    /// A built-in preset by name (`"tplsd"`, `"mlsd"`, `"mobile"`).
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "tplsd" => Ok(Self::tplsd()),
            "mlsd" => Ok(Self::mlsd()),
            "mobile" => Ok(Self::mobile()),
            other => Err(Error::InvalidValue(format!(
                "unknown model spec preset {other:?}; expected \"tplsd\", \"mlsd\", \"mobile\" or a JSON file"
            ))),
        }
    }

    /// Parses a spec from JSON text; `origin` names the source in errors.
    pub fn from_json(text: &str, origin: &Path) -> Result<Self> {
        let spec: ModelSpec =
            serde_json::from_str(text).map_err(|e| Error::format(origin, format!("invalid model spec: {e}")))?;
        spec.validate().map_err(|e| Error::format(origin, e.to_string()))?;
        Ok(spec)
    }

    /// Checks the spec's own values: its decoder settings ([`Self::check_decode`]), a non-zero
    /// input size, a finite threshold (a number beyond f32's range parses to infinity, which
    /// [`Self::to_json`] would write as `null`: found by fuzzing) and a finite normalisation with
    /// `std > 0` (a zero would divide the input by zero). [`Self::from_json`] and
    /// [`DetectorBuilder::build`](super::DetectorBuilder::build) call it, so a spec built in code is
    /// held to what a file is.
    pub fn validate(&self) -> Result<()> {
        self.check_decode(&self.decode)?;
        if let Some(size) = self.input_size
            && size.contains(&0)
        {
            return Err(Error::InvalidValue(format!("input_size = {size:?}: expected sizes > 0")));
        }
        if !self.decode.threshold.is_finite() {
            return Err(Error::InvalidValue(format!(
                "decode.threshold = {}: expected a finite number",
                self.decode.threshold
            )));
        }
        if let Normalize::MeanStd { mean, std } = self.normalize
            && !(mean.iter().all(|v| v.is_finite()) && std.iter().all(|v| v.is_finite() && *v > 0.0))
        {
            return Err(Error::InvalidValue(format!(
                "normalize: mean {mean:?} and std {std:?}: expected finite numbers, std > 0"
            )));
        }
        Ok(())
    }

    /// A preset name, or else a path to a JSON file.
    pub fn from_name_or_file(s: &str) -> Result<Self> {
        if let Ok(spec) = Self::preset(s) {
            return Ok(spec);
        }
        let path = Path::new(s);
        if !path.exists() {
            return Err(Error::InvalidValue(format!(
                "{s:?} is neither a spec preset (\"tplsd\", \"mlsd\", \"mobile\") nor an existing JSON file"
            )));
        }
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Self::from_json(&text, path)
    }

    /// The spec as JSON (what `tplsd export` stores under [`METADATA_KEY`]).
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a spec always serialises")
    }

    /// Number of input channels.
    pub fn channels(&self) -> usize {
        if self.color == Color::RgbOnes { 4 } else { 3 }
    }
}

/// The refinements' names before they were grouped, and their names in [`crate::Refine`].
const OLD_REFINE_NAMES: [(&str, &str); 5] = [
    ("snap", "snap_px"),
    ("extend", "extend_min_line"),
    ("trim", "trim_min_line"),
    ("merge", "merge_px"),
    ("merge_weight", "merge_weight"),
];

/// A spec's `decode`, in either layout: models exported by earlier versions keep working.
fn decode_with_old_names<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<DecodeConfig, D::Error> {
    use serde::de::Error as _;
    let mut value = serde_json::Value::deserialize(d)?;
    if let Some(top) = value.as_object_mut() {
        for (old, new) in OLD_REFINE_NAMES {
            if let Some(v) = top.remove(old) {
                let refine = top.entry("refine").or_insert_with(|| serde_json::json!({}));
                let Some(refine) = refine.as_object_mut() else { break }; // serde reports the type
                if refine.insert(new.to_string(), v).is_some() {
                    return Err(D::Error::custom(format!("decode.{old} and decode.refine.{new} are the same setting")));
                }
            }
        }
    }
    DecodeConfig::deserialize(value).map_err(D::Error::custom)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Refine;

    #[test]
    fn json_round_trip_and_errors() {
        for spec in [ModelSpec::tplsd(), ModelSpec::mlsd(), ModelSpec::mobile()] {
            assert_eq!(ModelSpec::from_json(&spec.to_json(), Path::new("x.json")).unwrap(), spec);
        }
        let e = ModelSpec::from_json("{\"family\": 3}", Path::new("bad.json")).unwrap_err();
        assert!(e.to_string().starts_with("bad.json: invalid model spec"), "{e}");
        assert!(ModelSpec::from_name_or_file("no-such-spec").is_err());
    }

    #[test]
    fn numbers_a_json_spec_cannot_hold_are_refused() {
        // Found by fuzz/fuzz_targets/spec.rs: a threshold of 4e113 parsed to f32 infinity, which
        // to_json wrote as null, so the spec did not re-parse.
        let json = ModelSpec::mobile().to_json();
        let thr = format!("\"threshold\":{}", ModelSpec::mobile().decode.threshold);
        assert!(json.contains(&thr), "{json}");
        let huge = json.replace(&thr, "\"threshold\":4e113");
        let e = ModelSpec::from_json(&huge, Path::new("huge.json")).unwrap_err().to_string();
        assert!(e.starts_with("huge.json: ") && e.contains("decode.threshold = inf"), "{e}");
        let zero_std = json.replace("\"std\":[0.5,0.5,0.5]", "\"std\":[0.5,0.0,0.5]");
        assert_ne!(zero_std, json);
        let e = ModelSpec::from_json(&zero_std, Path::new("std.json")).unwrap_err().to_string();
        assert!(e.contains("std > 0"), "{e}");
    }

    #[test]
    fn a_spec_built_in_code_is_checked_as_a_file_is() {
        for spec in [ModelSpec::tplsd(), ModelSpec::mlsd(), ModelSpec::mobile()] {
            spec.validate().unwrap();
        }
        let base = ModelSpec::mobile();
        let bad = [
            ("input_size", ModelSpec { input_size: Some([0, 352]), ..base.clone() }),
            (
                "decode.threshold",
                ModelSpec { decode: DecodeConfig { threshold: f32::INFINITY, ..base.decode.clone() }, ..base.clone() },
            ),
            (
                "normalize",
                ModelSpec { normalize: Normalize::MeanStd { mean: [f32::NAN; 3], std: [0.5; 3] }, ..base.clone() },
            ),
            ("nms_kernel", ModelSpec { decode: DecodeConfig { nms_kernel: 2, ..base.decode.clone() }, ..base.clone() }),
            (
                "needs a line map",
                ModelSpec {
                    line_output: None,
                    decode: DecodeConfig { refine: Refine { align_px: 1.5, ..Refine::OFF }, ..base.decode.clone() },
                    ..base.clone()
                },
            ),
        ];
        for (name, spec) in bad {
            let e = spec.validate().unwrap_err().to_string();
            assert!(e.contains(name), "{name}: {e}");
            let e = ModelSpec::from_json(&spec.to_json(), Path::new("s.json")).unwrap_err().to_string();
            assert!(e.starts_with("s.json: "), "{name}: {e}");
        }
    }

    #[test]
    fn a_spec_with_the_refinements_old_names_reads_into_the_group() {
        // `decode` as tplsd export wrote it before the refinements were grouped
        let old = r#"{"family": "old", "layout": "nchw", "color": "rgb", "normalize": "none", "resize": "area",
            "root_output": "root", "disp_output": "disp", "line_output": "line",
            "decode": {"threshold": 0.7738820314407349, "snap": 1.0, "extend": 0.5, "trim": 0.25, "merge": 1.5,
                       "merge_weight": 0.3, "scale": [1.0, 1.0]}}"#;
        let spec = ModelSpec::from_json(old, Path::new("old.json")).unwrap();
        let refine = Refine {
            align_px: 0.0,
            snap_px: 1.0,
            extend_min_line: 0.5,
            trim_min_line: 0.25,
            merge_px: 1.5,
            merge_weight: 0.3,
            edge_px: 0.0,
            edge_extend_px: 0.0,
        };
        assert_eq!(spec.decode, DecodeConfig { threshold: 0.773_882_03, refine, ..DecodeConfig::tplsd() });
        // written back in the new layout, and read again
        assert!(spec.to_json().contains(r#""refine":{"align_px":0.0,"snap_px":1.0"#), "{}", spec.to_json());
        assert_eq!(ModelSpec::from_json(&spec.to_json(), Path::new("new.json")).unwrap(), spec);
        let both = old.replace(r#""merge": 1.5,"#, r#""merge": 1.5, "refine": {"merge_px": 2},"#);
        let e = ModelSpec::from_json(&both, Path::new("both.json")).unwrap_err().to_string();
        assert!(e.contains("decode.merge and decode.refine.merge_px are the same setting"), "{e}");
        let e = ModelSpec::from_json(&old.replace("\"snap\"", "\"snapp\""), Path::new("typo.json")).unwrap_err();
        assert!(e.to_string().contains("unknown field `snapp`"), "{e}");
    }
}
