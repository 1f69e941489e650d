//! The service's errors and their one mapping to `tonic::Status` ([`ServiceCode`]).

use capsule_service::stream::{ServiceCode, StreamError};
use tonic::{Code, Status};

/// How the service names itself in messages.
pub const SERVICE: &str = "the preprocessing service";

/// Why a whole stream fails. Per-frame problems are not here: they are answered in-band (see
/// [`FrameError`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PreprocessError {
    /// The stream's `config` is invalid (`INVALID_ARGUMENT`); the message names the field.
    #[error("{0}")]
    InvalidConfig(String),
    /// What ends any stream: malformed or misplaced messages (a `config` after a frame), the
    /// stream cap, shutdown, bugs (codes in [`StreamError`]).
    #[error(transparent)]
    Stream(#[from] StreamError),
}

impl ServiceCode for PreprocessError {
    fn code(&self) -> Code {
        match self {
            PreprocessError::InvalidConfig(_) => Code::InvalidArgument,
            PreprocessError::Stream(e) => e.code(),
        }
    }
}

impl From<PreprocessError> for Status {
    fn from(e: PreprocessError) -> Self {
        e.to_status()
    }
}

impl From<capsule_service::CpuError> for PreprocessError {
    fn from(e: capsule_service::CpuError) -> Self {
        StreamError::cpu(e, SERVICE, "processing a frame").into()
    }
}

/// Why one frame was rejected: answered in-band (`capsule_wire::vision::in_band`), the stream
/// goes on with the next frame and the reference keyframe is unchanged.
pub use capsule_vision::FrameRejection as FrameError;
