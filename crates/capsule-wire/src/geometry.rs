//! Vectors, quaternions and poses.

use capsule_geometry::Pose;
use capsule_proto::v1;
use nalgebra::{Quaternion, Translation3, UnitQuaternion, Vector3};

/// A client's quaternion whose norm is within this of 1 is normalized; beyond, it is refused.
pub const QUATERNION_NORM_TOLERANCE: f64 = 0.01;

/// A domain vector.
pub fn vector(v: &v1::Vector3) -> Vector3<f64> {
    Vector3::new(v.x, v.y, v.z)
}

/// A wire vector.
pub fn vector_to_proto(v: &Vector3<f64>) -> v1::Vector3 {
    v1::Vector3 { x: v.x, y: v.y, z: v.z }
}

/// A domain quaternion `(w, x, y, z)`, not normalized.
pub fn quaternion(q: &v1::Quaternion) -> Quaternion<f64> {
    Quaternion::new(q.w, q.x, q.y, q.z)
}

/// A wire quaternion `(w, x, y, z)`.
pub fn quaternion_to_proto(q: &UnitQuaternion<f64>) -> v1::Quaternion {
    let [w, x, y, z] = capsule_geometry::quat_to_wxyz(q);
    v1::Quaternion { w, x, y, z }
}

/// A client's unit quaternion, normalized when within 1 % of unit length; the error names
/// `what`.
pub fn checked_quaternion(q: &v1::Quaternion, what: &str) -> Result<UnitQuaternion<f64>, String> {
    let q = quaternion(q);
    let n = q.norm();
    if !n.is_finite() || (n - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
        return Err(format!("{what} is not a unit quaternion (norm {n})"));
    }
    Ok(UnitQuaternion::new_normalize(q))
}

/// A client's pose, every part present, finite and unit; the error names `what`'s field.
pub fn checked_pose(p: &v1::Pose, what: &str) -> Result<Pose, String> {
    let t = p.position_m.as_ref().ok_or_else(|| format!("{what}.position_m is missing"))?;
    if ![t.x, t.y, t.z].iter().all(|v| v.is_finite()) {
        return Err(format!("{what}.position_m is not finite"));
    }
    let q = p.orientation.as_ref().ok_or_else(|| format!("{what}.orientation is missing"))?;
    let q = checked_quaternion(q, &format!("{what}.orientation"))?;
    Ok(Pose::from_parts(Translation3::new(t.x, t.y, t.z), q))
}

/// A recorded pose (any non-zero quaternion, normalized); `None` if it is incomplete or not
/// finite.
pub fn pose_from_proto(p: &v1::Pose) -> Option<Pose> {
    let t = p.position_m.as_ref()?;
    let q = p.orientation.as_ref()?;
    let rotation = capsule_geometry::quat_from_wxyz(q.w, q.x, q.y, q.z)?;
    if ![t.x, t.y, t.z].iter().all(|v| v.is_finite()) {
        return None;
    }
    Some(Pose::from_parts(Translation3::new(t.x, t.y, t.z), rotation))
}

/// A wire pose.
pub fn pose_to_proto(timestamp_ns: u64, pose: &Pose) -> v1::Pose {
    v1::Pose {
        timestamp_ns,
        position_m: Some(vector_to_proto(&pose.translation.vector)),
        orientation: Some(quaternion_to_proto(&pose.rotation)),
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn poses_round_trip_and_client_poses_are_checked() {
        let pose =
            Pose::from_parts(Translation3::new(1.0, -2.0, 3.0), UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3));
        let wire = pose_to_proto(7, &pose);
        let back = pose_from_proto(&wire).unwrap();
        assert!((back.translation.vector - pose.translation.vector).norm() < 1e-15);
        assert!(back.rotation.angle_to(&pose.rotation) < 1e-15);
        assert!(checked_pose(&wire, "initial_pose").is_ok());
        let long = v1::Pose { orientation: Some(v1::Quaternion { w: 2.0, x: 0.0, y: 0.0, z: 0.0 }), ..wire };
        assert!(pose_from_proto(&long).is_some(), "recorded poses are normalized");
        assert_eq!(
            checked_pose(&long, "initial_pose").unwrap_err(),
            "initial_pose.orientation is not a unit quaternion (norm 2)"
        );
        let none = v1::Pose { position_m: None, ..wire };
        assert_eq!(checked_pose(&none, "p").unwrap_err(), "p.position_m is missing");
        assert!(pose_from_proto(&none).is_none());
    }
}
