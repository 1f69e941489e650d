//! The `capsule.v1.Preprocess` gRPC service.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use capsule_proto::v1;
use capsule_proto::v1::preprocess_server::Preprocess;
use capsule_service::{CpuPool, Shutdown};
use tokio::sync::{Semaphore, mpsc};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument as _;

use crate::config::{Config, PipelineDefaults};
use crate::convert;
use crate::error::PreprocessError;
use crate::metrics::PreprocessMetrics;
use crate::session::PreprocessSession;

type Responses = mpsc::Sender<Result<v1::FrameFeatures, Status>>;

/// The service state shared by every call.
#[derive(Debug, Clone)]
pub struct PreprocessService {
    defaults: Arc<PipelineDefaults>,
    pool: CpuPool,
    streams: Arc<Semaphore>,
    max_streams: usize,
    queue_depth: usize,
    metrics: PreprocessMetrics,
    shutdown: Shutdown,
    next_stream_id: Arc<AtomicU64>,
}

impl PreprocessService {
    /// A service configured by `config`, counting into `metrics`, ending streams on `shutdown`.
    pub fn new(config: &Config, metrics: PreprocessMetrics, shutdown: Shutdown) -> Self {
        let pool = if config.cpu_jobs == 0 { CpuPool::per_core() } else { CpuPool::new(config.cpu_jobs) };
        Self {
            defaults: Arc::new(config.pipeline.clone()),
            pool,
            streams: Arc::new(Semaphore::new(config.max_streams)),
            max_streams: config.max_streams,
            queue_depth: config.queue_depth.max(1),
            metrics,
            shutdown,
            next_stream_id: Arc::new(AtomicU64::new(1)),
        }
    }

    /// Builds a stream's session from its config (or the defaults) on the CPU pool.
    async fn session(&self, config: Option<v1::PreprocessConfig>) -> Result<PreprocessSession, PreprocessError> {
        let defaults = self.defaults.clone();
        let given = config.is_some();
        let built = self
            .pool
            .run(move || convert::pipeline_config(&defaults, config.as_ref()).and_then(PreprocessSession::new))
            .await?;
        built.map_err(|m| {
            if given {
                PreprocessError::InvalidConfig(format!("invalid config: {m}"))
            } else {
                // The defaults are validated when the service starts.
                PreprocessError::Internal(format!("the service's default pipeline is invalid: {m}"))
            }
        })
    }

    /// Sends `item` unless the client is gone; waits while the queue is full (backpressure),
    /// unless the server is stopping. Returns whether the stream goes on.
    async fn send(&self, tx: &Responses, item: Result<v1::FrameFeatures, Status>) -> bool {
        tokio::select! {
            biased;
            () = self.shutdown.wait() => {
                let _ = tx.try_send(Err(PreprocessError::ShuttingDown.into()));
                false
            }
            sent = tx.send(item) => sent.is_ok(),
        }
    }

    /// Answers every message of a stream until the client ends it, it fails, a protocol
    /// violation ends it, or the server shuts down.
    async fn run_stream(&self, mut inbound: Streaming<v1::PreprocessInput>, tx: &Responses) {
        let mut session: Option<PreprocessSession> = None;
        let mut received: u64 = 0;
        let mut frames: u64 = 0;
        loop {
            let message = tokio::select! {
                biased;
                () = self.shutdown.wait() => {
                    let _ = tx.send(Err(PreprocessError::ShuttingDown.into())).await;
                    return;
                }
                m = inbound.message() => m,
            };
            let arrived = Instant::now();
            received += 1;
            let input = match message {
                Ok(None) => return,
                Err(status) => {
                    // The client reset or sent garbage; tell it if it is still listening.
                    tracing::debug!(%status, "Process input failed");
                    let _ = tx.send(Err(status)).await;
                    return;
                }
                Ok(Some(v1::PreprocessInput { input: None })) => {
                    let e = PreprocessError::InvalidMessage(format!(
                        "message {received} is empty: expected a frame (or a config as the first message)"
                    ));
                    let _ = tx.send(Err(e.into())).await;
                    return;
                }
                Ok(Some(v1::PreprocessInput { input: Some(input) })) => input,
            };
            let frame = match input {
                v1::preprocess_input::Input::Config(config) => {
                    let e = if frames > 0 {
                        PreprocessError::OutOfOrder(format!(
                            "message {received} is a config after {frames} frame(s): a Process stream may send one \
                             config, as its first message; open a new stream to change the settings"
                        ))
                    } else if received > 1 {
                        PreprocessError::OutOfOrder(format!(
                            "message {received} is a second config: a Process stream may send one config, as its \
                             first message"
                        ))
                    } else {
                        match self.session(Some(config)).await {
                            Ok(s) => {
                                session = Some(s);
                                continue;
                            }
                            Err(e) => e,
                        }
                    };
                    let _ = tx.send(Err(e.into())).await;
                    return;
                }
                v1::preprocess_input::Input::Frame(frame) => frame,
            };
            frames += 1;
            self.metrics.frames.inc();
            let mut current = match session.take() {
                Some(s) => s,
                None => match self.session(None).await {
                    Ok(s) => s,
                    Err(e) => {
                        let _ = tx.send(Err(e.into())).await;
                        return;
                    }
                },
            };
            let job = self.pool.run_timed(move || {
                let (features, outcome) = crate::session::answer(&mut current, &frame, arrived);
                (current, features, outcome)
            });
            let ((back, mut features, outcome), timing) = match job.await {
                Ok(done) => done,
                Err(e) => {
                    let _ = tx.send(Err(PreprocessError::from(e).into())).await;
                    return;
                }
            };
            session = Some(back);
            let total = arrived.elapsed();
            if let Some(latency) = features.latency.as_mut() {
                latency.total_ns = u64::try_from(total.as_nanos()).unwrap_or(u64::MAX);
            }
            self.metrics.cpu_wait.record(timing.queued);
            self.metrics.outcome(outcome, total);
            if !self.send(tx, Ok(features)).await {
                return;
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
        let permit = match self.streams.clone().try_acquire_owned() {
            Ok(p) => p,
            Err(_) => {
                self.metrics.streams_refused.inc();
                return Err(PreprocessError::TooManyStreams { limit: self.max_streams }.into());
            }
        };
        let active = self.metrics.streams_active.track();
        self.metrics.streams_opened.inc();
        let inbound = request.into_inner();
        let (tx, rx) = mpsc::channel(self.queue_depth);
        let stream_id = self.next_stream_id.fetch_add(1, Ordering::Relaxed);
        let span = tracing::info_span!("process", stream_id);
        let me = self.clone();
        tokio::spawn(
            async move {
                // The permit and the gauge live as long as the stream, not the handler, and are
                // released before the client can see the stream end (so it may open another).
                me.run_stream(inbound, &tx).await;
                drop(permit);
                drop(active);
                drop(tx);
            }
            .instrument(span),
        );
        Ok(Response::new(ReceiverStream::new(rx)))
    }
}
