//! The service's errors and their one mapping to `tonic::Status`.

use tonic::{Code, Status};

/// Why a call (or a whole stream) fails. Per-sample problems are not here: they are answered
/// in-band (see [`SampleError`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MaglocError {
    /// The stream's first message is missing, is not `start`, or is invalid (`INVALID_ARGUMENT`).
    #[error("{0}")]
    InvalidStart(String),
    /// A unary request is invalid (`INVALID_ARGUMENT`).
    #[error("{0}")]
    InvalidRequest(String),
    /// A message arrived in the wrong order (`FAILED_PRECONDITION`).
    #[error("{0}")]
    OutOfOrder(String),
    /// Too many streams at once (`RESOURCE_EXHAUSTED`).
    #[error("too many Track streams at once (limit {limit}); retry later or use another replica")]
    TooManyStreams {
        /// The configured cap.
        limit: usize,
    },
    /// The server is shutting down (`UNAVAILABLE`).
    #[error("the magnetic localizer is shutting down; reconnect to another replica")]
    ShuttingDown,
    /// A bug (`INTERNAL`).
    #[error("internal error: {0}")]
    Internal(String),
}

impl From<MaglocError> for Status {
    fn from(e: MaglocError) -> Self {
        let code = match &e {
            MaglocError::InvalidStart(_) | MaglocError::InvalidRequest(_) => Code::InvalidArgument,
            MaglocError::OutOfOrder(_) => Code::FailedPrecondition,
            MaglocError::TooManyStreams { .. } => Code::ResourceExhausted,
            MaglocError::ShuttingDown => Code::Unavailable,
            MaglocError::Internal(_) => Code::Internal,
        };
        Status::new(code, e.to_string())
    }
}

impl From<capsule_service::CpuError> for MaglocError {
    fn from(e: capsule_service::CpuError) -> Self {
        match e {
            capsule_service::CpuError::Closed => MaglocError::ShuttingDown,
            capsule_service::CpuError::Panicked(m) => MaglocError::Internal(format!("a fit panicked: {m}")),
        }
    }
}

/// Why one sample was rejected: answered in-band (`capsule_wire::magnetics::in_band`), the
/// stream goes on.
pub use capsule_magnetics::SampleRejection as SampleError;
