//! Causal state estimation over the magnetic fits, and their fusion with visual odometry.
//!
//! - [`MagneticKalman`]: a constant-velocity Kalman filter at the Hall rate on the magnet's
//!   position and axis, each fix weighted by its own covariance, chi-square gating, the camera
//!   pose through the hand-eye calibration with the roll carried by continuity;
//! - [`VisualMagneticEkf`]: an error-state EKF on the camera pose (right perturbation on SO(3))
//!   with velocity and angular rate, taking the fixes as 5-DoF absolute measurements and
//!   visual-odometry increments as relative-pose measurements by stochastic cloning, so vision
//!   carries the roll about the magnet axis.
//!
//! Inputs are validated domain types ([`MagneticFix`], [`VoIncrement`]); every refusal is a
//! [`FilterError`], never a panic. Units SI, poses body -> world (`capsule-geometry`).

mod ekf;
mod error;
mod input;
mod kalman;
mod linalg;
mod pose;

pub use ekf::{DEFAULT_EKF_ACCEL_PSD, DEFAULT_EKF_ANGULAR_ACCEL_PSD, EKF_DIM, EkfConfig, EkfState, VisualMagneticEkf};
pub use error::{FilterError, Result};
pub use input::{FixQuality, FlagReason, MagneticFix, VoIncrement};
pub use kalman::{
    DEFAULT_KALMAN_ACCEL_PSD, DEFAULT_KALMAN_AXIS_ACCEL_PSD, KALMAN_DIM, KalmanConfig, KalmanState, MagneticKalman,
    UpdateOutcome,
};
pub use linalg::chi2_999;
pub use pose::camera_pose_from_magnet;

#[cfg(test)]
mod tests;
