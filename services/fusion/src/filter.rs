//! Built-in estimators served as models of their own: `magnetic-kalman` runs
//! `capsule_filter::MagneticKalman` over the session's fitted magnetic poses (no network, no
//! model step). Measured on simulated sessions (capsule-filter's README) it is about three
//! times more accurate in translation than the raw latest fit or the fusion network.
//! `<bundle>+ekf` runs a network bundle as usual and feeds its keyframe poses, as visual
//! odometry, with every fit to capsule-filter's `OdometryEkf` (the `ekf-*` methods of
//! `capsule eval`): the estimate is the EKF's.

use capsule_filter::{EkfConfig, KalmanConfig, MagneticKalman, OdometryEkf, VoNoise};
use capsule_geometry::Pose;
use capsule_proto::v1;

use capsule_wire::magnetics::{magnetic_fix, magnetic_fix_at};

/// The version name of the magnetic Kalman filter.
pub const MAGNETIC_KALMAN: &str = "magnetic-kalman";

/// What a session runs: a loaded network bundle or a built-in filter.
#[derive(Debug, Clone)]
pub enum Estimator {
    /// A network bundle (its steps go through the engine's batcher).
    Network(capsule_model::Model),
    /// `magnetic-kalman`.
    MagneticKalman,
    /// `<bundle>+ekf`: the bundle's poses as odometry in the EKF with the fits.
    OdometryEkf { model: capsule_model::Model, version: String },
}

/// What names the EKF over a bundle: `<bundle version>+ekf`.
pub const EKF_SUFFIX: &str = "+ekf";

/// The served name of the EKF over the bundle `version`.
pub fn ekf_version(version: &str) -> String {
    format!("{version}{EKF_SUFFIX}")
}

impl Estimator {
    /// The version name estimates carry.
    pub fn version(&self) -> &str {
        match self {
            Self::Network(m) => m.version(),
            Self::MagneticKalman => MAGNETIC_KALMAN,
            Self::OdometryEkf { version, .. } => version,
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

/// One session's EKF over its fits and its network's keyframe poses. Times are seconds since
/// the session's first keyframe.
#[derive(Debug, Clone)]
pub struct OdometryTrack {
    hand_eye: Pose,
    filter: Option<OdometryEkf>,
    /// The first keyframe's timestamp, nanoseconds.
    t0_ns: u64,
    /// Time of the latest fix applied, seconds (older ones are skipped).
    last_s: f64,
}

impl OdometryTrack {
    /// A filter for a session with the hand-eye calibration `hand_eye` (not started yet).
    pub fn new(hand_eye: Pose) -> Self {
        Self { hand_eye, filter: None, t0_ns: 0, last_s: 0.0 }
    }

    fn seconds(&self, t_ns: u64) -> f64 {
        (i128::from(t_ns) - i128::from(self.t0_ns)) as f64 * 1e-9
    }

    /// Starts at the camera pose `camera` at the keyframe `t_ns`, where the network's own pose
    /// is `odometry`. An unusable pose is an error sentence.
    pub fn start(&mut self, camera: &Pose, t_ns: u64, odometry: &Pose) -> Result<(), String> {
        let f = OdometryEkf::new(EkfConfig::default(), VoNoise::default(), self.hand_eye, 0.0, camera, Some(odometry))
            .map_err(|e| e.to_string())?;
        self.filter = Some(f);
        self.t0_ns = t_ns;
        self.last_s = 0.0;
        Ok(())
    }

    /// Weighs one magnetic pose (skipped before the start, when unusable, or when it is older
    /// than the filter).
    pub fn apply(&mut self, m: &v1::MagneticPose) {
        let t = self.seconds(m.timestamp_ns);
        let Some(filter) = self.filter.as_mut() else { return };
        if t < self.last_s {
            return;
        }
        let Some(fix) = magnetic_fix_at(m, t) else { return };
        match filter.update_fix(&fix) {
            Ok(_) => self.last_s = t,
            Err(e) => tracing::debug!(sequence = m.sequence, error = %e, "magnetic fix not applied"),
        }
    }

    /// A keyframe at `t_ns` whose network pose is `odometry` (`reset`: the network's pose was
    /// just reset there, so no increment is weighed): the filter's camera pose.
    pub fn keyframe(&mut self, t_ns: u64, odometry: &Pose, reset: bool) -> Result<Pose, String> {
        let t = self.seconds(t_ns).max(self.last_s);
        let filter = self.filter.as_mut().ok_or("the filter has not started")?;
        let pose = if reset { filter.restart_odometry(t, odometry) } else { filter.keyframe(t, Some(odometry)) }
            .map_err(|e| e.to_string())?;
        self.last_s = t;
        Ok(pose)
    }
}
