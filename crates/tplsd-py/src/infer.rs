//! Inference: the ONNX Runtime library, model specs, `Detector` and preprocessing.

use numpy::IntoPyArray;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use tplsd_core::DecodeConfig;
use tplsd_core::infer::{self, Detector as CoreDetector, ModelSpec};

use crate::convert::{Lines, LinesAndSize, array_to_image, segments_to_numpy};
use crate::decode::decode_config;
use crate::errors::{InvalidValueError, ShapeError, to_py};

/// init_runtime(path=None) -> str: loads ONNX Runtime (once per process), returns the library path.
#[pyfunction]
#[pyo3(signature = (path=None))]
pub(crate) fn init_runtime(py: Python<'_>, path: Option<std::path::PathBuf>) -> PyResult<String> {
    let p = py.detach(|| infer::init_runtime(path.as_deref()).map(|p| p.display().to_string()));
    p.map_err(to_py)
}

/// spec_json(name_or_file) -> str: a model spec preset or JSON file, validated, as JSON.
#[pyfunction]
pub(crate) fn spec_json(name_or_file: &str) -> PyResult<String> {
    ModelSpec::from_name_or_file(name_or_file).map(|s| s.to_json()).map_err(to_py)
}

/// Detector(model_path=None, model_bytes=None, spec=None, provider="cpu", threads=0)
///
/// `spec` is a preset name or a JSON file; `None` reads the model's metadata.
#[pyclass(module = "tplsd._core", frozen)]
pub(crate) struct Detector {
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

/// preprocess(image, spec, size (h, w)) -> (1, C, H, W) or (1, H, W, C): a spec's input tensor.
#[pyfunction]
pub(crate) fn preprocess<'py>(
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
pub(crate) fn set_max_image_pixels(pixels: i64) -> PyResult<()> {
    let p = u64::try_from(pixels).ok().filter(|&p| p > 0).ok_or_else(|| {
        InvalidValueError::new_err(format!("max image pixels = {pixels}: expected a positive number"))
    })?;
    infer::set_max_image_pixels(p);
    Ok(())
}

/// max_image_pixels() -> the current limit of set_max_image_pixels.
#[pyfunction]
pub(crate) fn max_image_pixels() -> u64 {
    infer::max_image_pixels()
}
