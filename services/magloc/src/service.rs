//! The `capsule.v1.MagneticLocalizer` gRPC service.

use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;

use capsule_proto::v1;
use capsule_proto::v1::magnetic_localizer_server::MagneticLocalizer;
use capsule_service::{CpuPool, Shutdown};
use tokio::sync::{Semaphore, mpsc};
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument as _;

use crate::config::{Config, SolverDefaults};
use crate::error::MaglocError;
use crate::metrics::MaglocMetrics;
use crate::session::{self, TrackSession};

/// The service state shared by every call.
#[derive(Debug, Clone)]
pub struct MaglocService {
    defaults: Arc<SolverDefaults>,
    pool: CpuPool,
    streams: Arc<Semaphore>,
    max_streams: usize,
    response_buffer: usize,
    start_timeout: Duration,
    metrics: MaglocMetrics,
    shutdown: Shutdown,
}

impl MaglocService {
    /// A service configured by `config`, counting into `metrics`, ending streams on `shutdown`.
    pub fn new(config: &Config, metrics: MaglocMetrics, shutdown: Shutdown) -> Self {
        let pool = if config.cpu_jobs == 0 { CpuPool::per_core() } else { CpuPool::new(config.cpu_jobs) };
        Self {
            defaults: Arc::new(config.solver.clone()),
            pool,
            streams: Arc::new(Semaphore::new(config.max_streams)),
            max_streams: config.max_streams,
            response_buffer: config.response_buffer.max(1),
            start_timeout: Duration::from_millis(config.start_timeout_ms),
            metrics,
            shutdown,
        }
    }
}

type PoseStream = Pin<Box<dyn Stream<Item = Result<v1::MagneticPose, Status>> + Send>>;

/// Reads the first message, which must be a valid `start`.
async fn read_start(
    inbound: &mut Streaming<v1::TrackInput>,
    timeout: Duration,
    defaults: &SolverDefaults,
    pool: &CpuPool,
) -> Result<TrackSession, MaglocError> {
    let first = match tokio::time::timeout(timeout, inbound.message()).await {
        Err(_) => {
            return Err(MaglocError::InvalidStart(format!(
                "no start message within {} ms: the first message of a Track stream must be `start`",
                timeout.as_millis()
            )));
        }
        Ok(Err(status)) => {
            return Err(MaglocError::InvalidStart(format!("reading the start message failed: {}", status.message())));
        }
        Ok(Ok(None)) => {
            return Err(MaglocError::InvalidStart(
                "the stream ended before its start message: the first message of a Track stream must be `start`".into(),
            ));
        }
        Ok(Ok(Some(m))) => m,
    };
    match first.input {
        Some(v1::track_input::Input::Start(start)) => {
            let defaults = defaults.clone();
            // Validating a layout (and building differentiation operators) is CPU work too.
            pool.run(move || session::start(&start, &defaults)).await?
        }
        Some(v1::track_input::Input::Sample(s)) => Err(MaglocError::InvalidStart(format!(
            "the first message of a Track stream must be `start` (with the sensor layout); got sample {}",
            s.sequence
        ))),
        None => {
            Err(MaglocError::InvalidStart("the first message of a Track stream is empty; it must be `start`".into()))
        }
    }
}

impl MaglocService {
    /// Answers every message of a started stream until the client ends it, it fails, or the
    /// server shuts down.
    async fn run_stream(
        self,
        mut session: TrackSession,
        mut inbound: Streaming<v1::TrackInput>,
        tx: mpsc::Sender<Result<v1::MagneticPose, Status>>,
    ) {
        let mut received: u64 = 1;
        loop {
            let message = tokio::select! {
                biased;
                () = self.shutdown.wait() => {
                    let _ = tx.send(Err(MaglocError::ShuttingDown.into())).await;
                    return;
                }
                m = inbound.message() => m,
            };
            received += 1;
            let sample = match message {
                Ok(None) => return,
                Err(status) => {
                    // The client reset or sent garbage; tell it if it is still listening.
                    tracing::debug!(%status, "Track input failed");
                    let _ = tx.send(Err(status)).await;
                    return;
                }
                Ok(Some(v1::TrackInput { input: Some(v1::track_input::Input::Sample(sample)) })) => sample,
                Ok(Some(v1::TrackInput { input: Some(v1::track_input::Input::Start(_)) })) => {
                    let e = MaglocError::OutOfOrder(format!(
                        "message {received} is a second `start`: a Track stream has one start, first; open a new stream to change the layout"
                    ));
                    let _ = tx.send(Err(e.into())).await;
                    return;
                }
                Ok(Some(v1::TrackInput { input: None })) => {
                    let e = MaglocError::OutOfOrder(format!("message {received} is empty: expected a sample"));
                    let _ = tx.send(Err(e.into())).await;
                    return;
                }
            };
            self.metrics.samples.inc();
            let job = self.pool.run_timed(move || {
                let (pose, outcome) = session::answer(&mut session, &sample);
                (session, pose, outcome)
            });
            let ((back, pose, outcome), timing) = match job.await {
                Ok(done) => done,
                Err(e) => {
                    let _ = tx.send(Err(MaglocError::from(e).into())).await;
                    return;
                }
            };
            session = back;
            self.metrics.cpu_wait.record(timing.queued);
            if pose.status != v1::FitStatus::Rejected as i32 {
                self.metrics.fit_latency.record(Duration::from_nanos(pose.fit_latency_ns));
            }
            self.metrics.outcome(outcome);
            // A full queue means the client is not reading: wait (backpressure), unless the
            // server is stopping.
            tokio::select! {
                biased;
                () = self.shutdown.wait() => {
                    let _ = tx.try_send(Err(MaglocError::ShuttingDown.into()));
                    return;
                }
                sent = tx.send(Ok(pose)) => if sent.is_err() { return },
            }
        }
    }
}

#[tonic::async_trait]
impl MagneticLocalizer for MaglocService {
    type TrackStream = PoseStream;

    async fn track(&self, request: Request<Streaming<v1::TrackInput>>) -> Result<Response<Self::TrackStream>, Status> {
        let permit = match self.streams.clone().try_acquire_owned() {
            Ok(p) => p,
            Err(_) => {
                self.metrics.streams_refused.inc();
                return Err(MaglocError::TooManyStreams { limit: self.max_streams }.into());
            }
        };
        let active = self.metrics.streams_active.track();
        let peer = request.remote_addr().map(|a| a.to_string()).unwrap_or_default();
        let mut inbound = request.into_inner();
        let session = read_start(&mut inbound, self.start_timeout, &self.defaults, &self.pool).await?;
        self.metrics.streams_opened.inc();
        let (tx, rx) = mpsc::channel(self.response_buffer);
        let span = tracing::info_span!("track", %peer);
        let me = self.clone();
        tokio::spawn(
            async move {
                // The permit and the gauge live as long as the stream, not the handler.
                let _permit = permit;
                let _active = active;
                me.run_stream(session, inbound, tx).await;
            }
            .instrument(span),
        );
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn locate(&self, request: Request<v1::LocateRequest>) -> Result<Response<v1::MagneticPose>, Status> {
        self.metrics.locate_requests.inc();
        let request = request.into_inner();
        let defaults = self.defaults.clone();
        let (result, timing) =
            self.pool.run_timed(move || session::locate(&request, &defaults)).await.map_err(MaglocError::from)?;
        self.metrics.cpu_wait.record(timing.queued);
        let pose = result?;
        self.metrics.fit_latency.record(Duration::from_nanos(pose.fit_latency_ns));
        Ok(Response::new(pose))
    }
}
