//! The reader: the client's messages in order, frames to the preprocessing service and samples
//! to the magnetic localizer (both to the recording), events for the joiner.

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use capsule_proto::v1;
use capsule_service::stream;
use tokio::sync::mpsc;
use tonic::Streaming;

use super::{Counts, Event, FrameMeta, Recording};
use crate::convert::SessionSetup;
use crate::error::{FusionError, InBand};
use crate::metrics::FusionMetrics;
use crate::recorder::RecordItem;

/// How the reader ended without a protocol error.
#[derive(Debug, PartialEq)]
pub(super) enum ReaderEnd {
    /// The client sent `end` or closed its side.
    Finished,
    /// A downstream request stream closed (its service failed; the joiner sees why).
    DownstreamClosed,
}

pub(super) struct Reader {
    pub(super) setup: Arc<SessionSetup>,
    pub(super) pre_tx: mpsc::Sender<v1::PreprocessInput>,
    pub(super) mag_tx: Option<mpsc::Sender<v1::TrackInput>>,
    pub(super) events: mpsc::Sender<Event>,
    pub(super) recording: Option<Recording>,
    /// The live view's channels (never waited for).
    pub(super) live: Option<Arc<crate::live::LiveSession>>,
    pub(super) counts: Arc<Counts>,
    pub(super) metrics: FusionMetrics,
    /// Longest wait for the client's next message (zero: no limit).
    pub(super) idle_timeout: Duration,
    /// A resumed session: frames and Hall samples at or before these sequence numbers were
    /// answered before its snapshot, and are ignored.
    pub(super) frames_done: Option<u64>,
    pub(super) samples_done: Option<u64>,
}

impl Reader {
    async fn event(&self, e: Event) -> Result<(), FusionError> {
        self.events.send(e).await.map_err(|_| FusionError::internal("the session's joiner stopped".into()))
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

    pub(super) async fn run(self, mut inbound: Streaming<v1::SessionInput>) -> Result<ReaderEnd, FusionError> {
        let result = self.read(&mut inbound).await;
        self.counts.input_closed.store(true, Ordering::Relaxed);
        result
    }

    async fn read(&self, inbound: &mut Streaming<v1::SessionInput>) -> Result<ReaderEnd, FusionError> {
        let camera = (self.setup.camera.width, self.setup.camera.height);
        let mut received: u64 = 1;
        loop {
            // The session ends (DEADLINE_EXCEEDED) when the client sends nothing for the idle
            // timeout; supervision then closes the downstream streams.
            let message = match stream::read_within(inbound, self.idle_timeout).await? {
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
                    return Err(FusionError::invalid_message(format!(
                        "message {received} is empty: expected a frame, a hall_sample or end"
                    )));
                }
                Some(v1::session_input::Input::Start(_)) => {
                    return Err(FusionError::out_of_order(format!(
                        "message {received} is a second `start`: a Localize stream has one start, first; open a new \
                         stream for a new session"
                    )));
                }
                Some(v1::session_input::Input::End(_)) => return Ok(ReaderEnd::Finished),
                Some(v1::session_input::Input::Frame(frame))
                    if self.frames_done.is_some_and(|d| frame.sequence <= d) => {}
                Some(v1::session_input::Input::HallSample(sample))
                    if self.samples_done.is_some_and(|d| sample.sequence <= d) => {}
                Some(v1::session_input::Input::Frame(frame)) => {
                    self.metrics.frames.inc();
                    let arrived = Instant::now();
                    let (seq, ts) = (frame.sequence, frame.timestamp_ns);
                    if self.recording.is_some() {
                        self.record(RecordItem::Frame(frame.clone()), seq, ts).await?;
                    }
                    if let Some(live) = &self.live {
                        live.frame(&frame);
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
