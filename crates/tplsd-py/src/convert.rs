//! Arrays in and out: numpy views as core maps and images, segments as numpy arrays.

use image::DynamicImage;
use ndarray::{Array1, Array2, ArrayViewD};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArrayDyn, PyArrayMethods};
use pyo3::prelude::*;
use tplsd_core::{Maps, Segment};

use crate::errors::{InvalidValueError, NonFiniteError, ShapeError, to_py};

pub(crate) fn segments_to_numpy<'py>(
    py: Python<'py>,
    segs: &[Segment],
) -> (Bound<'py, PyArray2<f32>>, Bound<'py, PyArray1<f32>>) {
    let flat: Vec<f32> = segs.iter().flat_map(|s| s.to_array()).collect();
    let lines = Array2::from_shape_vec((segs.len(), 4), flat).expect("4 values per segment");
    let scores = Array1::from_iter(segs.iter().map(|s| s.score));
    (lines.into_pyarray(py), scores.into_pyarray(py))
}

pub(crate) fn maps<'a>(
    root: &'a ArrayViewD<'a, f32>,
    disp: &'a ArrayViewD<'a, f32>,
    line: Option<&'a ArrayViewD<'a, f32>>,
) -> PyResult<Maps<'a>> {
    Maps::from_dyn(root.view(), disp.view(), line.map(|l| l.view())).map_err(to_py)
}

pub(crate) type Lines<'py> = (Bound<'py, PyArray2<f32>>, Bound<'py, PyArray1<f32>>);
pub(crate) type Points<'py> = (Bound<'py, PyArray2<i64>>, Bound<'py, PyArray1<f32>>);
pub(crate) type LinesAndSize<'py> = (Bound<'py, PyArray2<f32>>, Bound<'py, PyArray1<f32>>, (u32, u32));

/// An image array (H, W) or (H, W, C), C in 1..=4, uint8, uint16 or float32 (0..1), as an image.
pub(crate) fn array_to_image(obj: &Bound<'_, PyAny>) -> PyResult<DynamicImage> {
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
                let data: Vec<$t> = v.as_slice().map_or_else(|| v.iter().copied().collect(), <[$t]>::to_vec);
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
        let flat: Vec<f32> = v.as_slice().map_or_else(|| v.iter().copied().collect(), <[f32]>::to_vec);
        // Float images hold 0..1; a NaN or a value outside is refused, not read as some other picture.
        if let Some((i, bad)) = flat.iter().enumerate().find(|(_, p)| !p.is_finite()) {
            let (y, x) = (i / c / w as usize, i / c % w as usize);
            return Err(NonFiniteError::new_err(format!("image array holds {bad} at row {y}, column {x}")));
        }
        let (lo, hi) = flat.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &p| (a.min(p), b.max(p)));
        if lo < 0.0 || hi > 1.0 {
            return Err(InvalidValueError::new_err(format!(
                "float image values must lie in 0..1, this one spans {lo}..{hi} (divide a 0..255 image by 255)"
            )));
        }
        // image has only RGB(A) float formats, so gray (+alpha) is widened.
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
