//! SE(3) and SO(3): exponential and logarithm maps, quaternion orders.

use nalgebra::{Isometry3, Matrix3, Quaternion, Translation3, UnitQuaternion, Vector3, Vector6};

/// A rigid transform body -> world (`p_world = rotation * p_body + translation`).
pub type Pose = Isometry3<f64>;

/// Below this rotation angle (radians) the quaternion maps switch to Taylor series (the closed
/// forms divide zero by zero at 0); truncation error there is below 1e-19.
const SMALL_ANGLE: f64 = 1e-4;

/// Below this angle the Jacobian coefficients of SE(3), whose closed forms suffer cancellation
/// (`theta - sin(theta)`, `1 - theta/2 cot(theta/2)`), use three-term series; truncation error
/// at the threshold is below 1e-17, and the closed forms lose at most ~1e-12 relative above it.
const SERIES_ANGLE: f64 = 1e-2;

/// Builds a unit quaternion from the wire order `(w, x, y, z)`, normalizing it.
/// Returns `None` for a zero or non-finite quaternion.
pub fn quat_from_wxyz(w: f64, x: f64, y: f64, z: f64) -> Option<UnitQuaternion<f64>> {
    normalized(Quaternion::new(w, x, y, z))
}

/// The wire order `(w, x, y, z)` of a unit quaternion.
pub fn quat_to_wxyz(q: &UnitQuaternion<f64>) -> [f64; 4] {
    [q.w, q.i, q.j, q.k]
}

/// Builds a unit quaternion from TUM's order `(qx, qy, qz, qw)`, normalizing it.
/// Returns `None` for a zero or non-finite quaternion.
pub fn quat_from_tum(qx: f64, qy: f64, qz: f64, qw: f64) -> Option<UnitQuaternion<f64>> {
    normalized(Quaternion::new(qw, qx, qy, qz))
}

/// TUM's order `(qx, qy, qz, qw)` of a unit quaternion.
pub fn quat_to_tum(q: &UnitQuaternion<f64>) -> [f64; 4] {
    [q.i, q.j, q.k, q.w]
}

fn normalized(q: Quaternion<f64>) -> Option<UnitQuaternion<f64>> {
    let norm = q.norm();
    if !norm.is_finite() || norm < 1e-12 {
        return None;
    }
    Some(UnitQuaternion::new_unchecked(q / norm))
}

/// The rotation angle of `q` in `[0, pi]`, radians, computed from the quaternion with `atan2`
/// (accurate at every angle, unlike `acos` of the trace near 0 and pi).
pub fn rotation_angle(q: &UnitQuaternion<f64>) -> f64 {
    let v = q.imag().norm();
    2.0 * v.atan2(q.w.abs())
}

fn hat(w: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -w.z, w.y, w.z, 0.0, -w.x, -w.y, w.x, 0.0)
}

/// SO(3) exponential: the rotation of angle `|omega|` about `omega`.
pub fn exp_so3(omega: &Vector3<f64>) -> UnitQuaternion<f64> {
    let theta = omega.norm();
    let half = 0.5 * theta;
    // sin(theta/2)/theta, by series below SMALL_ANGLE.
    let k = if theta < SMALL_ANGLE { 0.5 - theta * theta / 48.0 } else { half.sin() / theta };
    UnitQuaternion::new_unchecked(Quaternion::new(half.cos(), k * omega.x, k * omega.y, k * omega.z))
}

/// SO(3) logarithm: the rotation vector (axis * angle, angle in `[0, pi]`) of `q`.
///
/// Stable near zero (series) and near pi (the angle comes from `atan2` on the quaternion
/// whose scalar part is made non-negative, so the axis is never divided by a vanishing sine).
pub fn log_so3(q: &UnitQuaternion<f64>) -> Vector3<f64> {
    // q and -q are the same rotation; pick w >= 0 so the angle lands in [0, pi].
    let (w, v) = if q.w < 0.0 { (-q.w, -q.imag()) } else { (q.w, q.imag()) };
    let s = v.norm();
    let theta = 2.0 * s.atan2(w);
    // theta / sin(theta/2) = theta / s; series for small s: 2 / w * (1 + s^2/(3 w^2)) ...
    let k = if s < SMALL_ANGLE * 0.5 { 2.0 / w * (1.0 - s * s / (3.0 * w * w)) } else { theta / s };
    v * k
}

/// Left Jacobian of SO(3), `V = I + b [w]x + c [w]x^2`, which maps the translational tangent
/// part to the translation of `exp`.
fn left_jacobian(omega: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = omega.norm_squared();
    let theta = theta2.sqrt();
    let (b, c) = if theta < SERIES_ANGLE {
        (0.5 - theta2 / 24.0 + theta2 * theta2 / 720.0, 1.0 / 6.0 - theta2 / 120.0 + theta2 * theta2 / 5040.0)
    } else {
        // 1 - cos(theta) = 2 sin^2(theta/2), without cancellation.
        let s = (0.5 * theta).sin();
        (2.0 * s * s / theta2, (theta - theta.sin()) / (theta2 * theta))
    };
    let w = hat(omega);
    Matrix3::identity() + w * b + w * w * c
}

/// Inverse of [`left_jacobian`], in closed form: `I - [w]x / 2 + d [w]x^2`. Finite on the
/// whole range `[0, pi]` of the logarithm (at pi, `d = 1/pi^2`).
fn left_jacobian_inverse(omega: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = omega.norm_squared();
    let theta = theta2.sqrt();
    let d = if theta < SERIES_ANGLE {
        1.0 / 12.0 + theta2 / 720.0 + theta2 * theta2 / 30240.0
    } else {
        let half = 0.5 * theta;
        // (1 - theta/2 * cot(theta/2)) / theta^2, written with the half angle.
        (1.0 - half * half.cos() / half.sin()) / theta2
    };
    let w = hat(omega);
    Matrix3::identity() - w * 0.5 + w * w * d
}

/// SE(3) exponential of the tangent vector `[rho; omega]`.
pub fn exp_se3(xi: &Vector6<f64>) -> Pose {
    let rho = xi.fixed_rows::<3>(0).into_owned();
    let omega = xi.fixed_rows::<3>(3).into_owned();
    let rotation = exp_so3(&omega);
    let translation = left_jacobian(&omega) * rho;
    Isometry3::from_parts(Translation3::from(translation), rotation)
}

/// SE(3) logarithm: the tangent vector `[rho; omega]` with `|omega|` in `[0, pi]`.
pub fn log_se3(pose: &Pose) -> Vector6<f64> {
    let omega = log_so3(&pose.rotation);
    let rho = left_jacobian_inverse(&omega) * pose.translation.vector;
    let mut xi = Vector6::zeros();
    xi.fixed_rows_mut::<3>(0).copy_from(&rho);
    xi.fixed_rows_mut::<3>(3).copy_from(&omega);
    xi
}

/// The orientation `a Rz(roll)` (turned about its own z axis) whose product `a Rz(roll) b` is
/// closest to `previous`: how the unobservable roll of a 5-DoF fit (`a` with its z axis along
/// the fitted axis, `b` the fixed rotation from the fitted frame to the tracked one) is resolved
/// by continuity. Maximises `trace(previous^T a Rz b)` = `trace(M Rz)` with
/// `M = b previous^T a`: `roll = atan2(M01 - M10, M00 + M11)`.
pub fn closest_roll(
    a: &UnitQuaternion<f64>,
    b: &UnitQuaternion<f64>,
    previous: &UnitQuaternion<f64>,
) -> UnitQuaternion<f64> {
    let m: Matrix3<f64> = b.to_rotation_matrix().matrix()
        * previous.to_rotation_matrix().matrix().transpose()
        * a.to_rotation_matrix().matrix();
    let roll = (m[(0, 1)] - m[(1, 0)]).atan2(m[(0, 0)] + m[(1, 1)]);
    a * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), roll)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use std::f64::consts::PI;

    use super::*;

    #[test]
    fn quaternion_orders_round_trip() {
        let q = quat_from_wxyz(0.5, 0.5, -0.5, 0.5).unwrap();
        let [qx, qy, qz, qw] = quat_to_tum(&q);
        assert_eq!([qw, qx, qy, qz], quat_to_wxyz(&q));
        let back = quat_from_tum(qx, qy, qz, qw).unwrap();
        assert!(q.angle_to(&back) < 1e-15);
        assert!(quat_from_wxyz(0.0, 0.0, 0.0, 0.0).is_none());
        assert!(quat_from_tum(f64::NAN, 0.0, 0.0, 1.0).is_none());
    }

    #[test]
    fn exp_matches_nalgebra_away_from_singularities() {
        let omega = Vector3::new(0.3, -1.2, 0.7);
        let q = exp_so3(&omega);
        let reference = UnitQuaternion::from_scaled_axis(omega);
        assert!(q.angle_to(&reference) < 1e-14);
    }

    #[test]
    fn log_is_stable_at_pi() {
        let axis = Vector3::new(1.0, 2.0, -2.0).normalize();
        for eps in [0.0, 1e-12, 1e-9, 1e-6] {
            let omega = axis * (PI - eps);
            let back = log_so3(&exp_so3(&omega));
            assert!((back - omega).norm() < 1e-9, "eps {eps}: {back:?} vs {omega:?}");
            let xi = Vector6::new(0.1, -0.2, 0.3, omega.x, omega.y, omega.z);
            let xi_back = log_se3(&exp_se3(&xi));
            assert!((xi_back - xi).norm() < 1e-8, "eps {eps}: {xi_back:?}");
        }
    }

    #[test]
    fn log_is_stable_near_zero() {
        for theta in [0.0, 1e-15, 1e-10, 1e-6, 5e-5, 2e-4, 9.9e-3, 1.01e-2, 0.1] {
            let xi = Vector6::new(0.4, 0.5, -0.6, theta, -theta * 0.5, theta * 0.25);
            let back = log_se3(&exp_se3(&xi));
            assert!((back - xi).norm() < 1e-14, "theta {theta}: {back:?}");
        }
    }

    #[test]
    fn rotation_angle_matches_log_norm() {
        let q = exp_so3(&Vector3::new(0.0, 0.0, 3.0));
        assert!((rotation_angle(&q) - 3.0).abs() < 1e-14);
    }
}
