//! Training targets: `encode`.

use numpy::{IntoPyArray, PyArray2, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::prelude::*;

use crate::convert::segments_to_numpy;
use crate::errors::{ShapeError, to_py};

/// encode(lines (N, 4) float32 in image pixels, image_size (w, h), map_size (h, w), sigma, window,
/// along_radius, along_weight, scores (N,) float32 or None, score_full) -> (root, disp, disp_mask,
/// line, segments (K, 4)): TP-LSD training targets.
#[pyfunction]
#[pyo3(signature = (lines, image_size, map_size, sigma=1.0, window=5, along_radius=0.0, along_weight=1.0,
                    scores=None, score_full=0.0))]
#[allow(clippy::too_many_arguments)]
#[allow(clippy::type_complexity)]
pub(crate) fn encode<'py>(
    py: Python<'py>,
    lines: PyReadonlyArray2<'py, f32>,
    image_size: (f32, f32),
    map_size: (usize, usize),
    sigma: f32,
    window: usize,
    along_radius: f32,
    along_weight: f32,
    scores: Option<PyReadonlyArray1<'py, f32>>,
    score_full: f32,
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
    let sc: Option<Vec<f32>> = scores.map(|s| s.as_array().to_vec());
    let cfg = tplsd_core::encode::EncodeConfig {
        map_size: [map_size.0, map_size.1],
        sigma,
        window,
        along_radius,
        along_weight,
        score_full,
    };
    let t = py
        .detach(|| tplsd_core::encode::encode_scored(&l, sc.as_deref(), [image_size.0, image_size.1], &cfg))
        .map_err(to_py)?;
    let (segs, _) = segments_to_numpy(py, &t.segments);
    Ok((t.root.into_pyarray(py), t.disp.into_pyarray(py), t.disp_mask.into_pyarray(py), t.line.into_pyarray(py), segs))
}
