//! [`OdometryEkf`]: the [`VisualMagneticEkf`] driven by an odometry that reports absolute
//! poses at keyframes (a visual-odometry or fusion network's own trajectory), each keyframe's
//! increment `E_{k-1}^-1 E_k` weighed with the noise model [`VoNoise`], the fits at the Hall
//! rate in between. One implementation for the evaluation (`capsule eval`'s `ekf-*` methods)
//! and the fusion service (its `+ekf` models), so what is served is what was measured.

use capsule_geometry::{Pose, rotation_angle};
use nalgebra::Vector3;

use crate::error::{FilterError, Result};
use crate::input::{MagneticFix, VoIncrement};
use crate::kalman::UpdateOutcome;
use crate::{EkfConfig, VisualMagneticEkf};

/// The noise the EKF is told for one increment, per axis: translation sigma
/// `translation_m + translation_rel * |t|` (metres) and rotation sigma
/// `rotation_deg + rotation_rel * angle` (degrees, the angle in radians times the factor)
/// about the camera's optical (z) axis, `lateral_rotation_factor` times that about its x and y
/// axes. A monocular VO with a narrow field of view measures the turn about its optical axis
/// far better than the turns about the lateral axes, which look like a sideways translation.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct VoNoise {
    pub translation_m: f64,
    pub translation_rel: f64,
    pub rotation_deg: f64,
    pub rotation_rel: f64,
    pub lateral_rotation_factor: f64,
}

/// The increments' noise tuned with `capsule eval --tune-vo --split validation` (the grid of
/// `capsule_train::eval::tune_vo_noise`; models/README.md): 0.1 mm and 0.3 deg + 0.3 x angle.
pub const DEFAULT_VO_NOISE: VoNoise = VoNoise {
    translation_m: 1e-4,
    translation_rel: 0.0,
    rotation_deg: 0.3,
    rotation_rel: 0.3,
    lateral_rotation_factor: 1.0,
};

impl Default for VoNoise {
    fn default() -> Self {
        DEFAULT_VO_NOISE
    }
}

impl VoNoise {
    /// Checks the sigmas: finite, the constant parts > 0, the relative parts >= 0, the lateral
    /// factor > 0.
    pub fn validate(&self) -> Result<()> {
        let ok = |v: f64| v.is_finite() && v >= 0.0;
        let fine = ok(self.translation_m)
            && ok(self.translation_rel)
            && ok(self.rotation_deg)
            && ok(self.rotation_rel)
            && self.translation_m > 0.0
            && self.rotation_deg > 0.0
            && self.lateral_rotation_factor.is_finite()
            && self.lateral_rotation_factor > 0.0;
        if fine {
            Ok(())
        } else {
            Err(FilterError::InvalidConfig {
                field: "vo_noise",
                reason: format!(
                    "{self:?}: sigmas must be finite, the constant parts > 0, the relative >= 0, the lateral factor > 0"
                ),
            })
        }
    }

    /// Per-axis sigmas (metres, radians) of an increment.
    pub fn sigmas(&self, relative: &Pose) -> (Vector3<f64>, Vector3<f64>) {
        let t = self.translation_m + self.translation_rel * relative.translation.vector.norm();
        let r = self.rotation_deg.to_radians() + self.rotation_rel * rotation_angle(&relative.rotation);
        let lateral = r * self.lateral_rotation_factor;
        (Vector3::repeat(t), Vector3::new(lateral, lateral, r))
    }
}

/// The EKF over fits and an odometry's keyframe poses. Times are seconds on one clock
/// (non-decreasing); the odometry's poses may drift or be offset: only their increments are used.
#[derive(Debug, Clone)]
pub struct OdometryEkf {
    ekf: VisualMagneticEkf,
    noise: VoNoise,
    /// The odometry's pose at the keyframe the filter cloned, and that keyframe's time.
    previous: Option<(f64, Pose)>,
}

impl OdometryEkf {
    /// Starts at the camera pose `initial` at `time_s` (a keyframe), the odometry's own pose
    /// there being `odometry` (`None`: its first pose comes later, see [`Self::keyframe`]).
    pub fn new(
        config: EkfConfig,
        noise: VoNoise,
        camera_from_magnet: Pose,
        time_s: f64,
        initial: &Pose,
        odometry: Option<&Pose>,
    ) -> Result<Self> {
        noise.validate()?;
        let mut ekf = VisualMagneticEkf::new(config, camera_from_magnet, time_s, initial)?;
        ekf.set_keyframe(time_s)?;
        Ok(Self { ekf, noise, previous: odometry.map(|p| (time_s, *p)) })
    }

    /// Weighs one fix (predicting to its time).
    pub fn update_fix(&mut self, fix: &MagneticFix) -> Result<UpdateOutcome> {
        self.ekf.update_fix(fix)
    }

    /// A keyframe at `time_s` (after the fits up to it): with `odometry`, the odometry's pose
    /// there, the increment from the previous keyframe's pose is weighed (an increment that
    /// cannot be used, or the first pose, only clones the keyframe); without, the filter only
    /// predicts to it. Returns the filter's camera pose at the keyframe.
    pub fn keyframe(&mut self, time_s: f64, odometry: Option<&Pose>) -> Result<Pose> {
        let Some(current) = odometry else {
            self.ekf.predict(time_s)?;
            return Ok(self.ekf.camera_pose());
        };
        let used = match self.previous {
            Some((t0, previous)) => {
                let relative = previous.inverse() * current;
                let (st, sr) = self.noise.sigmas(&relative);
                VoIncrement::with_sigmas(t0, time_s, relative, st, sr)
                    .is_ok_and(|increment| self.ekf.update_vo(&increment).is_ok())
            }
            None => false,
        };
        if !used {
            // The first pose, an unusable increment, or the filter restarted since the last
            // keyframe: clone here, so the next increment starts from this keyframe.
            self.ekf.set_keyframe(time_s)?;
        }
        self.previous = Some((time_s, *current));
        Ok(self.ekf.camera_pose())
    }

    /// The odometry restarts at `time_s` from `odometry` (its pose was reset, so the increment
    /// from the previous keyframe means nothing): the filter predicts and clones the keyframe
    /// without weighing an increment. Returns the filter's camera pose.
    pub fn restart_odometry(&mut self, time_s: f64, odometry: &Pose) -> Result<Pose> {
        self.ekf.set_keyframe(time_s)?;
        self.previous = Some((time_s, *odometry));
        Ok(self.ekf.camera_pose())
    }

    /// The filter's camera pose now.
    pub fn camera_pose(&self) -> Pose {
        self.ekf.camera_pose()
    }

    /// The filter itself.
    pub fn ekf(&self) -> &VisualMagneticEkf {
        &self.ekf
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::input::FixQuality;
    use nalgebra::{Matrix5, Translation3, UnitQuaternion};

    fn pose(x: f64, roll: f64) -> Pose {
        Pose::from_parts(Translation3::new(x, 0.0, 0.06), UnitQuaternion::from_euler_angles(0.0, 0.0, roll))
    }

    #[test]
    fn vo_noise_grows_with_the_increment_and_is_validated() {
        let n = VoNoise {
            translation_m: 1e-3,
            translation_rel: 0.5,
            rotation_deg: 1.0,
            rotation_rel: 0.0,
            lateral_rotation_factor: 1.0,
        };
        let step = Pose::from_parts(Translation3::new(0.002, 0.0, 0.0), UnitQuaternion::identity());
        let (t, r) = n.sigmas(&step);
        assert!((t.x - 2e-3).abs() < 1e-12 && (r.z - 1f64.to_radians()).abs() < 1e-12);
        assert!(n.validate().is_ok());
        let (_, r) = VoNoise::default().sigmas(&pose(0.0, 0.5));
        assert!((r.x - 0.3f64.to_radians() - 0.15).abs() < 1e-9, "{r:?}");
        assert!(VoNoise { translation_m: 0.0, ..n }.validate().is_err());
        assert!(VoNoise { rotation_rel: f64::NAN, ..n }.validate().is_err());
        assert!(VoNoise { lateral_rotation_factor: 0.0, ..n }.validate().is_err());
        assert!(VoNoise { lateral_rotation_factor: f64::INFINITY, ..n }.validate().is_err());
        // The lateral axes (x, y) get the factor, the optical axis (z) not.
        let (_, r) = VoNoise { lateral_rotation_factor: 5.0, ..n }.sigmas(&step);
        assert!((r.x - 5f64.to_radians()).abs() < 1e-12 && (r.y - r.x).abs() < 1e-15, "{r:?}");
        assert!((r.z - 1f64.to_radians()).abs() < 1e-12, "{r:?}");
    }

    #[test]
    fn the_odometry_carries_the_roll_the_fits_cannot_see() {
        // The capsule turns about its own (the magnet's) axis, z, at 0.5 rad/s while the fits,
        // which cannot see that turn, say it stays put; an odometry offset by a constant pose
        // reports the turn. The filter follows the odometry's roll and the fits' position.
        let hand_eye = Pose::identity();
        let start = pose(0.0, 0.0);
        let offset = pose(0.3, 1.0);
        let mut f =
            OdometryEkf::new(EkfConfig::default(), VoNoise::default(), hand_eye, 0.0, &start, Some(&offset)).unwrap();
        let cov = Matrix5::from_diagonal(&[1e-8, 1e-8, 1e-8, 1e-4, 1e-4].into());
        let mut last = start;
        for k in 1..=20 {
            let t = k as f64 * 0.1;
            for i in 1..=4 {
                let tf = t - 0.1 + i as f64 * 0.025;
                let fix = MagneticFix::new(
                    tf,
                    Vector3::new(0.0, 0.0, 0.06),
                    Vector3::z(),
                    [Vector3::x(), Vector3::y()],
                    cov,
                    FixQuality::Ok,
                )
                .unwrap();
                f.update_fix(&fix).unwrap();
            }
            let odometry = offset * pose(0.0, 0.5 * t);
            last = f.keyframe(t, Some(&odometry)).unwrap();
        }
        let roll = last.rotation.euler_angles().2;
        // Most of it: the filter's prior that the capsule rarely turns about its own axis
        // (`roll_rate_sigma_with_vision`) holds some back (measured: 0.84 rad).
        assert!((0.7..1.05).contains(&roll), "roll {roll} rad, the odometry's 1.0");
        assert!(last.translation.vector.xy().norm() < 1e-3, "{:?}", last.translation);
        // Without the odometry the roll stays where it started.
        let mut g = OdometryEkf::new(EkfConfig::default(), VoNoise::default(), hand_eye, 0.0, &start, None).unwrap();
        let still = g.keyframe(2.0, None).unwrap();
        assert!(still.rotation.euler_angles().2.abs() < 1e-6);
        // A restart clones without weighing the jump.
        let before = f.camera_pose();
        let after = f.restart_odometry(2.1, &pose(5.0, -2.0)).unwrap();
        assert!((after.translation.vector - before.translation.vector).norm() < 1e-3);
    }
}
