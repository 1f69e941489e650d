//! The `capsule.v1.Fusion` gRPC service.
//!
//! One `Localize` stream is one session, run by two futures in one task:
//! - the **reader** takes the client's messages in order: frames go (bounded queue) to the
//!   session's `Preprocess.Process` stream, Hall samples (bounded queue) to its
//!   `MagneticLocalizer.Track` stream, both also to the recording; before forwarding a frame
//!   it queues the frame's receipt time and the number of samples forwarded so far (its
//!   magnetic barrier) for the joiner;
//! - the **joiner** reads both downstream result streams: magnetic poses go into the session
//!   core as they come; each frame's features are matched (in order) with the reader's record
//!   of that frame; a keyframe first waits until every sample forwarded before it has its pose
//!   (so all magnetic poses at or before it are applied first, whatever the relative speed of
//!   the two services), then its step runs on the batcher and its estimate goes (bounded
//!   queue) to the client and the recording.
//!
//! Backpressure: a full queue stops the stage before it (estimates to the client <- joiner <-
//! downstream results <- downstream services <- forwarded frames/samples <- reader <- HTTP/2
//! flow control <- client). Either future failing ends the session with its status; the other
//! is dropped, which closes the downstream streams.

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use capsule_model::Model;
use capsule_proto::v1;
use capsule_proto::v1::fusion_server::Fusion;
use capsule_proto::v1::magnetic_localizer_client::MagneticLocalizerClient;
use capsule_proto::v1::preprocess_client::PreprocessClient;
use capsule_service::Shutdown;
use tokio::sync::{Semaphore, mpsc};
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument as _;

use crate::config::Config;
use crate::convert::{self, SessionSetup};
use crate::engine::{Engine, Models};
use crate::error::{FusionError, InBand};
use crate::metrics::FusionMetrics;
use crate::recorder::{self, RecordItem, Recorder};
use crate::session::{self, SessionCore};

/// How long a session whose downstream request stream closed waits for the downstream's own
/// error before reporting a generic one.
const DOWNSTREAM_ERROR_WAIT: Duration = Duration::from_secs(1);
/// How long the final status may wait for room in a full response queue.
const FINAL_STATUS_WAIT: Duration = Duration::from_secs(1);

type Out = mpsc::Sender<Result<v1::PoseEstimate, Status>>;

/// The downstream services, as clients on shared (multiplexed, lazily connected) channels.
#[derive(Debug, Clone)]
pub struct Downstream {
    /// `Preprocess` client.
    pub preprocess: PreprocessClient<Channel>,
    /// `MagneticLocalizer` client.
    pub magloc: MagneticLocalizerClient<Channel>,
    /// "the preprocessing service at URL", for messages.
    pub preprocess_name: String,
    /// "the magnetic localizer at URL", for messages.
    pub magloc_name: String,
    /// The channels under the two clients (for health checks).
    pub preprocess_channel: Channel,
    pub magloc_channel: Channel,
}

fn channel(url: &str, config: &Config) -> Result<Channel, String> {
    let keepalive = Duration::from_millis(config.keepalive_ms.max(1));
    Ok(tonic::transport::Endpoint::from_shared(url.to_string())
        .map_err(|e| format!("{url}: {e}"))?
        .connect_timeout(Duration::from_millis(config.connect_timeout_ms.max(1)))
        .tcp_nodelay(true)
        .http2_keep_alive_interval(keepalive)
        .keep_alive_timeout(keepalive)
        .keep_alive_while_idle(true)
        .connect_lazy())
}

impl Downstream {
    /// Clients for the configured addresses (connected on first use).
    pub fn new(config: &Config) -> Result<Self, String> {
        let max = config.server.max_message_bytes;
        let preprocess_channel = channel(&config.preprocess_addr, config)?;
        let magloc_channel = channel(&config.magloc_addr, config)?;
        Ok(Self {
            preprocess: PreprocessClient::new(preprocess_channel.clone())
                .max_decoding_message_size(max)
                .max_encoding_message_size(max),
            magloc: MagneticLocalizerClient::new(magloc_channel.clone())
                .max_decoding_message_size(max)
                .max_encoding_message_size(max),
            preprocess_name: format!("the preprocessing service at {}", config.preprocess_addr),
            magloc_name: format!("the magnetic localizer at {}", config.magloc_addr),
            preprocess_channel,
            magloc_channel,
        })
    }
}

struct Inner {
    config: Config,
    models: Models,
    engine: Engine,
    downstream: Downstream,
    sessions: Arc<Semaphore>,
    metrics: FusionMetrics,
    shutdown: Shutdown,
    next_session: AtomicU64,
}

/// The service state shared by every call. Cheap to clone.
#[derive(Clone)]
pub struct FusionService {
    inner: Arc<Inner>,
}

impl std::fmt::Debug for FusionService {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FusionService")
            .field("models", &self.inner.models.versions())
            .field("max_sessions", &self.inner.config.max_sessions)
            .finish_non_exhaustive()
    }
}

impl FusionService {
    /// A service configured by `config`, serving `models`, counting into `metrics`, ending
    /// sessions on `shutdown`. Must be called inside a tokio runtime (it starts the batcher).
    pub fn new(
        config: &Config,
        models: Models,
        downstream: Downstream,
        metrics: FusionMetrics,
        shutdown: Shutdown,
    ) -> Self {
        let engine = Engine::start(config.inference_jobs, config.max_batch, config.max_sessions, metrics.clone());
        Self {
            inner: Arc::new(Inner {
                config: config.clone(),
                models,
                engine,
                downstream,
                sessions: Arc::new(Semaphore::new(config.max_sessions)),
                metrics,
                shutdown,
                next_session: AtomicU64::new(1),
            }),
        }
    }
}

/// What the reader tells the joiner, in input order.
#[derive(Debug)]
enum Event {
    /// A frame forwarded to the preprocessing service.
    Frame(FrameMeta),
    /// An input rejected by the fusion service itself, answered in order.
    Error(InBand),
}

#[derive(Debug, Clone, Copy)]
struct FrameMeta {
    sequence: u64,
    received: Instant,
    /// Samples forwarded to the magnetic localizer before this frame.
    samples_before: u64,
}

/// Per-session counts shared by the reader and the joiner (for the in-flight gauges).
#[derive(Debug, Default)]
struct Counts {
    frames_forwarded: AtomicU64,
    frames_answered: AtomicU64,
    samples_forwarded: AtomicU64,
    samples_answered: AtomicU64,
    input_closed: AtomicBool,
}

/// A session's recording, shared by reader and joiner; stops (once) on the first write error.
#[derive(Debug, Clone)]
struct Recording {
    recorder: Arc<Recorder>,
    failed: Arc<AtomicBool>,
}

impl Recording {
    /// Records `item`; `Some(error)` the first time the recording turns out to have failed.
    async fn record(&self, item: RecordItem, sequence: u64, timestamp_ns: u64) -> Option<InBand> {
        if self.failed.load(Ordering::Relaxed) {
            return None;
        }
        if self.recorder.record(item).await.is_ok() || self.failed.swap(true, Ordering::Relaxed) {
            return None;
        }
        Some(InBand {
            code: v1::ErrorCode::Internal,
            reason: "recording",
            message: format!(
                "recording {} stopped (see the service log); the session goes on unrecorded",
                self.recorder.path().display()
            ),
            sequence,
            timestamp_ns,
        })
    }
}

/// Everything a started session has.
struct Opened {
    setup: Arc<SessionSetup>,
    model: Model,
    pre_tx: mpsc::Sender<v1::PreprocessInput>,
    pre_rx: Streaming<v1::FrameFeatures>,
    mag: Option<(mpsc::Sender<v1::TrackInput>, Streaming<v1::MagneticPose>)>,
    recording: Option<Recording>,
}

fn open_error(name: &str, what: &str, status: &Status) -> FusionError {
    match status.code() {
        tonic::Code::InvalidArgument => FusionError::InvalidStart(format!(
            "invalid start: {name} refused the session's {what}: {}",
            status.message()
        )),
        tonic::Code::ResourceExhausted => {
            FusionError::Exhausted(format!("{name} has no room for another session: {}", status.message()))
        }
        tonic::Code::Unavailable | tonic::Code::Unknown | tonic::Code::Cancelled | tonic::Code::DeadlineExceeded => {
            FusionError::Unavailable(format!("{name} cannot be reached: {}", status.message()))
        }
        _ => FusionError::downstream(name, "refused the session", status),
    }
}

impl Inner {
    /// Reads and validates the `start`, then opens the downstream streams and the recording.
    async fn open(&self, inbound: &mut Streaming<v1::SessionInput>) -> Result<Opened, FusionError> {
        let timeout = self.config.start_timeout();
        let first = match tokio::time::timeout(timeout, inbound.message()).await {
            Err(_) => {
                return Err(FusionError::OutOfOrder(format!(
                    "no start message within {} ms: the first message of a Localize stream must be `start`",
                    timeout.as_millis()
                )));
            }
            Ok(Err(status)) => {
                return Err(FusionError::InvalidMessage(format!("reading start failed: {}", status.message())));
            }
            Ok(Ok(None)) => {
                return Err(FusionError::OutOfOrder(
                    "the stream ended before its start message: the first message of a Localize stream must be `start`"
                        .into(),
                ));
            }
            Ok(Ok(Some(m))) => m,
        };
        let start = match first.input {
            Some(v1::session_input::Input::Start(s)) => s,
            Some(v1::session_input::Input::Frame(f)) => {
                return Err(FusionError::OutOfOrder(format!(
                    "frame {} came before `start`: the first message of a Localize stream must be `start`",
                    f.sequence
                )));
            }
            Some(v1::session_input::Input::HallSample(s)) => {
                return Err(FusionError::OutOfOrder(format!(
                    "hall sample {} came before `start`: the first message of a Localize stream must be `start`",
                    s.sequence
                )));
            }
            Some(v1::session_input::Input::End(_)) => {
                return Err(FusionError::OutOfOrder(
                    "`end` came before `start`: the first message of a Localize stream must be `start`".into(),
                ));
            }
            None => {
                return Err(FusionError::InvalidMessage(
                    "the first message is empty: the first message of a Localize stream must be `start`".into(),
                ));
            }
        };
        let setup =
            convert::setup_from_start(&start).map_err(|m| FusionError::InvalidStart(format!("invalid start: {m}")))?;
        let model = self
            .models
            .get(&setup.model_version)
            .map_err(|m| FusionError::InvalidStart(format!("invalid start: {m}")))?
            .clone();
        let pre_config = preprocess_config_for(&model);
        let d = &self.downstream;
        let (pre_tx, pre_req) = mpsc::channel(self.config.frame_queue);
        pre_tx
            .try_send(v1::PreprocessInput { input: Some(v1::preprocess_input::Input::Config(pre_config)) })
            .map_err(|_| FusionError::Internal("the frame queue has no room for the config".into()))?;
        let mut preprocess = d.preprocess.clone();
        let open_pre = async move { preprocess.process(ReceiverStream::new(pre_req)).await };
        let mag_channel = match &setup.track_start {
            Some(track) => {
                let (tx, rx) = mpsc::channel(self.config.sample_queue);
                tx.try_send(v1::TrackInput { input: Some(v1::track_input::Input::Start(track.clone())) })
                    .map_err(|_| FusionError::Internal("the sample queue has no room for the start".into()))?;
                Some((tx, rx))
            }
            None => None,
        };
        let (mag_tx, mag_req) = match mag_channel {
            Some((tx, rx)) => (Some(tx), Some(rx)),
            None => (None, None),
        };
        let mut magloc = d.magloc.clone();
        let open_mag = async move {
            match mag_req {
                Some(rx) => Some(magloc.track(ReceiverStream::new(rx)).await),
                None => None,
            }
        };
        // Connecting is bounded by the channels' connect timeout; the calls themselves by the
        // downstream's own start handling.
        let limit = Duration::from_millis(self.config.connect_timeout_ms.max(1)) + timeout;
        let opened = tokio::time::timeout(limit, async { tokio::join!(open_pre, open_mag) }).await;
        let (pre, mag) = opened.map_err(|_| {
            FusionError::Unavailable(format!(
                "{} or {} did not open the session's streams within {} ms",
                d.preprocess_name,
                d.magloc_name,
                limit.as_millis()
            ))
        })?;
        let pre_rx = pre.map_err(|s| open_error(&d.preprocess_name, "preprocessing config", &s))?.into_inner();
        let mag = match (mag, mag_tx) {
            (Some(r), Some(tx)) => Some((
                tx,
                r.map_err(|s| open_error(&d.magloc_name, "sensor layout, coils or magnet", &s))?.into_inner(),
            )),
            _ => None,
        };
        let recording = if setup.record {
            let header = recorder::header(&start, model.version());
            let flush = Duration::from_millis(self.config.record_flush_ms);
            let recorder = Recorder::start(
                self.config.data_dir.clone(),
                setup.session_id.clone(),
                header,
                self.config.record_queue,
                flush,
            )
            .await
            .map_err(|m| FusionError::Precondition(format!("cannot record the session: {m}")))?;
            tracing::info!(path = %recorder.path().display(), "recording");
            Some(Recording { recorder: Arc::new(recorder), failed: Arc::new(AtomicBool::new(false)) })
        } else {
            None
        };
        Ok(Opened { setup: Arc::new(setup), model, pre_tx, pre_rx, mag, recording })
    }
}

/// How the reader ended without a protocol error.
#[derive(Debug, PartialEq)]
enum ReaderEnd {
    /// The client sent `end` or closed its side.
    Finished,
    /// A downstream request stream closed (its service failed; the joiner sees why).
    DownstreamClosed,
}

struct Reader {
    setup: Arc<SessionSetup>,
    pre_tx: mpsc::Sender<v1::PreprocessInput>,
    mag_tx: Option<mpsc::Sender<v1::TrackInput>>,
    events: mpsc::Sender<Event>,
    recording: Option<Recording>,
    counts: Arc<Counts>,
    metrics: FusionMetrics,
}

impl Reader {
    async fn event(&self, e: Event) -> Result<(), FusionError> {
        self.events.send(e).await.map_err(|_| FusionError::Internal("the session's joiner stopped".into()))
    }

    async fn record(&self, item: RecordItem, sequence: u64, timestamp_ns: u64) -> Result<(), FusionError> {
        if let Some(r) = &self.recording
            && let Some(e) = r.record(item, sequence, timestamp_ns).await
        {
            self.metrics.recording_errors.inc();
            self.event(Event::Error(e)).await?;
        }
        Ok(())
    }

    async fn run(self, mut inbound: Streaming<v1::SessionInput>) -> Result<ReaderEnd, FusionError> {
        let result = self.read(&mut inbound).await;
        self.counts.input_closed.store(true, Ordering::Relaxed);
        result
    }

    async fn read(&self, inbound: &mut Streaming<v1::SessionInput>) -> Result<ReaderEnd, FusionError> {
        let camera = (self.setup.camera.width, self.setup.camera.height);
        let mut received: u64 = 1;
        loop {
            let message = match inbound.message().await {
                Ok(Some(m)) => m,
                Ok(None) => return Ok(ReaderEnd::Finished),
                Err(status) => {
                    tracing::debug!(%status, "Localize input failed");
                    return Err(FusionError::ClientGone);
                }
            };
            received += 1;
            match message.input {
                None => {
                    return Err(FusionError::InvalidMessage(format!(
                        "message {received} is empty: expected a frame, a hall_sample or end"
                    )));
                }
                Some(v1::session_input::Input::Start(_)) => {
                    return Err(FusionError::OutOfOrder(format!(
                        "message {received} is a second `start`: a Localize stream has one start, first; open a new \
                         stream for a new session"
                    )));
                }
                Some(v1::session_input::Input::End(_)) => return Ok(ReaderEnd::Finished),
                Some(v1::session_input::Input::Frame(frame)) => {
                    self.metrics.frames.inc();
                    let arrived = Instant::now();
                    let (seq, ts) = (frame.sequence, frame.timestamp_ns);
                    if self.recording.is_some() {
                        self.record(RecordItem::Frame(frame.clone()), seq, ts).await?;
                    }
                    if (frame.width, frame.height) != camera {
                        let e = InBand {
                            code: v1::ErrorCode::InvalidArgument,
                            reason: "frame_size",
                            message: format!(
                                "frame {seq}: {}x{} does not match the session's camera ({}x{})",
                                frame.width, frame.height, camera.0, camera.1
                            ),
                            sequence: seq,
                            timestamp_ns: ts,
                        };
                        self.event(Event::Error(e)).await?;
                        continue;
                    }
                    let samples_before = self.counts.samples_forwarded.load(Ordering::Relaxed);
                    self.event(Event::Frame(FrameMeta { sequence: seq, received: arrived, samples_before })).await?;
                    self.counts.frames_forwarded.fetch_add(1, Ordering::Relaxed);
                    self.metrics.frames_in_flight.add(1);
                    let input = v1::PreprocessInput { input: Some(v1::preprocess_input::Input::Frame(frame)) };
                    if self.pre_tx.send(input).await.is_err() {
                        return Ok(ReaderEnd::DownstreamClosed);
                    }
                }
                Some(v1::session_input::Input::HallSample(sample)) => {
                    self.metrics.samples.inc();
                    let (seq, ts) = (sample.sequence, sample.timestamp_ns);
                    if self.recording.is_some() {
                        self.record(RecordItem::Hall(sample.clone()), seq, ts).await?;
                    }
                    let Some(tx) = &self.mag_tx else {
                        let e = InBand {
                            code: v1::ErrorCode::FailedPrecondition,
                            reason: "no_magnetics",
                            message: format!(
                                "sample {seq}: this session has no sensor layout, so Hall samples cannot be used \
                                 (send the layout in start)"
                            ),
                            sequence: seq,
                            timestamp_ns: ts,
                        };
                        self.event(Event::Error(e)).await?;
                        continue;
                    };
                    self.counts.samples_forwarded.fetch_add(1, Ordering::Relaxed);
                    self.metrics.samples_in_flight.add(1);
                    let input = v1::TrackInput { input: Some(v1::track_input::Input::Sample(sample)) };
                    if tx.send(input).await.is_err() {
                        return Ok(ReaderEnd::DownstreamClosed);
                    }
                }
            }
        }
    }
}

async fn next_magnetic(stream: &mut Option<Streaming<v1::MagneticPose>>) -> Result<Option<v1::MagneticPose>, Status> {
    match stream {
        Some(s) => s.message().await,
        None => std::future::pending().await,
    }
}

struct Joiner {
    core: SessionCore,
    pre: Streaming<v1::FrameFeatures>,
    mag: Option<Streaming<v1::MagneticPose>>,
    out: Out,
    engine: Engine,
    recording: Option<Recording>,
    counts: Arc<Counts>,
    metrics: FusionMetrics,
    every_frame: bool,
    names: (String, String),
    /// Capacity of the local queue of reader events.
    queue_cap: usize,
    /// Longest wait for the first valid fit.
    magnetic_timeout: Duration,
    /// Whether the preprocessing service closed its stream after answering every frame.
    pre_done: bool,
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
                let _ = self.out.send(Ok(session::error_estimate(&e, self.core.model_version()))).await;
            }
        }
        self.out.send(Ok(estimate)).await.map_err(|_| FusionError::ClientGone)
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

    async fn on_magnetic(&mut self, m: Result<Option<v1::MagneticPose>, Status>) -> Result<(), FusionError> {
        let pose = match m {
            Ok(Some(p)) => p,
            Ok(None) => {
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
            Err(status) => return Err(FusionError::downstream(&self.names.1, "failed mid-session", &status)),
        };
        self.counts.samples_answered.fetch_add(1, Ordering::Relaxed);
        self.metrics.samples_in_flight.add(-1);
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
            return Err(FusionError::Internal(format!(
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
        // Every sample forwarded before this frame is answered before its step.
        while self.mag.is_some() && self.counts.samples_answered.load(Ordering::Relaxed) < meta.samples_before {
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
        match self.core.end_keyframe(work, done) {
            Ok(estimate) => self.send(estimate, Some(meta.received)).await,
            Err(e) => self.emit_error(e).await,
        }
    }

    async fn run(mut self, mut events: mpsc::Receiver<Event>) -> Result<(), FusionError> {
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
                f = self.pre.message(), if !self.pre_done => {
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
                        Err(status) => {
                            return Err(FusionError::downstream(&self.names.0, "failed mid-session", &status));
                        }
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
                                    return Err(FusionError::Internal(format!(
                                        "{} answered frame {} that was not sent", self.names.0, features.sequence
                                    )));
                                }
                            }
                        },
                    };
                    self.on_features(meta, features).await?;
                }
                else => return Err(FusionError::Internal("the session's joiner has nothing left to wait for".into())),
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
        match self.pre.message().await {
            Ok(None) => Ok(()),
            Ok(Some(f)) => {
                Err(FusionError::Internal(format!("{} answered frame {} that was not sent", self.names.0, f.sequence)))
            }
            Err(status) => Err(FusionError::downstream(&self.names.0, "failed at the end of the session", &status)),
        }
    }
}

impl Inner {
    /// Runs a started session to its end and sends its final status.
    async fn run_session(
        self: Arc<Self>,
        opened: Opened,
        inbound: Streaming<v1::SessionInput>,
        out: Out,
        slot: (tokio::sync::OwnedSemaphorePermit, capsule_service::metrics::GaugeGuard),
    ) {
        let Opened { setup, model, pre_tx, pre_rx, mag, recording } = opened;
        let counts = Arc::new(Counts::default());
        let queue_cap = self.config.frame_queue + 4;
        let (events_tx, events_rx) = mpsc::channel(queue_cap);
        let (mag_tx, mag_rx) = match mag {
            Some((tx, rx)) => (Some(tx), Some(rx)),
            None => (None, None),
        };
        let reader = Reader {
            setup: setup.clone(),
            pre_tx,
            mag_tx,
            events: events_tx,
            recording: recording.clone(),
            counts: counts.clone(),
            metrics: self.metrics.clone(),
        };
        let core = SessionCore::new(
            model,
            setup.clone(),
            Duration::from_millis(self.config.magnetic_timeout_ms),
            self.config.max_pending_magnetic,
        );
        let joiner = Joiner {
            core,
            pre: pre_rx,
            mag: mag_rx,
            out: out.clone(),
            engine: self.engine.clone(),
            recording: recording.clone(),
            counts: counts.clone(),
            metrics: self.metrics.clone(),
            every_frame: self.config.estimate_every_frame,
            names: (self.downstream.preprocess_name.clone(), self.downstream.magloc_name.clone()),
            queue_cap,
            magnetic_timeout: Duration::from_millis(self.config.magnetic_timeout_ms),
            pre_done: false,
        };
        let mut reader = Box::pin(reader.run(inbound));
        let mut joiner = Box::pin(joiner.run(events_rx));
        let shutdown = self.shutdown.clone();
        let result = tokio::select! {
            biased;
            () = shutdown.wait() => Err(FusionError::ShuttingDown),
            r = &mut reader => match r {
                Ok(ReaderEnd::Finished) => tokio::select! {
                    biased;
                    () = shutdown.wait() => Err(FusionError::ShuttingDown),
                    j = &mut joiner => j,
                },
                Ok(ReaderEnd::DownstreamClosed) => match tokio::time::timeout(DOWNSTREAM_ERROR_WAIT, &mut joiner).await {
                    Ok(Err(e)) => Err(e),
                    _ => Err(FusionError::Unavailable(format!(
                        "{} or {} closed the session's stream",
                        self.downstream.preprocess_name, self.downstream.magloc_name
                    ))),
                },
                Err(e) => Err(e),
            },
            j = &mut joiner => j,
        };
        // Dropping both closes the downstream streams.
        drop(reader);
        drop(joiner);
        let unanswered = |f: &AtomicU64, a: &AtomicU64| {
            i64::try_from(f.load(Ordering::Relaxed).saturating_sub(a.load(Ordering::Relaxed))).unwrap_or(0)
        };
        self.metrics.frames_in_flight.add(-unanswered(&counts.frames_forwarded, &counts.frames_answered));
        self.metrics.samples_in_flight.add(-unanswered(&counts.samples_forwarded, &counts.samples_answered));
        if let Some(r) = recording
            && let Ok(recorder) = Arc::try_unwrap(r.recorder)
        {
            let path = recorder.path().display().to_string();
            match recorder.finish().await {
                Ok(n) => tracing::info!(%path, messages = n, "recording finished"),
                Err(e) => {
                    self.metrics.recording_errors.inc();
                    tracing::warn!(%path, error = %e, "recording failed");
                }
            }
        }
        // The slot is free before the client can see the stream end, so it may open another.
        drop(slot);
        match result {
            Ok(()) => {
                self.metrics.ended(None);
                tracing::info!("session ended");
            }
            Err(FusionError::ClientGone) => {
                self.metrics.ended(Some(tonic::Code::Cancelled));
                tracing::info!("session ended: the client went away");
            }
            Err(e) => {
                let status = Status::from(e);
                self.metrics.ended(Some(status.code()));
                tracing::info!(code = ?status.code(), message = status.message(), "session ended");
                let _ = tokio::time::timeout(FINAL_STATUS_WAIT, out.send(Err(status))).await;
            }
        }
    }
}

#[tonic::async_trait]
impl Fusion for FusionService {
    type LocalizeStream = ReceiverStream<Result<v1::PoseEstimate, Status>>;

    async fn localize(
        &self,
        request: Request<Streaming<v1::SessionInput>>,
    ) -> Result<Response<Self::LocalizeStream>, Status> {
        let inner = &self.inner;
        let permit = match inner.sessions.clone().try_acquire_owned() {
            Ok(p) => p,
            Err(_) => {
                inner.metrics.sessions_refused.inc();
                inner.metrics.ended(Some(tonic::Code::ResourceExhausted));
                return Err(FusionError::too_many_sessions(inner.config.max_sessions).into());
            }
        };
        let active = inner.metrics.sessions_active.track();
        let peer = request.remote_addr().map(|a| a.to_string()).unwrap_or_default();
        let number = inner.next_session.fetch_add(1, Ordering::Relaxed);
        let mut inbound = request.into_inner();
        let opened = match inner.open(&mut inbound).await {
            Ok(o) => o,
            Err(e) => {
                let status = Status::from(e);
                inner.metrics.ended(Some(status.code()));
                tracing::info!(%peer, code = ?status.code(), message = status.message(), "session refused");
                return Err(status);
            }
        };
        inner.metrics.sessions.inc();
        let span = tracing::info_span!("localize", session_id = %opened.setup.session_id, number, %peer, model = opened.model.version());
        let (tx, rx) = mpsc::channel(inner.config.response_queue);
        let me = inner.clone();
        tokio::spawn(
            async move {
                tracing::info!("session started");
                me.run_session(opened, inbound, tx, (permit, active)).await;
            }
            .instrument(span),
        );
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    async fn get_info(&self, _request: Request<v1::GetInfoRequest>) -> Result<Response<v1::FusionInfo>, Status> {
        let inner = &self.inner;
        let max = inner.config.max_sessions;
        let active = max.saturating_sub(inner.sessions.available_permits());
        Ok(Response::new(v1::FusionInfo {
            model_versions: inner.models.versions(),
            default_model_version: inner.models.default_version().to_string(),
            max_sessions: u32::try_from(max).unwrap_or(u32::MAX),
            active_sessions: u32::try_from(active).unwrap_or(u32::MAX),
        }))
    }
}

/// What the preprocessing service is asked for on a session of `model`: the complete
/// configuration its manifest records (`training.preprocess`), so that the model sees the
/// features it was trained on whatever that service's defaults. Bundles from before it was
/// recorded get the network's input size and bins and the trained keyframe threshold over the
/// service's defaults (the loader warns about them).
pub fn preprocess_config_for(model: &capsule_model::Model) -> v1::PreprocessConfig {
    let manifest = model.manifest();
    if let Some(record) = &manifest.training.preprocess {
        return capsule_wire::vision::settings_to_proto(record);
    }
    let c = model.config();
    v1::PreprocessConfig {
        output_width: u32::try_from(c.flow_width).ok(),
        output_height: u32::try_from(c.flow_height).ok(),
        bins: Some(c.bins),
        keyframe_threshold_px: manifest
            .training
            .hyperparameters
            .get("keyframe_threshold_px")
            .and_then(serde_json::Value::as_f64)
            .filter(|t| t.is_finite() && *t >= 0.0),
        ..Default::default()
    }
}
