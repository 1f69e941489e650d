//! The service's errors and their one mapping to `tonic::Status` ([`ServiceCode`]).

use capsule_service::stream::{ServiceCode, StreamError};
use capsule_train::TrainError;
use tonic::{Code, Status};

/// How the service names itself in messages.
pub const SERVICE: &str = "the trainer";

/// Why a call fails.
#[derive(Debug, thiserror::Error)]
pub enum TrainerError {
    /// A request field is invalid: an empty or escaping `dataset_dir`, a dataset without a
    /// manifest, an invalid training configuration (`INVALID_ARGUMENT`).
    #[error("{0}")]
    InvalidRequest(String),
    /// The trainer's own storage is unusable: its data root or model registry
    /// (`FAILED_PRECONDITION`).
    #[error("{0}")]
    Precondition(String),
    /// Another training is running, or no thread can be started for one (`RESOURCE_EXHAUSTED`).
    #[error("{0}")]
    Busy(String),
    /// The registry holds no such model (`NOT_FOUND`).
    #[error("{0}")]
    NotFound(String),
    /// The training itself failed (code by [`TrainError`] kind: invalid input, aborted,
    /// cancelled, internal).
    #[error(transparent)]
    Train(#[from] TrainError),
    /// Shutting down, bugs (codes in [`StreamError`]).
    #[error(transparent)]
    Stream(#[from] StreamError),
}

impl TrainerError {
    /// The server is stopping (`UNAVAILABLE`).
    pub fn shutting_down() -> Self {
        StreamError::ShuttingDown { service: SERVICE }.into()
    }

    /// A bug (`INTERNAL`).
    pub fn internal(m: impl Into<String>) -> Self {
        StreamError::Internal(m.into()).into()
    }
}

/// The gRPC code of a training failure.
fn train_code(e: &TrainError) -> Code {
    match e {
        TrainError::Config { .. } | TrainError::Dataset(_) | TrainError::Session { .. } => Code::InvalidArgument,
        TrainError::ExportMismatch { .. } | TrainError::Diverged(_) => Code::Aborted,
        TrainError::Cancelled => Code::Cancelled,
        TrainError::Weights(_) | TrainError::Export(_) | TrainError::Io { .. } | TrainError::Internal(_) => {
            Code::Internal
        }
    }
}

impl ServiceCode for TrainerError {
    fn code(&self) -> Code {
        match self {
            TrainerError::InvalidRequest(_) => Code::InvalidArgument,
            TrainerError::Precondition(_) => Code::FailedPrecondition,
            TrainerError::Busy(_) => Code::ResourceExhausted,
            TrainerError::NotFound(_) => Code::NotFound,
            TrainerError::Train(e) => train_code(e),
            TrainerError::Stream(e) => e.code(),
        }
    }
}

impl From<TrainerError> for Status {
    fn from(e: TrainerError) -> Self {
        e.to_status()
    }
}

/// The one mapping of training failures to statuses.
pub fn status_of(e: TrainError) -> Status {
    TrainerError::from(e).into()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes() {
        assert_eq!(Status::from(TrainerError::Busy("x".into())).code(), Code::ResourceExhausted);
        assert_eq!(Status::from(TrainerError::shutting_down()).code(), Code::Unavailable);
        assert_eq!(status_of(TrainError::Cancelled).code(), Code::Cancelled);
    }
}
