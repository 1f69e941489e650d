//! Built-in estimators served as models of their own: `magnetic-kalman` runs
//! `capsule_filter::MagneticKalman` over the session's fitted magnetic poses (no network, no
//! model step). Measured on simulated sessions (capsule-filter's README) it is about three
//! times more accurate in translation than the raw latest fit or the fusion network.

use capsule_filter::{KalmanConfig, MagneticKalman};
use capsule_geometry::Pose;
use capsule_proto::v1;

use capsule_wire::magnetics::magnetic_fix;

/// The version name of the magnetic Kalman filter.
pub const MAGNETIC_KALMAN: &str = "magnetic-kalman";

/// What a session runs: a loaded network bundle or a built-in filter.
#[derive(Debug, Clone)]
pub enum Estimator {
    /// A network bundle (its steps go through the engine's batcher).
    Network(capsule_model::Model),
    /// `magnetic-kalman`.
    MagneticKalman,
}

impl Estimator {
    /// The version name estimates carry.
    pub fn version(&self) -> &str {
        match self {
            Self::Network(m) => m.version(),
            Self::MagneticKalman => MAGNETIC_KALMAN,
        }
    }
}

/// One session's Kalman filter over its fits.
#[derive(Debug, Clone)]
pub struct KalmanTrack {
    hand_eye: Pose,
    filter: Option<MagneticKalman>,
    /// Time of the latest fix applied, seconds (older ones are skipped).
    last_s: Option<f64>,
}

impl KalmanTrack {
    /// A filter for a session with the hand-eye calibration `hand_eye` (not started yet).
    pub fn new(hand_eye: Pose) -> Self {
        Self { hand_eye, filter: None, last_s: None }
    }

    /// Whether the filter has started.
    pub fn started(&self) -> bool {
        self.filter.is_some()
    }

    /// Starts the filter at `camera` (the session's initial pose, or the first valid fit's
    /// with roll 0) at `time_s`. An unusable pose is an error sentence.
    pub fn start(&mut self, camera: &Pose, time_s: f64) -> Result<(), String> {
        let f = MagneticKalman::with_initial_pose(KalmanConfig::default(), self.hand_eye, time_s, camera)
            .map_err(|e| e.to_string())?;
        self.filter = Some(f);
        self.last_s = Some(time_s);
        Ok(())
    }

    /// Weighs one magnetic pose (skipped when the filter has not started, when the fit is not
    /// usable — rejected, diverged, no covariance — or when it is older than the last one).
    pub fn apply(&mut self, m: &v1::MagneticPose) {
        let Some(filter) = self.filter.as_mut() else { return };
        let Some(fix) = magnetic_fix(m) else { return };
        if self.last_s.is_some_and(|t| fix.time_s() < t) {
            return;
        }
        match filter.update(&fix) {
            Ok(_) => self.last_s = Some(fix.time_s()),
            Err(e) => tracing::debug!(sequence = m.sequence, error = %e, "magnetic fix not applied"),
        }
    }

    /// The camera pose predicted to `time_s` (the filter itself is not moved), if started.
    pub fn camera_at(&self, time_s: f64) -> Option<Pose> {
        let mut f = self.filter.clone()?;
        if self.last_s.is_none_or(|t| time_s > t) {
            f.predict(time_s).ok()?;
        }
        f.camera_pose()
    }
}
