//! The service's metrics (prefix `fusion_`).

use std::collections::HashMap;
use std::time::Duration;

use capsule_proto::v1;
use capsule_service::metrics::{Counter, Gauge, Histogram, Registry};

/// Handles to every fusion metric.
#[derive(Debug, Clone)]
pub struct FusionMetrics {
    registry: Registry,
    estimates: HashMap<&'static str, Counter>,
    in_band: HashMap<&'static str, Counter>,
    ended: HashMap<&'static str, Counter>,
    /// Sessions accepted (a valid start, downstream streams open).
    pub sessions: Counter,
    /// Sessions refused for the session cap.
    pub sessions_refused: Counter,
    /// Sessions in flight (from the permit to the end of the stream).
    pub sessions_active: Gauge,
    /// Frames received from clients.
    pub frames: Counter,
    /// Hall samples received from clients.
    pub samples: Counter,
    /// Frames forwarded to the preprocessing service and not answered yet, over all sessions.
    pub frames_in_flight: Gauge,
    /// Hall samples forwarded to the magnetic localizer and not answered yet, over all sessions.
    pub samples_in_flight: Gauge,
    /// Model calls and the session steps they carried (their ratio is the mean batch size).
    pub batches: Counter,
    pub batched_steps: Counter,
    /// Recordings that failed (disk full, ...); the session goes on unrecorded.
    pub recording_errors: Counter,
    /// Per-stage latencies of estimates.
    pub decode: Histogram,
    pub preprocess: Histogram,
    pub magnetic: Histogram,
    pub inference: Histogram,
    pub total: Histogram,
    /// Time a model call waited for the inference pool.
    pub inference_wait: Histogram,
    /// Bundles loaded (at start and by scans of the registry) and bundles refused (incomplete,
    /// corrupt, failing to load or to warm up; each counted once until its files change).
    pub model_loads_loaded: Counter,
    pub model_loads_failed: Counter,
    /// Network bundles offered to new sessions now.
    pub models_served: Gauge,
    /// Session snapshots written to `--resume-dir`, their bytes, and those that failed.
    pub resume_snapshots: Counter,
    pub resume_snapshot_bytes: Counter,
    pub resume_snapshot_errors: Counter,
    /// Snapshots removed by the sweep (older than `--resume-ttl-s`).
    pub resume_expired: Counter,
    /// Sessions resumed from a snapshot.
    pub resumed: Counter,
    resume_refused: HashMap<&'static str, Counter>,
}

const ESTIMATES_NAME: &str = "estimates_total";
const ESTIMATES_HELP: &str = "Pose estimates sent, by source.";
const IN_BAND_NAME: &str = "in_band_errors_total";
const IN_BAND_HELP: &str = "Inputs answered with an in-band error, by reason.";
const ENDED_NAME: &str = "sessions_ended_total";
const ENDED_HELP: &str = "Sessions ended, by outcome (ok or the gRPC code sent).";
const MODEL_LOADS_NAME: &str = "model_loads_total";
const MODEL_LOADS_HELP: &str =
    "Model bundles loaded, or refused (incomplete, corrupt, failing to load or warm up; once per change).";
const RESUME_REFUSED_NAME: &str = "resume_refused_total";
const RESUME_REFUSED_HELP: &str = "Resumes refused, by reason.";
/// Every reason a resume is refused for.
pub const RESUME_REFUSED_REASONS: [&str; 10] = [
    "disabled",
    "malformed_token",
    "not_found",
    "expired",
    "already_running",
    "corrupt",
    "newer_format",
    "io",
    "permission_denied",
    "model_missing",
];
const SOURCES: [&str; 5] = ["fused", "vision_only", "magnetic_only", "initial", "unspecified"];
/// Every in-band reason the service produces.
pub const IN_BAND_REASONS: [&str; 10] = [
    "frame",
    "frame_size",
    "sample",
    "no_magnetics",
    "no_initial_pose",
    "no_estimate",
    "recording",
    "failover",
    "resume",
    "other",
];
const OUTCOMES: [&str; 12] = [
    "ok",
    "invalid_argument",
    "failed_precondition",
    "resource_exhausted",
    "unavailable",
    "cancelled",
    "deadline_exceeded",
    "not_found",
    "already_exists",
    "permission_denied",
    "data_loss",
    "internal",
];

/// The metric label of a pose source.
pub fn source_label(source: v1::PoseSource) -> &'static str {
    match source {
        v1::PoseSource::Fused => "fused",
        v1::PoseSource::VisionOnly => "vision_only",
        v1::PoseSource::MagneticOnly => "magnetic_only",
        v1::PoseSource::Initial => "initial",
        v1::PoseSource::Unspecified => "unspecified",
    }
}

/// The metric label of how a session ended.
pub fn outcome_label(code: Option<tonic::Code>) -> &'static str {
    match code {
        None => "ok",
        Some(tonic::Code::InvalidArgument) => "invalid_argument",
        Some(tonic::Code::FailedPrecondition) => "failed_precondition",
        Some(tonic::Code::ResourceExhausted) => "resource_exhausted",
        Some(tonic::Code::Unavailable) => "unavailable",
        Some(tonic::Code::Cancelled) => "cancelled",
        Some(tonic::Code::DeadlineExceeded) => "deadline_exceeded",
        Some(tonic::Code::NotFound) => "not_found",
        Some(tonic::Code::AlreadyExists) => "already_exists",
        Some(tonic::Code::PermissionDenied) => "permission_denied",
        Some(tonic::Code::DataLoss) => "data_loss",
        Some(_) => "internal",
    }
}

fn labelled(
    registry: &Registry,
    name: &str,
    help: &str,
    label: &str,
    values: &[&'static str],
) -> HashMap<&'static str, Counter> {
    values.iter().map(|v| (*v, registry.counter_with_labels(name, help, &[(label, v)]))).collect()
}

impl FusionMetrics {
    /// Registers the metrics.
    pub fn new(registry: &Registry) -> Self {
        Self {
            registry: registry.clone(),
            estimates: labelled(registry, ESTIMATES_NAME, ESTIMATES_HELP, "source", &SOURCES),
            in_band: labelled(registry, IN_BAND_NAME, IN_BAND_HELP, "reason", &IN_BAND_REASONS),
            ended: labelled(registry, ENDED_NAME, ENDED_HELP, "outcome", &OUTCOMES),
            sessions: registry.counter("sessions_total", "Localize sessions accepted."),
            sessions_refused: registry
                .counter("sessions_refused_total", "Localize sessions refused with RESOURCE_EXHAUSTED (session cap)."),
            sessions_active: registry.gauge("sessions_active", "Localize sessions in flight."),
            frames: registry.counter("frames_total", "Frames received from clients."),
            samples: registry.counter("samples_total", "Hall samples received from clients."),
            frames_in_flight: registry
                .gauge("frames_in_flight", "Frames forwarded to the preprocessing service and not answered yet."),
            samples_in_flight: registry
                .gauge("samples_in_flight", "Hall samples forwarded to the magnetic localizer and not answered yet."),
            batches: registry
                .counter("inference_batches_total", "Model calls (each may carry several sessions' steps)."),
            batched_steps: registry.counter("inference_steps_total", "Session steps carried by model calls."),
            recording_errors: registry
                .counter("recording_errors_total", "Recordings that failed; the session went on."),
            decode: registry.histogram("decode_seconds", "Decode latency of keyframe estimates (preprocess service)."),
            preprocess: registry
                .histogram("preprocess_seconds", "Preprocessing latency of keyframe estimates (enhancement, flow)."),
            magnetic: registry.histogram("magnetic_seconds", "Fit latency of the magnetic pose an estimate used."),
            inference: registry.histogram("inference_seconds", "Model time of an estimate (magnetic and core steps)."),
            total: registry.histogram("total_seconds", "From receipt of a frame to its estimate being sent."),
            inference_wait: registry.histogram("inference_wait_seconds", "Time a model call waited for the pool."),
            model_loads_loaded: registry.counter_with_labels(
                MODEL_LOADS_NAME,
                MODEL_LOADS_HELP,
                &[("outcome", "loaded")],
            ),
            model_loads_failed: registry.counter_with_labels(
                MODEL_LOADS_NAME,
                MODEL_LOADS_HELP,
                &[("outcome", "failed")],
            ),
            models_served: registry.gauge("models_served", "Model bundles offered to new sessions."),
            resume_snapshots: registry
                .counter("resume_snapshots_total", "Session snapshots written to the resume directory."),
            resume_snapshot_bytes: registry
                .counter("resume_snapshot_bytes_total", "Bytes of session snapshots written to the resume directory."),
            resume_snapshot_errors: registry.counter(
                "resume_snapshot_errors_total",
                "Session snapshots not written (disk, size limit); the session went on.",
            ),
            resume_expired: registry
                .counter("resume_snapshots_expired_total", "Session snapshots removed after --resume-ttl-s."),
            resumed: registry.counter("sessions_resumed_total", "Sessions resumed from a snapshot."),
            resume_refused: labelled(
                registry,
                RESUME_REFUSED_NAME,
                RESUME_REFUSED_HELP,
                "reason",
                &RESUME_REFUSED_REASONS,
            ),
        }
    }

    fn bump(&self, map: &HashMap<&'static str, Counter>, name: &str, help: &str, label: &str, key: &'static str) {
        match map.get(key) {
            Some(c) => c.inc(),
            None => self.registry.counter_with_labels(name, help, &[(label, key)]).inc(),
        }
    }

    /// Counts one estimate sent, with its latencies.
    pub fn estimate(&self, e: &v1::PoseEstimate) {
        if e.error.is_some() {
            return;
        }
        let source = v1::PoseSource::try_from(e.source).unwrap_or(v1::PoseSource::Unspecified);
        self.bump(&self.estimates, ESTIMATES_NAME, ESTIMATES_HELP, "source", source_label(source));
        if let Some(l) = &e.latency {
            let d = Duration::from_nanos;
            if e.keyframe {
                self.decode.record(d(l.decode_ns));
                self.preprocess.record(d(l.preprocess_ns));
                if l.magnetic_ns > 0 {
                    self.magnetic.record(d(l.magnetic_ns));
                }
                if l.inference_ns > 0 {
                    self.inference.record(d(l.inference_ns));
                }
            }
            self.total.record(d(l.total_ns));
        }
    }

    /// Counts one in-band error.
    pub fn in_band(&self, reason: &'static str) {
        self.bump(&self.in_band, IN_BAND_NAME, IN_BAND_HELP, "reason", reason);
    }

    /// Counts one refused resume.
    pub fn resume_refused(&self, reason: &'static str) {
        self.bump(&self.resume_refused, RESUME_REFUSED_NAME, RESUME_REFUSED_HELP, "reason", reason);
    }

    /// Counts one ended session.
    pub fn ended(&self, code: Option<tonic::Code>) {
        self.bump(&self.ended, ENDED_NAME, ENDED_HELP, "outcome", outcome_label(code));
    }
}
