//! From a magnet position and axis to the camera's pose.

use capsule_geometry::{Pose, closest_roll};
use capsule_magnetics::quaternion_from_axis;
use nalgebra::{Translation3, Unit, UnitQuaternion, Vector3};

/// The camera pose (camera -> world) whose magnet, through the hand-eye calibration
/// `camera_from_magnet` (magnet -> camera), sits at `position` with its moment along `axis`;
/// of all such poses (they differ by the roll about the axis, which a 5-DoF fit cannot see) the
/// one whose orientation is closest to `previous` ([`capsule_geometry::closest_roll`]):
/// the roll is carried by continuity from whatever seeded `previous` (the initial pose).
///
/// NOTE (merge): this is the same fit -> camera-pose conversion as
/// `capsule_cluster::magnetic::camera_track` and `capsule_train::eval::magnetic_only`, which are
/// being unified into one domain function elsewhere; when that lands, this function must be
/// replaced by (or become) that one, so that every magnetic baseline resolves the roll the same way.
pub fn camera_pose_from_magnet(
    position: &Vector3<f64>,
    axis: &Unit<Vector3<f64>>,
    camera_from_magnet: &Pose,
    previous: &UnitQuaternion<f64>,
) -> Pose {
    let magnet_from_camera = camera_from_magnet.inverse();
    let shortest = quaternion_from_axis(axis);
    let rotation = closest_roll(&shortest, &magnet_from_camera.rotation, previous);
    Pose::from_parts(Translation3::from(*position), rotation) * magnet_from_camera
}
