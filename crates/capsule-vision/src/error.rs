//! The crate's single error type.

use thiserror::Error;

/// Everything that can go wrong in `capsule-vision`.
///
/// Every variant describes a problem with the caller's input; none of the public functions panic
/// on external data (bad bytes, zero sizes, mismatched sizes).
#[derive(Debug, Error, Clone, PartialEq)]
pub enum VisionError {
    /// The width or the height is zero.
    #[error("image size {width}x{height} is empty")]
    EmptyImage {
        /// Declared width.
        width: usize,
        /// Declared height.
        height: usize,
    },
    /// The byte count does not match the declared size of a raw buffer.
    #[error("raw {format} buffer has {actual} bytes but {width}x{height} needs {expected}")]
    SizeMismatch {
        /// `"gray8"`, `"rgb8"`, `"f32 plane"`...
        format: &'static str,
        /// Declared width.
        width: usize,
        /// Declared height.
        height: usize,
        /// Bytes (or values) the declared size needs.
        expected: usize,
        /// Bytes (or values) received.
        actual: usize,
    },
    /// The declared size overflows `usize` arithmetic.
    #[error("image size {width}x{height} is too large")]
    TooLarge {
        /// Declared width.
        width: usize,
        /// Declared height.
        height: usize,
    },
    /// Two inputs that must have the same size do not.
    #[error("size mismatch: {what} is {a_width}x{a_height}, expected {b_width}x{b_height}")]
    DimensionMismatch {
        /// Which input.
        what: &'static str,
        /// Its width.
        a_width: usize,
        /// Its height.
        a_height: usize,
        /// Expected width.
        b_width: usize,
        /// Expected height.
        b_height: usize,
    },
    /// The encoded image could not be decoded.
    #[error("cannot decode image: {0}")]
    Decode(String),
    /// A parameter is out of its valid range.
    #[error("invalid parameter {name}: {reason}")]
    InvalidParameter {
        /// Parameter name, as in the public API.
        name: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// A file in a binary format (`.flo`, `.npy`) is malformed.
    #[error("malformed {format} data: {reason}")]
    Format {
        /// `".flo"` or `".npy"`.
        format: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// Reading or writing a file failed.
    #[error("i/o error: {0}")]
    Io(String),
    /// The work was cancelled (its stream is gone; see [`crate::budget`]).
    #[error("cancelled")]
    Cancelled,
    /// The work ran past its CPU deadline (see [`crate::budget`]).
    #[error("the frame's work exceeded its CPU deadline of {limit_ms} ms")]
    DeadlineExceeded {
        /// The deadline, milliseconds.
        limit_ms: u64,
    },
}

impl From<std::io::Error> for VisionError {
    fn from(e: std::io::Error) -> Self {
        VisionError::Io(e.to_string())
    }
}

/// Shorthand for results of this crate.
pub type Result<T> = std::result::Result<T, VisionError>;

pub(crate) fn invalid(name: &'static str, reason: impl Into<String>) -> VisionError {
    VisionError::InvalidParameter { name, reason: reason.into() }
}
