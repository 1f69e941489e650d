//! Geometry of the capsule localization cluster: rigid poses, the SE(3) exponential and
//! logarithm, trajectories, timestamp association, Umeyama alignment, absolute and relative
//! trajectory error, and TUM trajectory files.
//!
//! # Conventions
//! - A [`Pose`] is an active rigid transform from a body frame (camera or magnet) into the
//!   world frame: `p_world = R * p_body + t`. Its rotation is a unit quaternion in Hamilton
//!   convention (`w + xi + yj + zk`), as nalgebra stores it.
//! - Quaternions cross process boundaries in two orders: the project's protobuf contracts use
//!   `(w, x, y, z)`; TUM files use `(qx, qy, qz, qw)`. [`quat_from_wxyz`], [`quat_to_wxyz`],
//!   [`quat_from_tum`] and [`quat_to_tum`] are the only conversions; use them.
//! - Lengths are metres, angles radians (degrees only where a name says `_deg`), timestamps of
//!   trajectories seconds as `f64` (TUM's unit; the wire uses integer nanoseconds).
//! - Tangent vectors of SE(3) are ordered `[rho; omega]` (translation part first).
//! - A magnetic fit becomes a camera pose in one place, [`camera_from_fit`] (hand-eye
//!   calibration, roll 0 or resolved by [`closest_roll`]).

mod hand_eye;
mod metrics;
mod se3;
mod trajectory;
mod tum;

pub use hand_eye::{axis_orientation, camera_from_fit};
pub use metrics::{
    AlignError, Alignment, ErrorStats, PoseRelation, Sim3, StatsError, absolute_errors, align_umeyama, relative_errors,
    tilt_roll_errors_deg,
};
pub use se3::{
    Pose, closest_roll, exp_se3, exp_so3, log_se3, log_so3, quat_from_tum, quat_from_wxyz, quat_to_tum, quat_to_wxyz,
    rotation_angle,
};
pub use trajectory::{AssociateError, StampedPose, Trajectory, TrajectoryError, associate};
pub use tum::{TumError, read_tum, read_tum_str, write_tum};
