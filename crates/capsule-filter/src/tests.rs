//! Synthetic-trajectory tests: closed-form motion, fixes = truth + Gaussian noise drawn with the
//! covariance the fixes state.
#![allow(clippy::unwrap_used)]

use capsule_geometry::{Pose, exp_so3, log_so3, rotation_angle};
use capsule_magnetics::sim::SimRng;
use capsule_magnetics::{Estimate, FitMethod, FitStatus, MagnetPose};
use nalgebra::{DMatrix, Matrix5, Matrix6, SVector, Translation3, Unit, UnitQuaternion, Vector3};

use crate::ekf::testing;
use crate::input::tangent_basis;
use crate::kalman::log_sphere;
use crate::*;

const HALL_DT: f64 = 0.01;

fn hand_eye() -> Pose {
    // Like the simulator's rig, plus a small rotation so the Jacobians see a general R_cm.
    Pose::from_parts(Translation3::new(0.001, -0.002, -0.012), UnitQuaternion::from_euler_angles(0.05, -0.03, 0.2))
}

/// Smooth closed-form camera motion: a Lissajous wander over 2 cm, the camera tilted by 30
/// degrees and turning about the vertical (its axis precesses: a roll that continuity misses).
fn truth(t: f64, spin: f64) -> Pose {
    let p = Vector3::new(0.02 * (0.5 * t).sin(), 0.016 * (0.37 * t + 1.0).sin(), 0.06 + 0.01 * (0.23 * t).sin());
    let r = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), spin * t + 0.3 * (0.4 * t).sin())
        * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 30f64.to_radians());
    Pose::from_parts(Translation3::from(p), r)
}

/// A fix covariance: anisotropic, correlated (as the solver's are: z worse than x, y).
fn fix_covariance() -> Matrix5<f64> {
    let s = [0.8e-3, 0.8e-3, 1.6e-3, 1.0f64.to_radians(), 1.2f64.to_radians()];
    let mut c = Matrix5::from_fn(|i, j| s[i] * s[j] * if i == j { 1.0 } else { 0.0 });
    let rho = 0.4;
    c[(0, 3)] = rho * s[0] * s[3];
    c[(3, 0)] = c[(0, 3)];
    c[(2, 4)] = -rho * s[2] * s[4];
    c[(4, 2)] = c[(2, 4)];
    c
}

/// The noisy fix of the magnet of `camera` at `t`.
fn noisy_fix(t: f64, camera: &Pose, rng: &mut SimRng) -> MagneticFix {
    let magnet = camera * hand_eye();
    let u = Unit::new_normalize(magnet.rotation * Vector3::z());
    let basis = tangent_basis(&u);
    let c = fix_covariance();
    let l = c.cholesky().unwrap().l();
    let n = l * SVector::<f64, 5>::from_fn(|_, _| rng.normal());
    let axis = u.into_inner() + basis[0] * n[3] + basis[1] * n[4];
    let axis = Unit::new_normalize(axis);
    // The basis the covariance refers to, at the measured axis (as the solver gives it).
    let mb = tangent_basis(&axis);
    let t2 = crate::input::basis_change(&mb, &basis);
    let mut tr = Matrix5::identity();
    tr.fixed_view_mut::<2, 2>(3, 3).copy_from(&t2);
    let cm = tr * c * tr.transpose();
    let cm = (cm + cm.transpose()) * 0.5;
    MagneticFix::new(t, magnet.translation.vector + n.fixed_rows::<3>(0), axis.into_inner(), mb, cm, FixQuality::Ok)
        .unwrap()
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
}

/// The VO increment between two truth poses with relative noise.
fn noisy_increment(t0: f64, t1: f64, a: &Pose, b: &Pose, rng: &mut SimRng, sigma_r: f64, scale: f64) -> VoIncrement {
    let rel = a.inverse() * b;
    let d = rel.translation.vector;
    let sigma_t = 0.03 * d.norm() + 5e-5;
    let nt = Vector3::from_fn(|_, _| rng.normal() * sigma_t);
    let nr = Vector3::from_fn(|_, _| rng.normal() * sigma_r);
    let measured = Pose::from_parts(Translation3::from(d * scale + nt), rel.rotation * exp_so3(&nr));
    VoIncrement::with_sigmas(t0, t1, measured, Vector3::repeat(sigma_t), Vector3::repeat(sigma_r)).unwrap()
}

struct Run {
    raw_pos: Vec<f64>,
    kal_pos: Vec<f64>,
    ekf_pos: Vec<f64>,
    raw_axis: Vec<f64>,
    kal_axis: Vec<f64>,
    kal_rot: Vec<f64>,
    ekf_rot: Vec<f64>,
    kal_predicted_ratio: f64,
    increments: usize,
}

/// Runs both filters over `seconds` of fixes; VO every `vo_every` samples (0: none).
fn run(seconds: f64, spin: f64, vo_every: usize, sigma_r: f64, seed: u64) -> Run {
    let mut rng = SimRng::new(seed);
    let t0 = 0.0;
    let start = truth(t0, spin);
    let mut kal = MagneticKalman::with_initial_pose(KalmanConfig::default(), hand_eye(), t0, &start).unwrap();
    let mut ekf = VisualMagneticEkf::new(EkfConfig::default(), hand_eye(), t0, &start).unwrap();
    let mut out = Run {
        raw_pos: vec![],
        kal_pos: vec![],
        ekf_pos: vec![],
        raw_axis: vec![],
        kal_axis: vec![],
        kal_rot: vec![],
        ekf_rot: vec![],
        kal_predicted_ratio: 0.0,
        increments: 0,
    };
    let mut key = (t0, start);
    let n = (seconds / HALL_DT) as usize;
    for j in 1..=n {
        let t = j as f64 * HALL_DT;
        let cam = truth(t, spin);
        let fix = noisy_fix(t, &cam, &mut rng);
        kal.update(&fix).unwrap();
        ekf.update_fix(&fix).unwrap();
        if vo_every > 0 && j % vo_every == 0 {
            let inc = noisy_increment(key.0, t, &key.1, &cam, &mut rng, sigma_r, 1.0);
            ekf.update_vo(&inc).unwrap();
            key = (t, cam);
            out.increments += 1;
        }
        if t < 1.0 {
            continue;
        }
        let magnet = cam * hand_eye();
        let u = Unit::new_normalize(magnet.rotation * Vector3::z());
        let ks = kal.state().unwrap();
        out.raw_pos.push((fix.position() - magnet.translation.vector).norm());
        out.kal_pos.push((ks.position - magnet.translation.vector).norm());
        out.raw_axis.push(fix.axis().angle(&u));
        out.kal_axis.push(ks.axis.angle(&u));
        let kc = kal.camera_pose().unwrap();
        let ec = ekf.camera_pose();
        // The magnet's position, as the fixes measure it (the camera's also carries the roll
        // error times the hand-eye lever arm off the axis).
        out.ekf_pos.push(((ec * hand_eye()).translation.vector - magnet.translation.vector).norm());
        out.kal_rot.push(rotation_angle(&(cam.rotation.inverse() * kc.rotation)));
        out.ekf_rot.push(rotation_angle(&(cam.rotation.inverse() * ec.rotation)));
        let pp = ks.covariance.fixed_view::<3, 3>(0, 0).trace();
        out.kal_predicted_ratio = (pp / fix_covariance().fixed_view::<3, 3>(0, 0).trace()).sqrt();
    }
    out
}

#[test]
fn kalman_and_ekf_beat_the_raw_fixes() {
    let r = run(20.0, 0.0, 0, 0.0, 1);
    let (raw, kal, ekf) = (rms(&r.raw_pos), rms(&r.kal_pos), rms(&r.ekf_pos));
    let (raw_a, kal_a) = (rms(&r.raw_axis), rms(&r.kal_axis));
    println!("raw {raw:.2e} kalman {kal:.2e} ekf {ekf:.2e} predicted ratio {:.2}", r.kal_predicted_ratio);
    println!("axis raw {raw_a:.2e} kalman {kal_a:.2e}");
    // The steady-state covariance of a CV filter with these noises predicts the ratio; the
    // measured one must be near it (a consistent filter) and clearly below 0.8.
    assert!(r.kal_predicted_ratio < 0.6, "predicted ratio {}", r.kal_predicted_ratio);
    assert!(kal < 0.8 * raw, "kalman {kal} raw {raw}");
    assert!(
        kal / raw < 1.5 * r.kal_predicted_ratio + 0.05,
        "measured {} predicted {}",
        kal / raw,
        r.kal_predicted_ratio
    );
    assert!(kal_a < 0.8 * raw_a, "axis kalman {kal_a} raw {raw_a}");
    assert!(ekf < 0.8 * raw, "ekf {ekf} raw {raw}");
}

#[test]
fn ekf_carries_the_roll_with_vo_and_continuity_does_not() {
    // The axis precesses at 0.5 rad/s about the vertical: the true roll rate about the camera
    // axis is 0.5 cos(30 deg) rad/s, which continuity cannot see.
    let sigma_r = 0.5f64.to_radians();
    let r = run(20.0, 0.5, 15, sigma_r, 2);
    let (kal, ekf) = (rms(&r.kal_rot), rms(&r.ekf_rot));
    let ekf_max = r.ekf_rot.iter().copied().fold(0.0, f64::max);
    // A random walk of the increments' roll noise: 3 sigma after all increments.
    let bound = 3.0 * sigma_r * (r.increments as f64).sqrt();
    println!(
        "rotation rmse kalman {:.1} deg, ekf {:.2} deg (max {:.2}, bound {:.1})",
        kal.to_degrees(),
        ekf.to_degrees(),
        ekf_max.to_degrees(),
        bound.to_degrees()
    );
    assert!(ekf_max < bound, "ekf max {ekf_max} bound {bound}");
    assert!(kal > 30f64.to_radians(), "continuity alone should lose the roll: {kal}");
    assert!(ekf < 0.2 * kal);
    // Position still filtered with the rotation moving.
    assert!(rms(&r.ekf_pos) < 0.8 * rms(&r.raw_pos));
}

#[test]
fn gates_drop_a_20_mm_outlier() {
    let mut rng = SimRng::new(3);
    let start = truth(0.0, 0.0);
    let mut kal = MagneticKalman::with_initial_pose(KalmanConfig::default(), hand_eye(), 0.0, &start).unwrap();
    let mut ekf = VisualMagneticEkf::new(EkfConfig::default(), hand_eye(), 0.0, &start).unwrap();
    for j in 1..=1000 {
        let t = j as f64 * HALL_DT;
        let cam = truth(t, 0.0);
        let mut fix = noisy_fix(t, &cam, &mut rng);
        if j == 600 {
            fix.position += Vector3::new(0.02, 0.0, 0.0);
            assert!(matches!(kal.update(&fix).unwrap(), UpdateOutcome::Rejected { .. }));
            assert!(matches!(ekf.update_fix(&fix).unwrap(), UpdateOutcome::Rejected { .. }));
            let magnet = cam * hand_eye();
            assert!((kal.state().unwrap().position - magnet.translation.vector).norm() < 2e-3);
            assert!(((ekf.camera_pose() * hand_eye()).translation.vector - magnet.translation.vector).norm() < 2e-3);
        } else {
            kal.update(&fix).unwrap();
            ekf.update_fix(&fix).unwrap();
        }
    }
}

#[test]
fn kalman_restarts_when_lost_and_predicts_through_gaps() {
    let mut rng = SimRng::new(4);
    let mut kal = MagneticKalman::new(KalmanConfig::default(), hand_eye()).unwrap();
    let first = noisy_fix(0.0, &truth(0.0, 0.0), &mut rng);
    assert_eq!(kal.update(&first).unwrap(), UpdateOutcome::Initialized);
    // A 2 s gap: predict only, the covariance grows.
    let before = kal.state().unwrap().covariance[(0, 0)];
    kal.predict(2.0).unwrap();
    assert!(kal.state().unwrap().covariance[(0, 0)] > before);
    // A jump of 5 cm held: restarted after the configured number of rejections.
    let mut restarted = false;
    for j in 0..100 {
        let t = 2.0 + j as f64 * HALL_DT;
        let cam = Pose::from_parts(Translation3::new(0.05, 0.05, 0.05), UnitQuaternion::identity());
        let f = noisy_fix(t, &cam, &mut rng);
        restarted |= kal.update(&f).unwrap() == UpdateOutcome::Restarted;
    }
    assert!(restarted || (kal.state().unwrap().position - Vector3::new(0.05, 0.05, 0.038)).norm() < 0.01);
    assert!(
        (kal.state().unwrap().position
            - (Pose::from_parts(Translation3::new(0.05, 0.05, 0.05), UnitQuaternion::identity()) * hand_eye())
                .translation
                .vector)
            .norm()
            < 5e-3
    );
}

#[test]
fn magnetic_jacobian_matches_finite_differences() {
    let p = Vector3::new(0.01, -0.02, 0.06);
    let rot = UnitQuaternion::from_euler_angles(0.4, -0.7, 1.9);
    let he = hand_eye();
    let t_cm = he.translation.vector;
    let m_c = he.rotation * Vector3::z();
    let ((p0, u0), h, basis) = testing::magnetic(&p, &rot, &t_cm, &m_c);
    let eps = 1e-7;
    for k in 0..6 {
        let mut d = Vector3::zeros();
        d[k % 3] = eps;
        let (pp, rr) = if k < 3 { (p + d, rot) } else { (p, rot * exp_so3(&d)) };
        let (p1, u1) = testing::magnet(&pp, &rr, &t_cm, &m_c);
        let g = log_sphere(&u0, &u1);
        let num =
            [(p1 - p0).x / eps, (p1 - p0).y / eps, (p1 - p0).z / eps, basis[0].dot(&g) / eps, basis[1].dot(&g) / eps];
        for (row, n) in num.iter().enumerate() {
            let a = h[(row, k)];
            assert!((a - n).abs() < 1e-6 * (1.0 + a.abs()), "row {row} col {k}: analytic {a} numeric {n}");
        }
    }
    // Columns beyond the pose are zero, and rotation about the magnet axis is invisible.
    assert!(h.fixed_view::<5, 13>(0, 6).iter().all(|v| *v == 0.0));
    let roll = h.fixed_view::<2, 3>(3, 3) * m_c;
    assert!(roll.norm() < 1e-12);
}

#[test]
fn vo_jacobian_matches_finite_differences() {
    let pk = Vector3::new(0.01, -0.02, 0.06);
    let rk = UnitQuaternion::from_euler_angles(0.4, -0.7, 1.9);
    let p = Vector3::new(0.013, -0.018, 0.062);
    let rot = UnitQuaternion::from_euler_angles(0.45, -0.68, 1.95);
    let scale = 1.3;
    let (dp0, dr0, h) = testing::relative(&pk, &rk, &p, &rot, scale);
    let eps = 1e-7;
    // Columns: current dp 0..3, dtheta 3..6, clone dp 12..15, dtheta 15..18, scale 18.
    for col in [0, 1, 2, 3, 4, 5, 12, 13, 14, 15, 16, 17, 18] {
        let mut d = Vector3::zeros();
        d[col % 3] = eps;
        let (mut a, mut b, mut c, mut e, mut sc) = (pk, rk, p, rot, scale);
        match col {
            0..=2 => c += d,
            3..=5 => e = rot * exp_so3(&d),
            12..=14 => a += d,
            15..=17 => b = rk * exp_so3(&d),
            _ => sc += eps,
        }
        let (dp1, dr1, _) = testing::relative(&a, &b, &c, &e, sc);
        let num_t = (dp1 - dp0) / eps;
        let num_r = log_so3(&(dr0.inverse() * dr1)) / eps;
        for i in 0..3 {
            assert!((h[(i, col)] - num_t[i]).abs() < 1e-6, "t row {i} col {col}: {} vs {}", h[(i, col)], num_t[i]);
            assert!(
                (h[(3 + i, col)] - num_r[i]).abs() < 1e-6,
                "r row {i} col {col}: {} vs {}",
                h[(3 + i, col)],
                num_r[i]
            );
        }
    }
}

fn estimate(status: FitStatus, covariance: DMatrix<f64>) -> Estimate {
    let axis = Unit::new_normalize(Vector3::new(0.2, 0.3, 0.9));
    Estimate {
        status,
        method: FitMethod::Tracking,
        pose: MagnetPose { position: Vector3::new(0.0, 0.01, 0.05), axis, strength: 0.2 },
        orientation: capsule_magnetics::quaternion_from_axis(&axis),
        residual_rms: 1e-6,
        relative_residual: 0.01,
        residual_count: 64,
        iterations: 5,
        evaluations: 20,
        condition: 10.0,
        covariance,
        tangent_basis: tangent_basis(&axis),
    }
}

#[test]
fn fixes_from_estimates_keep_flags_and_refuse_the_unusable() {
    let c = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(vec![1e-6, 1e-6, 4e-6, 1e-4, 1e-4]));
    let ok = MagneticFix::from_estimate(1.0, &estimate(FitStatus::Ok, c.clone())).unwrap();
    assert_eq!(ok.quality(), FixQuality::Ok);
    let flagged = MagneticFix::from_estimate(1.0, &estimate(FitStatus::ResidualTooHigh, c.clone())).unwrap();
    assert_eq!(flagged.quality(), FixQuality::Flagged(FlagReason::HighResidual));
    assert!((flagged.weighted_covariance(3.0)[(0, 0)] - 9e-6).abs() < 1e-18);
    assert!(matches!(
        MagneticFix::from_estimate(1.0, &estimate(FitStatus::Diverged, c.clone())),
        Err(FilterError::UnusableFit(_))
    ));
    assert!(matches!(
        MagneticFix::from_estimate(1.0, &estimate(FitStatus::NoSignal, c.clone())),
        Err(FilterError::UnusableFit(_))
    ));
    let mut inf = c.clone();
    inf[(0, 0)] = f64::INFINITY;
    assert_eq!(
        MagneticFix::from_estimate(1.0, &estimate(FitStatus::IllConditioned, inf)),
        Err(FilterError::NonFinite("fix covariance"))
    );
    // 6x6 (free moment): the strength's row is dropped.
    let c6 = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(vec![1e-6, 1e-6, 4e-6, 1e-4, 1e-4, 1e-3]));
    assert!(MagneticFix::from_estimate(1.0, &estimate(FitStatus::Ok, c6)).is_ok());
    let small = DMatrix::from_diagonal(&nalgebra::DVector::from_vec(vec![1e-6, 1e-6, 4e-6]));
    assert!(matches!(
        MagneticFix::from_estimate(1.0, &estimate(FitStatus::Ok, small)),
        Err(FilterError::UnusableFit(_))
    ));
}

#[test]
fn degenerate_inputs_are_typed_errors() {
    let u = Unit::new_normalize(Vector3::new(0.0, 0.0, 1.0));
    let b = tangent_basis(&u);
    let c = fix_covariance();
    let good =
        |t: f64, p: Vector3<f64>, a: Vector3<f64>, c: Matrix5<f64>| MagneticFix::new(t, p, a, b, c, FixQuality::Ok);
    let p = Vector3::new(0.0, 0.0, 0.05);
    assert_eq!(good(f64::NAN, p, u.into_inner(), c), Err(FilterError::NonFinite("timestamp")));
    assert_eq!(
        good(0.0, Vector3::new(f64::INFINITY, 0.0, 0.0), u.into_inner(), c),
        Err(FilterError::NonFinite("fix position"))
    );
    assert_eq!(good(0.0, p, Vector3::zeros(), c), Err(FilterError::Degenerate("fix axis")));
    assert_eq!(good(0.0, p, Vector3::new(1.0, 0.0, 0.0), c), Err(FilterError::Degenerate("fix tangent basis")));
    assert_eq!(good(0.0, p, u.into_inner(), -c), Err(FilterError::NotPositiveDefinite("fix covariance")));
    assert_eq!(good(0.0, p, u.into_inner(), Matrix5::zeros()), Err(FilterError::NotPositiveDefinite("fix covariance")));
    let mut asym = c;
    asym[(0, 1)] = 1e-3;
    assert_eq!(good(0.0, p, u.into_inner(), asym), Err(FilterError::NotPositiveDefinite("fix covariance")));
    let mut nan = c;
    nan[(2, 2)] = f64::NAN;
    assert_eq!(good(0.0, p, u.into_inner(), nan), Err(FilterError::NonFinite("fix covariance")));

    let id = Pose::identity();
    assert!(VoIncrement::with_sigmas(1.0, 1.0, id, Vector3::repeat(1e-4), Vector3::repeat(1e-2)).is_err());
    assert!(VoIncrement::with_sigmas(1.0, 0.5, id, Vector3::repeat(1e-4), Vector3::repeat(1e-2)).is_err());
    assert!(VoIncrement::with_sigmas(0.0, 1.0, id, Vector3::repeat(0.0), Vector3::repeat(1e-2)).is_err());
    let bad_pose = Pose::from_parts(Translation3::new(f64::NAN, 0.0, 0.0), UnitQuaternion::identity());
    assert_eq!(
        VoIncrement::new(0.0, 1.0, bad_pose, Matrix6::identity()),
        Err(FilterError::NonFinite("increment pose"))
    );

    let bad = KalmanConfig { accel_psd: f64::NAN, ..KalmanConfig::default() };
    assert!(matches!(MagneticKalman::new(bad, hand_eye()), Err(FilterError::InvalidConfig { field: "accel_psd", .. })));
    let bad = EkfConfig { flagged_sigma_scale: 0.5, ..EkfConfig::default() };
    assert!(matches!(
        VisualMagneticEkf::new(bad, hand_eye(), 0.0, &Pose::identity()),
        Err(FilterError::InvalidConfig { .. })
    ));
    let bad_he = Pose::from_parts(Translation3::new(0.0, 0.0, f64::NAN), UnitQuaternion::identity());
    assert!(MagneticKalman::new(KalmanConfig::default(), bad_he).is_err());
    assert!(VisualMagneticEkf::new(EkfConfig::default(), hand_eye(), f64::INFINITY, &Pose::identity()).is_err());

    // Filters: out of order, NaN times, keyframe mismatch; the state is untouched.
    let start = truth(0.0, 0.0);
    let mut kal = MagneticKalman::with_initial_pose(KalmanConfig::default(), hand_eye(), 1.0, &start).unwrap();
    let mut ekf = VisualMagneticEkf::new(EkfConfig::default(), hand_eye(), 1.0, &start).unwrap();
    let mut rng = SimRng::new(9);
    let old = noisy_fix(0.5, &start, &mut rng);
    assert!(matches!(kal.update(&old), Err(FilterError::OutOfOrder { .. })));
    assert!(matches!(ekf.update_fix(&old), Err(FilterError::OutOfOrder { .. })));
    assert_eq!(kal.predict(f64::NAN), Err(FilterError::NonFinite("timestamp")));
    assert_eq!(ekf.predict(f64::NAN), Err(FilterError::NonFinite("timestamp")));
    let inc = VoIncrement::with_sigmas(3.0, 4.0, id, Vector3::repeat(1e-4), Vector3::repeat(1e-2)).unwrap();
    assert!(matches!(ekf.update_vo(&inc), Err(FilterError::KeyframeMismatch { clone: Some(_), .. })));
    assert_eq!(ekf.state().time_s, 1.0);
    // Absurd but finite fixes never panic: rejected by the gate or refused.
    let far = MagneticFix::new(2.0, Vector3::repeat(1e200), u.into_inner(), b, c * 1e-200, FixQuality::Ok);
    if let Ok(far) = far {
        let _ = kal.update(&far);
        let _ = ekf.update_fix(&far);
    }
    let huge = MagneticFix::new(2.1, p, u.into_inner(), b, c * 1e250, FixQuality::Ok).unwrap();
    let _ = kal.update(&huge);
    let _ = ekf.update_fix(&huge);
    let s = kal.state().unwrap();
    assert!(s.position.iter().all(|v| v.is_finite()));
    assert!(ekf.camera_pose().translation.vector.iter().all(|v| v.is_finite()));
}

#[test]
fn ekf_from_fix_starts_without_a_pose() {
    let mut rng = SimRng::new(5);
    let fix = noisy_fix(0.0, &truth(0.0, 0.0), &mut rng);
    let ekf = VisualMagneticEkf::from_fix(EkfConfig::default(), hand_eye(), &fix).unwrap();
    let c = ekf.state().pose_covariance;
    // The roll about the axis is unknown: the largest orientation variance is about pi^2.
    let eig = c.fixed_view::<3, 3>(3, 3).into_owned().symmetric_eigen().eigenvalues;
    assert!(eig.max() > 9.0);
    assert!(ekf.keyframe_time() == Some(0.0));
}

#[test]
fn ekf_estimates_a_vo_scale_error() {
    let mut rng = SimRng::new(6);
    let start = truth(0.0, 0.5);
    let mut ekf = VisualMagneticEkf::new(EkfConfig::default(), hand_eye(), 0.0, &start).unwrap();
    let mut key = (0.0, start);
    for j in 1..=3000 {
        let t = j as f64 * HALL_DT;
        let cam = truth(t, 0.5);
        ekf.update_fix(&noisy_fix(t, &cam, &mut rng)).unwrap();
        if j % 15 == 0 {
            let inc = noisy_increment(key.0, t, &key.1, &cam, &mut rng, 0.5f64.to_radians(), 1.25);
            ekf.update_vo(&inc).unwrap();
            key = (t, cam);
        }
    }
    let (s, sigma) = ekf.state().vo_scale;
    println!("scale {s:.3} +- {sigma:.3}");
    assert!((s - 1.25).abs() < 0.05 && (s - 1.25).abs() < 4.0 * sigma + 0.01, "scale {s} sigma {sigma}");
}

#[test]
fn ekf_without_vision_keeps_the_roll_by_continuity() {
    // No increments: the zero roll-rate pseudo-measurement keeps the roll like continuity does
    // (no better, no worse), instead of letting it wander.
    let r = run(20.0, 0.0, 0, 0.0, 7);
    let (kal, ekf) = (rms(&r.kal_rot), rms(&r.ekf_rot));
    println!("no vision: rotation rmse kalman {:.2} deg, ekf {:.2} deg", kal.to_degrees(), ekf.to_degrees());
    assert!(ekf < 2.0 * kal + 2f64.to_radians(), "ekf {ekf} kalman {kal}");
}

#[test]
fn an_opposite_axis_is_a_half_turn_not_a_match() {
    let u = Unit::new_normalize(Vector3::new(0.3, -0.2, 0.9));
    let opposite = Unit::new_unchecked(-u.into_inner());
    let g = log_sphere(&u, &opposite);
    assert!((g.norm() - std::f64::consts::PI).abs() < 1e-12 && g.dot(&u).abs() < 1e-12);
    // A flipped fix (the mirror solution) is gated by both filters.
    let mut rng = SimRng::new(8);
    let start = truth(0.0, 0.0);
    let mut kal = MagneticKalman::with_initial_pose(KalmanConfig::default(), hand_eye(), 0.0, &start).unwrap();
    let mut ekf = VisualMagneticEkf::new(EkfConfig::default(), hand_eye(), 0.0, &start).unwrap();
    for j in 1..=200 {
        let t = j as f64 * HALL_DT;
        let f = noisy_fix(t, &truth(t, 0.0), &mut rng);
        kal.update(&f).unwrap();
        ekf.update_fix(&f).unwrap();
    }
    let t = 2.01;
    let f = noisy_fix(t, &truth(t, 0.0), &mut rng);
    let [ta, tb] = f.tangent_basis();
    let flipped =
        MagneticFix::new(t, f.position(), -f.axis().into_inner(), [tb, ta], f.covariance(), FixQuality::Ok).unwrap();
    assert!(matches!(kal.update(&flipped).unwrap(), UpdateOutcome::Rejected { .. }));
    assert!(matches!(ekf.update_fix(&flipped).unwrap(), UpdateOutcome::Rejected { .. }));
}

/// A 5-DoF fix cannot observe the turn about the magnet's axis, so weighing one must not turn
/// the camera about it, nor change the angular rate about it, whatever correlations the motion
/// built in the covariance (the camera here precesses and moves, with VO increments every
/// 0.1 s for 10 s, then fixes alone for 10 s).
#[test]
fn fixes_never_turn_the_camera_about_the_magnet_axis() {
    let mut rng = SimRng::new(41);
    let spin = 0.3;
    let start = truth(0.0, spin);
    // No zero roll-rate prior (it legitimately informs the rate): the fix's update alone.
    let config = EkfConfig {
        vision_timeout_s: f64::INFINITY,
        roll_rate_sigma_with_vision: f64::INFINITY,
        ..EkfConfig::default()
    };
    let mut ekf = VisualMagneticEkf::new(config, hand_eye(), 0.0, &start).unwrap();
    let m_c = hand_eye().rotation * Vector3::z();
    let mut key = (0.0, start);
    let mut worst_roll = 0.0f64;
    let mut worst_rate = 0.0f64;
    let mut roll_moved_by_tilt = 0.0f64;
    for j in 1..=2000usize {
        let t = j as f64 * HALL_DT;
        let cam = truth(t, spin);
        let fix = noisy_fix(t, &cam, &mut rng);
        ekf.predict(t).unwrap();
        let before = ekf.state();
        let outcome = ekf.update_fix(&fix).unwrap();
        let after = ekf.state();
        if matches!(outcome, UpdateOutcome::Accepted { .. }) {
            let turn = log_so3(&(before.pose.rotation.inverse() * after.pose.rotation));
            worst_roll = worst_roll.max(turn.dot(&m_c).abs());
            roll_moved_by_tilt = roll_moved_by_tilt.max((turn - m_c * turn.dot(&m_c)).norm());
            worst_rate = worst_rate.max((after.angular_velocity - before.angular_velocity).dot(&m_c).abs());
        }
        if t < 10.0 && j % 10 == 0 {
            let inc = noisy_increment(key.0, t, &key.1, &cam, &mut rng, 2e-3, 1.0);
            ekf.update_vo(&inc).unwrap();
            key = (t, cam);
        }
    }
    assert!(roll_moved_by_tilt > 1e-5, "the fixes corrected the tilt at all ({roll_moved_by_tilt:e} rad)");
    assert!(worst_roll < 1e-12, "a fix turned the camera about the magnet axis by {worst_roll:e} rad");
    assert!(worst_rate < 1e-12, "a fix changed the rate about the magnet axis by {worst_rate:e} rad/s");
}
