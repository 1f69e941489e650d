//! The synchronous core of a `Track` stream and of `Locate` is `capsule_magnetics::track`'s
//! ([`TrackSession`], [`capsule_magnetics::track::locate`]: domain descriptions in, fits out;
//! the trainer and the CLI run the same); this module is its wire side. Runs on the CPU pool.

pub use capsule_magnetics::TrackSession;
use capsule_proto::v1;
use capsule_wire::magnetics as wire;

use crate::config::SolverDefaults;
use crate::error::MaglocError;

/// What one processed sample gave, for metrics.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// Rejected before fitting, with its metric label.
    Rejected(&'static str),
    /// Fitted, with the wire status.
    Fitted(v1::FitStatus),
}

/// Validates a wire `start` (restoring its `resume_state`, if any); errors are `InvalidStart`
/// with a sentence naming the field.
pub fn start(start: &v1::TrackStart, defaults: &SolverDefaults) -> Result<TrackSession, MaglocError> {
    let invalid = |m: String| MaglocError::InvalidStart(format!("invalid start: {m}"));
    let settings = defaults.settings().map_err(invalid)?;
    let domain = wire::track_start(start);
    if start.resume_state.is_empty() {
        return TrackSession::from_start(&domain, &settings).map_err(|e| invalid(e.to_string()));
    }
    TrackSession::resume(&domain, &settings, &start.resume_state).map_err(|e| match e {
        capsule_magnetics::Error::InvalidResumeState(why) => MaglocError::InvalidResumeState(format!(
            "invalid start: resume_state cannot be restored: {why}; send the state a checkpoint of a stream with \
             this same start returned, or leave resume_state empty to start the stream fresh"
        )),
        other => invalid(other.to_string()),
    })
}

/// The reply to a `checkpoint` request: the stream's state after every sample before it.
pub fn checkpoint(session: &TrackSession, request: &v1::Checkpoint) -> v1::MagneticPose {
    let (sequence, timestamp_ns) = session.last_sample().unwrap_or((0, 0));
    v1::MagneticPose {
        sequence,
        timestamp_ns,
        checkpoint: Some(v1::TrackCheckpoint { id: request.id, track_state: session.checkpoint() }),
        ..Default::default()
    }
}

/// Answers one wire sample: a fit, or a REJECTED pose with an in-band error. Never fails.
pub fn answer(session: &mut TrackSession, sample: &v1::HallSample) -> (v1::MagneticPose, Outcome) {
    let result = session.process(&wire::hall_sample(sample));
    let outcome = match &result {
        Ok(fit) => Outcome::Fitted(wire::fit_status(fit.estimate.status)),
        Err(e) => Outcome::Rejected(e.reason),
    };
    (wire::answer_to_proto(sample.sequence, sample.timestamp_ns, &result), outcome)
}

/// Answers a `Locate` request: global initialization, or a fit from `initial_guess`.
pub fn locate(request: &v1::LocateRequest, defaults: &SolverDefaults) -> Result<v1::MagneticPose, MaglocError> {
    let invalid = |m: String| MaglocError::InvalidRequest(format!("invalid Locate request: {m}"));
    let request = wire::locate_request(request).map_err(invalid)?;
    let settings = defaults.settings().map_err(invalid)?;
    let fit = capsule_magnetics::track::locate(&request, &settings).map_err(|e| invalid(e.to_string()))?;
    let sample = &request.sample;
    Ok(wire::pose_to_proto(&fit.estimate, sample.sequence, sample.timestamp_ns, fit.latency_ns))
}
