//! A remote client of the cluster: streams a session to `Fusion.Localize` (or Hall samples to
//! `MagneticLocalizer.Track`) over gRPC and collects what comes back, with the end-to-end
//! latency of every pose (from the moment the transport took the keyframe's frame to the
//! moment its estimate arrived).
//!
//! The request stream is fed through a bounded channel, so a chain slower than the client
//! slows the client down (backpressure) instead of buffering without bound.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use capsule_proto::v1;
use capsule_proto::v1::fusion_client::FusionClient;
use capsule_proto::v1::magnetic_localizer_client::MagneticLocalizerClient;
use capsule_service::tls::ClientTls;
use tokio::sync::mpsc;
use tokio_stream::StreamExt as _;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;

use crate::ClusterError;
use crate::session::Input;

/// Messages the client queues ahead of the transport; small, so that the transport's (HTTP/2)
/// flow control is what paces a fast client.
pub const DEFAULT_SEND_BUFFER: usize = 4;

/// How the client paces its inputs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pacing {
    /// As fast as the chain accepts them (backpressure decides the rate).
    AsFastAsPossible,
    /// At the session's own clock (timestamps), scaled by `speed` (1.0: real time).
    RealTime { speed: f64 },
}

/// Options of one streamed session.
#[derive(Debug, Clone)]
pub struct StreamOptions {
    pub pacing: Pacing,
    pub send_buffer: usize,
    /// End the session with an error when nothing arrives for this long (a chain that hangs is
    /// reported, never waited on forever).
    pub idle_timeout: Duration,
    /// Send `end` after the last input (a client that vanishes does not).
    pub send_end: bool,
    /// Bearer token sent as `authorization` metadata (a service started with `--auth-tokens`).
    pub token: Option<String>,
}

impl Default for StreamOptions {
    fn default() -> Self {
        Self {
            pacing: Pacing::AsFastAsPossible,
            send_buffer: DEFAULT_SEND_BUFFER,
            idle_timeout: Duration::from_secs(30),
            send_end: true,
            token: None,
        }
    }
}

/// One estimate as the client received it.
#[derive(Debug, Clone)]
pub struct ReceivedEstimate {
    pub estimate: v1::PoseEstimate,
    /// From the transport taking the frame with the estimate's sequence number to the
    /// estimate's arrival (absent for in-band errors and estimates of no frame the client sent).
    pub latency: Option<Duration>,
    /// From the frame's scheduled send time (its capture time, under real-time pacing) to the
    /// estimate's arrival: includes any time the client was held back by backpressure.
    pub latency_from_schedule: Option<Duration>,
    /// Since the stream started.
    pub received_after: Duration,
}

impl ReceivedEstimate {
    pub fn is_error(&self) -> bool {
        self.estimate.error.is_some()
    }
}

/// Everything a streamed session produced.
#[derive(Debug)]
pub struct StreamReport {
    pub estimates: Vec<ReceivedEstimate>,
    /// How the stream ended: `Ok` when the service closed it after `end`.
    pub status: Result<(), tonic::Status>,
    pub frames_sent: u64,
    pub samples_sent: u64,
    /// Largest delay of a send behind its schedule (real-time pacing; zero otherwise): above a
    /// frame interval, the chain could not keep up and slowed the client.
    pub max_send_lag: Duration,
    pub elapsed: Duration,
    /// The session's resume token (`capsule-resume-token`), from a fusion service started with
    /// `--resume-dir`.
    pub resume_token: Option<String>,
    /// A resumed session: the frame (and sample) it resumed after.
    pub resumed_after: Option<(u64, Option<u64>)>,
}

impl StreamReport {
    /// Estimates carrying a pose.
    pub fn poses(&self) -> impl Iterator<Item = &ReceivedEstimate> {
        self.estimates.iter().filter(|e| e.estimate.error.is_none() && e.estimate.pose.is_some())
    }

    /// In-band errors.
    pub fn errors(&self) -> impl Iterator<Item = &v1::InBandError> {
        self.estimates.iter().filter_map(|e| e.estimate.error.as_ref())
    }

    /// End-to-end latencies of every pose (every frame, from a fusion service answering every
    /// frame).
    pub fn latencies(&self) -> Vec<Duration> {
        self.poses().filter_map(|e| e.latency).collect()
    }

    /// End-to-end latencies of the keyframes' poses (those the network stepped for).
    pub fn keyframe_latencies(&self) -> Vec<Duration> {
        self.poses().filter(|e| e.estimate.keyframe).filter_map(|e| e.latency).collect()
    }
}

/// Times at which the transport took each frame, by sequence number; pruned as estimates
/// arrive, so it holds at most the frames in flight.
#[derive(Debug, Default)]
struct SendTimes {
    frames: BTreeMap<u64, (Instant, Instant)>,
}

/// Connects a channel to `url` (`http://host:port`).
pub async fn connect(url: &str) -> Result<Channel, ClusterError> {
    connect_with(url, &ClientTls::default()).await
}

/// As [`connect`], over TLS when `tls` sets a CA or a client certificate (an `https://` URL).
pub async fn connect_with(url: &str, tls: &ClientTls) -> Result<Channel, ClusterError> {
    let mut endpoint = Channel::from_shared(url.to_string())
        .map_err(|e| ClusterError::Connect { url: url.into(), detail: format!("not a URL: {e}") })?
        .connect_timeout(Duration::from_secs(5))
        .tcp_nodelay(true);
    if let Some(config) = tls.config().map_err(|detail| ClusterError::Connect { url: url.into(), detail })? {
        endpoint = endpoint
            .tls_config(config)
            .map_err(|e| ClusterError::Connect { url: url.into(), detail: error_chain(&e) })?;
    }
    endpoint.connect().await.map_err(|e| ClusterError::Connect { url: url.into(), detail: error_chain(&e) })
}

fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut source = e.source();
    while let Some(inner) = source {
        s.push_str(": ");
        s.push_str(&inner.to_string());
        source = inner.source();
    }
    s
}

/// The `authorization` metadata value of a bearer token.
pub fn bearer(token: &str) -> Result<tonic::metadata::AsciiMetadataValue, tonic::Status> {
    tonic::metadata::AsciiMetadataValue::try_from(format!("Bearer {}", token.trim()))
        .map_err(|_| tonic::Status::invalid_argument("the bearer token is not printable ASCII (check the token file)"))
}

/// Streams `start`, then `inputs`, then `end` to `Fusion.Localize`, collecting every estimate.
/// `on_estimate` sees each estimate as it arrives (progress output).
pub async fn stream_session<I>(
    client: &mut FusionClient<Channel>,
    start: v1::SessionStart,
    inputs: I,
    options: &StreamOptions,
    on_estimate: &mut (dyn FnMut(&ReceivedEstimate) + Send),
) -> StreamReport
where
    I: IntoIterator<Item = Input>,
    I::IntoIter: Send + 'static,
{
    let began = Instant::now();
    let credential = match options.token.as_deref().map(bearer).transpose() {
        Ok(c) => c,
        Err(status) => {
            return StreamReport {
                estimates: Vec::new(),
                status: Err(status),
                frames_sent: 0,
                samples_sent: 0,
                max_send_lag: Duration::ZERO,
                elapsed: began.elapsed(),
                resume_token: None,
                resumed_after: None,
            };
        }
    };
    let times = Arc::new(Mutex::new(SendTimes::default()));
    let (tx, rx) = mpsc::channel::<(v1::SessionInput, Option<(u64, Instant)>)>(options.send_buffer.max(1));
    let counts = Arc::new(Mutex::new((0u64, 0u64, Duration::ZERO)));
    let producer = tokio::spawn(produce(
        tx,
        v1::SessionInput { input: Some(v1::session_input::Input::Start(start)) },
        inputs.into_iter(),
        options.pacing,
        options.send_end,
        counts.clone(),
    ));
    let taken = times.clone();
    let request = ReceiverStream::new(rx).map(move |(message, frame)| {
        if let Some((sequence, scheduled)) = frame
            && let Ok(mut t) = taken.lock()
        {
            t.frames.insert(sequence, (Instant::now(), scheduled));
        }
        message
    });
    let mut request = tonic::Request::new(request);
    if let Some(v) = credential {
        request.metadata_mut().insert("authorization", v);
    }
    let mut estimates = Vec::new();
    let (mut resume_token, mut resumed_after) = (None, None);
    let status = match client.localize(request).await {
        Err(status) => Err(status),
        Ok(response) => {
            let meta = |key: &str| response.metadata().get(key).and_then(|v| v.to_str().ok()).map(str::to_string);
            resume_token = meta("capsule-resume-token");
            resumed_after = meta("capsule-resumed-after-frame")
                .and_then(|f| f.parse().ok())
                .map(|f| (f, meta("capsule-resumed-after-sample").and_then(|s| s.parse().ok())));
            let mut stream = response.into_inner();
            loop {
                let next = match tokio::time::timeout(options.idle_timeout, stream.message()).await {
                    Ok(r) => r,
                    Err(_) => {
                        break Err(tonic::Status::deadline_exceeded(format!(
                            "the service sent nothing for {} s",
                            options.idle_timeout.as_secs_f64()
                        )));
                    }
                };
                match next {
                    Ok(Some(estimate)) => {
                        let now = Instant::now();
                        let sent = if estimate.error.is_none() {
                            times.lock().ok().and_then(|mut t| {
                                let sent = t.frames.get(&estimate.sequence).copied();
                                // Estimates come in frame order: older entries will not be answered.
                                t.frames = t.frames.split_off(&estimate.sequence.saturating_add(1));
                                sent
                            })
                        } else {
                            None
                        };
                        let received = ReceivedEstimate {
                            latency: sent.map(|(at, _)| now.saturating_duration_since(at)),
                            latency_from_schedule: sent.map(|(_, s)| now.saturating_duration_since(s)),
                            received_after: now - began,
                            estimate,
                        };
                        on_estimate(&received);
                        estimates.push(received);
                    }
                    Ok(None) => break Ok(()),
                    Err(status) => break Err(status),
                }
            }
        }
    };
    // The stream is over: a producer still waiting to send is stopped.
    producer.abort();
    let (frames_sent, samples_sent, max_send_lag) = counts.lock().map(|c| *c).unwrap_or_default();
    StreamReport {
        estimates,
        status,
        frames_sent,
        samples_sent,
        max_send_lag,
        elapsed: began.elapsed(),
        resume_token,
        resumed_after,
    }
}

type Outgoing = (v1::SessionInput, Option<(u64, Instant)>);

async fn produce(
    tx: mpsc::Sender<Outgoing>,
    start: v1::SessionInput,
    inputs: impl Iterator<Item = Input>,
    pacing: Pacing,
    send_end: bool,
    counts: Arc<Mutex<(u64, u64, Duration)>>,
) {
    if tx.send((start, None)).await.is_err() {
        return;
    }
    let t0 = tokio::time::Instant::now();
    let mut ts0 = None;
    for input in inputs {
        let scheduled = match pacing {
            Pacing::AsFastAsPossible => tokio::time::Instant::now(),
            Pacing::RealTime { speed } => {
                let ts = input.timestamp_ns();
                let first = *ts0.get_or_insert(ts);
                let offset = Duration::from_nanos(ts.saturating_sub(first)).div_f64(speed.max(1e-3));
                let at = t0 + offset;
                tokio::time::sleep_until(at).await;
                at
            }
        };
        let frame = match &input {
            Input::Frame(f) => Some((f.sequence, scheduled.into_std())),
            Input::Hall(_) => None,
        };
        if tx.send((input.to_message(), frame)).await.is_err() {
            return;
        }
        let lag = tokio::time::Instant::now().saturating_duration_since(scheduled);
        if let Ok(mut c) = counts.lock() {
            match input {
                Input::Frame(_) => c.0 += 1,
                Input::Hall(_) => c.1 += 1,
            }
            if matches!(pacing, Pacing::RealTime { .. }) {
                c.2 = c.2.max(lag);
            }
        }
    }
    if send_end {
        let end = v1::SessionInput { input: Some(v1::session_input::Input::End(v1::SessionEnd {})) };
        let _ = tx.send((end, None)).await;
    }
    // Dropping `tx` closes the request stream.
}

/// Streams `samples` to `MagneticLocalizer.Track` (after `start`) and returns every pose, in
/// order. The magnetic-only baseline of the demo and the tests.
pub async fn track_magnetic(
    client: &mut MagneticLocalizerClient<Channel>,
    start: v1::TrackStart,
    samples: Vec<v1::HallSample>,
) -> Result<Vec<v1::MagneticPose>, ClusterError> {
    let (tx, rx) = mpsc::channel::<v1::TrackInput>(DEFAULT_SEND_BUFFER);
    let producer = tokio::spawn(async move {
        if tx.send(v1::TrackInput { input: Some(v1::track_input::Input::Start(start)) }).await.is_err() {
            return;
        }
        for s in samples {
            if tx.send(v1::TrackInput { input: Some(v1::track_input::Input::Sample(s)) }).await.is_err() {
                return;
            }
        }
    });
    let mut poses = Vec::new();
    let mut stream = client
        .track(ReceiverStream::new(rx))
        .await
        .map_err(|s| ClusterError::rpc("MagneticLocalizer.Track", &s))?
        .into_inner();
    loop {
        match stream.message().await {
            Ok(Some(p)) => poses.push(p),
            Ok(None) => break,
            Err(s) => {
                producer.abort();
                return Err(ClusterError::rpc("MagneticLocalizer.Track", &s));
            }
        }
    }
    Ok(poses)
}
