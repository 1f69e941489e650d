//! The `capsule.v1.MagneticLocalizer` gRPC service.

use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;

use capsule_proto::v1;
use capsule_proto::v1::magnetic_localizer_server::MagneticLocalizer;
use capsule_service::stream::{self, Responses, StreamError, StreamLimits, StreamSlots};
use capsule_service::{CallLimit, CpuPool, Shutdown};
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};

use crate::config::{Config, SolverDefaults};
use crate::error::{MaglocError, SERVICE};
use crate::metrics::MaglocMetrics;
use crate::session::{self, TrackSession};

/// The service state shared by every call.
#[derive(Debug, Clone)]
pub struct MaglocService {
    defaults: Arc<SolverDefaults>,
    pool: CpuPool,
    slots: StreamSlots,
    limits: StreamLimits,
    metrics: MaglocMetrics,
    shutdown: Shutdown,
    locate_calls: CallLimit,
}

impl MaglocService {
    /// A service configured by `config`, counting into `metrics`, ending streams on `shutdown`.
    pub fn new(config: &Config, metrics: MaglocMetrics, shutdown: Shutdown) -> Self {
        let pool = if config.cpu_jobs == 0 { CpuPool::per_core() } else { CpuPool::new(config.cpu_jobs) };
        let limits = StreamLimits {
            max_streams: config.max_streams,
            response_buffer: config.response_buffer,
            start_timeout: Duration::from_millis(config.start_timeout_ms),
            idle_timeout: Duration::from_millis(config.idle_timeout_ms),
        };
        let slots = StreamSlots::new(
            "Track streams",
            limits.max_streams,
            metrics.streams_refused.clone(),
            metrics.streams_active.clone(),
        );
        let locate_calls = CallLimit::new("Locate", "--max-concurrent-locate", config.max_concurrent_locate);
        Self { defaults: Arc::new(config.solver.clone()), pool, slots, limits, metrics, shutdown, locate_calls }
    }
}

type PoseStream = Pin<Box<dyn Stream<Item = Result<v1::MagneticPose, Status>> + Send>>;

/// Reads the first message, which must be a valid `start`.
async fn read_start(
    inbound: &mut Streaming<v1::TrackInput>,
    timeout: Duration,
    defaults: &SolverDefaults,
    pool: &CpuPool,
    metrics: &MaglocMetrics,
) -> Result<TrackSession, MaglocError> {
    let first = stream::read_start(inbound, timeout, "Track").await?;
    match first.input {
        Some(v1::track_input::Input::Start(start)) => {
            let defaults = defaults.clone();
            let resuming = !start.resume_state.is_empty();
            // Validating a layout (and building differentiation operators) is CPU work too.
            let session = pool.run(move || session::start(&start, &defaults)).await?;
            match &session {
                Ok(_) if resuming => metrics.streams_resumed.inc(),
                Err(MaglocError::InvalidResumeState(_)) => metrics.resume_refused.inc(),
                _ => {}
            }
            session
        }
        Some(v1::track_input::Input::Checkpoint(_)) => Err(StreamError::OutOfOrder(
            "the first message of a Track stream must be `start` (with the sensor layout); got a checkpoint request"
                .into(),
        )
        .into()),
        Some(v1::track_input::Input::Sample(s)) => Err(StreamError::OutOfOrder(format!(
            "the first message of a Track stream must be `start` (with the sensor layout); got sample {}",
            s.sequence
        ))
        .into()),
        None => {
            Err(StreamError::InvalidMessage("the first message of a Track stream is empty; it must be `start`".into())
                .into())
        }
    }
}

impl MaglocService {
    /// Answers every message of a started stream until the client ends it, it fails, or the
    /// server shuts down; the error, if any, is the stream's final status.
    async fn run_stream(
        self,
        mut session: TrackSession,
        mut inbound: Streaming<v1::TrackInput>,
        out: Responses<v1::MagneticPose>,
    ) -> Result<(), Status> {
        let mut received: u64 = 1;
        loop {
            let message = stream::next_input(&mut inbound, &self.shutdown, SERVICE, self.limits.idle_timeout).await?;
            received += 1;
            let sample = match message {
                None => return Ok(()),
                Some(v1::TrackInput { input: Some(v1::track_input::Input::Sample(sample)) }) => sample,
                Some(v1::TrackInput { input: Some(v1::track_input::Input::Checkpoint(request)) }) => {
                    // A little over a kilobyte copied out, no fit: cheap enough for this task.
                    self.metrics.checkpoints.inc();
                    if let Err(e) = out.send(session::checkpoint(&session, &request)).await {
                        return e.outcome(SERVICE);
                    }
                    continue;
                }
                Some(v1::TrackInput { input: Some(v1::track_input::Input::Start(_)) }) => {
                    return Err(StreamError::OutOfOrder(format!(
                        "message {received} is a second `start`: a Track stream has one start, first; open a new stream to change the layout"
                    ))
                    .into());
                }
                Some(v1::TrackInput { input: None }) => {
                    return Err(StreamError::InvalidMessage(format!(
                        "message {received} is empty: expected a sample or a checkpoint request"
                    ))
                    .into());
                }
            };
            self.metrics.samples.inc();
            let job = self.pool.run_timed(move || {
                let (pose, outcome) = session::answer(&mut session, &sample);
                (session, pose, outcome)
            });
            let ((back, pose, outcome), timing) = job.await.map_err(MaglocError::from)?;
            session = back;
            self.metrics.cpu_wait.record(timing.queued);
            if pose.status != v1::FitStatus::Rejected as i32 {
                self.metrics.fit_latency.record(Duration::from_nanos(pose.fit_latency_ns));
            }
            self.metrics.outcome(outcome);
            // A full queue means the client is not reading: wait (backpressure), unless the
            // server is stopping.
            if let Err(e) = out.send(pose).await {
                return e.outcome(SERVICE);
            }
        }
    }
}

#[tonic::async_trait]
impl MagneticLocalizer for MaglocService {
    type TrackStream = PoseStream;

    async fn track(&self, request: Request<Streaming<v1::TrackInput>>) -> Result<Response<Self::TrackStream>, Status> {
        let slot = self.slots.acquire().map_err(MaglocError::from)?;
        let peer = request.remote_addr().map(|a| a.to_string()).unwrap_or_default();
        let mut inbound = request.into_inner();
        let session =
            read_start(&mut inbound, self.limits.start_timeout, &self.defaults, &self.pool, &self.metrics).await?;
        self.metrics.streams_opened.inc();
        let span = tracing::info_span!("track", %peer);
        let me = self.clone();
        let responses = slot.serve(self.limits.response_buffer, self.shutdown.clone(), span, move |out| {
            me.run_stream(session, inbound, out)
        });
        Ok(Response::new(Box::pin(responses)))
    }

    async fn locate(&self, request: Request<v1::LocateRequest>) -> Result<Response<v1::MagneticPose>, Status> {
        self.metrics.locate_requests.inc();
        // Held until the fit is answered or the call is cancelled (dropped with this future).
        let _place = self.locate_calls.try_enter()?;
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
