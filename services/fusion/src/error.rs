//! The service's errors and their one mapping to `tonic::Status`.

use capsule_proto::v1;
use tonic::{Code, Status};

/// Why a call (or a whole session) fails. Problems with one frame or sample are not here: they
/// are answered in-band (see [`InBand`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FusionError {
    /// The `start` message is invalid, or names an unknown model (`INVALID_ARGUMENT`).
    #[error("{0}")]
    InvalidStart(String),
    /// A message is malformed at the protocol level, for example empty (`INVALID_ARGUMENT`).
    #[error("{0}")]
    InvalidMessage(String),
    /// A message arrived in the wrong order: a frame before `start`, a second `start`
    /// (`FAILED_PRECONDITION`).
    #[error("{0}")]
    OutOfOrder(String),
    /// The service cannot do what was asked in its current state, for example record into an
    /// unwritable data directory (`FAILED_PRECONDITION`).
    #[error("{0}")]
    Precondition(String),
    /// Too many sessions at once, here or downstream (`RESOURCE_EXHAUSTED`).
    #[error("{0}")]
    Exhausted(String),
    /// A downstream service is unreachable or went away (`UNAVAILABLE`).
    #[error("{0}")]
    Unavailable(String),
    /// The server is shutting down (`UNAVAILABLE`).
    #[error("the fusion service is shutting down; reconnect to another replica")]
    ShuttingDown,
    /// The client went away; nothing can be sent to it.
    #[error("the client closed the stream")]
    ClientGone,
    /// A bug (`INTERNAL`).
    #[error("internal error: {0}")]
    Internal(String),
}

impl FusionError {
    /// Too many sessions on this replica.
    pub fn too_many_sessions(limit: usize) -> Self {
        FusionError::Exhausted(format!(
            "too many Localize sessions at once (limit {limit}); retry later or use another replica"
        ))
    }

    /// The error for a downstream call that failed with `status`. `service` names it ("the
    /// magnetic localizer at http://..."), `when` says what was being done.
    pub fn downstream(service: &str, when: &str, status: &Status) -> Self {
        let detail = format!("{service} {when}: {} ({:?})", status.message(), status.code());
        match status.code() {
            // Our own messages are well formed; a downstream refusing them mid-stream is a bug
            // on one side or the other, not something a retry fixes.
            Code::FailedPrecondition | Code::OutOfRange | Code::Unimplemented => FusionError::Internal(detail),
            Code::InvalidArgument => FusionError::InvalidStart(detail),
            Code::ResourceExhausted => FusionError::Exhausted(detail),
            _ => FusionError::Unavailable(detail),
        }
    }
}

impl From<FusionError> for Status {
    fn from(e: FusionError) -> Self {
        let code = match &e {
            FusionError::InvalidStart(_) | FusionError::InvalidMessage(_) => Code::InvalidArgument,
            FusionError::OutOfOrder(_) | FusionError::Precondition(_) => Code::FailedPrecondition,
            FusionError::Exhausted(_) => Code::ResourceExhausted,
            FusionError::Unavailable(_) | FusionError::ShuttingDown => Code::Unavailable,
            FusionError::ClientGone => Code::Cancelled,
            FusionError::Internal(_) => Code::Internal,
        };
        Status::new(code, e.to_string())
    }
}

impl From<capsule_service::CpuError> for FusionError {
    fn from(e: capsule_service::CpuError) -> Self {
        match e {
            capsule_service::CpuError::Closed => FusionError::ShuttingDown,
            capsule_service::CpuError::Panicked(m) => FusionError::Internal(format!("a model step panicked: {m}")),
        }
    }
}

/// One rejected input (or an estimate that could not be made), answered in-band; the session
/// goes on.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InBand {
    /// The in-band code.
    pub code: v1::ErrorCode,
    /// A short metric label (`frame`, `sample`, `no_initial_pose`, ...).
    pub reason: &'static str,
    /// The full sentence, naming the frame or sample ("frame 41: ...").
    pub message: String,
    /// The sequence number of the frame or sample.
    pub sequence: u64,
    /// Its timestamp, ns.
    pub timestamp_ns: u64,
}

impl InBand {
    /// The wire form.
    pub fn to_proto(&self) -> v1::InBandError {
        v1::InBandError { code: self.code as i32, message: self.message.clone(), sequence: self.sequence }
    }
}
