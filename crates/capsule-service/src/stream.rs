//! The skeleton every streaming call shares (preprocess `Process`, magloc `Track`, fusion
//! `Localize`): stream slots, the start message under a timeout, the response queue, the final
//! status, the in-band error, the input-order check, and the one mapping of errors to statuses.
//!
//! | need | here |
//! | --- | --- |
//! | caps, buffers and the start timeout of a service's streams | [`StreamLimits`] |
//! | a cap on concurrent streams counting refusals and streams in flight | [`StreamSlots`] -> [`StreamSlot`] |
//! | run a stream's body in its own task; slot freed **before** the response stream closes | [`StreamSlot::serve`] with [`Responses`] |
//! | the first message within a time limit | [`read_start`] |
//! | every later message within the idle timeout | [`next_input`], [`read_within`] |
//! | the protocol errors every stream has | [`StreamError`] |
//! | one place per service mapping its error enum to `tonic::Status` | [`ServiceCode`] |
//! | a rejected frame or sample, answered in-band | [`Rejection`], [`InBand`] |
//! | sequence numbers increase, timestamps never go back | [`InputOrder`] |
//!
//! Status codes (the same in every service; ARCHITECTURE.md has the table): a malformed message
//! is `INVALID_ARGUMENT`; a message in the wrong place, a stream ending before its start, and a
//! start that does not arrive within the start timeout are `FAILED_PRECONDITION` (the client
//! broke the protocol's order; `DEADLINE_EXCEEDED` is left to the client's own deadline, and
//! retry policies treat it as retryable, which a stream that never sends its start is not); too
//! many streams is `RESOURCE_EXHAUSTED`; shutting down is `UNAVAILABLE`; a bug is `INTERNAL`;
//! a started stream whose client sends nothing for the idle timeout is `DEADLINE_EXCEEDED` (a
//! server-side time limit passed; `CANCELLED` stays what a client that went away gives, so the
//! two are told apart in logs and metrics), and its slot is freed.

use std::future::Future;
use std::marker::PhantomData;
use std::sync::Arc;
use std::time::Duration;

use capsule_proto::v1;
use tokio::sync::{OwnedSemaphorePermit, Semaphore, mpsc};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Code, Status, Streaming};
use tracing::Instrument as _;

use crate::cpu::CpuError;
use crate::metrics::{Counter, Gauge, GaugeGuard};
use crate::shutdown::Shutdown;

/// How long a stream's final status may wait for room in a full response queue.
pub const FINAL_STATUS_WAIT: Duration = Duration::from_secs(1);
/// Default time a stream may take to send its start message, milliseconds.
pub const DEFAULT_START_TIMEOUT_MS: u64 = 10_000;
/// Default time a stream may go without a message from its client once it is open,
/// milliseconds (0: no limit). A real-time client sends frames or samples many times a second.
pub const DEFAULT_IDLE_TIMEOUT_MS: u64 = 30_000;

/// How a service caps and buffers its streams (each service fills it from its own flags).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamLimits {
    /// Streams allowed at once over the whole service; more get `RESOURCE_EXHAUSTED`.
    pub max_streams: usize,
    /// Responses computed but not yet sent, per stream (at least 1). When the queue is full the
    /// stream stops reading, so HTTP/2 flow control slows the client.
    pub response_buffer: usize,
    /// Time the first message may take (streams that require a start message).
    pub start_timeout: Duration,
    /// Time the stream may wait for the client's next message (zero: no limit). Beyond it the
    /// stream ends with `DEADLINE_EXCEEDED` ([`StreamError::Idle`]) and its slot is freed. Only
    /// the time spent waiting for input counts, not the time the server takes to answer.
    pub idle_timeout: Duration,
}

impl Default for StreamLimits {
    fn default() -> Self {
        Self {
            max_streams: 16,
            response_buffer: 4,
            start_timeout: Duration::from_millis(DEFAULT_START_TIMEOUT_MS),
            idle_timeout: Duration::from_millis(DEFAULT_IDLE_TIMEOUT_MS),
        }
    }
}

/// Maps a service's error enum to its gRPC code: implement it once per service and convert
/// with [`ServiceCode::to_status`] (the message is the error's `Display`).
pub trait ServiceCode: std::fmt::Display {
    /// The gRPC code of this error.
    fn code(&self) -> Code;

    /// The status sent to the client.
    fn to_status(&self) -> Status {
        Status::new(self.code(), self.to_string())
    }
}

/// What ends any stream, whatever the service.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum StreamError {
    /// A message is malformed at the protocol level, for example empty, or could not be read
    /// (`INVALID_ARGUMENT`).
    #[error("{0}")]
    InvalidMessage(String),
    /// A message arrived in the wrong place (before `start`, a second `start`, a config after a
    /// frame), or the start never came: the stream ended, or the start timeout passed
    /// (`FAILED_PRECONDITION`).
    #[error("{0}")]
    OutOfOrder(String),
    /// Too many streams at once (`RESOURCE_EXHAUSTED`).
    #[error("too many {what} at once (limit {limit}); retry later or use another replica")]
    TooManyStreams {
        /// "Track streams", "Localize sessions", ...
        what: &'static str,
        /// The configured cap.
        limit: usize,
    },
    /// One identity already holds its share of the streams (`RESOURCE_EXHAUSTED`).
    #[error(
        "identity {identity:?} already has {limit} {what} open, the limit per identity; end one before opening \
         another, or ask the operator for a higher limit"
    )]
    TooManyForIdentity {
        /// "Localize sessions", ...
        what: &'static str,
        /// The caller's identity (the token file's name; not secret).
        identity: String,
        /// The configured cap per identity.
        limit: usize,
    },
    /// The server is shutting down (`UNAVAILABLE`).
    #[error("{service} is shutting down; reconnect to another replica")]
    ShuttingDown {
        /// "the magnetic localizer", ...
        service: &'static str,
    },
    /// The client sent nothing for the idle timeout (`DEADLINE_EXCEEDED`).
    #[error(
        "no message from the client for {timeout_ms} ms (the idle timeout): the stream is closed; send inputs \
         more often, or end the stream when done and open a new one"
    )]
    Idle {
        /// The configured idle timeout, milliseconds.
        timeout_ms: u64,
    },
    /// A bug (`INTERNAL`).
    #[error("internal error: {0}")]
    Internal(String),
}

impl StreamError {
    /// The error for CPU-pool work that failed: the pool closing means shutdown, a panic is a
    /// bug in `job` ("a fit", "processing a frame").
    pub fn cpu(e: CpuError, service: &'static str, job: &str) -> Self {
        match e {
            CpuError::Closed => StreamError::ShuttingDown { service },
            CpuError::Panicked(m) => StreamError::Internal(format!("{job} panicked: {m}")),
        }
    }
}

impl ServiceCode for StreamError {
    fn code(&self) -> Code {
        match self {
            StreamError::InvalidMessage(_) => Code::InvalidArgument,
            StreamError::OutOfOrder(_) => Code::FailedPrecondition,
            StreamError::TooManyStreams { .. } | StreamError::TooManyForIdentity { .. } => Code::ResourceExhausted,
            StreamError::ShuttingDown { .. } => Code::Unavailable,
            StreamError::Idle { .. } => Code::DeadlineExceeded,
            StreamError::Internal(_) => Code::Internal,
        }
    }
}

impl From<StreamError> for Status {
    fn from(e: StreamError) -> Self {
        e.to_status()
    }
}

/// Reads the first message of a stream of `rpc` ("Track", "Localize") within `timeout`. The
/// caller checks that it is the start.
pub async fn read_start<M>(inbound: &mut Streaming<M>, timeout: Duration, rpc: &str) -> Result<M, StreamError> {
    match tokio::time::timeout(timeout, inbound.message()).await {
        Err(_) => Err(StreamError::OutOfOrder(format!(
            "no start message within {} ms: the first message of a {rpc} stream must be `start`",
            timeout.as_millis()
        ))),
        Ok(Err(status)) => {
            Err(StreamError::InvalidMessage(format!("reading the start message failed: {}", status.message())))
        }
        Ok(Ok(None)) => Err(StreamError::OutOfOrder(format!(
            "the stream ended before its start message: the first message of a {rpc} stream must be `start`"
        ))),
        Ok(Ok(Some(m))) => Ok(m),
    }
}

/// The cap on a service's concurrent streams. Cheap to clone; clones share the cap.
#[derive(Debug, Clone)]
pub struct StreamSlots {
    semaphore: Arc<Semaphore>,
    limit: usize,
    what: &'static str,
    refused: Counter,
    active: Gauge,
    /// The cap per identity, when there is one.
    per_identity: Option<Arc<PerIdentity>>,
}

/// Streams open per identity, under a cap.
#[derive(Debug)]
struct PerIdentity {
    limit: usize,
    open: std::sync::Mutex<std::collections::HashMap<String, usize>>,
}

/// One identity's count of one stream, until dropped.
#[derive(Debug)]
struct IdentityGuard {
    table: Arc<PerIdentity>,
    identity: String,
}

impl Drop for IdentityGuard {
    fn drop(&mut self) {
        let mut open = self.table.open.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        if let Some(n) = open.get_mut(&self.identity) {
            *n = n.saturating_sub(1);
            if *n == 0 {
                open.remove(&self.identity);
            }
        }
    }
}

impl StreamSlots {
    /// `limit` slots for `what` ("Track streams"); refusals count into `refused`, slots in use
    /// into `active`.
    pub fn new(what: &'static str, limit: usize, refused: Counter, active: Gauge) -> Self {
        Self { semaphore: Arc::new(Semaphore::new(limit)), limit, what, refused, active, per_identity: None }
    }

    /// The same slots with at most `limit` of them held by any one identity (0: no cap per
    /// identity), so that one client cannot take every slot ([`StreamSlots::acquire_for`]).
    pub fn with_identity_limit(mut self, limit: usize) -> Self {
        self.per_identity = (limit > 0).then(|| Arc::new(PerIdentity { limit, open: Default::default() }));
        self
    }

    /// A slot, or `TooManyStreams` (counted) when all are taken. Never waits.
    pub fn acquire(&self) -> Result<StreamSlot, StreamError> {
        self.acquire_for(None)
    }

    /// A slot for a caller: `TooManyForIdentity` when `identity` (authenticated callers; `None`
    /// without authentication) already holds its cap, `TooManyStreams` when all are taken; both
    /// counted as refused. Never waits.
    pub fn acquire_for(&self, identity: Option<&str>) -> Result<StreamSlot, StreamError> {
        let guard = match (&self.per_identity, identity) {
            (Some(table), Some(identity)) => {
                let mut open = table.open.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
                let n = open.entry(identity.to_string()).or_default();
                if *n >= table.limit {
                    drop(open);
                    self.refused.inc();
                    return Err(StreamError::TooManyForIdentity {
                        what: self.what,
                        identity: identity.to_string(),
                        limit: table.limit,
                    });
                }
                *n += 1;
                Some(IdentityGuard { table: table.clone(), identity: identity.to_string() })
            }
            _ => None,
        };
        match self.semaphore.clone().try_acquire_owned() {
            // On refusal the identity's count is given back with `guard`.
            Ok(permit) => Ok(StreamSlot { _permit: permit, _active: self.active.track(), _identity: guard }),
            Err(_) => {
                self.refused.inc();
                Err(StreamError::TooManyStreams { what: self.what, limit: self.limit })
            }
        }
    }

    /// The cap.
    pub fn limit(&self) -> usize {
        self.limit
    }

    /// Slots in use now.
    pub fn in_use(&self) -> usize {
        self.limit.saturating_sub(self.semaphore.available_permits())
    }
}

/// One stream's place under the cap (and its count in the active gauge), until dropped.
#[derive(Debug)]
pub struct StreamSlot {
    _permit: OwnedSemaphorePermit,
    _active: GaugeGuard,
    _identity: Option<IdentityGuard>,
}

/// Why a response could not be sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SendError {
    /// The client no longer reads the stream.
    ClientGone,
    /// The server is stopping; the stream should end with `ShuttingDown`.
    ShuttingDown,
}

impl SendError {
    /// How a stream of `service` ends after this: quietly when the client is gone, with
    /// `ShuttingDown` when the server stops.
    pub fn outcome(self, service: &'static str) -> Result<(), Status> {
        match self {
            SendError::ClientGone => Ok(()),
            SendError::ShuttingDown => Err(StreamError::ShuttingDown { service }.into()),
        }
    }
}

/// The next message of a stream within `idle` (zero: no limit): what the stream gave (a
/// message, `None` when the client closed its side, or the client's own error), or
/// [`StreamError::Idle`] when nothing came in time. The one idle-timeout rule of every stream;
/// [`next_input`] adds shutdown to it.
pub async fn read_within<M>(
    inbound: &mut Streaming<M>,
    idle: Duration,
) -> Result<Result<Option<M>, Status>, StreamError> {
    if idle.is_zero() {
        return Ok(inbound.message().await);
    }
    tokio::time::timeout(idle, inbound.message()).await.map_err(|_| {
        let timeout_ms = u64::try_from(idle.as_millis()).unwrap_or(u64::MAX);
        tracing::info!(timeout_ms, "stream idle: closing it");
        StreamError::Idle { timeout_ms }
    })
}

/// The next message of a stream of `service`: `Ok(None)` when the client closed its side; the
/// client's own error as it came; `ShuttingDown` as soon as the server stops; `Idle`
/// (`DEADLINE_EXCEEDED`) when the client sent nothing for `idle` (zero: no limit).
pub async fn next_input<M>(
    inbound: &mut Streaming<M>,
    shutdown: &Shutdown,
    service: &'static str,
    idle: Duration,
) -> Result<Option<M>, Status> {
    tokio::select! {
        biased;
        () = shutdown.wait() => Err(StreamError::ShuttingDown { service }.into()),
        m = read_within(inbound, idle) => m?.inspect_err(|status| tracing::debug!(%status, "stream input failed")),
    }
}

/// The sending side of a stream's bounded response queue, given to the stream's body.
#[derive(Debug)]
pub struct Responses<T> {
    tx: mpsc::Sender<Result<T, Status>>,
    shutdown: Shutdown,
}

impl<T> Clone for Responses<T> {
    fn clone(&self) -> Self {
        Self { tx: self.tx.clone(), shutdown: self.shutdown.clone() }
    }
}

impl<T> Responses<T> {
    /// Sends one response, waiting while the queue is full (backpressure) unless the server
    /// starts stopping meanwhile.
    pub async fn send(&self, item: T) -> Result<(), SendError> {
        tokio::select! {
            biased;
            () = self.shutdown.wait() => Err(SendError::ShuttingDown),
            sent = self.tx.send(Ok(item)) => sent.map_err(|_| SendError::ClientGone),
        }
    }
}

impl StreamSlot {
    /// Runs a stream: `body` gets the response queue (capacity `buffer`, at least 1) and runs in
    /// its own task under `span`; when it returns, the slot is released, then its error (if
    /// any) is sent as the final status (waiting at most [`FINAL_STATUS_WAIT`] for room), then
    /// the stream closes. The slot is free before the client can see the end of the stream, so
    /// it may open the next one at once. `body` must not hand its [`Responses`] to tasks that
    /// outlive it. When the client goes away (the response stream is dropped), `body` is
    /// dropped at once, wherever it is waiting (see [`StreamSlot::serve_to_end`] for a body
    /// with cleanup of its own).
    pub fn serve<T, F, Fut>(
        self,
        buffer: usize,
        shutdown: Shutdown,
        span: tracing::Span,
        body: F,
    ) -> ReceiverStream<Result<T, Status>>
    where
        T: Send + 'static,
        F: FnOnce(Responses<T>) -> Fut,
        Fut: Future<Output = Result<(), Status>> + Send + 'static,
    {
        self.serve_with(buffer, shutdown, span, body, true)
    }

    /// As [`StreamSlot::serve`], but a client that goes away does not drop `body`: for a body
    /// that notices it itself (its input fails, its sends fail) and has cleanup to do then
    /// (fusion finishes the session's recording and its gauges).
    pub fn serve_to_end<T, F, Fut>(
        self,
        buffer: usize,
        shutdown: Shutdown,
        span: tracing::Span,
        body: F,
    ) -> ReceiverStream<Result<T, Status>>
    where
        T: Send + 'static,
        F: FnOnce(Responses<T>) -> Fut,
        Fut: Future<Output = Result<(), Status>> + Send + 'static,
    {
        self.serve_with(buffer, shutdown, span, body, false)
    }

    fn serve_with<T, F, Fut>(
        self,
        buffer: usize,
        shutdown: Shutdown,
        span: tracing::Span,
        body: F,
        drop_when_gone: bool,
    ) -> ReceiverStream<Result<T, Status>>
    where
        T: Send + 'static,
        F: FnOnce(Responses<T>) -> Fut,
        Fut: Future<Output = Result<(), Status>> + Send + 'static,
    {
        let (tx, rx) = mpsc::channel(buffer.max(1));
        let run = body(Responses { tx: tx.clone(), shutdown });
        tokio::spawn(
            async move {
                // A client that is gone (cancelled, reset, its connection closed) drops the
                // response stream: the work is dropped with it at once (its CPU job told, its
                // downstream streams closed), not when it next tries to answer.
                let gone = async {
                    if drop_when_gone {
                        tx.closed().await;
                    } else {
                        std::future::pending::<()>().await;
                    }
                };
                let result = tokio::select! {
                    r = run => r,
                    () = gone => {
                        tracing::debug!("the client is gone: the stream's work is dropped");
                        Ok(())
                    }
                };
                // This task's sender keeps the stream open until the slot is released.
                drop(self);
                if let Err(status) = result {
                    let _ = tokio::time::timeout(FINAL_STATUS_WAIT, tx.send(Err(status))).await;
                }
                drop(tx);
            }
            .instrument(span),
        );
        ReceiverStream::new(rx)
    }
}

/// What an in-band error names: a frame or a sample.
pub trait Subject {
    /// The word in messages: "frame 41: ...".
    const NOUN: &'static str;
}

/// Frames (the preprocessing service's inputs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameInput;

impl Subject for FrameInput {
    const NOUN: &'static str = "frame";
}

/// Hall samples (the magnetic localizer's inputs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SampleInput;

impl Subject for SampleInput {
    const NOUN: &'static str = "sample";
}

/// Why one input was rejected, before it is located: answered in-band, the stream goes on.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rejection<S> {
    /// The in-band code.
    pub code: v1::ErrorCode,
    /// A short metric label (`decode`, `non_finite`, ...).
    pub reason: &'static str,
    /// What is wrong, without the sequence number (added by [`Rejection::in_band`]).
    pub detail: String,
    subject: PhantomData<S>,
}

impl<S: Subject> Rejection<S> {
    /// A rejection with `code`.
    pub fn new(code: v1::ErrorCode, reason: &'static str, detail: impl Into<String>) -> Self {
        Self { code, reason, detail: detail.into(), subject: PhantomData }
    }

    /// An invalid input (`INVALID_ARGUMENT`).
    pub fn invalid(reason: &'static str, detail: impl Into<String>) -> Self {
        Self::new(v1::ErrorCode::InvalidArgument, reason, detail)
    }

    /// An input that does not fit the stream's state, e.g. out of order (`FAILED_PRECONDITION`).
    pub fn precondition(reason: &'static str, detail: impl Into<String>) -> Self {
        Self::new(v1::ErrorCode::FailedPrecondition, reason, detail)
    }

    /// An input over a limit (`RESOURCE_EXHAUSTED`).
    pub fn limit(reason: &'static str, detail: impl Into<String>) -> Self {
        Self::new(v1::ErrorCode::ResourceExhausted, reason, detail)
    }

    /// A bug (`INTERNAL`).
    pub fn internal(detail: impl Into<String>) -> Self {
        Self::new(v1::ErrorCode::Internal, "internal", detail)
    }

    /// The sentence naming the input: "frame 41: declared 640x480 ...".
    pub fn message(&self, sequence: u64) -> String {
        format!("{} {sequence}: {}", S::NOUN, self.detail)
    }

    /// The wire form, naming the input.
    pub fn in_band(&self, sequence: u64) -> v1::InBandError {
        v1::InBandError { code: self.code as i32, message: self.message(sequence), sequence }
    }

    /// Located at input `sequence` (at `timestamp_ns`).
    pub fn at(&self, sequence: u64, timestamp_ns: u64) -> InBand {
        InBand { code: self.code, reason: self.reason, message: self.message(sequence), sequence, timestamp_ns }
    }
}

/// One rejected input (or an answer that could not be made), located: answered in-band, the
/// stream goes on.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InBand {
    /// The in-band code.
    pub code: v1::ErrorCode,
    /// A short metric label (`frame`, `sample`, `no_initial_pose`, ...).
    pub reason: &'static str,
    /// The full sentence, naming the input ("frame 41: ...").
    pub message: String,
    /// The sequence number of the input.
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

/// The order rule of a stream's inputs: sequence numbers strictly increase, timestamps never go
/// back. A rejected input does not move the reference.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct InputOrder {
    last: Option<(u64, u64)>,
}

impl InputOrder {
    /// Accepts input `sequence` at `timestamp_ns`, or says why it is out of order
    /// (`FAILED_PRECONDITION`, reasons `sequence` and `timestamp`).
    pub fn check<S: Subject>(&mut self, sequence: u64, timestamp_ns: u64) -> Result<(), Rejection<S>> {
        if let Some((last_seq, last_ts)) = self.last {
            if sequence <= last_seq {
                return Err(Rejection::precondition(
                    "sequence",
                    format!("sequence number does not increase (the previous {} was {last_seq})", S::NOUN),
                ));
            }
            if timestamp_ns < last_ts {
                return Err(Rejection::precondition(
                    "timestamp",
                    format!(
                        "timestamp {timestamp_ns} ns goes backwards (the previous {} {last_seq} was at {last_ts} ns)",
                        S::NOUN
                    ),
                ));
            }
        }
        self.last = Some((sequence, timestamp_ns));
        Ok(())
    }

    /// The last accepted input's sequence number.
    pub fn last_sequence(&self) -> Option<u64> {
        self.last.map(|(s, _)| s)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn order_rejects_repeats_and_going_back() {
        let mut order = InputOrder::default();
        order.check::<FrameInput>(1, 100).unwrap();
        let e = order.check::<FrameInput>(1, 200).unwrap_err();
        assert_eq!((e.code, e.reason), (v1::ErrorCode::FailedPrecondition, "sequence"));
        assert_eq!(e.message(1), "frame 1: sequence number does not increase (the previous frame was 1)");
        let e = order.check::<FrameInput>(2, 50).unwrap_err();
        assert_eq!(e.reason, "timestamp");
        assert!(e.message(2).contains("timestamp 50 ns goes backwards"), "{}", e.message(2));
        // Rejected inputs do not move the reference.
        order.check::<FrameInput>(2, 100).unwrap();
        assert_eq!(order.last_sequence(), Some(2));
    }

    #[test]
    fn every_condition_has_one_code() {
        let cases = [
            (StreamError::InvalidMessage("x".into()), Code::InvalidArgument),
            (StreamError::OutOfOrder("x".into()), Code::FailedPrecondition),
            (StreamError::TooManyStreams { what: "Track streams", limit: 2 }, Code::ResourceExhausted),
            (StreamError::ShuttingDown { service: "the magnetic localizer" }, Code::Unavailable),
            (StreamError::Idle { timeout_ms: 200 }, Code::DeadlineExceeded),
            (StreamError::Internal("x".into()), Code::Internal),
        ];
        for (e, code) in cases {
            assert_eq!(Status::from(e).code(), code);
        }
        let e = StreamError::cpu(CpuError::Closed, "the fusion service", "a model step");
        assert_eq!(e.to_string(), "the fusion service is shutting down; reconnect to another replica");
    }

    #[test]
    fn one_identity_cannot_take_every_slot() {
        let refused = Counter::default();
        let slots = StreamSlots::new("test streams", 3, refused.clone(), Gauge::default()).with_identity_limit(2);
        let a1 = slots.acquire_for(Some("ward-1")).unwrap();
        let _a2 = slots.acquire_for(Some("ward-1")).unwrap();
        let e = slots.acquire_for(Some("ward-1")).unwrap_err();
        assert!(matches!(&e, StreamError::TooManyForIdentity { limit: 2, identity, .. } if identity == "ward-1"));
        assert_eq!(e.code(), Code::ResourceExhausted);
        assert!(e.to_string().starts_with("identity \"ward-1\" already has 2 test streams open"), "{e}");
        // Another identity gets the last slot; then the cap of all applies, to anyone.
        let b1 = slots.acquire_for(Some("ward-2")).unwrap();
        assert!(matches!(slots.acquire_for(Some("ward-3")), Err(StreamError::TooManyStreams { limit: 3, .. })));
        assert!(matches!(slots.acquire_for(None), Err(StreamError::TooManyStreams { .. })));
        assert_eq!(refused.get(), 3);
        // A refusal by the cap of all gives the identity's count back; a closed stream does too.
        drop(b1);
        let _b2 = slots.acquire_for(Some("ward-2")).unwrap();
        drop(a1);
        let _a3 = slots.acquire_for(Some("ward-1")).unwrap();
        assert!(matches!(slots.acquire_for(Some("ward-3")), Err(StreamError::TooManyStreams { .. })));
        // Without a cap per identity, one identity may take them all.
        let open = StreamSlots::new("test streams", 2, Counter::default(), Gauge::default()).with_identity_limit(0);
        let _x = open.acquire_for(Some("ward-1")).unwrap();
        assert!(open.acquire_for(Some("ward-1")).is_ok());
    }

    #[tokio::test]
    async fn the_slot_is_free_before_the_stream_closes() {
        let slots = StreamSlots::new("test streams", 1, Counter::default(), Gauge::default());
        let slot = slots.acquire().unwrap();
        assert!(matches!(slots.acquire(), Err(StreamError::TooManyStreams { limit: 1, .. })));
        let mut stream = slot.serve(1, Shutdown::never(), tracing::Span::none(), |out: Responses<u32>| async move {
            out.send(7).await.map_err(|_| Status::cancelled("gone"))?;
            Err(StreamError::OutOfOrder("done".into()).into())
        });
        use tokio_stream::StreamExt as _;
        assert_eq!(stream.next().await.unwrap().unwrap(), 7);
        let last = stream.next().await.unwrap().unwrap_err();
        assert_eq!(last.code(), Code::FailedPrecondition);
        // Deterministic: the final status is sent only after the slot is released.
        assert_eq!(slots.in_use(), 0);
        assert!(stream.next().await.is_none());
        slots.acquire().unwrap();
    }
}
