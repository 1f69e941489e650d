//! The service's errors and their one mapping to `tonic::Status` ([`ServiceCode`]).

use capsule_service::stream::{SendError, ServiceCode, StreamError};
use tonic::{Code, Status};

/// How the service names itself in messages.
pub const SERVICE: &str = "the fusion service";

/// Why a call (or a whole session) fails. Problems with one frame or sample are not here: they
/// are answered in-band (see [`InBand`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FusionError {
    /// The `start` message is invalid, or names an unknown model (`INVALID_ARGUMENT`).
    #[error("{0}")]
    InvalidStart(String),
    /// The service cannot do what was asked in its current state, for example record into an
    /// unwritable data directory (`FAILED_PRECONDITION`).
    #[error("{0}")]
    Precondition(String),
    /// No room for the session downstream (`RESOURCE_EXHAUSTED`).
    #[error("{0}")]
    Exhausted(String),
    /// A downstream service is unreachable or went away (`UNAVAILABLE`).
    #[error("{0}")]
    Unavailable(String),
    /// A resume refused, with its code: NOT_FOUND (unknown or expired token), ALREADY_EXISTS
    /// (the session runs elsewhere), PERMISSION_DENIED (another identity's token), DATA_LOSS
    /// (corrupt snapshot), FAILED_PRECONDITION (newer format, model not served, resuming off).
    #[error("{1}")]
    Resume(Code, String),
    /// The client went away; nothing can be sent to it (`CANCELLED`, for metrics).
    #[error("the client closed the stream")]
    ClientGone,
    /// What ends any stream: malformed or misplaced messages (a frame before `start`, a second
    /// `start`), no start, the session cap, shutdown, bugs (codes in [`StreamError`]).
    #[error(transparent)]
    Stream(#[from] StreamError),
}

impl FusionError {
    /// A message malformed at the protocol level (`INVALID_ARGUMENT`).
    pub fn invalid_message(m: String) -> Self {
        StreamError::InvalidMessage(m).into()
    }

    /// A message in the wrong place (`FAILED_PRECONDITION`).
    pub fn out_of_order(m: String) -> Self {
        StreamError::OutOfOrder(m).into()
    }

    /// The server is stopping (`UNAVAILABLE`).
    pub fn shutting_down() -> Self {
        StreamError::ShuttingDown { service: SERVICE }.into()
    }

    /// A bug (`INTERNAL`).
    pub fn internal(m: String) -> Self {
        StreamError::Internal(m).into()
    }

    /// The error for a downstream call that failed with `status`. `service` names it ("the
    /// magnetic localizer at http://..."), `when` says what was being done.
    pub fn downstream(service: &str, when: &str, status: &Status) -> Self {
        let detail = format!("{service} {when}: {} ({:?})", status.message(), status.code());
        match status.code() {
            // Our own messages are well formed; a downstream refusing them mid-stream is a bug
            // on one side or the other, not something a retry fixes.
            Code::FailedPrecondition | Code::OutOfRange | Code::Unimplemented => FusionError::internal(detail),
            Code::InvalidArgument => FusionError::InvalidStart(detail),
            Code::ResourceExhausted => FusionError::Exhausted(detail),
            _ => FusionError::Unavailable(detail),
        }
    }
}

impl ServiceCode for FusionError {
    fn code(&self) -> Code {
        match self {
            FusionError::InvalidStart(_) => Code::InvalidArgument,
            FusionError::Precondition(_) => Code::FailedPrecondition,
            FusionError::Exhausted(_) => Code::ResourceExhausted,
            FusionError::Unavailable(_) => Code::Unavailable,
            FusionError::Resume(code, _) => *code,
            FusionError::ClientGone => Code::Cancelled,
            FusionError::Stream(e) => e.code(),
        }
    }
}

impl From<FusionError> for Status {
    fn from(e: FusionError) -> Self {
        e.to_status()
    }
}

impl From<capsule_service::CpuError> for FusionError {
    fn from(e: capsule_service::CpuError) -> Self {
        StreamError::cpu(e, SERVICE, "a model step").into()
    }
}

impl From<SendError> for FusionError {
    fn from(e: SendError) -> Self {
        match e {
            SendError::ClientGone => FusionError::ClientGone,
            SendError::ShuttingDown => FusionError::shutting_down(),
        }
    }
}

/// One rejected input (or an estimate that could not be made), answered in-band; the session
/// goes on.
pub use capsule_service::stream::InBand;
