//! Metrics: the incremental `Evaluator` and FH's rasterisation and pixel matching.

use ndarray::Array2;
use numpy::{IntoPyArray, PyArray2, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::prelude::*;
use tplsd_core::metrics::{EvalConfig, Evaluator as CoreEvaluator, Sample};

use crate::errors::{InvalidValueError, ShapeError, to_py};

/// One image for the evaluator: (filename, width, height, gt (N, 4), pred (M, 4), scores (M,)).
pub(crate) type Record<'py> =
    (String, f64, f64, PyReadonlyArray2<'py, f64>, PyReadonlyArray2<'py, f64>, PyReadonlyArray1<'py, f64>);

pub(crate) fn rows(a: &PyReadonlyArray2<'_, f64>, what: &str, name: &str) -> PyResult<Vec<[f64; 4]>> {
    let v = a.as_array();
    if v.ncols() != 4 && v.nrows() > 0 {
        return Err(ShapeError::new_err(format!("{name}: {what} lines have shape {:?}; expected (N, 4)", v.shape())));
    }
    Ok(v.rows().into_iter().map(|r| [r[0], r[1], r[2], r[3]]).collect())
}

/// Evaluator(config_json): accumulates images, then summarises sAP, LAP and FH/APH.
#[pyclass(module = "tplsd._core")]
pub(crate) struct Evaluator {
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
pub(crate) fn rasterize<'py>(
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
pub(crate) fn match_pixels(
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
