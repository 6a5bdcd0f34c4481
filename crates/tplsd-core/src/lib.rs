#![doc = include_str!("../README.md")]
#![deny(missing_docs)]

pub mod decode;
pub mod encode;
mod error;
#[cfg(feature = "infer")]
pub mod infer;
pub mod metrics;
pub mod segment;

pub use decode::{DecodeConfig, Maps, Peak, decode, decode_batch, peaks};
pub use error::{Error, Result};
#[cfg(feature = "infer")]
pub use infer::{Detector, ModelSpec};
/// The `ndarray` version tplsd-core is built with, so users need not match it in their own manifest.
pub use ndarray;
pub use segment::Segment;

/// The repository README's Rust examples, compiled and run as doctests.
#[cfg(all(doctest, feature = "infer"))]
#[doc = include_str!("../../../README.md")]
struct RepositoryReadme;
