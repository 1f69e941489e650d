//! Classical (geometric) visual odometry for the capsule, in four layers that can be used alone:
//!
//! - [`corners`]: Shi-Tomasi "good features to track", as OpenCV's `goodFeaturesToTrack`;
//! - [`klt`]: pyramidal Lucas-Kanade in Bouguet's formulation, as OpenCV's
//!   `calcOpticalFlowPyrLK`, with a forward-backward check;
//! - [`epipolar`]: the normalized 8-point essential matrix inside RANSAC (Sampson distance,
//!   adaptive iteration count, seeded deterministic sampling) and the pose recovered from it
//!   (four candidates, cheirality), as OpenCV's `recoverPose`;
//! - [`vo`]: a keyframe VO over a frame sequence whose metric scale comes from a reference
//!   the caller supplies (see the crate README), giving timestamped camera poses and
//!   increments in the camera frame, the input `capsule-filter`'s `OdometryEkf` takes.
//!
//! Images are `capsule_vision::Plane`s (grey `f32`, the 0..255 scale of 8-bit input).

pub mod corners;
pub mod distortion;
pub mod epipolar;
mod error;
pub mod klt;
mod rng;
pub mod vo;

pub use corners::{CornerParams, good_features_to_track, good_features_to_track_excluding, min_eigen_map};
pub use distortion::BrownConrady;
pub use epipolar::{
    Intrinsics, RansacParams, RecoveredPose, RelativePose, essential_eight_point, estimate_relative_pose,
    ransac_essential, recover_pose, sampson_distance_sq,
};
pub use error::{Result, VoError};
pub use klt::{LkParams, LkTracker, Pyramid, Track, TrackStatus};
pub use rng::XorShift64;
pub use vo::{GeometricVo, StepOutcome, Undistort, VoConfig, VoKeyframe, VoStep, VoTrajectory, rotation_error_deg};
