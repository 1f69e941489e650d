//! [`ScaledVoEkf`]: the EKF over the fits and a **monocular** visual odometry, whose steps carry
//! a rotation and a translation direction but no length. Each step's length is the distance
//! the camera travelled between the step's two times according to a [`MagneticKalman`] run on
//! the same fits (the scale reference a capsule has; the VO itself cannot see it), the step so
//! scaled is chained into the VO's own trajectory, and that trajectory drives an
//! [`OdometryEkf`]. One implementation for `capsule eval`'s `vo (geometric)` and `ekf-vo` and
//! the fusion service's classical-VO model, so what is served is what was measured.
//!
//! The translation of such an increment is not independent of the fits (its norm came from
//! them), so the noise it is given should be large in translation; its rotation and direction
//! are the frames' own, and the rotation is what carries the roll about the magnet's axis.

use capsule_geometry::Pose;
use nalgebra::{Translation3, Unit, UnitQuaternion, Vector3};

use crate::error::{FilterError, Result};
use crate::input::{MagneticFix, check_pose, finite_time};
use crate::kalman::UpdateOutcome;
use crate::{EkfConfig, KalmanConfig, MagneticKalman, OdometryEkf, VoNoise};

/// The noise `ekf-vo` (`capsule eval`, `capsule vo`, the fusion service's `ekf-vo` model) tells
/// the EKF for a classical-VO increment, per axis: rotation about the optical axis (the roll)
/// 0.01 deg plus 0.1 x the step's angle, about the lateral axes 10 x that (a narrow-angle
/// monocular VO confuses those turns with a sideways translation, and letting them pull the
/// tilt against the fits bent the roll), translation 0.3 mm + 1 x its norm (the norm is the
/// magnetic Kalman filter's, not the frames'). The best of
/// `capsule_train::vo::CLASSICAL_VO_TUNING_GRID` x `CLASSICAL_VO_LATERAL_GRID` x
/// `CLASSICAL_VO_ROLL_PRIOR_GRID` on the train and validation sessions of both magnetic worlds
/// (`capsule eval --tune-vo --tune-data`, models/README.md); the test split was not used.
/// Kept when the fixes' gain was constrained ([`crate::VisualMagneticEkf`], 2026-12-18): the
/// grid's new best (isotropic, no relative translation term) won the pooled score only through
/// one session every method loses, and is worse on the other train and validation sessions of
/// the clinical world (models/README.md says what was measured and in which order).
pub const DEFAULT_CLASSICAL_VO_NOISE: VoNoise = VoNoise {
    translation_m: 3e-4,
    translation_rel: 1.0,
    rotation_deg: 0.01,
    rotation_rel: 0.1,
    lateral_rotation_factor: 10.0,
};

/// The sigma (rad/s) of `ekf-vo`'s prior that the capsule rarely turns about its own (the
/// magnet's) axis while vision is present ([`EkfConfig::roll_rate_sigma_with_vision`]). Tuned
/// with the noise above: the weakest prior of the grid (1 rad/s) won in both worlds, a stronger
/// one (0.1 rad/s) costs the rolling sessions more than it gives the others.
pub const DEFAULT_CLASSICAL_VO_ROLL_RATE_SIGMA: f64 = 1.0;

/// The EKF configuration `ekf-vo` runs with (`capsule eval`, `capsule vo`, the fusion service):
/// [`EkfConfig::default`] with the roll prior [`DEFAULT_CLASSICAL_VO_ROLL_RATE_SIGMA`].
pub fn classical_vo_ekf_config() -> EkfConfig {
    EkfConfig { roll_rate_sigma_with_vision: DEFAULT_CLASSICAL_VO_ROLL_RATE_SIGMA, ..EkfConfig::default() }
}

/// Tolerance when matching a step's start to the last keyframe's time, seconds.
const STEP_TIME_TOLERANCE_S: f64 = 1e-6;

/// What a VO step did to the filter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StepUse {
    /// Scaled, chained and weighed (or gated) by the EKF.
    Used {
        /// The length given to the step, metres.
        norm_m: f64,
    },
    /// The step does not start at the VO's last keyframe (a step missed, or none yet): the
    /// trajectory restarts at its end without an increment.
    Restarted,
}

/// The fits' Kalman filter as the scale reference, the monocular VO's scaled trajectory and
/// the EKF it drives (see the module documentation). Times are seconds on one clock,
/// non-decreasing across every call.
#[derive(Debug, Clone)]
pub struct ScaledVoEkf {
    kalman: MagneticKalman,
    ekf: OdometryEkf,
    /// The VO trajectory's last keyframe: time, its pose, and the Kalman filter's camera
    /// position then (the scale reference; `None` while the filter has no estimate).
    last: Option<(f64, Pose, Option<Vector3<f64>>)>,
    initial: Pose,
}

impl ScaledVoEkf {
    /// Starts both filters at the camera pose `initial` at `time_s`.
    pub fn new(
        kalman: KalmanConfig,
        ekf: EkfConfig,
        noise: VoNoise,
        camera_from_magnet: Pose,
        time_s: f64,
        initial: &Pose,
    ) -> Result<Self> {
        check_pose(initial, "initial camera pose")?;
        Ok(Self {
            kalman: MagneticKalman::with_initial_pose(kalman, camera_from_magnet, time_s, initial)?,
            ekf: OdometryEkf::new(ekf, noise, camera_from_magnet, time_s, initial, None)?,
            last: None,
            initial: *initial,
        })
    }

    /// Weighs one fix in both filters. A fix either filter refuses leaves that filter as it was
    /// (the EKF's outcome is returned).
    pub fn update_fix(&mut self, fix: &MagneticFix) -> Result<UpdateOutcome> {
        // The reference's refusal (gated, out of order) changes nothing it holds. A restart
        // (it lost the fits and jumped to this one) breaks the reference: the step spanning the
        // jump must not take the jump as its length.
        if let Ok(UpdateOutcome::Restarted) = self.kalman.update(fix)
            && let Some(last) = self.last.as_mut()
        {
            last.2 = None;
        }
        self.ekf.update_fix(fix)
    }

    /// The Kalman filter's camera position at `time_s` (predicting it there).
    fn reference_at(&mut self, time_s: f64) -> Result<Option<Vector3<f64>>> {
        self.kalman.predict(time_s)?;
        Ok(self.kalman.camera_pose().map(|p| p.translation.vector))
    }

    /// The VO (re)started at `time_s` (its first frame, or the first after a loss): the
    /// trajectory continues from its last pose without an increment.
    pub fn vo_start(&mut self, time_s: f64) -> Result<()> {
        let time_s = finite_time(time_s)?;
        let reference = self.reference_at(time_s)?;
        let pose = self.vo_pose();
        self.ekf.restart_odometry(time_s, &pose)?;
        self.last = Some((time_s, pose, reference));
        Ok(())
    }

    /// A VO step from its keyframe at `from_s` to the one at `to_s`: `rotation` is the later
    /// camera's orientation in the earlier camera's frame, `direction` the unit direction of the
    /// later camera's centre there.
    pub fn vo_step(
        &mut self,
        from_s: f64,
        to_s: f64,
        rotation: &UnitQuaternion<f64>,
        direction: &Unit<Vector3<f64>>,
    ) -> Result<StepUse> {
        let (from_s, to_s) = (finite_time(from_s)?, finite_time(to_s)?);
        if to_s <= from_s {
            return Err(FilterError::OutOfOrder { now: from_s, got: to_s });
        }
        let finite = rotation.coords.iter().chain(direction.iter()).all(|v| v.is_finite());
        if !finite {
            return Err(FilterError::NonFinite("visual odometry step"));
        }
        if (rotation.coords.norm() - 1.0).abs() > 1e-6 || (direction.norm() - 1.0).abs() > 1e-6 {
            return Err(FilterError::Degenerate("visual odometry step: rotation or direction not of unit norm"));
        }
        let Some((last_s, last_pose, last_reference)) = self.last else {
            self.vo_start(to_s)?;
            return Ok(StepUse::Restarted);
        };
        if (last_s - from_s).abs() > STEP_TIME_TOLERANCE_S {
            self.vo_start(to_s)?;
            return Ok(StepUse::Restarted);
        }
        let reference = self.reference_at(to_s)?;
        let Some(norm_m) = last_reference.zip(reference).map(|(a, b)| (b - a).norm()) else {
            // No length for this step (the reference restarted or has no estimate): the chain
            // restarts here rather than tell the EKF the camera did not move.
            self.vo_start(to_s)?;
            return Ok(StepUse::Restarted);
        };
        let increment = Pose::from_parts(Translation3::from(direction.into_inner() * norm_m), *rotation);
        let pose = last_pose * increment;
        self.ekf.keyframe(to_s, Some(&pose))?;
        self.last = Some((to_s, pose, reference));
        Ok(StepUse::Used { norm_m })
    }

    /// The EKF's camera pose at `time_s` (predicted there; no keyframe is cloned).
    pub fn pose_at(&mut self, time_s: f64) -> Result<Pose> {
        self.ekf.keyframe(time_s, None)
    }

    /// The scaled VO's own pose at its last keyframe (the initial pose before any): the
    /// `vo (geometric)` estimate.
    pub fn vo_pose(&self) -> Pose {
        self.last.map_or(self.initial, |(_, pose, _)| pose)
    }

    /// The EKF.
    pub fn odometry_ekf(&self) -> &OdometryEkf {
        &self.ekf
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::input::FixQuality;
    use nalgebra::Matrix5;

    fn pose(x: f64, roll: f64) -> Pose {
        Pose::from_parts(Translation3::new(x, 0.0, 0.06), UnitQuaternion::from_euler_angles(0.0, 0.0, roll))
    }

    fn fix(t: f64, x: f64) -> MagneticFix {
        let cov = Matrix5::from_diagonal(&[1e-8, 1e-8, 1e-8, 1e-4, 1e-4].into());
        MagneticFix::new(t, Vector3::new(x, 0.0, 0.06), Vector3::z(), [Vector3::x(), Vector3::y()], cov, FixQuality::Ok)
            .unwrap()
    }

    /// The capsule moves along x at 10 mm/s while turning about its own (the magnet's) axis
    /// at 0.5 rad/s; the fits see the motion, not the turn; the VO's steps give the turn and
    /// the direction without the length. The step lengths come from the fits, the trajectory
    /// and the EKF follow the roll.
    #[test]
    fn steps_are_scaled_by_the_fits_and_carry_the_roll() {
        let hand_eye = Pose::identity();
        let config = (KalmanConfig::default(), EkfConfig::default(), VoNoise::default());
        let mut f = ScaledVoEkf::new(config.0, config.1, config.2, hand_eye, 0.0, &pose(0.0, 0.0)).unwrap();
        let truth = |t: f64| pose(0.01 * t, 0.5 * t);
        f.vo_start(0.0).unwrap();
        let mut norms = Vec::new();
        for k in 1..=20 {
            let t = f64::from(k) * 0.1;
            for i in 1..=10 {
                let tf = t - 0.1 + f64::from(i) * 0.01;
                f.update_fix(&fix(tf, 0.01 * tf)).unwrap();
            }
            let inc = truth(t - 0.1).inverse() * truth(t);
            let dir = Unit::new_normalize(inc.translation.vector);
            match f.vo_step(t - 0.1, t, &inc.rotation, &dir).unwrap() {
                StepUse::Used { norm_m } => norms.push(norm_m),
                StepUse::Restarted => panic!("step {k} not used"),
            }
        }
        // The true step is 1 mm; the reference settles on it after the filter's start.
        let late: Vec<f64> = norms[5..].to_vec();
        assert!(late.iter().all(|n| (n - 1e-3).abs() < 3e-4), "{late:?}");
        let est = f.pose_at(2.0).unwrap();
        let roll = est.rotation.euler_angles().2;
        assert!((0.7..1.05).contains(&roll), "roll {roll}, the truth's 1.0");
        assert!((est.translation.vector.x - 0.02).abs() < 1e-3, "{:?}", est.translation);
        let vo_roll = f.vo_pose().rotation.euler_angles().2;
        assert!((vo_roll - 1.0).abs() < 1e-6, "the VO's own roll {vo_roll}");
    }

    #[test]
    fn a_step_from_elsewhere_restarts_and_bad_steps_are_refused() {
        let c = (KalmanConfig::default(), EkfConfig::default(), VoNoise::default());
        let mut f = ScaledVoEkf::new(c.0, c.1, c.2, Pose::identity(), 0.0, &pose(0.0, 0.0)).unwrap();
        let dir = Unit::new_normalize(Vector3::x());
        let q = UnitQuaternion::identity();
        // No start yet: the first step restarts.
        assert_eq!(f.vo_step(0.0, 0.1, &q, &dir).unwrap(), StepUse::Restarted);
        // A step whose start is not the last keyframe (0.1 s) restarts too.
        assert_eq!(f.vo_step(0.15, 0.2, &q, &dir).unwrap(), StepUse::Restarted);
        assert!(matches!(f.vo_step(0.2, 0.3, &q, &dir).unwrap(), StepUse::Used { .. }));
        assert!(f.vo_step(0.4, 0.35, &q, &dir).is_err());
        assert!(f.vo_step(f64::NAN, 0.5, &q, &dir).is_err());
        let bad = Unit::new_unchecked(Vector3::new(f64::NAN, 0.0, 0.0));
        assert!(f.vo_step(0.3, 0.5, &q, &bad).is_err());
    }
}
