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
//!
//! | module | owns |
//! | --- | --- |
//! | `downstream` | the downstream pools, and opening a session (start, downstream streams, recording) |
//! | `link` | a session's stream to one downstream service: inputs forwarded and kept until answered, failover to another replica |
//! | `reader` | the client's messages to the downstream streams and the recording |
//! | `joiner` | downstream results joined, model steps, estimates out |
//! | `supervise` | reader and joiner together, the session's end and its final status |

mod downstream;
mod joiner;
mod link;
mod reader;
mod supervise;

pub use downstream::Downstream;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Instant;

use capsule_proto::v1;
use capsule_proto::v1::fusion_server::Fusion;
use capsule_service::Shutdown;
use capsule_service::stream::{Responses, StreamSlots};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use crate::config::Config;
use crate::convert::SessionSetup;
use crate::engine::Engine;
use crate::error::{FusionError, InBand};
use crate::filter::Estimator;
use crate::library::LiveModels;
use crate::metrics::FusionMetrics;
use crate::recorder::{RecordItem, Recorder};
use crate::resume::{self, Lease, ResumeStore, Snapshot, Token};
use crate::session::SessionCore;

type Out = Responses<v1::PoseEstimate>;

struct Inner {
    config: Config,
    /// The models new sessions get (swapped when the registry changes; a session keeps the
    /// model it started with).
    models: LiveModels,
    engine: Engine,
    downstream: Downstream,
    slots: StreamSlots,
    metrics: FusionMetrics,
    shutdown: Shutdown,
    next_session: AtomicU64,
    catalog: Option<crate::catalog::Catalog>,
    /// The resume directory (`--resume-dir`), if sessions are snapshotted.
    resume: Option<Arc<ResumeStore>>,
    /// The live view (`--foxglove-addr`), if sessions are shown live.
    live: Option<Arc<crate::live::LiveView>>,
}

/// The service state shared by every call. Cheap to clone.
#[derive(Clone)]
pub struct FusionService {
    inner: Arc<Inner>,
}

impl std::fmt::Debug for FusionService {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FusionService")
            .field("models", &self.inner.models.current().versions())
            .field("max_sessions", &self.inner.config.max_sessions)
            .finish_non_exhaustive()
    }
}

impl FusionService {
    /// A service configured by `config`, serving `models`, counting into `metrics`, ending
    /// sessions on `shutdown`. Must be called inside a tokio runtime (it starts the batcher).
    pub fn new(
        config: &Config,
        models: LiveModels,
        downstream: Downstream,
        metrics: FusionMetrics,
        shutdown: Shutdown,
        catalog: Option<crate::catalog::Catalog>,
    ) -> Self {
        let engine = Engine::start(config.inference_jobs, config.max_batch, config.max_sessions, metrics.clone());
        Self {
            inner: Arc::new(Inner {
                config: config.clone(),
                models,
                engine,
                downstream,
                slots: StreamSlots::new(
                    "Localize sessions",
                    config.max_sessions,
                    metrics.sessions_refused.clone(),
                    metrics.sessions_active.clone(),
                )
                .with_identity_limit(config.max_sessions_per_identity),
                metrics,
                shutdown,
                next_session: AtomicU64::new(1),
                catalog,
                resume: None,
                live: None,
            }),
        }
    }

    /// Snapshots every session into `store` (resume tokens, `SessionStart.resume_token`). Call
    /// before serving.
    pub fn with_resume(mut self, store: Option<Arc<ResumeStore>>) -> Self {
        if let Some(inner) = Arc::get_mut(&mut self.inner) {
            inner.resume = store;
        }
        self
    }

    /// Shows every session on the live view (`--foxglove-addr`). Call before serving.
    pub fn with_live(mut self, live: Option<Arc<crate::live::LiveView>>) -> Self {
        if let Some(inner) = Arc::get_mut(&mut self.inner) {
            inner.live = live;
        }
        self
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
    model: Estimator,
    /// The queue of frames for the `Process` stream, and the stream (on the replica it was
    /// opened on, which it keeps to its end unless that replica fails).
    pre_tx: mpsc::Sender<v1::PreprocessInput>,
    pre: link::Link<v1::PreprocessInput, v1::FrameFeatures>,
    mag: Option<(mpsc::Sender<v1::TrackInput>, link::Link<v1::TrackInput, v1::MagneticPose>)>,
    recording: Option<Recording>,
    /// The session's entry in the session store, when the service keeps one.
    log: Option<Arc<crate::catalog::SessionLog>>,
    /// Its channels on the live view, when the service has one.
    live: Option<Arc<crate::live::LiveSession>>,
    /// Its snapshots, when the service keeps them.
    resume: Option<SessionResume>,
}

/// A session's resuming: its token and lock, and for a resumed session what it continues from.
struct SessionResume {
    token: Token,
    lease: Lease,
    /// The original start (what every snapshot carries).
    start: v1::SessionStart,
    identity: Option<String>,
    /// A resumed session: its snapshot, and its core rebuilt from it (with whether its EKF
    /// restarted).
    from: Option<(Snapshot, SessionCore, bool)>,
    /// Why the magnetic localizer refused the snapshot's checkpoint, when it did: its `Track`
    /// stream then restarted from the last well-fitted sample (self-calibration relearnt).
    magnetic_state_refused: Option<String>,
}

#[tonic::async_trait]
impl Fusion for FusionService {
    type LocalizeStream = ReceiverStream<Result<v1::PoseEstimate, Status>>;

    async fn localize(
        &self,
        request: Request<Streaming<v1::SessionInput>>,
    ) -> Result<Response<Self::LocalizeStream>, Status> {
        let inner = &self.inner;
        // The caller's identity, when the server authenticates (capsule_service::auth).
        let identity = request.extensions().get::<capsule_service::auth::Identity>().map(|i| i.name.clone());
        let slot = match inner.slots.acquire_for(identity.as_deref()) {
            Ok(s) => s,
            Err(e) => {
                inner.metrics.ended(Some(tonic::Code::ResourceExhausted));
                return Err(FusionError::from(e).into());
            }
        };
        let peer = request.remote_addr().map(|a| a.to_string()).unwrap_or_default();
        let number = inner.next_session.fetch_add(1, Ordering::Relaxed);
        // The client's credential, passed on to the downstream services unless fusion has its own.
        let credential = request.metadata().get("authorization").cloned();
        let mut inbound = request.into_inner();
        let opened = match inner.open(&mut inbound, credential, identity.as_deref()).await {
            Ok(mut o) => {
                o.log = inner.catalog.as_ref().map(|c| {
                    let recording = o.recording.as_ref().map(|r| r.recorder.path());
                    Arc::new(c.start(&o.setup, o.model.version(), identity.as_deref(), recording))
                });
                o.live = inner.live.as_ref().map(|v| Arc::new(v.session(&o.setup.session_id)));
                o
            }
            Err(e) => {
                let status = Status::from(e);
                inner.metrics.ended(Some(status.code()));
                tracing::info!(%peer, code = ?status.code(), message = status.message(), "session refused");
                return Err(status);
            }
        };
        inner.metrics.sessions.inc();
        // What the client needs to resume, in the response's initial metadata.
        let mut resume_metadata = Vec::new();
        if let Some(r) = &opened.resume {
            resume_metadata.push((resume::TOKEN_METADATA, r.token.hex()));
            if let Some((snap, _, _)) = &r.from {
                inner.metrics.resumed.inc();
                resume_metadata.push((resume::AFTER_FRAME_METADATA, snap.after_frame.to_string()));
                if let Some(s) = snap.after_sample {
                    resume_metadata.push((resume::AFTER_SAMPLE_METADATA, s.to_string()));
                }
                tracing::info!(session_id = %opened.setup.session_id, after_frame = snap.after_frame, after_sample = ?snap.after_sample, resumes = snap.resumes + 1, "session resumed from its snapshot");
            }
        }
        let uid = opened.log.as_ref().map(|l| l.uid().to_string()).unwrap_or_default();
        let span = tracing::info_span!("localize", session_id = %opened.setup.session_id, number, %peer, model = opened.model.version(), store_uid = %uid);
        let me = inner.clone();
        let responses =
            slot.serve_to_end(inner.config.response_queue, inner.shutdown.clone(), span, move |out| async move {
                tracing::info!("session started");
                me.run_session(opened, inbound, out).await
            });
        let mut response = Response::new(responses);
        for (key, value) in resume_metadata {
            if let Ok(v) = tonic::metadata::AsciiMetadataValue::try_from(value) {
                response.metadata_mut().insert(key, v);
            }
        }
        Ok(response)
    }

    async fn get_info(&self, _request: Request<v1::GetInfoRequest>) -> Result<Response<v1::FusionInfo>, Status> {
        let inner = &self.inner;
        let max = inner.slots.limit();
        let active = inner.slots.in_use();
        let models = inner.models.current();
        Ok(Response::new(v1::FusionInfo {
            model_versions: models.versions(),
            default_model_version: models.default_version().to_string(),
            max_sessions: u32::try_from(max).unwrap_or(u32::MAX),
            active_sessions: u32::try_from(active).unwrap_or(u32::MAX),
        }))
    }

    async fn reload_models(
        &self,
        request: Request<v1::ReloadModelsRequest>,
    ) -> Result<Response<v1::ReloadModelsResponse>, Status> {
        let identity = request.extensions().get::<capsule_service::auth::Identity>().map(|i| i.name.clone());
        let outcome = self.inner.models.rescan(false).await.map_err(FusionError::Precondition)?;
        let r = &outcome.report;
        tracing::info!(
            identity = identity.as_deref().unwrap_or("anonymous"),
            loaded = r.loaded.len(),
            unloaded = r.unloaded.len(),
            failed = r.failed.len(),
            "models reloaded on request"
        );
        let problems = |list: &[(String, String)]| {
            list.iter()
                .map(|(bundle, reason)| v1::BundleProblem { bundle: bundle.clone(), reason: reason.clone() })
                .collect()
        };
        Ok(Response::new(v1::ReloadModelsResponse {
            loaded: r.loaded.clone(),
            unloaded: r.unloaded.iter().map(|(v, _)| v.clone()).collect(),
            failed: problems(&r.failed),
            standby: problems(&r.standby),
            model_versions: outcome.versions,
            default_model_version: outcome.default_version,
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
