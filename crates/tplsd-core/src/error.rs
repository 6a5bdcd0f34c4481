//! The one error type of `tplsd-core`.

use std::path::PathBuf;

/// Everything that can go wrong in `tplsd-core`. Messages name the file, the shape or the value.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// An array has a shape the operation cannot use.
    #[error("shape error: {0}")]
    Shape(String),
    /// A configuration or argument value is out of its range.
    #[error("invalid value: {0}")]
    InvalidValue(String),
    /// A map or a coordinate holds NaN (or infinity where a finite value is required).
    #[error("non-finite value: {0}")]
    NonFinite(String),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// An image could not be decoded or encoded.
    #[error("{path}: cannot read image: {message}")]
    Image {
        /// The file (empty for in-memory images).
        path: PathBuf,
        /// The decoder's message.
        message: String,
    },
    /// A JSON, npz, mat or spec file is malformed.
    #[error("{path}: {message}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong, naming the entry.
        message: String,
    },
    /// The ONNX Runtime library could not be found or loaded, or a session could not be made.
    #[error("onnx runtime: {0}")]
    Runtime(String),
    /// A model failed while it ran (ONNX Runtime's message).
    #[error("inference failed: {0}")]
    Inference(String),
    /// A model's inputs or outputs do not match its [`ModelSpec`](crate::infer::ModelSpec).
    #[error("model does not match its spec: {0}")]
    Model(String),
}

/// `Result` with [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

// The readers that use these live in `infer` (image files) and `metrics`.
#[cfg_attr(not(feature = "infer"), allow(dead_code))]
impl Error {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), source }
    }
    pub(crate) fn format(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Error::Format { path: path.into(), message: message.into() }
    }

    /// The same kind of error, its message led by `what` (`"image 3"`, say).
    pub fn context(self, what: &str) -> Self {
        let lead = |m: String| format!("{what}: {m}");
        match self {
            Error::Shape(m) => Error::Shape(lead(m)),
            Error::InvalidValue(m) => Error::InvalidValue(lead(m)),
            Error::NonFinite(m) => Error::NonFinite(lead(m)),
            Error::Runtime(m) => Error::Runtime(lead(m)),
            Error::Inference(m) => Error::Inference(lead(m)),
            Error::Model(m) => Error::Model(lead(m)),
            Error::Image { path, message } => Error::Image { path, message: lead(message) },
            Error::Format { path, message } => Error::Format { path, message: lead(message) },
            // The path names what failed already; io::Error has no message to lead.
            e @ Error::Io { .. } => e,
        }
    }
}

#[cfg(feature = "infer")]
impl From<ort::Error> for Error {
    fn from(e: ort::Error) -> Self {
        Error::Runtime(e.to_string())
    }
}
