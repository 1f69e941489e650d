//! The camera pose a 5-DoF magnetic fit implies, through the hand-eye calibration: the one
//! place the fusion service, the magnetic-only baseline of the cluster and the trainer's
//! features and evaluation turn a fit (magnet position and moment axis, world frame) into a
//! camera pose.
//!
//! The roll about the magnet's axis is unobservable. Without a previous estimate it is the
//! fit's own convention ("roll 0": the minimal rotation taking world +z to the axis, a half
//! turn about +x for an axis along -z, as `capsule_magnetics::quaternion_from_axis`); with
//! one, it is resolved by continuity with [`closest_roll`]: of all camera orientations
//! consistent with the axis, the one closest to the previous camera orientation.

use nalgebra::{Translation3, Unit, UnitQuaternion, Vector3};

use crate::se3::{Pose, closest_roll};

/// The "roll 0" orientation of a magnet whose moment points along `axis`: the minimal
/// rotation taking +z to it (a half turn about +x when `axis` is -z).
pub fn axis_orientation(axis: &Unit<Vector3<f64>>) -> UnitQuaternion<f64> {
    UnitQuaternion::rotation_between(&Vector3::z(), &axis.into_inner())
        .unwrap_or_else(|| UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI))
}

/// The camera pose (camera -> world) of a magnet at `position` with its moment along `axis`,
/// through `camera_from_magnet` (the hand-eye calibration, magnet -> camera). `previous` is
/// the previous camera orientation (camera -> world) to take the roll from ([`closest_roll`]);
/// `None` takes roll 0. `None` when the position or axis is not finite or the axis is (almost)
/// zero.
pub fn camera_from_fit(
    position: &Vector3<f64>,
    axis: &Vector3<f64>,
    camera_from_magnet: &Pose,
    previous: Option<&UnitQuaternion<f64>>,
) -> Option<Pose> {
    if !(position.iter().chain(axis.iter()).all(|v| v.is_finite())) {
        return None;
    }
    let axis = Unit::try_new(*axis, 1e-9)?;
    let magnet_from_camera = camera_from_magnet.inverse();
    let roll0 = axis_orientation(&axis);
    let rotation = match previous {
        Some(previous) => closest_roll(&roll0, &magnet_from_camera.rotation, previous),
        None => roll0,
    };
    Some(Pose::from_parts(Translation3::from(*position), rotation) * magnet_from_camera)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn roll_zero_and_roll_by_continuity() {
        let hand_eye =
            Pose::from_parts(Translation3::new(0.0, 0.0, -0.012), UnitQuaternion::from_euler_angles(0.1, -0.2, 0.3));
        let truth_magnet =
            Pose::from_parts(Translation3::new(0.01, -0.02, 0.06), UnitQuaternion::from_euler_angles(0.4, 0.5, 1.2));
        let truth_camera = truth_magnet * hand_eye.inverse();
        let axis = truth_magnet.rotation * Vector3::z();
        let p = truth_magnet.translation.vector;
        // Roll 0: the camera's position is right whatever the roll only if the hand-eye
        // offset is along the axis; the magnet axis is always right.
        let c0 = camera_from_fit(&p, &axis, &hand_eye, None).unwrap();
        let m0 = c0 * hand_eye;
        assert!(((m0.rotation * Vector3::z()) - axis).norm() < 1e-12);
        // With the true orientation as the previous one, the truth comes back.
        let c = camera_from_fit(&p, &axis, &hand_eye, Some(&truth_camera.rotation)).unwrap();
        assert!(c.rotation.angle_to(&truth_camera.rotation) < 1e-9);
        assert!((c.translation.vector - truth_camera.translation.vector).norm() < 1e-12);
        assert!(camera_from_fit(&p, &Vector3::zeros(), &hand_eye, None).is_none());
        assert!(camera_from_fit(&Vector3::new(f64::NAN, 0.0, 0.0), &axis, &hand_eye, None).is_none());
        let down = axis_orientation(&-Vector3::z_axis());
        assert!(((down * Vector3::z()) + Vector3::z()).norm() < 1e-12);
    }
}
