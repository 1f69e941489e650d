//! The crate's one error type.

/// Why an input was refused or a step could not be taken. No input makes the filters panic:
/// every refusal is one of these, and the filter's state is left as it was before the call.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FilterError {
    /// A number that must be finite is NaN or infinite; names the field.
    #[error("{0} is not finite")]
    NonFinite(&'static str),
    /// A vector that must have unit length (or be non-zero) is degenerate; names it.
    #[error("{0} is zero or degenerate")]
    Degenerate(&'static str),
    /// A covariance is not symmetric positive definite; names it.
    #[error("{0} is not a symmetric positive definite covariance")]
    NotPositiveDefinite(&'static str),
    /// A configuration value is out of range.
    #[error("invalid configuration: {field}: {reason}")]
    InvalidConfig { field: &'static str, reason: String },
    /// The fit cannot be used at all (diverged, no signal, or no usable covariance).
    #[error("unusable magnetic fit: {0}")]
    UnusableFit(&'static str),
    /// A measurement older than the filter's current time (the filters are causal).
    #[error("measurement at {got} s is older than the filter's time {now} s")]
    OutOfOrder { now: f64, got: f64 },
    /// A visual-odometry increment whose start is not the filter's cloned keyframe.
    #[error("increment starts at {got} s but the keyframe clone is at {clone:?} s")]
    KeyframeMismatch { clone: Option<f64>, got: f64 },
    /// An update produced a non-finite or non-positive-definite state; it was undone.
    #[error("numerical failure in {0}; the update was undone")]
    Numerical(&'static str),
}

/// Shorthand.
pub type Result<T> = std::result::Result<T, FilterError>;
