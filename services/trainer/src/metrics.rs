//! The service's metrics (prefix `trainer_`).

use capsule_service::metrics::{Counter, Registry};

/// Handles to every trainer metric.
#[derive(Debug, Clone)]
pub struct TrainerMetrics {
    /// Trainings started.
    pub started: Counter,
    /// Trainings that published a bundle.
    pub finished: Counter,
    /// Trainings that ended with an error (including cancellation and failed export checks).
    pub failed: Counter,
    /// `Train` calls refused because another training was running.
    pub refused: Counter,
    /// Step reports not sent because the client read too slowly.
    pub dropped_steps: Counter,
}

impl TrainerMetrics {
    /// Registers the metrics.
    pub fn new(registry: &Registry) -> Self {
        Self {
            started: registry.counter("trainings_started_total", "Trainings started"),
            finished: registry.counter("trainings_finished_total", "Trainings that published a bundle"),
            failed: registry.counter("trainings_failed_total", "Trainings that ended with an error"),
            refused: registry.counter("trainings_refused_total", "Train calls refused: another training was running"),
            dropped_steps: registry.counter("step_reports_dropped_total", "Step reports dropped for a slow client"),
        }
    }
}
