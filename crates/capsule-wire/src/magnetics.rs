//! Hall samples, sensor layouts, coils, magnets, solver options, `Track` starts and `Locate`
//! requests; fits to `MagneticPose`, and a `MagneticPose` back to a camera pose.
//!
//! Descriptions are converted structurally (an unknown axis value is kept): their validation,
//! with messages naming the sensor or field, is [`capsule_magnetics::track`]'s.
//!
//! Domain layouts and coils go to the wire with [`layout_to_proto`] and [`coils_to_proto`]
//! (the simulator's rig in session headers and in tests). This is the magnetic localizer's
//! former conversion, kept over the cluster's former copy where they differed: a mono-axial
//! sensor along any direction is described as a z-axis sensor whose orientation takes +z to
//! that direction (the cluster's copy refused directions other than x, y or z), and coil axes
//! are sent as they are (the cluster's copy normalized them; the simulator's are unit).

use capsule_filter::{FixQuality, FlagReason, MagneticFix};
use capsule_geometry::Pose;
use capsule_magnetics::track::{RejectKind, SampleRejection};
use capsule_magnetics::{
    Coil, CoilField, CoilSpec, Estimate, Fit, FitStatus, HallSample, InitialGuess, LayoutSpec, LocateRequest,
    MagnetSpec, MeasuredAxis, SensorArray, SensorAxes, SensorSpec, SolverOptions, TrackStart,
};
use capsule_proto::v1;
use nalgebra::{DMatrix, Matrix5, Unit, Vector3};

use crate::geometry::{quaternion, vector, vector_to_proto};

/// A described sensor layout.
pub fn layout_spec(l: &v1::SensorLayout) -> LayoutSpec {
    LayoutSpec {
        name: l.name.clone(),
        sensors: l
            .sensors
            .iter()
            .map(|s| SensorSpec {
                id: s.id.clone(),
                position_m: s.position_m.as_ref().map(vector),
                orientation: s.orientation.as_ref().map(quaternion),
                axes: s
                    .axes
                    .iter()
                    .map(|&a| match v1::SensorAxis::try_from(a) {
                        Ok(v1::SensorAxis::X) => MeasuredAxis::X,
                        Ok(v1::SensorAxis::Y) => MeasuredAxis::Y,
                        Ok(v1::SensorAxis::Z) => MeasuredAxis::Z,
                        Ok(v1::SensorAxis::Unspecified) | Err(_) => MeasuredAxis::Invalid(a),
                    })
                    .collect(),
                gain: s.gain.clone(),
                offset_t: s.offset_t.clone(),
            })
            .collect(),
        background_field_t: l.background_field_t.as_ref().map(vector),
        background_per_value_t: l.background_per_value_t.clone(),
        saturation_t: l.saturation_t,
    }
}

/// Described actuator coils.
pub fn coil_specs(c: &v1::CoilLayout) -> Vec<CoilSpec> {
    c.coils
        .iter()
        .map(|c| CoilSpec {
            id: c.id.clone(),
            position_m: c.position_m.as_ref().map(vector),
            axis: c.axis.as_ref().map(vector),
            moment_per_ampere: c.moment_per_ampere,
            field_per_ampere_t: c.field_per_ampere_t.clone(),
        })
        .collect()
}

/// A described magnet.
pub fn magnet_spec(m: &v1::MagnetDescription) -> MagnetSpec {
    MagnetSpec { moment_am2: m.moment_am2, fit_moment: m.fit_moment }
}

/// A client's solver options.
pub fn solver_options(o: &v1::SolverOptions) -> SolverOptions {
    SolverOptions {
        differentiate: o.differentiate,
        max_residual_rms_t: o.max_residual_rms_t,
        workspace_min_m: o.workspace_min_m.as_ref().map(vector),
        workspace_max_m: o.workspace_max_m.as_ref().map(vector),
        max_iterations: o.max_iterations,
        self_calibrate: o.self_calibrate,
    }
}

/// A `Track` stream's start.
pub fn track_start(s: &v1::TrackStart) -> TrackStart {
    TrackStart {
        layout: s.layout.as_ref().map(layout_spec),
        coils: s.coils.as_ref().map(coil_specs),
        magnet: s.magnet.as_ref().map(magnet_spec),
        options: s.options.as_ref().map(solver_options),
    }
}

/// A Hall sample (borrowing its values).
pub fn hall_sample(s: &v1::HallSample) -> HallSample<'_> {
    HallSample {
        sequence: s.sequence,
        timestamp_ns: s.timestamp_ns,
        values_t: &s.values_t,
        coil_currents_a: &s.coil_currents_a,
        layout: s.layout.as_ref().map(layout_spec),
    }
}

/// A `Locate` request; the error says it has no sample.
pub fn locate_request(r: &v1::LocateRequest) -> Result<LocateRequest<'_>, String> {
    let sample = r.sample.as_ref().ok_or("it has no sample")?;
    Ok(LocateRequest {
        sample: hall_sample(sample),
        layout: r.layout.as_ref().map(layout_spec),
        coils: r.coils.as_ref().map(coil_specs),
        magnet: r.magnet.as_ref().map(magnet_spec),
        options: r.options.as_ref().map(solver_options),
        initial_guess: r.initial_guess.as_ref().map(|g| InitialGuess {
            position_m: g.position_m.as_ref().map(vector),
            axis: g.axis.as_ref().map(vector),
            moment_am2: g.moment_am2,
        }),
    })
}

/// The wire status of a fit outcome.
pub fn fit_status(s: FitStatus) -> v1::FitStatus {
    match s {
        FitStatus::Ok => v1::FitStatus::Ok,
        FitStatus::ResidualTooHigh => v1::FitStatus::HighResidual,
        FitStatus::Diverged => v1::FitStatus::Diverged,
        FitStatus::OutOfWorkspace => v1::FitStatus::OutOfWorkspace,
        FitStatus::Ambiguous | FitStatus::IllConditioned | FitStatus::NoSignal => v1::FitStatus::Ambiguous,
    }
}

fn status_detail(s: FitStatus) -> Option<&'static str> {
    match s {
        FitStatus::Ok => None,
        FitStatus::ResidualTooHigh => Some("the dipole model does not explain the readings (residual above threshold)"),
        FitStatus::Diverged => Some("the fit did not converge"),
        FitStatus::OutOfWorkspace => Some("the fitted position lies outside the workspace"),
        FitStatus::Ambiguous => Some("another distinct pose explains the readings about as well"),
        FitStatus::IllConditioned => Some("the layout and pose do not determine the parameters (ill-conditioned)"),
        FitStatus::NoSignal => Some("the magnet's field is indistinguishable from noise (too far from the array?)"),
    }
}

/// The covariance in the wire's parameters `(x, y, z, theta, phi[, moment])`, row-major: the
/// solver's `(x, y, z, a, b)` tangent-chart covariance propagated through
/// `d(theta, phi)/d(a, b)`, where theta is the axis's polar angle from +z and phi its azimuth
/// from +x. Infinite diagonal (and zero elsewhere) when the solver's is not finite; phi's
/// variance is infinite on the poles, where the azimuth is undefined.
pub fn covariance_to_wire(est: &Estimate) -> Vec<f64> {
    let c = &est.covariance;
    let n = c.nrows();
    let undetermined = || {
        let mut m = DMatrix::<f64>::zeros(n, n);
        for i in 0..n {
            m[(i, i)] = f64::INFINITY;
        }
        m
    };
    let wire = if n < 5 || !c.iter().all(|v| v.is_finite()) {
        undetermined()
    } else {
        let u = est.pose.axis.into_inner();
        let theta = u.z.clamp(-1.0, 1.0).acos();
        let phi = u.y.atan2(u.x);
        let sin_t = theta.sin();
        let e_theta = Vector3::new(theta.cos() * phi.cos(), theta.cos() * phi.sin(), -sin_t);
        let e_phi = Vector3::new(-phi.sin(), phi.cos(), 0.0);
        let [ta, tb] = est.tangent_basis;
        let mut t = DMatrix::<f64>::identity(n, n);
        t[(3, 3)] = ta.dot(&e_theta);
        t[(3, 4)] = tb.dot(&e_theta);
        if sin_t > 1e-9 {
            t[(4, 3)] = ta.dot(&e_phi) / sin_t;
            t[(4, 4)] = tb.dot(&e_phi) / sin_t;
            &t * c * t.transpose()
        } else {
            t[(4, 3)] = 0.0;
            t[(4, 4)] = 0.0;
            let mut m = &t * c * t.transpose();
            m[(4, 4)] = f64::INFINITY;
            m
        }
    };
    // DMatrix is column-major; the wire is row-major (the matrix is symmetric, but be exact).
    let mut out = Vec::with_capacity(n * n);
    for r in 0..n {
        for col in 0..n {
            out.push(wire[(r, col)]);
        }
    }
    out
}

/// The wire pose of a fit.
pub fn pose_to_proto(est: &Estimate, sequence: u64, timestamp_ns: u64, fit_latency_ns: u64) -> v1::MagneticPose {
    let q = est.orientation;
    let status = fit_status(est.status);
    let error = status_detail(est.status).map(|detail| v1::InBandError {
        code: v1::ErrorCode::Aborted as i32,
        message: format!("sample {sequence}: {detail}"),
        sequence,
    });
    v1::MagneticPose {
        sequence,
        timestamp_ns,
        status: status as i32,
        position_m: Some(vector_to_proto(&est.pose.position)),
        axis: Some(vector_to_proto(&est.pose.axis.into_inner())),
        orientation: Some(v1::Quaternion { w: q.w, x: q.i, y: q.j, z: q.k }),
        moment_am2: est.pose.strength,
        residual_rms_t: est.residual_rms,
        iterations: u32::try_from(est.iterations).unwrap_or(u32::MAX),
        covariance: covariance_to_wire(est),
        error,
        fit_latency_ns,
        checkpoint: None,
    }
}

/// The wire code of a per-sample rejection.
pub fn error_code(kind: RejectKind) -> v1::ErrorCode {
    match kind {
        RejectKind::InvalidArgument => v1::ErrorCode::InvalidArgument,
        RejectKind::FailedPrecondition => v1::ErrorCode::FailedPrecondition,
    }
}

/// The in-band error of a rejected sample, naming it.
pub fn in_band(e: &SampleRejection, sequence: u64) -> v1::InBandError {
    v1::InBandError { code: error_code(e.kind) as i32, message: e.message(sequence), sequence }
}

/// The answer to a rejected sample: status REJECTED and the in-band error, no pose.
pub fn rejected_pose(sequence: u64, timestamp_ns: u64, e: &SampleRejection) -> v1::MagneticPose {
    v1::MagneticPose {
        sequence,
        timestamp_ns,
        status: v1::FitStatus::Rejected as i32,
        error: Some(in_band(e, sequence)),
        ..Default::default()
    }
}

/// The wire answer to one sample of a `Track` stream.
pub fn answer_to_proto(sequence: u64, timestamp_ns: u64, answer: &Result<Fit, SampleRejection>) -> v1::MagneticPose {
    match answer {
        Ok(fit) => pose_to_proto(&fit.estimate, sequence, timestamp_ns, fit.latency_ns),
        Err(e) => rejected_pose(sequence, timestamp_ns, e),
    }
}

/// Position and axis of a fitted magnetic pose whose status is OK, if both are present and
/// finite and the axis is not zero.
pub fn ok_fit(m: &v1::MagneticPose) -> Option<(Vector3<f64>, Unit<Vector3<f64>>)> {
    if m.status != v1::FitStatus::Ok as i32 {
        return None;
    }
    fit_position_axis(m)
}

/// Position and axis of a magnetic pose (whatever its status), if both are present and finite
/// and the axis is not zero (nor so long that its norm overflows: divided by an infinite norm
/// it would be the zero vector).
pub fn fit_position_axis(m: &v1::MagneticPose) -> Option<(Vector3<f64>, Unit<Vector3<f64>>)> {
    let p = vector(m.position_m.as_ref()?);
    let a = vector(m.axis.as_ref()?);
    if !p.iter().chain(a.iter()).all(|v| v.is_finite()) || !a.norm().is_finite() {
        return None;
    }
    Some((p, Unit::try_new(a, 1e-9)?))
}

/// The camera pose a magnetic pose implies through the hand-eye calibration
/// ([`capsule_geometry::camera_from_fit`]: roll 0 without `previous`, else the roll closest to
/// the previous camera orientation). Its status is not looked at.
pub fn camera_from_magnetic(m: &v1::MagneticPose, camera_from_magnet: &Pose, previous: Option<&Pose>) -> Option<Pose> {
    let (position, axis) = fit_position_axis(m)?;
    capsule_geometry::camera_from_fit(&position, &axis.into_inner(), camera_from_magnet, previous.map(|p| &p.rotation))
}

/// The filters' fix of a wire magnetic pose: OK as is, HIGH_RESIDUAL / AMBIGUOUS /
/// OUT_OF_WORKSPACE flagged (the filter inflates their covariance); REJECTED, DIVERGED and
/// anything without a finite position, a non-zero axis and a positive-definite covariance give
/// `None`. The wire covariance is `(x, y, z, theta, phi)` row-major (`common.proto`); the
/// filter's is `(x, y, z, a, b)` in the tangent basis `[e_theta, e_phi]`, where `a = d theta`
/// and `b = sin(theta) d phi`. On a pole (phi undefined, infinite variance) the fix is refused.
pub fn magnetic_fix(m: &v1::MagneticPose) -> Option<MagneticFix> {
    magnetic_fix_at(m, m.timestamp_ns as f64 * 1e-9)
}

/// [`magnetic_fix`] at `time_s` on the caller's own clock (seconds since a session's start,
/// say) instead of the timestamp in seconds.
pub fn magnetic_fix_at(m: &v1::MagneticPose, time_s: f64) -> Option<MagneticFix> {
    let quality = match v1::FitStatus::try_from(m.status).ok()? {
        v1::FitStatus::Ok => FixQuality::Ok,
        v1::FitStatus::HighResidual => FixQuality::Flagged(FlagReason::HighResidual),
        v1::FitStatus::Ambiguous => FixQuality::Flagged(FlagReason::Ambiguous),
        v1::FitStatus::OutOfWorkspace => FixQuality::Flagged(FlagReason::OutOfWorkspace),
        _ => return None,
    };
    let (position, axis) = fit_position_axis(m)?;
    let c = &m.covariance;
    // 5x5, or 6x6 with the moment's row and column last.
    let n = [5usize, 6].into_iter().find(|n| c.len() == n * n)?;
    let wire = Matrix5::from_fn(|r, k| c[r * n + k]);
    if !wire.iter().all(|v| v.is_finite()) {
        return None;
    }
    let u = axis.into_inner();
    let theta = u.z.clamp(-1.0, 1.0).acos();
    let phi = u.y.atan2(u.x);
    let sin_t = theta.sin();
    if sin_t < 1e-6 {
        return None;
    }
    let e_theta = Vector3::new(theta.cos() * phi.cos(), theta.cos() * phi.sin(), -sin_t);
    let e_phi = Vector3::new(-phi.sin(), phi.cos(), 0.0);
    let mut j = Matrix5::<f64>::identity();
    j[(4, 4)] = sin_t;
    let tangent = j * wire * j.transpose();
    MagneticFix::new(time_s, position, u, [e_theta, e_phi], (tangent + tangent.transpose()) * 0.5, quality).ok()
}

/// The wire form of a domain layout (for clients and tools): each sensor's position,
/// orientation, axes and calibration, a uniform background and one saturation level (the
/// largest full scale; 0 when none). A mono-axial sensor measuring along an arbitrary direction
/// is described as a z-axis sensor whose orientation takes +z to that direction.
pub fn layout_to_proto(array: &SensorArray, name: &str, background_t: Option<Vector3<f64>>) -> v1::SensorLayout {
    let sensors = array
        .sensors()
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let (orientation, axes) = match s.axes {
                SensorAxes::Triaxial => {
                    (s.orientation, vec![v1::SensorAxis::X as i32, v1::SensorAxis::Y as i32, v1::SensorAxis::Z as i32])
                }
                SensorAxes::Single(dir) => {
                    let turn = capsule_magnetics::quaternion_from_axis(&Unit::new_normalize(dir));
                    (s.orientation * turn, vec![v1::SensorAxis::Z as i32])
                }
            };
            let n = s.axes.count();
            v1::Sensor {
                id: format!("s{i}"),
                position_m: Some(vector_to_proto(&s.position)),
                orientation: Some(v1::Quaternion {
                    w: orientation.w,
                    x: orientation.i,
                    y: orientation.j,
                    z: orientation.k,
                }),
                axes,
                gain: s.gain[..n].to_vec(),
                offset_t: s.offset[..n].to_vec(),
            }
        })
        .collect();
    v1::SensorLayout {
        name: name.to_owned(),
        sensors,
        background_field_t: background_t.map(|b| vector_to_proto(&b)),
        background_per_value_t: Vec::new(),
        saturation_t: array.sensors().iter().filter_map(|s| s.full_scale).fold(0.0, f64::max),
    }
}

/// The wire form of domain coils (ids `coil0`, `coil1`, ...).
pub fn coils_to_proto(coils: &[Coil]) -> v1::CoilLayout {
    v1::CoilLayout {
        coils: coils
            .iter()
            .enumerate()
            .map(|(i, c)| {
                let (moment_per_ampere, field_per_ampere_t) = match &c.field {
                    CoilField::Dipole { moment_per_ampere } => (*moment_per_ampere, Vec::new()),
                    CoilField::Table(t) => (0.0, t.clone()),
                };
                v1::Coil {
                    id: format!("coil{i}"),
                    position_m: Some(vector_to_proto(&c.position)),
                    axis: Some(vector_to_proto(&c.axis)),
                    moment_per_ampere,
                    field_per_ampere_t,
                }
            })
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use capsule_magnetics::{SolverSettings, TrackSession};
    use nalgebra::{Translation3, UnitQuaternion};

    use super::*;

    #[test]
    fn wire_fits_become_filter_fixes() {
        let v = |x, y, z| Some(v1::Vector3 { x, y, z });
        let mut cov = vec![0.0; 25];
        for (i, s2) in [1e-8, 1e-8, 1e-8, 1e-4, 4e-4].into_iter().enumerate() {
            cov[i * 6] = s2;
        }
        // The axis 45 degrees from the pole: b = sin(theta) d phi.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let m = v1::MagneticPose {
            timestamp_ns: 2_000_000_000,
            status: v1::FitStatus::HighResidual as i32,
            position_m: v(0.0, 0.01, 0.08),
            axis: v(h, 0.0, h),
            covariance: cov.clone(),
            ..Default::default()
        };
        let fix = magnetic_fix(&m).unwrap();
        assert!((fix.time_s() - 2.0).abs() < 1e-12);
        assert!(matches!(fix.quality(), FixQuality::Flagged(_)));
        let c = fix.covariance();
        assert!((c[(3, 3)] - 1e-4).abs() < 1e-12 && (c[(4, 4)] - 2e-4).abs() < 1e-12, "{c}");
        let ok = v1::MagneticPose { status: v1::FitStatus::Ok as i32, ..m.clone() };
        assert_eq!(magnetic_fix(&ok).unwrap().quality(), FixQuality::Ok);
        for bad in [
            v1::MagneticPose { status: v1::FitStatus::Rejected as i32, ..m.clone() },
            v1::MagneticPose { status: v1::FitStatus::Diverged as i32, ..m.clone() },
            v1::MagneticPose { covariance: vec![], ..m.clone() },
            v1::MagneticPose { covariance: vec![f64::INFINITY; 25], ..m.clone() },
            v1::MagneticPose { axis: v(0.0, 0.0, 1.0), ..m.clone() },
            v1::MagneticPose { position_m: None, ..m.clone() },
        ] {
            assert!(magnetic_fix(&bad).is_none(), "{bad:?}");
        }
    }

    /// The solver's tangent-chart covariance, sent as `(theta, phi)` and read back by
    /// [`magnetic_fix`], describes the same uncertainty of the axis: the 3x3 tensors
    /// `B C B^T` of the two charts agree, whatever tangent basis the solver chose.
    #[test]
    fn fit_covariance_round_trips_through_the_wire() {
        let axis = Unit::new_normalize(Vector3::new(0.3, -0.5, 0.8));
        // A solver basis rotated 0.7 rad within the tangent plane.
        let (e0, e1) = {
            let a = axis.into_inner();
            let t0 = a.cross(&Vector3::z()).normalize();
            let t1 = a.cross(&t0);
            (t0 * 0.7f64.cos() + t1 * 0.7f64.sin(), t1 * 0.7f64.cos() - t0 * 0.7f64.sin())
        };
        let mut c = DMatrix::<f64>::from_row_slice(
            5,
            5,
            &[
                4e-8, 1e-9, 0.0, 2e-7, 0.0, //
                1e-9, 3e-8, 0.0, 0.0, 1e-7, //
                0.0, 0.0, 9e-8, 0.0, 0.0, //
                2e-7, 0.0, 0.0, 4e-4, 1e-4, //
                0.0, 1e-7, 0.0, 1e-4, 9e-4,
            ],
        );
        c = (&c + c.transpose()) * 0.5;
        let est = Estimate {
            status: FitStatus::Ok,
            method: capsule_magnetics::FitMethod::Tracking,
            pose: capsule_magnetics::MagnetPose { position: Vector3::new(0.01, 0.02, 0.07), axis, strength: 0.1 },
            orientation: capsule_magnetics::quaternion_from_axis(&axis),
            residual_rms: 1e-7,
            relative_residual: 0.01,
            residual_count: 192,
            iterations: 3,
            evaluations: 4,
            condition: 10.0,
            covariance: c.clone(),
            tangent_basis: [e0, e1],
        };
        let wire = pose_to_proto(&est, 7, 1_500_000_000, 0);
        let fix = magnetic_fix(&wire).unwrap();
        assert_eq!(fix.quality(), FixQuality::Ok);
        assert!((fix.time_s() - 1.5).abs() < 1e-12);
        let tensor = |basis: [Vector3<f64>; 2], cov: &Matrix5<f64>| {
            let b = nalgebra::Matrix3x2::from_columns(&basis);
            b * cov.fixed_view::<2, 2>(3, 3) * b.transpose()
        };
        let solver = tensor([e0, e1], &Matrix5::from_fn(|r, k| c[(r, k)]));
        let back = tensor(fix.tangent_basis(), &fix.covariance());
        assert!((solver - back).abs().max() < 1e-12 * solver.abs().max().max(1.0), "{solver} vs {back}");
        let pos = |m: &Matrix5<f64>| m.fixed_view::<3, 3>(0, 0).into_owned();
        assert!((pos(&fix.covariance()) - pos(&Matrix5::from_fn(|r, k| c[(r, k)]))).abs().max() < 1e-20);
    }

    #[test]
    fn a_layout_round_trips_into_a_valid_setup() {
        let array = SensorArray::default_hall_8x8();
        let wire = layout_to_proto(&array, "hall-8x8", Some(Vector3::new(1e-5, 0.0, -4e-5)));
        let spec = layout_spec(&wire);
        let layout = spec.validate(true).unwrap();
        assert_eq!(layout.array.channel_count(), array.channel_count());
        let start = v1::TrackStart {
            layout: Some(wire.clone()),
            magnet: Some(v1::MagnetDescription { moment_am2: 0.1, fit_moment: false }),
            ..Default::default()
        };
        assert!(TrackSession::from_start(&track_start(&start), &SolverSettings::default()).is_ok());
        let mut bad = wire;
        bad.sensors[3].axes = vec![9];
        let e = layout_spec(&bad).validate(false).unwrap_err();
        assert!(e.contains("axis value 9 is not X, Y or Z"), "{e}");
    }

    #[test]
    fn magnetic_pose_through_hand_eye_keeps_the_previous_roll() {
        // Magnet 12 mm behind the lens, along the camera axis.
        let hand_eye = Pose::from_parts(Translation3::new(0.0, 0.0, -0.012), UnitQuaternion::identity());
        let camera =
            Pose::from_parts(Translation3::new(0.01, -0.02, 0.06), UnitQuaternion::from_euler_angles(0.3, -0.4, 1.2));
        let magnet = camera * hand_eye;
        let axis = magnet.rotation * Vector3::z();
        let m = v1::MagneticPose {
            position_m: Some(vector_to_proto(&magnet.translation.vector)),
            axis: Some(vector_to_proto(&axis)),
            status: v1::FitStatus::Ok as i32,
            ..Default::default()
        };
        // With the true previous pose, the roll is recovered exactly.
        let back = camera_from_magnetic(&m, &hand_eye, Some(&camera)).unwrap();
        assert!((back.translation.vector - camera.translation.vector).norm() < 1e-12);
        assert!(back.rotation.angle_to(&camera.rotation) < 1e-9);
        // Without, the position still follows (the offset is along the axis) and the axis agrees.
        let roll0 = camera_from_magnetic(&m, &hand_eye, None).unwrap();
        assert!((roll0.translation.vector - camera.translation.vector).norm() < 1e-12);
        assert!(((roll0.rotation * Vector3::z()) - (camera.rotation * Vector3::z())).norm() < 1e-9);
        assert!(ok_fit(&m).is_some());
        assert!(ok_fit(&v1::MagneticPose { status: v1::FitStatus::Rejected as i32, ..m }).is_none());
    }
}
