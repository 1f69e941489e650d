//! The `capsule.v1.Preprocess` gRPC service.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use capsule_proto::v1;
use capsule_proto::v1::preprocess_server::Preprocess;
use capsule_service::stream::{self, Responses, StreamError, StreamLimits, StreamSlots};
use capsule_service::{CpuPool, Shutdown};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use crate::config::{Config, PipelineDefaults};
use crate::convert;
use crate::error::{PreprocessError, SERVICE};
use crate::metrics::PreprocessMetrics;
use crate::session::{PreprocessSession, StreamCore};

/// The service state shared by every call.
#[derive(Debug, Clone)]
pub struct PreprocessService {
    defaults: Arc<PipelineDefaults>,
    pool: CpuPool,
    slots: StreamSlots,
    limits: StreamLimits,
    metrics: PreprocessMetrics,
    shutdown: Shutdown,
    next_stream_id: Arc<AtomicU64>,
    frame_cpu_deadline: Option<Duration>,
}

impl PreprocessService {
    /// A service configured by `config`, counting into `metrics`, ending streams on `shutdown`.
    pub fn new(config: &Config, metrics: PreprocessMetrics, shutdown: Shutdown) -> Self {
        let pool = if config.cpu_jobs == 0 { CpuPool::per_core() } else { CpuPool::new(config.cpu_jobs) };
        // A Process stream needs no start message (its config is optional): no start timeout,
        // but the idle timeout applies from the first message on.
        let limits = StreamLimits {
            max_streams: config.max_streams,
            response_buffer: config.queue_depth,
            idle_timeout: Duration::from_millis(config.idle_timeout_ms),
            ..StreamLimits::default()
        };
        let slots = StreamSlots::new(
            "Process streams",
            limits.max_streams,
            metrics.streams_refused.clone(),
            metrics.streams_active.clone(),
        );
        Self {
            defaults: Arc::new(config.pipeline.clone()),
            pool,
            slots,
            limits,
            metrics,
            shutdown,
            next_stream_id: Arc::new(AtomicU64::new(1)),
            frame_cpu_deadline: (config.frame_cpu_deadline_ms > 0)
                .then(|| Duration::from_millis(config.frame_cpu_deadline_ms)),
        }
    }

    /// Builds a stream's session from its config (or the defaults) on the CPU pool.
    async fn session(&self, config: Option<v1::PreprocessConfig>) -> Result<StreamCore, PreprocessError> {
        let defaults = self.defaults.clone();
        let given = config.is_some();
        let built = self
            .pool
            .run(move || {
                convert::pipeline_config(&defaults, config.as_ref()).and_then(PreprocessSession::new).and_then(
                    |session| {
                        let vo = defaults.vo_config()?;
                        StreamCore::with_vo_config(session, config.as_ref(), vo)
                    },
                )
            })
            .await?;
        built.map_err(|m| {
            if given {
                PreprocessError::InvalidConfig(format!("invalid config: {m}"))
            } else {
                // The defaults are validated when the service starts.
                StreamError::Internal(format!("the service's default pipeline is invalid: {m}")).into()
            }
        })
    }

    /// Answers every message of a stream until the client ends it, it fails, a protocol
    /// violation ends it, or the server shuts down; the error, if any, is the stream's final
    /// status.
    async fn run_stream(
        self,
        mut inbound: Streaming<v1::PreprocessInput>,
        out: Responses<v1::FrameFeatures>,
    ) -> Result<(), Status> {
        let mut session: Option<StreamCore> = None;
        let mut received: u64 = 0;
        let mut frames: u64 = 0;
        loop {
            let message = stream::next_input(&mut inbound, &self.shutdown, SERVICE, self.limits.idle_timeout).await?;
            let arrived = Instant::now();
            received += 1;
            let input = match message {
                None => return Ok(()),
                Some(v1::PreprocessInput { input: None }) => {
                    return Err(StreamError::InvalidMessage(format!(
                        "message {received} is empty: expected a frame (or a config as the first message)"
                    ))
                    .into());
                }
                Some(v1::PreprocessInput { input: Some(input) }) => input,
            };
            let frame = match input {
                v1::preprocess_input::Input::Config(config) => {
                    if frames > 0 {
                        return Err(StreamError::OutOfOrder(format!(
                            "message {received} is a config after {frames} frame(s): a Process stream may send one \
                             config, as its first message; open a new stream to change the settings"
                        ))
                        .into());
                    }
                    if received > 1 {
                        return Err(StreamError::OutOfOrder(format!(
                            "message {received} is a second config: a Process stream may send one config, as its \
                             first message"
                        ))
                        .into());
                    }
                    session = Some(self.session(Some(config)).await?);
                    continue;
                }
                v1::preprocess_input::Input::Frame(frame) => frame,
            };
            frames += 1;
            self.metrics.frames.inc();
            let mut current = match session.take() {
                Some(s) => s,
                None => self.session(None).await?,
            };
            let deadline = self.frame_cpu_deadline;
            let cancelled_frames = self.metrics.frames_cancelled.clone();
            let job = self.pool.run_cancellable(move |gone| {
                let budget = capsule_vision::budget::Budget::new(deadline, gone);
                let (features, outcome) =
                    capsule_vision::budget::within(budget, || crate::session::answer(&mut current, &frame, arrived));
                if outcome == crate::session::Outcome::Rejected("cancelled") {
                    cancelled_frames.inc();
                }
                (current, features, outcome)
            });
            let ((back, mut features, outcome), timing) = job.await.map_err(PreprocessError::from)?;
            session = Some(back);
            let total = arrived.elapsed();
            if let Some(latency) = features.latency.as_mut() {
                latency.total_ns = u64::try_from(total.as_nanos()).unwrap_or(u64::MAX);
            }
            self.metrics.cpu_wait.record(timing.queued);
            self.metrics.outcome(outcome, total);
            // A full queue means the client is not reading: wait (backpressure), unless the
            // server is stopping.
            if let Err(e) = out.send(features).await {
                return e.outcome(SERVICE);
            }
        }
    }
}

#[tonic::async_trait]
impl Preprocess for PreprocessService {
    type ProcessStream = ReceiverStream<Result<v1::FrameFeatures, Status>>;

    async fn process(
        &self,
        request: Request<Streaming<v1::PreprocessInput>>,
    ) -> Result<Response<Self::ProcessStream>, Status> {
        let slot = self.slots.acquire().map_err(PreprocessError::from)?;
        self.metrics.streams_opened.inc();
        let inbound = request.into_inner();
        let stream_id = self.next_stream_id.fetch_add(1, Ordering::Relaxed);
        let span = tracing::info_span!("process", stream_id);
        let me = self.clone();
        // The slot lives as long as the stream, not the handler, and is released before the
        // client can see the stream end (so it may open another).
        Ok(Response::new(
            slot.serve(self.limits.response_buffer, self.shutdown.clone(), span, move |out| {
                me.run_stream(inbound, out)
            }),
        ))
    }
}
