//! `tplsd._core`: thin PyO3 bindings of tplsd-core. Each function checks and converts its
//! arguments, runs the core with the GIL released (`py.detach`), maps errors in [`errors::to_py`] and
//! wraps the result as numpy arrays. The Python API lives in `python/tplsd`.
//!
//! Modules by domain: [`errors`] (the exceptions), [`convert`] (arrays in and out), [`decode`],
//! [`infer`], [`metrics`] and [`encode`].

mod convert;
mod decode;
mod encode;
mod errors;
mod infer;
mod metrics;

use pyo3::prelude::*;

use errors::{
    FormatError, ImageError, InferenceError, InvalidValueError, ModelError, NonFiniteError, RuntimeLoadError,
    ShapeError, TplsdError, TplsdIOError,
};

/// The compiled core of tplsd.
#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add_function(wrap_pyfunction!(decode::decode, m)?)?;
    m.add_function(wrap_pyfunction!(decode::decoder_options, m)?)?;
    m.add_function(wrap_pyfunction!(encode::encode, m)?)?;
    m.add_function(wrap_pyfunction!(infer::preprocess, m)?)?;
    m.add_function(wrap_pyfunction!(decode::decode_batch, m)?)?;
    m.add_function(wrap_pyfunction!(decode::peaks, m)?)?;
    m.add_function(wrap_pyfunction!(infer::init_runtime, m)?)?;
    m.add_function(wrap_pyfunction!(infer::spec_json, m)?)?;
    m.add_function(wrap_pyfunction!(metrics::rasterize, m)?)?;
    m.add_function(wrap_pyfunction!(metrics::match_pixels, m)?)?;
    m.add_function(wrap_pyfunction!(infer::set_max_image_pixels, m)?)?;
    m.add_function(wrap_pyfunction!(infer::max_image_pixels, m)?)?;
    m.add_class::<infer::Detector>()?;
    m.add_class::<metrics::Evaluator>()?;
    for (name, e) in [
        ("TplsdError", py.get_type::<TplsdError>()),
        ("ShapeError", py.get_type::<ShapeError>()),
        ("InvalidValueError", py.get_type::<InvalidValueError>()),
        ("NonFiniteError", py.get_type::<NonFiniteError>()),
        ("TplsdIOError", py.get_type::<TplsdIOError>()),
        ("ImageError", py.get_type::<ImageError>()),
        ("FormatError", py.get_type::<FormatError>()),
        ("RuntimeLoadError", py.get_type::<RuntimeLoadError>()),
        ("InferenceError", py.get_type::<InferenceError>()),
        ("ModelError", py.get_type::<ModelError>()),
    ] {
        m.add(name, e)?;
    }
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
