//! The service's metrics (prefix `magloc_`).

use capsule_proto::v1;
use capsule_service::metrics::{Counter, Gauge, Histogram, Registry};

use crate::session::Outcome;

/// Handles to every magloc metric.
#[derive(Debug, Clone)]
pub struct MaglocMetrics {
    registry: Registry,
    /// Samples received on Track streams.
    pub samples: Counter,
    /// Track streams opened (accepted).
    pub streams_opened: Counter,
    /// Track streams refused for the stream cap.
    pub streams_refused: Counter,
    /// Track streams in flight.
    pub streams_active: Gauge,
    /// Locate calls.
    pub locate_requests: Counter,
    /// Time per fit (Track and Locate), on the CPU pool.
    pub fit_latency: Histogram,
    /// Time a fit waited for a CPU permit.
    pub cpu_wait: Histogram,
}

impl MaglocMetrics {
    /// Registers the metrics.
    pub fn new(registry: &Registry) -> Self {
        Self {
            registry: registry.clone(),
            samples: registry.counter("samples_total", "Hall samples received on Track streams."),
            streams_opened: registry.counter("track_streams_total", "Track streams accepted."),
            streams_refused: registry
                .counter("track_streams_refused_total", "Track streams refused with RESOURCE_EXHAUSTED (stream cap)."),
            streams_active: registry.gauge("track_streams_active", "Track streams in flight."),
            locate_requests: registry.counter("locate_requests_total", "Locate calls."),
            fit_latency: registry.histogram("fit_latency_seconds", "Time per magnetic fit on the CPU pool."),
            cpu_wait: registry.histogram("cpu_wait_seconds", "Time a fit waited for a CPU permit."),
        }
    }

    /// Counts one processed sample by outcome.
    pub fn outcome(&self, outcome: Outcome) {
        match outcome {
            Outcome::Rejected(reason) => self
                .registry
                .counter_with_labels(
                    "samples_rejected_total",
                    "Samples rejected before fitting, by reason.",
                    &[("reason", reason)],
                )
                .inc(),
            Outcome::Fitted(status) => self
                .registry
                .counter_with_labels("fits_total", "Fits by status.", &[("status", status_label(status))])
                .inc(),
        }
    }
}

fn status_label(s: v1::FitStatus) -> &'static str {
    match s {
        v1::FitStatus::Ok => "ok",
        v1::FitStatus::HighResidual => "high_residual",
        v1::FitStatus::Diverged => "diverged",
        v1::FitStatus::OutOfWorkspace => "out_of_workspace",
        v1::FitStatus::Ambiguous => "ambiguous",
        v1::FitStatus::Rejected => "rejected",
        v1::FitStatus::Unspecified => "unspecified",
    }
}
