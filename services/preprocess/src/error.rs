//! The service's errors and their one mapping to `tonic::Status`.

use tonic::{Code, Status};

/// Why a whole stream fails. Per-frame problems are not here: they are answered in-band (see
/// [`FrameError`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PreprocessError {
    /// The stream's `config` is invalid (`INVALID_ARGUMENT`); the message names the field.
    #[error("{0}")]
    InvalidConfig(String),
    /// A message is malformed at the protocol level, for example empty (`INVALID_ARGUMENT`).
    #[error("{0}")]
    InvalidMessage(String),
    /// A message arrived in the wrong order, for example a `config` after a frame
    /// (`FAILED_PRECONDITION`).
    #[error("{0}")]
    OutOfOrder(String),
    /// Too many streams at once (`RESOURCE_EXHAUSTED`).
    #[error("too many Process streams at once (limit {limit}); retry later or use another replica")]
    TooManyStreams {
        /// The configured cap.
        limit: usize,
    },
    /// The server is shutting down (`UNAVAILABLE`).
    #[error("the preprocessing service is shutting down; reconnect to another replica")]
    ShuttingDown,
    /// A bug (`INTERNAL`).
    #[error("internal error: {0}")]
    Internal(String),
}

impl From<PreprocessError> for Status {
    fn from(e: PreprocessError) -> Self {
        let code = match &e {
            PreprocessError::InvalidConfig(_) | PreprocessError::InvalidMessage(_) => Code::InvalidArgument,
            PreprocessError::OutOfOrder(_) => Code::FailedPrecondition,
            PreprocessError::TooManyStreams { .. } => Code::ResourceExhausted,
            PreprocessError::ShuttingDown => Code::Unavailable,
            PreprocessError::Internal(_) => Code::Internal,
        };
        Status::new(code, e.to_string())
    }
}

impl From<capsule_service::CpuError> for PreprocessError {
    fn from(e: capsule_service::CpuError) -> Self {
        match e {
            capsule_service::CpuError::Closed => PreprocessError::ShuttingDown,
            capsule_service::CpuError::Panicked(m) => {
                PreprocessError::Internal(format!("processing a frame panicked: {m}"))
            }
        }
    }
}

/// Why one frame was rejected: answered in-band (`capsule_wire::vision::in_band`), the stream
/// goes on with the next frame and the reference keyframe is unchanged.
pub use capsule_vision::FrameRejection as FrameError;
