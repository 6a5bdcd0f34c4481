#![doc = include_str!("../README.md")]
#![deny(missing_docs)]

pub mod decode;
pub mod encode;
mod error;
#[cfg(feature = "infer")]
pub mod infer;
pub mod metrics;
pub mod segment;

pub use decode::{DecodeConfig, Maps, Peak, Refine, decode, decode_batch, peaks};
pub use error::{Error, Result};
#[cfg(feature = "infer")]
pub use infer::{Detector, ModelSpec};
/// The `ndarray` version tplsd-core is built with, so users need not match it in their own manifest.
pub use ndarray;
pub use segment::Segment;

/// What the unit tests share.
#[cfg(test)]
pub(crate) mod test_util {
    /// Uniform numbers in [0, 1) from a seeded 64-bit LCG (Knuth's MMIX constants): the same
    /// sequence on every machine, with no dependency.
    pub(crate) fn uniform(seed: u64) -> impl FnMut() -> f64 {
        let mut s = seed;
        move || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64
        }
    }
}

/// The repository README's Rust examples, compiled and run as doctests.
#[cfg(all(doctest, feature = "infer"))]
#[doc = include_str!("../../../README.md")]
struct RepositoryReadme;
