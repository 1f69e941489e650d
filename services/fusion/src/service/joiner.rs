//! The joiner: both downstream result streams joined by timestamp; keyframe steps on the
//! batcher; estimates to the client and the recording.

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use capsule_proto::v1;
use tokio::sync::mpsc;
use tonic::Status;

use super::link::Link;
use super::{Counts, Event, FrameMeta, Out, Recording};
use crate::engine::Engine;
use crate::error::{FusionError, InBand};
use crate::metrics::FusionMetrics;
use crate::recorder::RecordItem;
use crate::resume;
use crate::session::{self, SessionCore};

type PreLink = Link<v1::PreprocessInput, v1::FrameFeatures>;
type MagLink = Link<v1::TrackInput, v1::MagneticPose>;

/// How a failed `Process` stream is reported when no replica can take it.
fn pre_failed(url: &str, status: Result<(), &Status>) -> FusionError {
    let name = format!("the preprocessing service at {url}");
    match status {
        Ok(()) => FusionError::Unavailable(format!("{name} ended the session's Process stream unexpectedly")),
        Err(s) => FusionError::downstream(&name, "failed mid-session", s),
    }
}

/// How a failed `Track` stream is reported when no replica can take it.
fn mag_failed(url: &str, status: Result<(), &Status>) -> FusionError {
    let name = format!("the magnetic localizer at {url}");
    match status {
        Ok(()) => FusionError::Unavailable(format!("{name} ended the session's Track stream unexpectedly")),
        Err(s) => FusionError::downstream(&name, "failed mid-session", s),
    }
}

async fn next_magnetic(link: &mut Option<MagLink>) -> Result<Option<v1::MagneticPose>, FusionError> {
    match link {
        Some(l) => l.next(mag_failed).await,
        None => std::future::pending().await,
    }
}

pub(super) struct Joiner {
    pub(super) core: SessionCore,
    pub(super) pre: PreLink,
    pub(super) mag: Option<MagLink>,
    pub(super) out: Out,
    pub(super) engine: Engine,
    pub(super) recording: Option<Recording>,
    pub(super) log: Option<Arc<crate::catalog::SessionLog>>,
    /// The live view's channels (never waited for).
    pub(super) live: Option<Arc<crate::live::LiveSession>>,
    pub(super) counts: Arc<Counts>,
    pub(super) metrics: FusionMetrics,
    pub(super) every_frame: bool,
    /// Whether a checkpoint of the `Track` stream is asked for at each keyframe
    /// (`--magloc-checkpoints`).
    pub(super) checkpoints: bool,
    pub(super) names: (String, String),
    /// Capacity of the local queue of reader events.
    pub(super) queue_cap: usize,
    /// Longest wait for the first valid fit.
    pub(super) magnetic_timeout: Duration,
    /// Whether the preprocessing service closed its stream after answering every frame.
    pub(super) pre_done: bool,
    /// Whether the session's vision restarts when its `Process` stream moves to another
    /// replica (the classical VO's state cannot be carried over; a network's reference
    /// keyframe can, exactly).
    pub(super) vision_restarts_on_failover: bool,
    /// Where the session's snapshots go (`--resume-dir`).
    pub(super) snapshots: Option<Snapshots>,
    /// A resumed session whose filter restarted: said in-band once, first.
    pub(super) resumed_notice: Option<InBand>,
    /// A keyframe's snapshot waiting for the `Track` stream's checkpoint reply (see
    /// [`crate::resume`]).
    pub(super) awaiting_checkpoint: Option<resume::Snapshot>,
    /// The last checkpoint request's id.
    pub(super) checkpoint_id: u64,
}

/// What a session's snapshots carry besides its core's state.
pub(super) struct Snapshots {
    pub(super) writer: Arc<resume::Writer>,
    pub(super) start: v1::SessionStart,
    pub(super) identity: Option<String>,
    pub(super) model_version: String,
    pub(super) resumes: u32,
    /// The last Hall sample answered.
    pub(super) last_sample: Option<u64>,
    /// The last answers sent (at most `resume::RECENT_ANSWERS`).
    pub(super) recent: VecDeque<v1::PoseEstimate>,
    /// A resumed session: the answers to repeat first.
    pub(super) repeat: Vec<v1::PoseEstimate>,
}

impl Joiner {
    async fn send(&mut self, mut estimate: v1::PoseEstimate, received: Option<Instant>) -> Result<(), FusionError> {
        if let (Some(l), Some(r)) = (estimate.latency.as_mut(), received) {
            l.total_ns = u64::try_from(r.elapsed().as_nanos()).unwrap_or(u64::MAX);
        }
        self.metrics.estimate(&estimate);
        if let Some(r) = &self.recording {
            let (seq, ts) = (estimate.sequence, estimate.timestamp_ns);
            if let Some(e) = r.record(RecordItem::Estimate(Box::new(estimate.clone())), seq, ts).await {
                self.metrics.recording_errors.inc();
                self.metrics.in_band(e.reason);
                let _ = self.out.send(session::error_estimate(&e, self.core.model_version())).await;
            }
        }
        if let Some(log) = &self.log {
            log.estimate(&estimate);
        }
        if let Some(live) = &self.live {
            live.estimate(&estimate);
        }
        if let Some(s) = self.snapshots.as_mut() {
            if s.recent.len() >= resume::RECENT_ANSWERS {
                s.recent.pop_front();
            }
            s.recent.push_back(estimate.clone());
        }
        Ok(self.out.send(estimate).await?)
    }

    /// Whether the client's input is over and the preprocessing service answered every frame.
    fn all_frames_answered(&self) -> bool {
        self.counts.input_closed.load(Ordering::Relaxed)
            && self.counts.frames_answered.load(Ordering::Relaxed)
                >= self.counts.frames_forwarded.load(Ordering::Relaxed)
    }

    async fn emit_error(&mut self, e: InBand) -> Result<(), FusionError> {
        self.metrics.in_band(e.reason);
        let estimate = session::error_estimate(&e, self.core.model_version());
        self.send(estimate, None).await
    }

    /// Reports a failover of the `Process` stream: in-band, once, when the session's vision
    /// restarts (the classical VO); a network session continues exactly and is only logged and
    /// counted (as is a `Track` failover, whose tracker prior is re-established).
    async fn on_pre_failover(&mut self, next_sequence: u64) -> Result<(), FusionError> {
        let Some(f) = self.pre.take_failover() else { return Ok(()) };
        if !self.vision_restarts_on_failover {
            return Ok(());
        }
        let e = InBand {
            code: v1::ErrorCode::Aborted,
            reason: "failover",
            message: format!(
                "the preprocessing replica {} failed ({}); the session goes on on {} ({} frame(s) sent again): the \
                 classical VO restarts its chain there, the magnetic fits carry the pose meanwhile",
                f.from, f.why, f.to, f.replayed
            ),
            sequence: next_sequence,
            timestamp_ns: 0,
        };
        self.emit_error(e).await
    }

    async fn on_magnetic(&mut self, m: Result<Option<v1::MagneticPose>, FusionError>) -> Result<(), FusionError> {
        // A `Track` failover (logged and counted by the pool) needs no word to the client.
        let _ = self.mag.as_mut().and_then(Link::take_failover);
        let pose = match m {
            Ok(Some(p)) if p.checkpoint.is_some() => {
                self.on_checkpoint(p);
                return Ok(());
            }
            Ok(Some(p)) => p,
            Ok(None) => {
                self.offer_without_checkpoint();
                if self.counts.input_closed.load(Ordering::Relaxed)
                    && self.counts.samples_answered.load(Ordering::Relaxed)
                        >= self.counts.samples_forwarded.load(Ordering::Relaxed)
                {
                    self.mag = None;
                    return Ok(());
                }
                return Err(FusionError::Unavailable(format!(
                    "{} ended the session's Track stream unexpectedly",
                    self.names.1
                )));
            }
            Err(e) => return Err(e),
        };
        self.counts.samples_answered.fetch_add(1, Ordering::Relaxed);
        self.metrics.samples_in_flight.add(-1);
        if let Some(s) = self.snapshots.as_mut() {
            s.last_sample = Some(pose.sequence);
        }
        if let Some(live) = &self.live {
            live.magnetic(&pose);
        }
        if let Some(e) = self.core.on_magnetic(pose) {
            self.emit_error(e).await?;
        }
        if let Some(step) = self.core.begin_flush() {
            let done = self.engine.run(step).await?;
            if let Some(why) = self.core.end_flush(done) {
                tracing::warn!(error = %why, "applying waiting magnetic poses failed");
            }
        }
        Ok(())
    }

    async fn on_features(&mut self, meta: FrameMeta, features: v1::FrameFeatures) -> Result<(), FusionError> {
        self.counts.frames_answered.fetch_add(1, Ordering::Relaxed);
        self.metrics.frames_in_flight.add(-1);
        if features.sequence != meta.sequence {
            return Err(FusionError::internal(format!(
                "{} answered frame {} where frame {} was expected",
                self.names.0, features.sequence, meta.sequence
            )));
        }
        if let Some(err) = &features.error {
            let e = InBand {
                code: v1::ErrorCode::try_from(err.code).unwrap_or(v1::ErrorCode::InvalidArgument),
                reason: "frame",
                message: err.message.clone(),
                sequence: features.sequence,
                timestamp_ns: features.timestamp_ns,
            };
            return self.emit_error(e).await;
        }
        if !features.is_keyframe {
            if self.every_frame
                && let Some(e) = self.core.held(&features)
            {
                return self.send(e, Some(meta.received)).await;
            }
            return Ok(());
        }
        // Every sample forwarded before this frame is answered before its step, and the last
        // keyframe's snapshot is completed (its checkpoint reply) before the core moves on.
        while self.mag.is_some()
            && (self.counts.samples_answered.load(Ordering::Relaxed) < meta.samples_before
                || self.awaiting_checkpoint.is_some())
        {
            let m = next_magnetic(&mut self.mag).await;
            self.on_magnetic(m).await?;
        }
        // The session starts at the first valid fit: it usually follows the first frame by a
        // millisecond, so wait for it (bounded).
        let deadline = tokio::time::Instant::now() + self.magnetic_timeout;
        while self.mag.is_some() && self.core.waiting_for_first_fit() {
            match tokio::time::timeout_at(deadline, next_magnetic(&mut self.mag)).await {
                Ok(m) => self.on_magnetic(m).await?,
                Err(_) => break,
            }
        }
        let mut work = self.core.begin_keyframe(&features);
        let done = match work.step.take() {
            Some(step) => Some(self.engine.run(step).await?),
            None => None,
        };
        let result = match self.core.end_keyframe(work, done) {
            Ok(estimate) => self.send(estimate, Some(meta.received)).await,
            Err(e) => self.emit_error(e).await,
        };
        // After the keyframe's answer went out: a resume continues after it.
        self.checkpoint_at_keyframe(&features);
        result
    }

    /// Completes the keyframe's snapshot waiting for this checkpoint reply: the core's state,
    /// the last sample answered and the magnetic stream's state, all as of the reply (which
    /// follows the answers of every sample before it).
    fn on_checkpoint(&mut self, reply: v1::MagneticPose) {
        // A reply to an earlier request (one no snapshot waited for) is not this one's.
        if reply.checkpoint.as_ref().is_some_and(|c| c.id != self.checkpoint_id) {
            return;
        }
        let Some(mut snapshot) = self.awaiting_checkpoint.take() else { return };
        let Some(s) = &self.snapshots else { return };
        let Some(core) = self.core.snapshot() else { return };
        snapshot.core = Some(core);
        snapshot.after_sample = s.last_sample;
        snapshot.sample_anchor = self.sample_anchor();
        snapshot.recent = s.recent.iter().cloned().collect();
        snapshot.magnetic_state = reply.checkpoint.map(|c| c.track_state).unwrap_or_default();
        s.writer.offer(snapshot);
    }

    /// Writes a snapshot waiting for a checkpoint that will not come (the `Track` stream
    /// ended) as it was taken at its keyframe: a resume from it replays the anchor.
    fn offer_without_checkpoint(&mut self) {
        if let (Some(snapshot), Some(s)) = (self.awaiting_checkpoint.take(), &self.snapshots) {
            s.writer.offer(snapshot);
        }
    }

    /// Asks for a checkpoint of the `Track` stream (the link restores it on a magloc failover),
    /// and the keyframe's snapshot waits for its reply; without a magnetic stream (or one that
    /// takes no more input) the snapshot is written now.
    fn checkpoint_at_keyframe(&mut self, features: &v1::FrameFeatures) {
        let snapshot = self.keyframe_snapshot(features);
        let asked = self.checkpoints
            && self.mag.as_mut().is_some_and(|mag| {
                self.checkpoint_id += 1;
                mag.request(v1::TrackInput {
                    input: Some(v1::track_input::Input::Checkpoint(v1::Checkpoint { id: self.checkpoint_id })),
                })
            });
        match (snapshot, &self.snapshots) {
            (Some(snapshot), _) if asked => self.awaiting_checkpoint = Some(snapshot),
            (Some(snapshot), Some(s)) => s.writer.offer(snapshot),
            _ => {}
        }
    }

    /// The sample whose fit is the `Track` stream's prior now.
    fn sample_anchor(&self) -> Option<v1::HallSample> {
        self.mag.as_ref().and_then(Link::anchor).and_then(|i| match &i.input {
            Some(v1::track_input::Input::Sample(h)) => Some(h.clone()),
            _ => None,
        })
    }

    /// The session's state after the keyframe `features`, for its snapshot writer.
    fn keyframe_snapshot(&self, features: &v1::FrameFeatures) -> Option<resume::Snapshot> {
        let s = self.snapshots.as_ref()?;
        let core = self.core.snapshot()?;
        let frame_anchor = self.pre.anchor().and_then(|i| match &i.input {
            Some(v1::preprocess_input::Input::Frame(f)) => Some(f.clone()),
            _ => None,
        });
        let sample_anchor = self.sample_anchor();
        Some(resume::Snapshot {
            start: Some(s.start.clone()),
            identity: s.identity.clone(),
            model_version: s.model_version.clone(),
            written_unix_ms: 0,
            after_frame: features.sequence,
            keyframe_ns: features.timestamp_ns,
            after_sample: s.last_sample,
            frame_anchor,
            sample_anchor,
            core: Some(core),
            resumes: s.resumes,
            recent: s.recent.iter().cloned().collect(),
            magnetic_state: Vec::new(),
        })
    }

    pub(super) async fn run(mut self, mut events: mpsc::Receiver<Event>) -> Result<(), FusionError> {
        // A resumed session first repeats the answers its snapshot kept (the client drops those
        // it has), then says if its filter restarted.
        let repeat = self.snapshots.as_mut().map(|s| std::mem::take(&mut s.repeat)).unwrap_or_default();
        for e in repeat {
            self.out.send(e).await?;
        }
        if let Some(e) = self.resumed_notice.take() {
            self.emit_error(e).await?;
        }
        let mut queue: VecDeque<Event> = VecDeque::new();
        let mut events_closed = false;
        loop {
            while matches!(queue.front(), Some(Event::Error(_))) {
                if let Some(Event::Error(e)) = queue.pop_front() {
                    self.emit_error(e).await?;
                }
            }
            if events_closed && queue.is_empty() {
                return self.drain().await;
            }
            let has_room = queue.len() < self.queue_cap;
            tokio::select! {
                m = next_magnetic(&mut self.mag), if self.mag.is_some() => self.on_magnetic(m).await?,
                e = events.recv(), if !events_closed && has_room => match e {
                    Some(e) => queue.push_back(e),
                    None => events_closed = true,
                },
                f = self.pre.next(pre_failed), if !self.pre_done => {
                    let next_sequence = match queue.front() {
                        Some(Event::Frame(m)) => m.sequence,
                        _ => 0,
                    };
                    self.on_pre_failover(next_sequence).await?;
                    let features = match f {
                        Ok(Some(f)) => f,
                        Ok(None) => {
                            if self.all_frames_answered() {
                                // The input is over and every frame answered; reader events
                                // (in-band errors) may still be queued.
                                self.pre_done = true;
                                continue;
                            }
                            return Err(FusionError::Unavailable(format!(
                                "{} ended the session's Process stream unexpectedly", self.names.0
                            )));
                        }
                        Err(e) => return Err(e),
                    };
                    let meta = match queue.pop_front() {
                        Some(Event::Frame(m)) => m,
                        // The reader queues a frame's record before forwarding the frame, so
                        // it is in the channel (after any errors before it).
                        _ => loop {
                            match events.try_recv() {
                                Ok(Event::Error(e)) => self.emit_error(e).await?,
                                Ok(Event::Frame(m)) => break m,
                                Err(_) => {
                                    return Err(FusionError::internal(format!(
                                        "{} answered frame {} that was not sent", self.names.0, features.sequence
                                    )));
                                }
                            }
                        },
                    };
                    self.on_features(meta, features).await?;
                }
                else => return Err(FusionError::internal("the session's joiner has nothing left to wait for".into())),
            }
        }
    }

    /// The client's input is over and every frame answered: the remaining magnetic answers,
    /// then the end of both downstream streams.
    async fn drain(&mut self) -> Result<(), FusionError> {
        while self.mag.is_some() {
            let m = next_magnetic(&mut self.mag).await;
            self.on_magnetic(m).await?;
        }
        if self.pre_done {
            return Ok(());
        }
        let answer = self.pre.next(pre_failed).await;
        self.on_pre_failover(0).await?;
        match answer {
            Ok(None) => Ok(()),
            Ok(Some(f)) => {
                Err(FusionError::internal(format!("{} answered frame {} that was not sent", self.names.0, f.sequence)))
            }
            Err(e) => Err(e),
        }
    }
}
