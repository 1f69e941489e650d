//! The service's errors and their one mapping to `tonic::Status` ([`ServiceCode`]).

use capsule_service::stream::{ServiceCode, StreamError};
use tonic::{Code, Status};

/// How the service names itself in messages.
pub const SERVICE: &str = "the magnetic localizer";

/// Why a call (or a whole stream) fails. Per-sample problems are not here: they are answered
/// in-band (see [`SampleError`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MaglocError {
    /// The stream's start message is invalid (`INVALID_ARGUMENT`).
    #[error("{0}")]
    InvalidStart(String),
    /// The start's `resume_state` cannot be restored (`INVALID_ARGUMENT`).
    #[error("{0}")]
    InvalidResumeState(String),
    /// A unary request is invalid (`INVALID_ARGUMENT`).
    #[error("{0}")]
    InvalidRequest(String),
    /// What ends any stream: malformed or misplaced messages, no start, the stream cap,
    /// shutdown, bugs (codes in [`StreamError`]).
    #[error(transparent)]
    Stream(#[from] StreamError),
}

impl ServiceCode for MaglocError {
    fn code(&self) -> Code {
        match self {
            MaglocError::InvalidStart(_) | MaglocError::InvalidResumeState(_) | MaglocError::InvalidRequest(_) => {
                Code::InvalidArgument
            }
            MaglocError::Stream(e) => e.code(),
        }
    }
}

impl From<MaglocError> for Status {
    fn from(e: MaglocError) -> Self {
        e.to_status()
    }
}

impl From<capsule_service::CpuError> for MaglocError {
    fn from(e: capsule_service::CpuError) -> Self {
        StreamError::cpu(e, SERVICE, "a fit").into()
    }
}

/// Why one sample was rejected: answered in-band (`capsule_wire::magnetics::in_band`), the
/// stream goes on.
pub use capsule_magnetics::SampleRejection as SampleError;
