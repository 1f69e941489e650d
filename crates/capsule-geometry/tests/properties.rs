//! Property tests: exp/log round trips over the whole angle range (with the regions near 0 and
//! pi sampled on purpose) and invariance of aligned errors to the estimate's frame.
#![allow(clippy::unwrap_used)]

use std::f64::consts::PI;

use capsule_geometry::{Alignment, Pose, PoseRelation, absolute_errors, exp_se3, exp_so3, log_se3};
use nalgebra::{Translation3, UnitQuaternion, Vector3, Vector6};
use proptest::prelude::*;

fn unit_vector() -> impl Strategy<Value = Vector3<f64>> {
    (-1.0f64..1.0, 0.0f64..(2.0 * PI)).prop_map(|(z, phi)| {
        let r = (1.0 - z * z).sqrt();
        Vector3::new(r * phi.cos(), r * phi.sin(), z)
    })
}

/// Rotation angles spread over [0, pi), with a third of the samples within 1e-3 of 0 and
/// a third within 1e-3 of pi, where the closed forms are delicate.
fn angle() -> impl Strategy<Value = f64> {
    prop_oneof![0.0f64..1e-3, 1e-3f64..(PI - 1e-3), (PI - 1e-3)..(PI - 1e-9)]
}

fn tangent() -> impl Strategy<Value = Vector6<f64>> {
    (unit_vector(), angle(), -2.0f64..2.0, -2.0f64..2.0, -2.0f64..2.0).prop_map(|(axis, theta, x, y, z)| {
        let w = axis * theta;
        Vector6::new(x, y, z, w.x, w.y, w.z)
    })
}

fn pose() -> impl Strategy<Value = Pose> {
    tangent().prop_map(|xi| exp_se3(&xi))
}

proptest! {
    #[test]
    fn log_inverts_exp(xi in tangent()) {
        let back = log_se3(&exp_se3(&xi));
        // Near pi the rotation vector is determined to ~1e-9 by the quaternion's precision.
        prop_assert!((back - xi).norm() < 1e-7, "{xi:?} -> {back:?}");
    }

    #[test]
    fn exp_inverts_log(p in pose()) {
        let back = exp_se3(&log_se3(&p));
        prop_assert!((back.translation.vector - p.translation.vector).norm() < 1e-9);
        prop_assert!(back.rotation.angle_to(&p.rotation) < 1e-9);
    }

    #[test]
    fn so3_exp_agrees_with_nalgebra(axis in unit_vector(), theta in angle()) {
        let q = exp_so3(&(axis * theta));
        let reference = UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(axis), theta);
        prop_assert!(q.angle_to(&reference) < 1e-12);
    }

    #[test]
    fn aligned_errors_ignore_the_estimate_frame(
        steps in proptest::collection::vec(tangent(), 8..30),
        noise in proptest::collection::vec(tangent(), 30),
        frame in pose(),
        scale in 0.2f64..5.0,
    ) {
        // A random walk as reference; the estimate is the reference perturbed by small noise.
        let mut reference = vec![Pose::identity()];
        for s in &steps {
            let last = *reference.last().unwrap();
            reference.push(last * exp_se3(&(s * 0.3)));
        }
        let estimate: Vec<Pose> = reference.iter().zip(&noise).map(|(r, n)| r * exp_se3(&(n * 0.01))).collect();
        // The same estimate expressed in another world frame, and scaled.
        let moved: Vec<Pose> = estimate.iter().map(|p| frame * p).collect();
        let scaled: Vec<Pose> = moved
            .iter()
            .map(|p| Pose::from_parts(Translation3::from(p.translation.vector * scale), p.rotation))
            .collect();
        for relation in [PoseRelation::TranslationPart, PoseRelation::RotationAngleDeg] {
            let base = absolute_errors(&reference, &estimate, relation, Alignment::Se3).unwrap();
            let after = absolute_errors(&reference, &moved, relation, Alignment::Se3).unwrap();
            let base_sim = absolute_errors(&reference, &estimate, relation, Alignment::Sim3).unwrap();
            let after_sim = absolute_errors(&reference, &scaled, relation, Alignment::Sim3).unwrap();
            for (a, b) in base.iter().zip(&after).chain(base_sim.iter().zip(&after_sim)) {
                prop_assert!((a - b).abs() < 1e-7 * (1.0 + a.abs()), "{relation:?}: {a} vs {b}");
            }
        }
    }
}
