//! From a magnet position and axis to the camera's pose.

use capsule_geometry::{Pose, camera_from_fit};
use nalgebra::{Translation3, Unit, UnitQuaternion, Vector3};

/// The camera pose (camera -> world) whose magnet, through the hand-eye calibration
/// `camera_from_magnet` (magnet -> camera), sits at `position` with its moment along `axis`;
/// of all such poses (they differ by the roll about the axis, which a 5-DoF fit cannot see) the
/// one whose orientation is closest to `previous`: the roll is carried by continuity from
/// whatever seeded `previous` (the initial pose). This is the project's one fit -> camera rule,
/// [`capsule_geometry::camera_from_fit`], for an axis already known to be a unit vector.
pub fn camera_pose_from_magnet(
    position: &Vector3<f64>,
    axis: &Unit<Vector3<f64>>,
    camera_from_magnet: &Pose,
    previous: &UnitQuaternion<f64>,
) -> Pose {
    // A unit axis and finite position (the filters keep both) always convert; the fallback only
    // keeps this total.
    camera_from_fit(position, axis.as_ref(), camera_from_magnet, Some(previous))
        .unwrap_or_else(|| Pose::from_parts(Translation3::from(*position), *previous))
}
