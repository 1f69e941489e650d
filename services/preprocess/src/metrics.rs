//! The service's metrics (prefix `preprocess_`).

use std::time::Duration;

use capsule_service::metrics::{Counter, Gauge, Histogram, Registry};
use capsule_vision::StageTimings;

use crate::session::Outcome;

/// Handles to every preprocess metric.
#[derive(Debug, Clone)]
pub struct PreprocessMetrics {
    registry: Registry,
    /// Frames received on Process streams (good or bad).
    pub frames: Counter,
    /// Frames that became keyframes (the first of each stream included).
    pub keyframes: Counter,
    /// Process streams opened (accepted).
    pub streams_opened: Counter,
    /// Process streams refused for the stream cap.
    pub streams_refused: Counter,
    /// Process streams in flight.
    pub streams_active: Gauge,
    /// Decoding to a grey plane.
    pub decode: Histogram,
    /// Vessel enhancement.
    pub enhance: Histogram,
    /// Keyframe decision (reduction, expansion, decision flow).
    pub decide: Histogram,
    /// Full-resolution flow (keyframes only).
    pub flow: Histogram,
    /// Quantization (keyframes only).
    pub quantize: Histogram,
    /// From receipt of a frame to its result being queued for sending.
    pub total: Histogram,
    /// Time a frame waited for a CPU permit.
    pub cpu_wait: Histogram,
    /// Frames whose work was stopped because their stream was gone.
    pub frames_cancelled: Counter,
}

impl PreprocessMetrics {
    /// Registers the metrics.
    pub fn new(registry: &Registry) -> Self {
        Self {
            registry: registry.clone(),
            frames: registry.counter("frames_total", "Frames received on Process streams."),
            keyframes: registry.counter("keyframes_total", "Frames that became keyframes (first frames included)."),
            streams_opened: registry.counter("process_streams_total", "Process streams accepted."),
            streams_refused: registry.counter(
                "process_streams_refused_total",
                "Process streams refused with RESOURCE_EXHAUSTED (stream cap).",
            ),
            streams_active: registry.gauge("process_streams_active", "Process streams in flight."),
            decode: registry.histogram("decode_seconds", "Time decoding a frame to a grey plane."),
            enhance: registry.histogram("enhance_seconds", "Time in the vessel enhancement."),
            decide: registry.histogram("decide_seconds", "Time deciding the keyframe (decision flow)."),
            flow: registry.histogram("flow_seconds", "Time computing the full-resolution flow of a keyframe."),
            quantize: registry.histogram("quantize_seconds", "Time reducing and quantizing a keyframe's flow."),
            total: registry.histogram("frame_seconds", "Time from receipt of a frame to its result being queued."),
            cpu_wait: registry.histogram("cpu_wait_seconds", "Time a frame waited for a CPU permit."),
            frames_cancelled: registry.counter(
                "frames_cancelled_total",
                "Frames whose work was stopped part-way because their stream was gone.",
            ),
        }
    }

    fn stages(&self, t: &StageTimings, keyframe: bool) {
        self.decode.record(t.decode);
        self.enhance.record(t.enhance);
        self.decide.record(t.decide);
        if keyframe {
            self.flow.record(t.flow);
            self.quantize.record(t.quantize);
        }
    }

    /// Counts one processed frame by outcome, with its total latency.
    pub fn outcome(&self, outcome: Outcome, total: Duration) {
        self.total.record(total);
        match outcome {
            Outcome::Rejected(reason) => {
                self.registry
                    .counter_with_labels(
                        "frames_rejected_total",
                        "Frames answered with an in-band error, by reason.",
                        &[("reason", reason)],
                    )
                    .inc();
            }
            Outcome::First(t) => {
                self.keyframes.inc();
                self.stages(&t, false);
            }
            Outcome::Skip(t) => self.stages(&t, false),
            Outcome::Keyframe(t) => {
                self.keyframes.inc();
                self.stages(&t, true);
            }
        }
    }
}
