//! The service's metrics (prefix `magloc_`).

use std::collections::HashMap;

use capsule_proto::v1;
use capsule_service::metrics::{Counter, Gauge, Histogram, Registry};

use crate::session::Outcome;

/// Handles to every magloc metric.
#[derive(Debug, Clone)]
pub struct MaglocMetrics {
    registry: Registry,
    /// Per-reason and per-status counters, created up front so the per-sample path takes no
    /// registry lock.
    rejected: HashMap<&'static str, Counter>,
    fits: HashMap<&'static str, Counter>,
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
    /// Track streams restored from a `resume_state`.
    pub streams_resumed: Counter,
    /// Track streams refused for a `resume_state` that cannot be restored.
    pub resume_refused: Counter,
    /// Checkpoint requests answered.
    pub checkpoints: Counter,
    /// Time per fit (Track and Locate), on the CPU pool.
    pub fit_latency: Histogram,
    /// Time a fit waited for a CPU permit.
    pub cpu_wait: Histogram,
}

impl MaglocMetrics {
    /// Registers the metrics.
    pub fn new(registry: &Registry) -> Self {
        let rejected = REJECT_REASONS
            .iter()
            .map(|r| (*r, registry.counter_with_labels(REJECTED_NAME, REJECTED_HELP, &[("reason", r)])))
            .collect();
        let fits = FIT_STATUSES
            .iter()
            .map(|s| {
                (status_label(*s), registry.counter_with_labels(FITS_NAME, FITS_HELP, &[("status", status_label(*s))]))
            })
            .collect();
        Self {
            registry: registry.clone(),
            rejected,
            fits,
            samples: registry.counter("samples_total", "Hall samples received on Track streams."),
            streams_opened: registry.counter("track_streams_total", "Track streams accepted."),
            streams_refused: registry
                .counter("track_streams_refused_total", "Track streams refused with RESOURCE_EXHAUSTED (stream cap)."),
            streams_active: registry.gauge("track_streams_active", "Track streams in flight."),
            locate_requests: registry.counter("locate_requests_total", "Locate calls."),
            streams_resumed: registry
                .counter("track_streams_resumed_total", "Track streams restored from a start's resume_state."),
            resume_refused: registry.counter(
                "track_resume_refused_total",
                "Track streams refused with INVALID_ARGUMENT for a resume_state that cannot be restored.",
            ),
            checkpoints: registry.counter("track_checkpoints_total", "Checkpoint requests answered on Track streams."),
            fit_latency: registry.histogram("fit_latency_seconds", "Time per magnetic fit on the CPU pool."),
            cpu_wait: registry.histogram("cpu_wait_seconds", "Time a fit waited for a CPU permit."),
        }
    }

    /// Counts one processed sample by outcome.
    pub fn outcome(&self, outcome: Outcome) {
        let (map, key, name, help, label) = match outcome {
            Outcome::Rejected(reason) => (&self.rejected, reason, REJECTED_NAME, REJECTED_HELP, "reason"),
            Outcome::Fitted(status) => (&self.fits, status_label(status), FITS_NAME, FITS_HELP, "status"),
        };
        match map.get(key) {
            Some(counter) => counter.inc(),
            // A label not listed up front: registered on first use.
            None => self.registry.counter_with_labels(name, help, &[(label, key)]).inc(),
        }
    }
}

const REJECTED_NAME: &str = "samples_rejected_total";
const REJECTED_HELP: &str = "Samples rejected before fitting, by reason.";
const FITS_NAME: &str = "fits_total";
const FITS_HELP: &str = "Fits by status.";
/// Every rejection label `session` and `convert` produce.
const REJECT_REASONS: [&str; 8] =
    ["sequence", "timestamp", "layout", "non_finite", "saturated", "value_count", "current_count", "other"];
const FIT_STATUSES: [v1::FitStatus; 5] = [
    v1::FitStatus::Ok,
    v1::FitStatus::HighResidual,
    v1::FitStatus::Diverged,
    v1::FitStatus::OutOfWorkspace,
    v1::FitStatus::Ambiguous,
];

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
