//! A session's stream to one downstream service (`Preprocess.Process` or
//! `MagneticLocalizer.Track`) that survives the death of the replica it runs on.
//!
//! The reader queues inputs (frames, samples) in the link's inbox; the link forwards them to the
//! current call while the joiner waits for answers ([`Link::next`] does both, so no input waits
//! for the joiner to be idle and no answer for an input to be sent). Each input forwarded is kept
//! until its answer arrives (answers come one per input, in order), and so is the **anchor**: the
//! input whose answer set the downstream session's state (for preprocessing the current reference
//! keyframe's frame; for the magnetic localizer the last sample with a valid fit, the tracker's
//! prior).
//!
//! When the call fails in a way another replica could help with (unreachable, reset, ended
//! early), the link marks the replica failed, leases another ([`crate::balance::Pool::lease`]),
//! opens a new call with the same opening message (config or start), sends the anchor first and
//! drops its answer (which re-establishes the reference keyframe, or the tracker's prior), then
//! sends again every input that was not answered, and goes on. With no other replica the
//! session ends UNAVAILABLE as it would have with one.
//!
//! A link can also follow **checkpoints** ([`Link::with_checkpoints`]): an answer that carries
//! the downstream session's whole state (the magnetic localizer's reply to a `checkpoint`
//! request, [`Link::request`]) gives a new opening message that restores it (a `TrackStart` with
//! `resume_state`). The inputs answered after it are kept (at most [`MAX_SINCE_CHECKPOINT`]), and
//! a failover then opens the new call with that message, sends those inputs again and drops
//! their answers: the downstream state is then exactly what the failed replica had (the anchor
//! re-establishes only the tracker's prior, not the self-calibration). Past the bound, or
//! before the first checkpoint, the anchor is used.

use std::collections::VecDeque;
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;
use tonic::{Code, Status, Streaming};

use crate::balance::{Lease, Pool};
use crate::error::FusionError;

/// Failovers one stream may make; past them the failure ends the session (a replica that fails
/// every stream it is given must not keep a session bouncing).
pub(super) const MAX_FAILOVERS: u32 = 8;
/// Answered inputs kept after the last checkpoint, to send again after it on a failover (5 s of
/// samples at 100 Hz; keyframes, and so checkpoints, come several times a second). Past it the
/// checkpoint is dropped and a failover falls back to the anchor.
pub(super) const MAX_SINCE_CHECKPOINT: usize = 512;
/// Bytes of answered inputs kept after the last checkpoint (each input's size as the link's
/// `size` function counts it): past it, as past [`MAX_SINCE_CHECKPOINT`].
pub(super) const MAX_SINCE_CHECKPOINT_BYTES: usize = 4 << 20;

/// How a link's first call starts the downstream session.
#[derive(Debug, Clone)]
pub(super) enum Restart<I> {
    /// Fresh: the opening message alone.
    Fresh,
    /// Sends this input after the opening message and drops its answer (a resumed session's
    /// anchor, as after a failover).
    Anchor(I),
    /// Opens with this message instead, which restores the downstream state (a checkpoint's);
    /// the anchor is what a failover replays if the state cannot be used (it is refused, or no
    /// checkpoint follows within the bound).
    From(I, Option<I>),
}

/// Makes the opening message that restores the state an answer carries, if it is a checkpoint
/// (from the plain opening message and the answer).
pub(super) type Restorer<I, O> = fn(&I, &O) -> Option<I>;

/// The latest checkpoint: the opening message restoring it, and the inputs answered since
/// (with their size).
struct Checkpoint<I> {
    header: I,
    since: Vec<I>,
    bytes: usize,
}

impl<I> Checkpoint<I> {
    fn new(header: I) -> Self {
        Self { header, since: Vec::new(), bytes: 0 }
    }
}

type OpenFuture<O> = Pin<Box<dyn Future<Output = Result<Streaming<O>, Status>> + Send>>;
/// Opens the call on a channel with the given request stream (the client, its limits and the
/// session's credential inside).
pub(super) type Opener<I, O> = Arc<dyn Fn(Channel, ReceiverStream<I>) -> OpenFuture<O> + Send + Sync>;

/// Whether a call failing with `status` may be retried on another replica: the replica or the
/// path to it failed, not the request.
pub(super) fn retryable(status: &Status) -> bool {
    matches!(
        status.code(),
        Code::Unavailable | Code::Unknown | Code::Cancelled | Code::DeadlineExceeded | Code::Aborted | Code::Internal
    )
}

/// What an answer does to the anchor (the input to send first on a new stream).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Anchor {
    /// Its input becomes the anchor.
    Set,
    /// The downstream state no longer depends on any earlier input (a failed fit clears the
    /// tracker's prior): no anchor.
    Clear,
    /// Unchanged (a rejected input changes no state).
    Keep,
}

/// What a failover did, for the joiner to report.
#[derive(Debug, Clone)]
pub(super) struct Failover {
    pub(super) from: String,
    pub(super) to: String,
    pub(super) why: String,
    /// Inputs sent again.
    pub(super) replayed: usize,
}

pub(super) struct Link<I, O> {
    pool: Arc<Pool>,
    lease: Lease,
    opener: Opener<I, O>,
    /// The opening message of every call (config or start).
    header: I,
    /// Capacity of a call's request queue.
    queue: usize,
    /// Longest wait for a call to open.
    limit: std::time::Duration,
    /// The current call's requests; `None` once the input is over and everything was sent.
    tx: Option<mpsc::Sender<I>>,
    rx: Streaming<O>,
    inbox: mpsc::Receiver<I>,
    inbox_closed: bool,
    /// An input waiting for room in the call's queue; `true`: not yet kept in `unanswered`.
    next: Option<(I, bool)>,
    /// Inputs to send (again) on the current call before anything else.
    resend: VecDeque<(I, bool)>,
    /// Inputs sent and not answered yet, oldest first.
    unanswered: VecDeque<I>,
    anchor: Option<I>,
    /// What an answer does to the anchor.
    anchors: fn(&O) -> Anchor,
    /// Answers to drop (the anchor's, after a failover).
    skip: usize,
    failovers: u32,
    /// The last failover, until the joiner takes it.
    reported: Option<Failover>,
    /// A failover under way.
    reopening: Option<Reopening<I, O>>,
    /// Makes a restoring opening message from a checkpoint answer (links that follow them).
    restorer: Option<Restorer<I, O>>,
    /// The latest checkpoint, while it can be used.
    checkpoint: Option<Checkpoint<I>>,
    /// An input's size, for the bound on the inputs kept after a checkpoint.
    size: fn(&I) -> usize,
    /// Why a downstream replica refused to restore a checkpoint, once (the stream went on
    /// from the anchor instead).
    refused: Option<String>,
}

impl<I: Clone + Send + 'static, O: Send + 'static> Link<I, O> {
    /// Opens the stream on the best replica of `pool`, trying the others when one cannot be
    /// reached. `Err` carries the last refusal (its status, and the replica's URL). `anchor`
    /// (a resumed session's, from its snapshot) is sent first and its answer dropped, as after
    /// a failover.
    #[allow(clippy::too_many_arguments)]
    pub(super) async fn open(
        pool: Arc<Pool>,
        opener: Opener<I, O>,
        header: I,
        queue: usize,
        inbox: mpsc::Receiver<I>,
        anchors: fn(&O) -> Anchor,
        limit: std::time::Duration,
        restart: Restart<I>,
    ) -> Result<Self, (Status, String)> {
        let (anchor, checkpoint) = match restart {
            Restart::Fresh => (None, None),
            Restart::Anchor(i) => (Some(i), None),
            Restart::From(h, anchor) => (anchor, Some(Checkpoint::new(h))),
        };
        let mut checkpoint = checkpoint;
        let mut refused = None;
        let mut tried = Vec::new();
        loop {
            let lease = match pool.lease(&tried) {
                Ok(l) => l,
                Err(why) => return Err((Status::unavailable(why), pool.spec.clone())),
            };
            let url = lease.replica.url.clone();
            tried.push(url.clone());
            let (opening, skip) = match &checkpoint {
                Some(c) => (vec![c.header.clone()], 0),
                None => {
                    (std::iter::once(header.clone()).chain(anchor.clone()).collect(), usize::from(anchor.is_some()))
                }
            };
            match call(opener.clone(), lease.channel.clone(), url.clone(), opening, queue, limit).await {
                Ok((tx, rx)) => {
                    return Ok(Self {
                        pool,
                        lease,
                        opener,
                        header,
                        queue,
                        limit,
                        tx: Some(tx),
                        rx,
                        inbox,
                        inbox_closed: false,
                        next: None,
                        resend: VecDeque::new(),
                        unanswered: VecDeque::new(),
                        skip,
                        anchor,
                        anchors,
                        failovers: 0,
                        reported: None,
                        reopening: None,
                        restorer: None,
                        checkpoint,
                        size: |_| 0,
                        refused,
                    });
                }
                Err(status) if status.code() == Code::InvalidArgument && checkpoint.is_some() => {
                    // The replica cannot restore the state (another version, a damaged state):
                    // the same replica again, from the anchor.
                    tracing::warn!(service = pool.service, endpoint = %url, %status, "downstream replica refused to restore the checkpoint: the stream starts from the anchor instead");
                    refused = Some(status.message().to_string());
                    checkpoint = None;
                    tried.pop();
                }
                Err(status) if retryable(&status) || status.code() == Code::ResourceExhausted => {
                    if status.code() != Code::ResourceExhausted {
                        lease.replica.mark_failed();
                    }
                    tracing::info!(service = pool.service, endpoint = %url, %status, "downstream replica refused a new stream; trying another");
                    if tried.len() >= pool.replicas().len() {
                        return Err((status, url));
                    }
                }
                Err(status) => return Err((status, url)),
            }
        }
    }

    /// The input the downstream session's state depends on now (see the module's docs).
    pub(super) fn anchor(&self) -> Option<&I> {
        self.anchor.as_ref()
    }

    /// Follows checkpoints: `restorer` tells a checkpoint answer and makes the opening message
    /// that restores it (see the module's docs).
    /// `size` measures an input, for the bound on those kept after a checkpoint.
    pub(super) fn with_checkpoints(mut self, restorer: Restorer<I, O>, size: fn(&I) -> usize) -> Self {
        self.restorer = Some(restorer);
        self.size = size;
        self
    }

    /// Why a replica refused to restore the checkpoint the stream was to start or fail over
    /// from (it went on from the anchor instead), once.
    pub(super) fn take_refused(&mut self) -> Option<String> {
        self.refused.take()
    }

    /// Sends `input` (one the joiner makes, such as a checkpoint request) after the inputs
    /// taken so far; its answer comes in order like any other. `false` when the call takes no
    /// more input (its request stream is closed: the input is over, or the call failed): then
    /// nothing is sent.
    pub(super) fn request(&mut self, input: I) -> bool {
        if self.tx.is_none() || self.reopening.is_some() {
            return false;
        }
        self.resend.push_back((input, true));
        true
    }

    /// The opening messages of a new call and how many of their answers to drop: the latest
    /// checkpoint's and the inputs answered since it, else the plain opening and the anchor.
    fn opening(&self) -> (Vec<I>, usize) {
        match &self.checkpoint {
            Some(c) => (std::iter::once(c.header.clone()).chain(c.since.iter().cloned()).collect(), c.since.len()),
            None => {
                let anchor = self.anchor.clone();
                let skip = usize::from(anchor.is_some());
                (std::iter::once(self.header.clone()).chain(anchor).collect(), skip)
            }
        }
    }

    /// Keeps what an answer does to the latest checkpoint: a checkpoint answer replaces it, any
    /// other answer's input is kept after it (up to the bound).
    fn follow_checkpoint(&mut self, input: Option<&I>, answer: &O) {
        let Some(restorer) = self.restorer else { return };
        if let Some(header) = restorer(&self.header, answer) {
            self.checkpoint = Some(Checkpoint::new(header));
            return;
        }
        let Some(c) = self.checkpoint.as_mut() else { return };
        let size = input.map_or(0, self.size);
        if c.since.len() >= MAX_SINCE_CHECKPOINT || c.bytes + size > MAX_SINCE_CHECKPOINT_BYTES {
            tracing::debug!(
                service = self.pool.service,
                "no checkpoint for {} answers ({} bytes): a failover replays the anchor",
                c.since.len(),
                c.bytes
            );
            self.checkpoint = None;
        } else if let Some(i) = input {
            c.since.push(i.clone());
            c.bytes += size;
        }
    }

    /// The last failover, once.
    pub(super) fn take_failover(&mut self) -> Option<Failover> {
        self.reported.take()
    }

    /// The next answer, forwarding queued inputs meanwhile and failing over when the replica
    /// dies. `Ok(None)`: the stream ended after the input ended and every input was answered.
    /// `Err`: the call failed and no other replica could take it (`describe` words the error).
    pub(super) async fn next(
        &mut self,
        describe: impl Fn(&str, Result<(), &Status>) -> FusionError,
    ) -> Result<Option<O>, FusionError> {
        loop {
            self.reopen().await?;
            if self.next.is_none() {
                self.next = self.resend.pop_front();
            }
            if self.inbox_closed && self.next.is_none() && self.resend.is_empty() {
                // Everything sent: close the request stream so the downstream ends its side.
                self.tx = None;
            }
            let can_send = self.next.is_some() && self.tx.is_some();
            let tx = self.tx.clone();
            tokio::select! {
                biased;
                m = self.rx.message() => match m {
                    Ok(Some(o)) => {
                        if self.skip > 0 {
                            self.skip -= 1;
                            continue;
                        }
                        let input = self.unanswered.pop_front();
                        self.follow_checkpoint(input.as_ref(), &o);
                        match (self.anchors)(&o) {
                            Anchor::Set if input.is_some() => self.anchor = input,
                            Anchor::Clear => self.anchor = None,
                            _ => {}
                        }
                        return Ok(Some(o));
                    }
                    Ok(None) if self.inbox_closed && self.next.is_none() && self.resend.is_empty() && self.unanswered.is_empty() => {
                        return Ok(None);
                    }
                    Ok(None) => {
                        let why = describe(&self.lease.replica.url, Ok(()));
                        self.fail_over(why, "ended the stream early".into())?;
                    }
                    Err(status) if retryable(&status) => {
                        let why = describe(&self.lease.replica.url, Err(&status));
                        self.fail_over(why, status.message().to_string())?;
                    }
                    Err(status) => return Err(describe(&self.lease.replica.url, Err(&status))),
                },
                permit = reserve(tx.as_ref()), if can_send => match permit {
                    Ok(permit) => {
                        if let Some((input, new)) = self.next.take() {
                            if new {
                                self.unanswered.push_back(input.clone());
                            }
                            permit.send(input);
                        }
                    }
                    // A closed request queue: the call is gone and its answer stream says why;
                    // the input waits (in `next`) for the stream that replaces it.
                    Err(_) => self.tx = None,
                },
                input = self.inbox.recv(), if self.next.is_none() && !self.inbox_closed => match input {
                    Some(i) => self.next = Some((i, true)),
                    None => self.inbox_closed = true,
                },
            }
        }
    }

    /// Starts reopening the stream on another replica (the attempt lives in `self.reopening`,
    /// so a caller that stops waiting loses nothing); `Err(why)` when none is left (or too many
    /// failovers were made).
    fn fail_over(&mut self, why: FusionError, cause: String) -> Result<(), FusionError> {
        let from = self.lease.replica.url.clone();
        self.lease.replica.mark_failed();
        if self.failovers >= MAX_FAILOVERS {
            self.pool.failovers_failed.inc();
            tracing::warn!(service = self.pool.service, endpoint = %from, cause = %cause, "downstream replica failed and the stream has failed over {MAX_FAILOVERS} times already");
            return Err(why);
        }
        self.try_next(Reopening { tried: vec![from.clone()], from, why, cause, attempt: None, skip: 0 })
    }

    /// Leases the next replica to try and starts the call on it.
    fn try_next(&mut self, mut r: Reopening<I, O>) -> Result<(), FusionError> {
        let lease = match self.pool.lease(&r.tried) {
            Ok(l) => l,
            Err(none) => {
                self.pool.failovers_failed.inc();
                tracing::warn!(service = self.pool.service, endpoint = %r.from, cause = %r.cause, why = %none, "downstream replica failed and no other is left");
                return Err(r.why);
            }
        };
        r.tried.push(lease.replica.url.clone());
        let (opening, skip) = self.opening();
        r.skip = skip;
        let call = call(
            self.opener.clone(),
            lease.channel.clone(),
            lease.replica.url.clone(),
            opening,
            self.queue,
            self.limit,
        );
        r.attempt = Some((lease, Box::pin(call)));
        self.reopening = Some(r);
        Ok(())
    }

    /// Waits for the reopening call; on success the stream goes on there, else the next
    /// replica is tried.
    async fn reopen(&mut self) -> Result<(), FusionError> {
        while let Some(r) = self.reopening.as_mut() {
            let Some((_, attempt)) = r.attempt.as_mut() else {
                self.reopening = None;
                break;
            };
            let result = attempt.as_mut().await;
            let Some(mut r) = self.reopening.take() else { break };
            let Some((lease, _)) = r.attempt.take() else { break };
            match result {
                Ok((tx, rx)) => {
                    let to = lease.replica.url.clone();
                    self.skip = r.skip;
                    let mut resend: VecDeque<(I, bool)> = self.unanswered.iter().cloned().map(|i| (i, false)).collect();
                    // An input taken but not sent yet goes after those, kept when sent; one
                    // being sent again is in `unanswered` already.
                    if let Some((i, true)) = self.next.take() {
                        resend.push_back((i, true));
                    }
                    // So do inputs queued and never sent (a checkpoint request).
                    resend.extend(std::mem::take(&mut self.resend).into_iter().filter(|(_, new)| *new));
                    let replayed = self.unanswered.len();
                    self.resend = resend;
                    self.tx = Some(tx);
                    self.rx = rx;
                    self.lease = lease;
                    self.failovers += 1;
                    self.pool.failovers.inc();
                    tracing::warn!(service = self.pool.service, from = %r.from, to = %to, cause = %r.cause, replayed, anchored = self.anchor.is_some(), restored = self.checkpoint.is_some(), "downstream replica failed: the stream continues on another");
                    self.reported = Some(Failover { from: r.from, to, why: r.cause, replayed });
                }
                Err(status) if status.code() == Code::InvalidArgument && self.checkpoint.is_some() => {
                    // It cannot restore the checkpoint (another version): not a failed replica;
                    // the same one again, from the anchor.
                    tracing::warn!(service = self.pool.service, endpoint = %lease.replica.url, %status, "downstream replica refused to restore the checkpoint: the stream continues from the anchor instead");
                    self.refused = Some(status.message().to_string());
                    self.checkpoint = None;
                    r.tried.pop();
                    self.try_next(r)?;
                }
                Err(status) => {
                    lease.replica.mark_failed();
                    tracing::info!(service = self.pool.service, endpoint = %lease.replica.url, %status, "downstream replica refused the reopened stream; trying another");
                    self.try_next(r)?;
                }
            }
        }
        Ok(())
    }
}

type CallFuture<I, O> = Pin<Box<dyn Future<Output = Result<(mpsc::Sender<I>, Streaming<O>), Status>> + Send>>;

/// A failover in progress: the replicas tried, why the stream failed, the call being opened.
struct Reopening<I, O> {
    from: String,
    tried: Vec<String>,
    why: FusionError,
    cause: String,
    attempt: Option<(Lease, CallFuture<I, O>)>,
    /// Answers of the opening messages to drop.
    skip: usize,
}

async fn reserve<I>(tx: Option<&mpsc::Sender<I>>) -> Result<mpsc::Permit<'_, I>, mpsc::error::SendError<()>> {
    match tx {
        Some(tx) => tx.reserve().await,
        None => std::future::pending().await,
    }
}

/// Opens one call on `channel` with `opening` queued first (bounded by `limit`).
async fn call<I: Send + 'static, O>(
    opener: Opener<I, O>,
    channel: Channel,
    url: String,
    opening: Vec<I>,
    queue: usize,
    limit: std::time::Duration,
) -> Result<(mpsc::Sender<I>, Streaming<O>), Status> {
    let (tx, rx) = mpsc::channel(queue.max(opening.len()).max(1));
    for message in opening {
        tx.try_send(message).map_err(|_| Status::internal("the opening messages do not fit the request queue"))?;
    }
    match tokio::time::timeout(limit, opener(channel, ReceiverStream::new(rx))).await {
        Ok(Ok(stream)) => Ok((tx, stream)),
        Ok(Err(status)) => Err(status),
        Err(_) => Err(Status::unavailable(format!("{url} did not open the stream within {} ms", limit.as_millis()))),
    }
}
