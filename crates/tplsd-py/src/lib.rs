//! `tplsd._core`: thin PyO3 bindings of tplsd-core. Each function checks and converts its
//! arguments, runs the core with the GIL released (`py.detach`), maps errors in [`to_py`] and
//! wraps the result as numpy arrays. The Python API lives in `python/tplsd`.

use image::DynamicImage;
use ndarray::{Array1, Array2, ArrayViewD};
use numpy::{
    IntoPyArray, PyArray1, PyArray2, PyArrayDyn, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2,
    PyReadonlyArrayDyn, PyUntypedArray, PyUntypedArrayMethods,
};
use pyo3::create_exception;
use pyo3::exceptions::PyException;
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyDictMethods};
use tplsd_core::infer::{self, Detector as CoreDetector, ModelSpec};
use tplsd_core::metrics::{EvalConfig, Evaluator as CoreEvaluator, Sample};
use tplsd_core::{DecodeConfig, Error, Maps, Segment};

create_exception!(tplsd._core, TplsdError, PyException, "Base class of every tplsd error.");
create_exception!(tplsd._core, ShapeError, TplsdError, "An array has a shape the operation cannot use.");
create_exception!(tplsd._core, InvalidValueError, TplsdError, "An argument or configuration value is out of range.");
create_exception!(tplsd._core, NonFiniteError, TplsdError, "A map or coordinate holds NaN or infinity.");
create_exception!(tplsd._core, TplsdIOError, TplsdError, "A file could not be read or written.");
create_exception!(tplsd._core, ImageError, TplsdError, "An image could not be decoded.");
create_exception!(tplsd._core, FormatError, TplsdError, "A JSON, spec or data file is malformed.");
create_exception!(tplsd._core, RuntimeLoadError, TplsdError, "ONNX Runtime could not be found, loaded or run.");
create_exception!(tplsd._core, ModelError, TplsdError, "A model does not match its spec.");

/// The one place where core errors become Python exceptions.
fn to_py(e: Error) -> PyErr {
    let msg = e.to_string();
    match e {
        Error::Shape(_) => ShapeError::new_err(msg),
        Error::InvalidValue(_) => InvalidValueError::new_err(msg),
        Error::NonFinite(_) => NonFiniteError::new_err(msg),
        Error::Io { .. } => TplsdIOError::new_err(msg),
        Error::Image { .. } => ImageError::new_err(msg),
        Error::Format { .. } => FormatError::new_err(msg),
        Error::Runtime(_) => RuntimeLoadError::new_err(msg),
        Error::Model(_) => ModelError::new_err(msg),
        _ => TplsdError::new_err(msg),
    }
}

/// Decoder settings from a preset name and a dict of overrides. The dict is read by serde into
/// `DecodeConfig`, whose fields are the one schema of the options; `None` values are skipped.
fn decode_config(
    base: DecodeConfig,
    preset: Option<&str>,
    overrides: Option<&Bound<'_, PyDict>>,
) -> PyResult<DecodeConfig> {
    let mut c = match preset {
        Some(p) => DecodeConfig::preset(p).map_err(to_py)?,
        None => base,
    };
    if let Some(d) = overrides.filter(|d| !d.is_empty()) {
        let current = pythonize::pythonize(d.py(), &c)?.cast_into::<PyDict>()?;
        // serde reads any value as a bool by its truth; an option that is a bool takes only one
        // (or numpy's).
        let is_bool = |v: &Bound<'_, PyAny>| {
            v.is_instance_of::<PyBool>() || v.get_type().name().is_ok_and(|n| n == "bool_" || n == "bool")
        };
        for (k, v) in d.iter() {
            if current.get_item(&k)?.is_some_and(|now| now.is_instance_of::<PyBool>()) && !is_bool(&v) && !v.is_none() {
                return Err(InvalidValueError::new_err(format!(
                    "decoder option {}: expected True or False (got {})",
                    k.repr()?,
                    v.repr()?
                )));
            }
        }
        let with = |key: Option<&Bound<'_, PyAny>>| -> PyResult<Result<DecodeConfig, String>> {
            let merged = current.copy()?;
            for (k, v) in d.iter().filter(|(k, v)| !v.is_none() && key.is_none_or(|key| key.eq(k).unwrap_or(false))) {
                // numpy arrays (a scale, say) as the lists serde reads
                let v = if v.is_instance_of::<PyUntypedArray>() { v.call_method0("tolist")? } else { v };
                merged.set_item(k, v)?;
            }
            Ok(pythonize::depythonize::<DecodeConfig>(merged.as_any()).map_err(|e| e.to_string()))
        };
        c = match with(None)? {
            Ok(c) => c,
            // Name the option at fault: the first that fails on its own.
            Err(e) => {
                for (k, v) in d.iter() {
                    if let Err(e) = with(Some(&k))? {
                        return Err(InvalidValueError::new_err(format!(
                            "decoder option {}: {e} (got {})",
                            k.repr()?,
                            v.repr()?
                        )));
                    }
                }
                return Err(InvalidValueError::new_err(format!("decoder options: {e}")));
            }
        };
    }
    c.validate().map_err(to_py)?;
    Ok(c)
}

fn segments_to_numpy<'py>(py: Python<'py>, segs: &[Segment]) -> (Bound<'py, PyArray2<f32>>, Bound<'py, PyArray1<f32>>) {
    let flat: Vec<f32> = segs.iter().flat_map(|s| s.to_array()).collect();
    let lines = Array2::from_shape_vec((segs.len(), 4), flat).expect("4 values per segment");
    let scores = Array1::from_iter(segs.iter().map(|s| s.score));
    (lines.into_pyarray(py), scores.into_pyarray(py))
}

fn maps<'a>(
    root: &'a ArrayViewD<'a, f32>,
    disp: &'a ArrayViewD<'a, f32>,
    line: Option<&'a ArrayViewD<'a, f32>>,
) -> PyResult<Maps<'a>> {
    Maps::from_dyn(root.view(), disp.view(), line.map(|l| l.view())).map_err(to_py)
}

type Lines<'py> = (Bound<'py, PyArray2<f32>>, Bound<'py, PyArray1<f32>>);
type Points<'py> = (Bound<'py, PyArray2<i64>>, Bound<'py, PyArray1<f32>>);
type LinesAndSize<'py> = (Bound<'py, PyArray2<f32>>, Bound<'py, PyArray1<f32>>, (u32, u32));

/// decode(root, disp, line=None, preset=None, options=None) -> (lines (N, 4), scores (N,))
#[pyfunction]
#[pyo3(signature = (root, disp, line=None, preset=None, options=None))]
fn decode<'py>(
    py: Python<'py>,
    root: PyReadonlyArrayDyn<'py, f32>,
    disp: PyReadonlyArrayDyn<'py, f32>,
    line: Option<PyReadonlyArrayDyn<'py, f32>>,
    preset: Option<&str>,
    options: Option<&Bound<'py, PyDict>>,
) -> PyResult<Lines<'py>> {
    let cfg = decode_config(DecodeConfig::tplsd(), preset, options)?;
    let (r, d, l) = (root.as_array(), disp.as_array(), line.as_ref().map(|l| l.as_array()));
    let m = maps(&r, &d, l.as_ref())?;
    let segs = py.detach(|| tplsd_core::decode(&m, &cfg)).map_err(to_py)?;
    Ok(segments_to_numpy(py, &segs))
}

/// decode_batch(roots, disps, lines=None, preset=None, options=None) -> list of (lines, scores).
/// The first axis of every array is the image; images are decoded in parallel.
#[pyfunction]
#[pyo3(signature = (roots, disps, lines=None, preset=None, options=None))]
fn decode_batch<'py>(
    py: Python<'py>,
    roots: PyReadonlyArrayDyn<'py, f32>,
    disps: PyReadonlyArrayDyn<'py, f32>,
    lines: Option<PyReadonlyArrayDyn<'py, f32>>,
    preset: Option<&str>,
    options: Option<&Bound<'py, PyDict>>,
) -> PyResult<Vec<Lines<'py>>> {
    let cfg = decode_config(DecodeConfig::tplsd(), preset, options)?;
    let n = roots.shape().first().copied().unwrap_or(0);
    if disps.shape().first() != Some(&n) || lines.as_ref().is_some_and(|l| l.shape().first() != Some(&n)) {
        return Err(ShapeError::new_err(format!(
            "batch sizes differ: roots {:?}, disps {:?}, lines {:?}",
            roots.shape(),
            disps.shape(),
            lines.as_ref().map(|l| l.shape().to_vec())
        )));
    }
    let (r, d, l) = (roots.as_array(), disps.as_array(), lines.as_ref().map(|l| l.as_array()));
    let per_image: Vec<Maps> = (0..n)
        .map(|i| {
            let ax = ndarray::Axis(0);
            Maps::from_dyn(r.index_axis(ax, i), d.index_axis(ax, i), l.as_ref().map(|l| l.index_axis(ax, i)))
                .map_err(to_py)
        })
        .collect::<PyResult<_>>()?;
    let out = py.detach(|| tplsd_core::decode_batch(&per_image, &cfg)).map_err(to_py)?;
    Ok(out.iter().map(|s| segments_to_numpy(py, s)).collect())
}

/// peaks(root, disp, line=None, preset=None, options=None) -> (rows_cols (N, 2) int64, scores (N,))
#[pyfunction]
#[pyo3(signature = (root, disp, line=None, preset=None, options=None))]
fn peaks<'py>(
    py: Python<'py>,
    root: PyReadonlyArrayDyn<'py, f32>,
    disp: PyReadonlyArrayDyn<'py, f32>,
    line: Option<PyReadonlyArrayDyn<'py, f32>>,
    preset: Option<&str>,
    options: Option<&Bound<'py, PyDict>>,
) -> PyResult<Points<'py>> {
    let cfg = decode_config(DecodeConfig::tplsd(), preset, options)?;
    let (r, d, l) = (root.as_array(), disp.as_array(), line.as_ref().map(|l| l.as_array()));
    let m = maps(&r, &d, l.as_ref())?;
    let p = py.detach(|| tplsd_core::peaks(&m, &cfg)).map_err(to_py)?;
    let rc = Array2::from_shape_fn((p.len(), 2), |(i, k)| if k == 0 { p[i].row as i64 } else { p[i].col as i64 });
    let scores = Array1::from_iter(p.iter().map(|q| q.score));
    Ok((rc.into_pyarray(py), scores.into_pyarray(py)))
}

/// decoder_options(preset="tplsd") -> dict: a preset's decoder settings, the fields of the Rust
/// `DecodeConfig` (the schema of every decoder option).
#[pyfunction]
#[pyo3(signature = (preset="tplsd"))]
fn decoder_options<'py>(py: Python<'py>, preset: &str) -> PyResult<Bound<'py, PyAny>> {
    Ok(pythonize::pythonize(py, &DecodeConfig::preset(preset).map_err(to_py)?)?)
}

/// init_runtime(path=None) -> str: loads ONNX Runtime (once per process), returns the library path.
#[pyfunction]
#[pyo3(signature = (path=None))]
fn init_runtime(py: Python<'_>, path: Option<std::path::PathBuf>) -> PyResult<String> {
    let p = py.detach(|| infer::init_runtime(path.as_deref()).map(|p| p.display().to_string()));
    p.map_err(to_py)
}

/// spec_json(name_or_file) -> str: a model spec preset or JSON file, validated, as JSON.
#[pyfunction]
fn spec_json(name_or_file: &str) -> PyResult<String> {
    ModelSpec::from_name_or_file(name_or_file).map(|s| s.to_json()).map_err(to_py)
}

/// An image array (H, W) or (H, W, C), C in 1..=4, uint8, uint16 or float32 (0..1), as an image.
fn array_to_image(obj: &Bound<'_, PyAny>) -> PyResult<DynamicImage> {
    fn dims(shape: &[usize]) -> PyResult<(u32, u32, usize)> {
        let c = match shape.len() {
            2 => 1,
            3 if (1..=4).contains(&shape[2]) => shape[2],
            _ => {
                return Err(ShapeError::new_err(format!(
                    "image array has shape {shape:?}; expected (H, W) or (H, W, C) with C in 1..4"
                )));
            }
        };
        let (h, w) = (u32::try_from(shape[0]), u32::try_from(shape[1]));
        match (h, w) {
            (Ok(h), Ok(w)) if h > 0 && w > 0 => Ok((w, h, c)),
            _ => Err(ShapeError::new_err(format!("image array has shape {shape:?}; it needs at least one pixel"))),
        }
    }
    macro_rules! convert {
        ($t:ty, $luma:ident, $la:ident, $rgb:ident, $rgba:ident) => {
            if let Ok(a) = obj.cast::<PyArrayDyn<$t>>() {
                let ro = a.readonly();
                let v = ro.as_array();
                let (w, h, c) = dims(v.shape())?;
                let data: Vec<$t> = v.iter().copied().collect();
                let bad = || ShapeError::new_err("image buffer size");
                return Ok(match c {
                    1 => DynamicImage::$luma(image::ImageBuffer::from_raw(w, h, data).ok_or_else(bad)?),
                    2 => DynamicImage::$la(image::ImageBuffer::from_raw(w, h, data).ok_or_else(bad)?),
                    3 => DynamicImage::$rgb(image::ImageBuffer::from_raw(w, h, data).ok_or_else(bad)?),
                    _ => DynamicImage::$rgba(image::ImageBuffer::from_raw(w, h, data).ok_or_else(bad)?),
                });
            }
        };
    }
    convert!(u8, ImageLuma8, ImageLumaA8, ImageRgb8, ImageRgba8);
    convert!(u16, ImageLuma16, ImageLumaA16, ImageRgb16, ImageRgba16);
    if let Ok(a) = obj.cast::<PyArrayDyn<f32>>() {
        let ro = a.readonly();
        let v = ro.as_array();
        let (w, h, c) = dims(v.shape())?;
        // Float images hold 0..1; a NaN or a value outside is refused, not read as some other picture.
        if let Some(((y, x), bad)) = v.indexed_iter().find(|(_, p)| !p.is_finite()).map(|(i, p)| ((i[0], i[1]), *p)) {
            return Err(NonFiniteError::new_err(format!("image array holds {bad} at row {y}, column {x}")));
        }
        let (lo, hi) = v.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &p| (a.min(p), b.max(p)));
        if lo < 0.0 || hi > 1.0 {
            return Err(InvalidValueError::new_err(format!(
                "float image values must lie in 0..1, this one spans {lo}..{hi} (divide a 0..255 image by 255)"
            )));
        }
        // image has only RGB(A) float formats, so gray (+alpha) is widened.
        let flat: Vec<f32> = v.iter().copied().collect();
        let data: Vec<f32> = match c {
            1 => flat.iter().flat_map(|&g| [g, g, g]).collect(),
            2 => flat.chunks_exact(2).flat_map(|p| [p[0], p[0], p[0], p[1]]).collect(),
            _ => flat,
        };
        let bad = || ShapeError::new_err("image buffer size");
        return Ok(if c == 2 || c == 4 {
            DynamicImage::ImageRgba32F(image::ImageBuffer::from_raw(w, h, data).ok_or_else(bad)?)
        } else {
            DynamicImage::ImageRgb32F(image::ImageBuffer::from_raw(w, h, data).ok_or_else(bad)?)
        });
    }
    Err(InvalidValueError::new_err("image arrays must be uint8, uint16 or float32 numpy arrays"))
}

/// Detector(model_path=None, model_bytes=None, spec=None, provider="cpu", threads=0)
///
/// `spec` is a preset name or a JSON file; `None` reads the model's metadata.
#[pyclass(module = "tplsd._core", frozen)]
struct Detector {
    inner: CoreDetector,
}

impl Detector {
    /// The spec's decoder settings with `options` over them; `scale` is the detector's own.
    fn options(&self, options: Option<&Bound<'_, PyDict>>) -> PyResult<DecodeConfig> {
        if let Some(v) = options.and_then(|d| d.get_item("scale").ok().flatten()).filter(|v| !v.is_none()) {
            return Err(InvalidValueError::new_err(format!(
                "scale = {v}: a detector sets the scale itself, from the image and map sizes; it is not a detection option"
            )));
        }
        decode_config(self.inner.spec().decode.clone(), None, options)
    }
}

#[pymethods]
impl Detector {
    #[new]
    #[pyo3(signature = (model_path=None, model_bytes=None, spec=None, provider="cpu", threads=0))]
    fn new(
        py: Python<'_>,
        model_path: Option<std::path::PathBuf>,
        model_bytes: Option<Vec<u8>>,
        spec: Option<&str>,
        provider: &str,
        threads: i64,
    ) -> PyResult<Self> {
        let threads = usize::try_from(threads).map_err(|_| {
            InvalidValueError::new_err(format!("threads = {threads}: expected 0 (ONNX Runtime's choice) or more"))
        })?;
        let mut b = match (model_path, model_bytes) {
            (Some(p), None) => CoreDetector::builder(p),
            (None, Some(bytes)) => CoreDetector::builder_from_bytes(bytes),
            _ => {
                return Err(InvalidValueError::new_err("give exactly one of model_path and model_bytes"));
            }
        };
        if let Some(s) = spec {
            b = b.spec(ModelSpec::from_name_or_file(s).map_err(to_py)?);
        }
        b = b.provider(provider.parse().map_err(to_py)?).threads(threads);
        let inner = py.detach(|| b.build()).map_err(to_py)?;
        Ok(Detector { inner })
    }

    /// The model spec as JSON.
    #[getter]
    fn spec_json(&self) -> String {
        self.inner.spec().to_json()
    }

    /// Input (height, width).
    #[getter]
    fn input_size(&self) -> (usize, usize) {
        let [h, w] = self.inner.input_size();
        (h, w)
    }

    /// check_options(options): raises the error that detecting with these decoder options would.
    fn check_options(&self, options: &Bound<'_, PyDict>) -> PyResult<()> {
        let cfg = self.options(Some(options))?;
        self.inner.spec().check_decode(&cfg).map_err(to_py)
    }

    /// detect_path(path, options=None) -> (lines, scores, (width, height))
    #[pyo3(signature = (path, options=None))]
    fn detect_path<'py>(
        &self,
        py: Python<'py>,
        path: std::path::PathBuf,
        options: Option<&Bound<'py, PyDict>>,
    ) -> PyResult<LinesAndSize<'py>> {
        let cfg = self.options(options)?;
        let (segs, size) = py
            .detach(|| {
                let img = infer::open_image(&path)?;
                let size = (img.width(), img.height());
                self.inner.detect_with(&img, &cfg).map(|s| (s, size))
            })
            .map_err(to_py)?;
        let (l, s) = segments_to_numpy(py, &segs);
        Ok((l, s, size))
    }

    /// detect_array(image, options=None) -> (lines, scores)
    #[pyo3(signature = (image, options=None))]
    fn detect_array<'py>(
        &self,
        py: Python<'py>,
        image: &Bound<'py, PyAny>,
        options: Option<&Bound<'py, PyDict>>,
    ) -> PyResult<Lines<'py>> {
        let cfg = self.options(options)?;
        let img = array_to_image(image)?;
        let segs = py.detach(|| self.inner.detect_with(&img, &cfg)).map_err(to_py)?;
        Ok(segments_to_numpy(py, &segs))
    }

    /// preprocess_array(image) -> the model's input tensor for this image.
    fn preprocess_array<'py>(
        &self,
        py: Python<'py>,
        image: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, numpy::PyArray4<f32>>> {
        let img = array_to_image(image)?;
        Ok(py.detach(|| self.inner.preprocess(&img)).into_pyarray(py))
    }

    /// preprocess_path(path) -> the model's input tensor for the image file (decoded as detect_path does).
    fn preprocess_path<'py>(
        &self,
        py: Python<'py>,
        path: std::path::PathBuf,
    ) -> PyResult<Bound<'py, numpy::PyArray4<f32>>> {
        let t = py.detach(|| infer::open_image(&path).map(|img| self.inner.preprocess(&img))).map_err(to_py)?;
        Ok(t.into_pyarray(py))
    }

    /// run_path(path) -> dict of the model's raw outputs for the image file.
    fn run_path<'py>(&self, py: Python<'py>, path: std::path::PathBuf) -> PyResult<Bound<'py, PyDict>> {
        let outputs = py.detach(|| infer::open_image(&path).and_then(|img| self.inner.run(&img))).map_err(to_py)?;
        let d = PyDict::new(py);
        for (k, v) in outputs {
            d.set_item(k, v.into_pyarray(py))?;
        }
        Ok(d)
    }

    /// run_array(image) -> dict of the model's raw outputs (numpy arrays).
    fn run_array<'py>(&self, py: Python<'py>, image: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyDict>> {
        let img = array_to_image(image)?;
        let outputs = py.detach(|| self.inner.run(&img)).map_err(to_py)?;
        let d = PyDict::new(py);
        for (k, v) in outputs {
            d.set_item(k, v.into_pyarray(py))?;
        }
        Ok(d)
    }
}

/// One image for the evaluator: (filename, width, height, gt (N, 4), pred (M, 4), scores (M,)).
type Record<'py> =
    (String, f64, f64, PyReadonlyArray2<'py, f64>, PyReadonlyArray2<'py, f64>, PyReadonlyArray1<'py, f64>);

fn rows(a: &PyReadonlyArray2<'_, f64>, what: &str, name: &str) -> PyResult<Vec<[f64; 4]>> {
    let v = a.as_array();
    if v.ncols() != 4 && v.nrows() > 0 {
        return Err(ShapeError::new_err(format!("{name}: {what} lines have shape {:?}; expected (N, 4)", v.shape())));
    }
    Ok(v.rows().into_iter().map(|r| [r[0], r[1], r[2], r[3]]).collect())
}

/// Evaluator(config_json): accumulates images, then summarises sAP, LAP and FH/APH.
#[pyclass(module = "tplsd._core")]
struct Evaluator {
    inner: CoreEvaluator,
}

#[pymethods]
impl Evaluator {
    #[new]
    #[pyo3(signature = (config_json="{}"))]
    fn new(config_json: &str) -> PyResult<Self> {
        let cfg: EvalConfig = serde_json::from_str(config_json)
            .map_err(|e| InvalidValueError::new_err(format!("evaluator settings: {e}")))?;
        cfg.validate().map_err(to_py)?;
        Ok(Evaluator { inner: CoreEvaluator::new(cfg) })
    }

    /// update_batch(records): adds images, computed in parallel.
    fn update_batch(&mut self, py: Python<'_>, records: Vec<Record<'_>>) -> PyResult<()> {
        let mut owned = Vec::with_capacity(records.len());
        for (name, w, h, gt, pred, scores) in &records {
            let s = scores.as_array().to_vec();
            owned.push((name.clone(), *w, *h, rows(gt, "ground-truth", name)?, rows(pred, "predicted", name)?, s));
        }
        let samples: Vec<Sample> = owned
            .iter()
            .map(|(name, w, h, gt, pred, scores)| Sample { filename: name, width: *w, height: *h, gt, pred, scores })
            .collect();
        let inner = &mut self.inner;
        py.detach(|| inner.update_batch(&samples)).map_err(to_py)
    }

    /// summarize() -> str: the report as JSON.
    fn summarize(&self, py: Python<'_>) -> String {
        let inner = &self.inner;
        py.detach(|| serde_json::to_string(&inner.summarize()).expect("reports serialise"))
    }

    fn __len__(&self) -> usize {
        self.inner.len()
    }
}

/// rasterize(lines (N, 4) float64, width, height) -> (height, width) uint8: the FH drawing of segments.
#[pyfunction]
fn rasterize<'py>(
    py: Python<'py>,
    lines: PyReadonlyArray2<'py, f64>,
    width: usize,
    height: usize,
) -> PyResult<Bound<'py, PyArray2<u8>>> {
    if width == 0 || height == 0 {
        return Err(ShapeError::new_err(format!("image size {width}x{height} has no pixels")));
    }
    let l = rows(&lines, "", "rasterize")?;
    let mut map = Array2::<u8>::zeros((height, width));
    let flat = map.as_slice_mut().expect("new arrays are contiguous");
    tplsd_core::metrics::heatmap::rasterize(&l, width, height, |p, _| flat[p] = 1);
    Ok(map.into_pyarray(py))
}

/// match_pixels(pred (H, W), gt (H, W), max_dist=0.01) -> int: maximum one-to-one matching size.
#[pyfunction]
#[pyo3(signature = (pred, gt, max_dist=0.01))]
fn match_pixels(
    py: Python<'_>,
    pred: PyReadonlyArray2<'_, u8>,
    gt: PyReadonlyArray2<'_, u8>,
    max_dist: f64,
) -> PyResult<usize> {
    let (p, g) = (pred.as_array(), gt.as_array());
    if p.shape() != g.shape() {
        return Err(ShapeError::new_err(format!(
            "pred map {:?} and gt map {:?} differ in shape",
            p.shape(),
            g.shape()
        )));
    }
    let (h, w) = p.dim();
    let pb: Vec<bool> = p.iter().map(|&v| v != 0).collect();
    let gb: Vec<bool> = g.iter().map(|&v| v != 0).collect();
    py.detach(|| tplsd_core::metrics::heatmap::match_pixels(&pb, &gb, w, h, max_dist)).map_err(to_py)
}

/// encode(lines (N, 4) float32 in image pixels, image_size (w, h), map_size (h, w), sigma, window,
/// along_radius, along_weight) -> (root, disp, disp_mask, line, segments (K, 4)): TP-LSD training
/// targets.
#[pyfunction]
#[pyo3(signature = (lines, image_size, map_size, sigma=1.0, window=5, along_radius=0.0, along_weight=1.0))]
#[allow(clippy::too_many_arguments)]
#[allow(clippy::type_complexity)]
fn encode<'py>(
    py: Python<'py>,
    lines: PyReadonlyArray2<'py, f32>,
    image_size: (f32, f32),
    map_size: (usize, usize),
    sigma: f32,
    window: usize,
    along_radius: f32,
    along_weight: f32,
) -> PyResult<(
    Bound<'py, PyArray2<f32>>,
    Bound<'py, numpy::PyArray3<f32>>,
    Bound<'py, PyArray2<f32>>,
    Bound<'py, PyArray2<f32>>,
    Bound<'py, PyArray2<f32>>,
)> {
    let v = lines.as_array();
    if v.ncols() != 4 && v.nrows() > 0 {
        return Err(ShapeError::new_err(format!("lines have shape {:?}; expected (N, 4)", v.shape())));
    }
    let l: Vec<[f32; 4]> = v.rows().into_iter().map(|r| [r[0], r[1], r[2], r[3]]).collect();
    let cfg = tplsd_core::encode::EncodeConfig {
        map_size: [map_size.0, map_size.1],
        sigma,
        window,
        along_radius,
        along_weight,
    };
    let t = py.detach(|| tplsd_core::encode::encode(&l, [image_size.0, image_size.1], &cfg)).map_err(to_py)?;
    let (segs, _) = segments_to_numpy(py, &t.segments);
    Ok((t.root.into_pyarray(py), t.disp.into_pyarray(py), t.disp_mask.into_pyarray(py), t.line.into_pyarray(py), segs))
}

/// preprocess(image, spec, size (h, w)) -> (1, C, H, W) or (1, H, W, C): a spec's input tensor.
#[pyfunction]
fn preprocess<'py>(
    py: Python<'py>,
    image: &Bound<'py, PyAny>,
    spec: &str,
    size: (usize, usize),
) -> PyResult<Bound<'py, numpy::PyArray4<f32>>> {
    let spec = ModelSpec::from_name_or_file(spec).map_err(to_py)?;
    if size.0 == 0 || size.1 == 0 {
        return Err(ShapeError::new_err(format!("input size {size:?} has no pixels")));
    }
    let img = array_to_image(image)?;
    Ok(py.detach(|| infer::preprocess::to_tensor(&img, &spec, [size.0, size.1])).into_pyarray(py))
}

/// set_max_image_pixels(pixels): the largest image (width x height) read from a file; larger ones
/// are refused from their header with ImageError (a guard against decompression bombs).
#[pyfunction]
fn set_max_image_pixels(pixels: i64) -> PyResult<()> {
    let p = u64::try_from(pixels).ok().filter(|&p| p > 0).ok_or_else(|| {
        InvalidValueError::new_err(format!("max image pixels = {pixels}: expected a positive number"))
    })?;
    infer::set_max_image_pixels(p);
    Ok(())
}

/// max_image_pixels() -> the current limit of set_max_image_pixels.
#[pyfunction]
fn max_image_pixels() -> u64 {
    infer::max_image_pixels()
}

/// The compiled core of tplsd.
#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add_function(wrap_pyfunction!(decode, m)?)?;
    m.add_function(wrap_pyfunction!(decoder_options, m)?)?;
    m.add_function(wrap_pyfunction!(encode, m)?)?;
    m.add_function(wrap_pyfunction!(preprocess, m)?)?;
    m.add_function(wrap_pyfunction!(decode_batch, m)?)?;
    m.add_function(wrap_pyfunction!(peaks, m)?)?;
    m.add_function(wrap_pyfunction!(init_runtime, m)?)?;
    m.add_function(wrap_pyfunction!(spec_json, m)?)?;
    m.add_function(wrap_pyfunction!(rasterize, m)?)?;
    m.add_function(wrap_pyfunction!(match_pixels, m)?)?;
    m.add_function(wrap_pyfunction!(set_max_image_pixels, m)?)?;
    m.add_function(wrap_pyfunction!(max_image_pixels, m)?)?;
    m.add_class::<Detector>()?;
    m.add_class::<Evaluator>()?;
    for (name, e) in [
        ("TplsdError", py.get_type::<TplsdError>()),
        ("ShapeError", py.get_type::<ShapeError>()),
        ("InvalidValueError", py.get_type::<InvalidValueError>()),
        ("NonFiniteError", py.get_type::<NonFiniteError>()),
        ("TplsdIOError", py.get_type::<TplsdIOError>()),
        ("ImageError", py.get_type::<ImageError>()),
        ("FormatError", py.get_type::<FormatError>()),
        ("RuntimeLoadError", py.get_type::<RuntimeLoadError>()),
        ("ModelError", py.get_type::<ModelError>()),
    ] {
        m.add(name, e)?;
    }
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
