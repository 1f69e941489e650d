//! The crate's single error type.

use thiserror::Error;

/// Everything that can go wrong in `capsule-vo`. Every variant describes a problem with the
/// caller's input or a geometry that cannot be estimated; no public function panics on
/// external data (images of any size, empty or mismatched point sets, non-finite values).
#[derive(Debug, Error, Clone, PartialEq)]
pub enum VoError {
    /// A parameter is out of its valid range.
    #[error("invalid parameter {name}: {reason}")]
    InvalidParameter {
        /// The parameter's field name.
        name: &'static str,
        /// Why it is rejected.
        reason: String,
    },
    /// Two images that must have the same size do not.
    #[error("image sizes differ: {a_width}x{a_height} and {b_width}x{b_height}")]
    SizeMismatch {
        /// First image's width.
        a_width: usize,
        /// First image's height.
        a_height: usize,
        /// Second image's width.
        b_width: usize,
        /// Second image's height.
        b_height: usize,
    },
    /// Two point sets that must correspond one to one have different lengths.
    #[error("{what}: {a} and {b} points do not correspond")]
    LengthMismatch {
        /// Which inputs.
        what: &'static str,
        /// First length.
        a: usize,
        /// Second length.
        b: usize,
    },
    /// Fewer correspondences than the estimator needs.
    #[error("{what}: {got} correspondences, at least {need} needed")]
    TooFewPoints {
        /// Which estimator.
        what: &'static str,
        /// Correspondences given (or left after filtering).
        got: usize,
        /// The minimum.
        need: usize,
    },
    /// An input value is NaN or infinite.
    #[error("{0} contains a non-finite value")]
    NonFinite(&'static str),
    /// The data does not determine the quantity (all points coincide, no parallax...).
    #[error("degenerate geometry: {0}")]
    Degenerate(&'static str),
    /// Frames arrive out of order.
    #[error("frame time {time_s} s is before the previous frame's {previous_s} s")]
    TimeOrder {
        /// The new frame's time.
        time_s: f64,
        /// The previous frame's time.
        previous_s: f64,
    },
    /// An image could not be decoded or built.
    #[error(transparent)]
    Vision(#[from] capsule_vision::VisionError),
}

/// `Result` with [`VoError`].
pub type Result<T> = std::result::Result<T, VoError>;
