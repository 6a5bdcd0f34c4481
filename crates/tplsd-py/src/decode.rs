//! Decoding: `decode`, `decode_batch`, `peaks` and the options' schema.

use ndarray::{Array1, Array2};
use numpy::{IntoPyArray, PyReadonlyArrayDyn, PyUntypedArray, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyDictMethods};
use tplsd_core::{DecodeConfig, Maps};

use crate::convert::{Lines, Points, array_to_image, maps, segments_to_numpy};
use crate::errors::{InvalidValueError, ShapeError, to_py};

/// Decoder settings from a preset name and a dict of overrides. The dict is read by serde into
/// `DecodeConfig`, whose fields are the one schema of the options; `None` values are skipped.
pub(crate) fn decode_config(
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
                // a group (`refine`) given in part keeps its other settings
                let v = match (merged.get_item(&k)?, v.cast::<PyDict>()) {
                    (Some(now), Ok(part)) if now.is_instance_of::<PyDict>() => {
                        let group = now.cast_into::<PyDict>()?.copy()?;
                        group.update(part.as_mapping())?;
                        group.into_any()
                    }
                    _ => v,
                };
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

/// decode(root, disp, line=None, preset=None, options=None, image=None) -> (lines (N, 4), scores (N,));
/// `image` an array as `Detector.detect_array` takes, for `refine.edge_px` and `refine.edge_extend_px`.
#[pyfunction]
#[pyo3(signature = (root, disp, line=None, preset=None, options=None, image=None))]
pub(crate) fn decode<'py>(
    py: Python<'py>,
    root: PyReadonlyArrayDyn<'py, f32>,
    disp: PyReadonlyArrayDyn<'py, f32>,
    line: Option<PyReadonlyArrayDyn<'py, f32>>,
    preset: Option<&str>,
    options: Option<&Bound<'py, PyDict>>,
    image: Option<&Bound<'py, PyAny>>,
) -> PyResult<Lines<'py>> {
    let cfg = decode_config(DecodeConfig::tplsd(), preset, options)?;
    let (r, d, l) = (root.as_array(), disp.as_array(), line.as_ref().map(|l| l.as_array()));
    let gray = image.map(|i| array_to_image(i).map(|img| tplsd_core::infer::gray(&img))).transpose()?;
    let mut m = maps(&r, &d, l.as_ref())?;
    if let Some(g) = &gray {
        m = m.with_image(g.view()).map_err(to_py)?;
    }
    let segs = py.detach(|| tplsd_core::decode(&m, &cfg)).map_err(to_py)?;
    Ok(segments_to_numpy(py, &segs))
}

/// decode_batch(roots, disps, lines=None, preset=None, options=None) -> list of (lines, scores).
/// The first axis of every array is the image; images are decoded in parallel.
#[pyfunction]
#[pyo3(signature = (roots, disps, lines=None, preset=None, options=None))]
pub(crate) fn decode_batch<'py>(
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
pub(crate) fn peaks<'py>(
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
pub(crate) fn decoder_options<'py>(py: Python<'py>, preset: &str) -> PyResult<Bound<'py, PyAny>> {
    Ok(pythonize::pythonize(py, &DecodeConfig::preset(preset).map_err(to_py)?)?)
}
