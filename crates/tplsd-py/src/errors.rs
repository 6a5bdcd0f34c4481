//! The one place where core errors become Python exceptions.

use pyo3::create_exception;
use pyo3::exceptions::PyException;
use pyo3::prelude::*;
use tplsd_core::Error;

create_exception!(tplsd._core, TplsdError, PyException, "Base class of every tplsd error.");
create_exception!(tplsd._core, ShapeError, TplsdError, "An array has a shape the operation cannot use.");
create_exception!(tplsd._core, InvalidValueError, TplsdError, "An argument or configuration value is out of range.");
create_exception!(tplsd._core, NonFiniteError, TplsdError, "A map or coordinate holds NaN or infinity.");
create_exception!(tplsd._core, TplsdIOError, TplsdError, "A file could not be read or written.");
create_exception!(tplsd._core, ImageError, TplsdError, "An image could not be decoded.");
create_exception!(tplsd._core, FormatError, TplsdError, "A JSON, spec or data file is malformed.");
create_exception!(
    tplsd._core,
    RuntimeLoadError,
    TplsdError,
    "ONNX Runtime could not be found or loaded, or a session made."
);
create_exception!(tplsd._core, InferenceError, TplsdError, "A model failed while it ran.");
create_exception!(tplsd._core, ModelError, TplsdError, "A model does not match its spec.");

/// The one place where core errors become Python exceptions.
pub(crate) fn to_py(e: Error) -> PyErr {
    let msg = e.to_string();
    match e {
        Error::Shape(_) => ShapeError::new_err(msg),
        Error::InvalidValue(_) => InvalidValueError::new_err(msg),
        Error::NonFinite(_) => NonFiniteError::new_err(msg),
        Error::Io { .. } => TplsdIOError::new_err(msg),
        Error::Image { .. } => ImageError::new_err(msg),
        Error::Format { .. } => FormatError::new_err(msg),
        Error::Runtime(_) => RuntimeLoadError::new_err(msg),
        Error::Inference(_) => InferenceError::new_err(msg),
        Error::Model(_) => ModelError::new_err(msg),
        _ => TplsdError::new_err(msg),
    }
}
