//! Causal state estimation over the magnetic fits, and their fusion with visual odometry.
//!
//! - [`MagneticKalman`]: a constant-velocity Kalman filter at the Hall rate on the magnet's
//!   position and axis, each fix weighted by its own covariance, chi-square gating, the camera
//!   pose through the hand-eye calibration with the roll carried by continuity;
//! - [`VisualMagneticEkf`]: an error-state EKF on the camera pose (right perturbation on SO(3))
//!   with velocity and angular rate, taking the fixes as 5-DoF absolute measurements and
//!   visual-odometry increments as relative-pose measurements by stochastic cloning, so vision
//!   carries the roll about the magnet axis;
//! - [`OdometryEkf`]: that EKF driven by an odometry's keyframe poses (their increments, with
//!   the noise model [`VoNoise`]): what `capsule eval`'s `ekf-*` methods and the fusion
//!   service's `+ekf` models run;
//! - [`ScaledVoEkf`]: that EKF driven by a monocular VO's steps (rotation and direction), each
//!   step's length from a [`MagneticKalman`] on the same fits: `capsule eval`'s `ekf-vo`.
//!
//! Inputs are validated domain types ([`MagneticFix`], [`VoIncrement`]); every refusal is a
//! [`FilterError`], never a panic. Units SI, poses body -> world (`capsule-geometry`).
//!
//! ```
//! use capsule_filter::{
//!     EkfConfig, FixQuality, KalmanConfig, MagneticFix, MagneticKalman, UpdateOutcome, VisualMagneticEkf,
//!     VoIncrement,
//! };
//! use capsule_geometry::Pose;
//! use nalgebra::{Matrix5, Translation3, UnitQuaternion, Vector3};
//!
//! // Hand-eye calibration: the magnet 12 mm behind the lens (magnet -> camera).
//! let camera_from_magnet = Pose::from_parts(Translation3::new(0.0, 0.0, -0.012), UnitQuaternion::identity());
//! let start = Pose::from_parts(Translation3::new(0.0, 0.0, 0.06), UnitQuaternion::identity());
//! let mut kalman = MagneticKalman::with_initial_pose(KalmanConfig::default(), camera_from_magnet, 0.0, &start)?;
//! let mut ekf = VisualMagneticEkf::new(EkfConfig::default(), camera_from_magnet, 0.0, &start)?;
//!
//! // A fix (normally `MagneticFix::from_estimate(t, &estimate)`): 1 mm, 1 degree.
//! let s2 = [1e-6, 1e-6, 1e-6, 3e-4, 3e-4];
//! let covariance = Matrix5::from_diagonal(&s2.into());
//! let basis = [Vector3::x(), Vector3::y()];
//! let fix = MagneticFix::new(0.01, Vector3::new(0.0, 0.0, 0.048), Vector3::z(), basis, covariance, FixQuality::Ok)?;
//! assert!(matches!(kalman.update(&fix)?, UpdateOutcome::Accepted { .. }));
//! ekf.update_fix(&fix)?;
//!
//! // A visual-odometry increment from the keyframe at 0 s (the EKF cloned it at the start).
//! let still = VoIncrement::with_sigmas(0.0, 0.15, Pose::identity(), Vector3::repeat(1e-4), Vector3::repeat(0.01))?;
//! ekf.update_vo(&still)?;
//! let pose = ekf.camera_pose();
//! assert!((pose.translation.vector - start.translation.vector).norm() < 1e-3);
//! assert!(kalman.camera_pose().is_some());
//! # Ok::<(), capsule_filter::FilterError>(())
//! ```

mod ekf;
mod error;
mod input;
mod kalman;
mod linalg;
mod odometry;
mod pose;
mod scaled_vo;

pub use ekf::{DEFAULT_EKF_ACCEL_PSD, DEFAULT_EKF_ANGULAR_ACCEL_PSD, EKF_DIM, EkfConfig, EkfState, VisualMagneticEkf};
pub use error::{FilterError, Result};
pub use input::{FixQuality, FlagReason, MagneticFix, VoIncrement};
pub use kalman::{
    DEFAULT_KALMAN_ACCEL_PSD, DEFAULT_KALMAN_AXIS_ACCEL_PSD, KALMAN_DIM, KalmanCarry, KalmanConfig, KalmanState,
    MagneticKalman, UpdateOutcome,
};
pub use linalg::chi2_999;
pub use odometry::{DEFAULT_VO_NOISE, OdometryEkf, VoNoise};
pub use pose::camera_pose_from_magnet;
pub use scaled_vo::{
    DEFAULT_CLASSICAL_VO_NOISE, DEFAULT_CLASSICAL_VO_ROLL_RATE_SIGMA, ScaledVoEkf, StepUse, classical_vo_ekf_config,
};

#[cfg(test)]
mod tests;
