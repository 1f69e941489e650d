//! Wire types <-> validated domain types, in one place. Nothing past this module sees a prost
//! struct on the way in; errors are sentences naming the offending field (the caller wraps them
//! in `INVALID_ARGUMENT` or an in-band error).
//!
//! Layout rules (see `common.proto`): a sensor needs a position and at least one axis;
//! orientation defaults to identity (a quaternion within 1 % of unit length is normalized);
//! `gain`/`offset_t` are empty (1 and 0) or one per axis; axes `[X, Y, Z]` make a three-axis
//! magnetometer, any other list one mono-axial channel per axis, in order; `saturation_t`
//! (0: none) applies to every reading; `background_per_value_t` (one per value) overrides
//! `background_field_t`. When differentiation is on, the layout must be a regular planar grid,
//! listed row by row along the sensors' own x axis (as `SensorArray::planar_grid` lays it out).

use capsule_magnetics::{
    Background, Coil, CoilField, EdgeHandling, Error as MagError, Estimate, FitStatus, GridSpec, LocalizerConfig,
    MagnetPose, MomentModel, ResidualModel, Sensor, SensorArray, SensorAxes, Workspace,
};
use capsule_proto::v1;
use nalgebra::{DMatrix, Quaternion, Unit, UnitQuaternion, Vector3};

use crate::config::SolverDefaults;
use crate::error::SampleError;

/// Edge handling used with differentiation (see `capsule_magnetics::diff`).
pub const DIFFERENTIATION: ResidualModel = ResidualModel::WhitenedSecondDerivative(EdgeHandling::Shifted);
/// A sensor quaternion whose norm is within this of 1 is normalized; beyond, it is rejected.
const QUATERNION_NORM_TOLERANCE: f64 = 0.01;
/// Positions agreeing within this (m) are the same grid node.
const GRID_TOLERANCE_M: f64 = 1e-6;

/// A validated sensor layout.
#[derive(Debug, Clone)]
pub struct Layout {
    /// The sensors, flattened into channels in wire order.
    pub array: SensorArray,
    /// Background to subtract.
    pub background: Background,
    /// `"s3 axis y"` for each channel, for messages.
    pub channel_names: Vec<String>,
    /// The wire id (or index) of each domain sensor, for messages.
    sensor_names: Vec<String>,
}

fn vec3(v: &v1::Vector3) -> Vector3<f64> {
    Vector3::new(v.x, v.y, v.z)
}

fn finite(v: &Vector3<f64>) -> bool {
    v.iter().all(|x| x.is_finite())
}

fn axis_name(a: v1::SensorAxis) -> &'static str {
    match a {
        v1::SensorAxis::X => "x",
        v1::SensorAxis::Y => "y",
        v1::SensorAxis::Z => "z",
        v1::SensorAxis::Unspecified => "?",
    }
}

fn quaternion(q: Option<&v1::Quaternion>, what: &str) -> Result<UnitQuaternion<f64>, String> {
    let Some(q) = q else { return Ok(UnitQuaternion::identity()) };
    let q = Quaternion::new(q.w, q.x, q.y, q.z);
    let n = q.norm();
    if !n.is_finite() || (n - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
        return Err(format!("{what} is not a unit quaternion (norm {n})"));
    }
    Ok(UnitQuaternion::new_normalize(q))
}

/// Converts and validates a wire layout. `want_grid`: detect a planar grid (needed for
/// differentiation; it costs building the operators, so only when asked).
pub fn layout_from_proto(layout: &v1::SensorLayout, want_grid: bool) -> Result<Layout, String> {
    if layout.sensors.is_empty() {
        return Err("layout has no sensors".into());
    }
    let saturation = layout.saturation_t;
    if !(saturation.is_finite() && saturation >= 0.0) {
        return Err(format!("layout saturation_t must be finite and >= 0, got {saturation}"));
    }
    let full_scale = (saturation > 0.0).then_some(saturation);
    let mut sensors = Vec::with_capacity(layout.sensors.len());
    let mut sensor_names = Vec::with_capacity(layout.sensors.len());
    let mut channel_names = Vec::new();
    for (i, s) in layout.sensors.iter().enumerate() {
        let name = if s.id.is_empty() { format!("#{i}") } else { s.id.clone() };
        let what = |msg: &str| format!("sensor {i} ({name}): {msg}");
        let position = s.position_m.as_ref().map(vec3).ok_or_else(|| what("position_m is missing"))?;
        let orientation = quaternion(s.orientation.as_ref(), "orientation").map_err(|e| what(&e))?;
        if s.axes.is_empty() {
            return Err(what("lists no measured axes"));
        }
        let mut axes = Vec::with_capacity(s.axes.len());
        for &a in &s.axes {
            match v1::SensorAxis::try_from(a) {
                Ok(v1::SensorAxis::Unspecified) | Err(_) => {
                    return Err(what(&format!("axis value {a} is not X, Y or Z")));
                }
                Ok(axis) => axes.push(axis),
            }
        }
        let n = axes.len();
        for (field, values) in [("gain", &s.gain), ("offset_t", &s.offset_t)] {
            if !values.is_empty() && values.len() != n {
                return Err(what(&format!(
                    "has {} {field} values for {n} axes (give one per axis, or none)",
                    values.len()
                )));
            }
        }
        let gain = |k: usize| s.gain.get(k).copied().unwrap_or(1.0);
        let offset = |k: usize| s.offset_t.get(k).copied().unwrap_or(0.0);
        for &a in &axes {
            channel_names.push(format!("{name} axis {}", axis_name(a)));
        }
        if axes == [v1::SensorAxis::X, v1::SensorAxis::Y, v1::SensorAxis::Z] {
            let mut sensor = Sensor::triaxial(position, orientation)
                .with_gain([gain(0), gain(1), gain(2)])
                .with_offset([offset(0), offset(1), offset(2)]);
            sensor.full_scale = full_scale;
            sensors.push(sensor);
            sensor_names.push(name.clone());
        } else {
            for (k, a) in axes.iter().enumerate() {
                let dir = match a {
                    v1::SensorAxis::X => Vector3::x(),
                    v1::SensorAxis::Y => Vector3::y(),
                    _ => Vector3::z(),
                };
                let mut sensor = Sensor::single_axis(position, orientation, dir)
                    .with_gain([gain(k), 1.0, 1.0])
                    .with_offset([offset(k), 0.0, 0.0]);
                sensor.full_scale = full_scale;
                sensors.push(sensor);
                sensor_names.push(name.clone());
            }
        }
    }
    let named = |e: MagError| match e {
        MagError::InvalidSensor { sensor, reason } => {
            format!("sensor {}: {reason}", sensor_names.get(sensor).map_or("?", String::as_str))
        }
        other => other.to_string(),
    };
    let array = match want_grid.then(|| detect_grid(&sensors)).flatten() {
        Some(spec) => SensorArray::planar_grid(&spec).map_err(named)?,
        None => SensorArray::new(sensors).map_err(named)?,
    };
    let background = if !layout.background_per_value_t.is_empty() {
        let n = array.channel_count();
        if layout.background_per_value_t.len() != n {
            return Err(format!(
                "background_per_value_t has {} values but the layout has {n} values per sample",
                layout.background_per_value_t.len()
            ));
        }
        Background::PerChannel(layout.background_per_value_t.clone())
    } else if let Some(b) = &layout.background_field_t {
        let b = vec3(b);
        if !finite(&b) {
            return Err("background_field_t is not finite".into());
        }
        Background::Uniform(b)
    } else {
        Background::None
    };
    Ok(Layout { array, background, channel_names, sensor_names })
}

/// The grid `sensors` form, if they are identical sensors on a regular planar grid listed row
/// by row along their common frame's x axis.
fn detect_grid(sensors: &[Sensor]) -> Option<GridSpec> {
    let first = sensors.first()?;
    let same = |s: &Sensor| {
        s.axes == first.axes
            && s.gain == first.gain
            && s.offset == first.offset
            && s.full_scale == first.full_scale
            && s.orientation.angle_to(&first.orientation) < 1e-9
    };
    if sensors.len() < 4 || !sensors.iter().all(same) {
        return None;
    }
    let frame = first.orientation;
    let local: Vec<Vector3<f64>> = sensors.iter().map(|s| frame.inverse() * (s.position - first.position)).collect();
    let pitch_x = local[1].x;
    let nx = local.iter().take_while(|p| p.y.abs() < GRID_TOLERANCE_M).count();
    if pitch_x.is_nan() || pitch_x <= GRID_TOLERANCE_M || nx < 2 || !sensors.len().is_multiple_of(nx) {
        return None;
    }
    let ny = sensors.len() / nx;
    let pitch_y = local.get(nx)?.y;
    if pitch_y.is_nan() || pitch_y <= GRID_TOLERANCE_M || ny < 2 {
        return None;
    }
    let half = Vector3::new((nx as f64 - 1.0) / 2.0 * pitch_x, (ny as f64 - 1.0) / 2.0 * pitch_y, 0.0);
    let spec = GridSpec {
        nx,
        ny,
        pitch_x,
        pitch_y,
        centre: first.position + frame * half,
        frame,
        axes: first.axes,
        gain: first.gain,
        offset: first.offset,
        full_scale: first.full_scale,
    };
    let grid = SensorArray::planar_grid(&spec).ok()?;
    let matches = grid.sensors().iter().zip(sensors).all(|(g, s)| (g.position - s.position).norm() < GRID_TOLERANCE_M);
    matches.then_some(spec)
}

/// Converts the actuator coils.
pub fn coils_from_proto(coils: Option<&v1::CoilLayout>) -> Result<(Vec<Coil>, Vec<String>), String> {
    let Some(coils) = coils else { return Ok((Vec::new(), Vec::new())) };
    let mut out = Vec::with_capacity(coils.coils.len());
    let mut names = Vec::with_capacity(coils.coils.len());
    for (i, c) in coils.coils.iter().enumerate() {
        let name = if c.id.is_empty() { format!("#{i}") } else { c.id.clone() };
        let what = |msg: &str| format!("coil {i} ({name}): {msg}");
        let position = c.position_m.as_ref().map(vec3).ok_or_else(|| what("position_m is missing"))?;
        let axis = c.axis.as_ref().map(vec3).ok_or_else(|| what("axis is missing"))?;
        let field = if c.field_per_ampere_t.is_empty() {
            CoilField::Dipole { moment_per_ampere: c.moment_per_ampere }
        } else {
            CoilField::Table(c.field_per_ampere_t.clone())
        };
        out.push(Coil { position, axis, field });
        names.push(name);
    }
    Ok((out, names))
}

/// Names a domain error from building a setup or validating a sample with wire ids.
pub fn describe(e: &MagError, layout: &Layout, coil_names: &[String]) -> String {
    let channel = |c: usize| layout.channel_names.get(c).map_or("?", String::as_str).to_owned();
    match e {
        MagError::NonFiniteReading { channel: c, value } => {
            format!("value {c} ({}) is not finite ({value})", channel(*c))
        }
        MagError::Saturated { channel: c, value, full_scale } => {
            format!("value {c} ({}) = {value} T is saturated (saturation_t {full_scale} T)", channel(*c))
        }
        MagError::WrongReadingCount { expected, got } => {
            format!("has {got} values but its layout has {expected} (one per sensor axis)")
        }
        MagError::WrongCurrentCount { expected, got } => {
            format!("has {got} coil currents but the stream has {expected} coils")
        }
        MagError::NonFiniteCurrent { coil, value } => {
            format!(
                "coil current {coil} ({}) is not finite ({value})",
                coil_names.get(*coil).map_or("?", String::as_str)
            )
        }
        MagError::InvalidCoil { coil, reason } => {
            format!("coil {}: {reason}", coil_names.get(*coil).map_or("?", String::as_str))
        }
        MagError::InvalidSensor { sensor, reason } => {
            format!("sensor {}: {reason}", layout.sensor_names.get(*sensor).map_or("?", String::as_str))
        }
        other => other.to_string(),
    }
}

/// The metric label of a sample error.
pub fn reason(e: &MagError) -> &'static str {
    match e {
        MagError::NonFiniteReading { .. } | MagError::NonFiniteCurrent { .. } => "non_finite",
        MagError::Saturated { .. } => "saturated",
        MagError::WrongReadingCount { .. } => "value_count",
        MagError::WrongCurrentCount { .. } => "current_count",
        _ => "other",
    }
}

/// Maps a domain error met while fitting one sample to its in-band error.
pub fn sample_error(e: &MagError, layout: &Layout, coil_names: &[String]) -> SampleError {
    SampleError::invalid(reason(e), describe(e, layout, coil_names))
}

/// Whether differentiation is on for these options.
pub fn differentiate(options: Option<&v1::SolverOptions>, defaults: &SolverDefaults) -> bool {
    options.and_then(|o| o.differentiate).unwrap_or(defaults.differentiate)
}

/// Builds the solver configuration from the magnet, the options and the service defaults.
pub fn localizer_config(
    magnet: Option<&v1::MagnetDescription>,
    options: Option<&v1::SolverOptions>,
    defaults: &SolverDefaults,
) -> Result<LocalizerConfig, String> {
    let moment = match magnet {
        None => MomentModel::Free,
        Some(m) if m.fit_moment => MomentModel::Free,
        Some(m) if m.moment_am2.is_finite() && m.moment_am2 > 0.0 => MomentModel::Known(m.moment_am2),
        Some(m) => {
            return Err(format!(
                "magnet.moment_am2 must be a positive number of A*m^2 unless fit_moment is set, got {}",
                m.moment_am2
            ));
        }
    };
    let corner = |v: &[f64], what: &str| -> Result<Vector3<f64>, String> {
        match v {
            [x, y, z] => Ok(Vector3::new(*x, *y, *z)),
            _ => Err(format!("default {what} needs 3 values")),
        }
    };
    let (min, max) = match options.map(|o| (o.workspace_min_m.as_ref(), o.workspace_max_m.as_ref())) {
        Some((Some(lo), Some(hi))) => (vec3(lo), vec3(hi)),
        Some((None, None)) | None => {
            (corner(&defaults.workspace_min_m, "workspace min")?, corner(&defaults.workspace_max_m, "workspace max")?)
        }
        Some(_) => return Err("options: give both workspace_min_m and workspace_max_m, or neither".into()),
    };
    let workspace = Workspace::new(min, max).map_err(|_| {
        format!("options: workspace must be finite with min < max on every axis, got {min:?} .. {max:?}")
    })?;
    let mut config = LocalizerConfig::new(workspace, moment);
    if differentiate(options, defaults) {
        config = config.with_residual(DIFFERENTIATION);
    }
    if let Some(rms) = options.and_then(|o| o.max_residual_rms_t).or(defaults.max_residual_rms_t) {
        if !(rms.is_finite() && rms > 0.0) {
            return Err(format!("options: max_residual_rms_t must be positive, got {rms}"));
        }
        // The solver flags residual RMS above max_normalized_residual * noise: pick the noise so
        // that threshold is the requested RMS.
        config.noise_sigma = Some(rms / config.max_normalized_residual);
    }
    let iterations = options.and_then(|o| o.max_iterations).unwrap_or(defaults.max_iterations);
    if iterations == 0 {
        return Err("options: max_iterations must be at least 1".into());
    }
    let params = match moment {
        MomentModel::Known(_) => 5,
        MomentModel::Free => 6,
    };
    config.patience = (iterations as usize).div_ceil(params + 1).max(1);
    Ok(config)
}

/// A validated starting point from a `MagneticPose` (position and axis are used).
pub fn initial_guess(guess: &v1::MagneticPose, strength: f64) -> Result<MagnetPose, String> {
    let position = guess.position_m.as_ref().map(vec3).ok_or("initial_guess.position_m is missing")?;
    let axis = guess.axis.as_ref().map(vec3).ok_or("initial_guess.axis is missing")?;
    if !finite(&position) || !finite(&axis) || axis.norm() < 1e-9 {
        return Err("initial_guess: position and axis must be finite, the axis non-zero".into());
    }
    let strength = if guess.moment_am2.is_finite() && guess.moment_am2 > 0.0 { guess.moment_am2 } else { strength };
    Ok(MagnetPose { position, axis: Unit::new_normalize(axis), strength })
}

fn v3(v: &Vector3<f64>) -> v1::Vector3 {
    v1::Vector3 { x: v.x, y: v.y, z: v.z }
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
        position_m: Some(v3(&est.pose.position)),
        axis: Some(v3(&est.pose.axis.into_inner())),
        orientation: Some(v1::Quaternion { w: q.w, x: q.i, y: q.j, z: q.k }),
        moment_am2: est.pose.strength,
        residual_rms_t: est.residual_rms,
        iterations: u32::try_from(est.iterations).unwrap_or(u32::MAX),
        covariance: covariance_to_wire(est),
        error,
        fit_latency_ns,
    }
}

/// The answer to a rejected sample: status REJECTED and the in-band error, no pose.
pub fn rejected_pose(sequence: u64, timestamp_ns: u64, e: &SampleError) -> v1::MagneticPose {
    v1::MagneticPose {
        sequence,
        timestamp_ns,
        status: v1::FitStatus::Rejected as i32,
        error: Some(e.in_band(sequence)),
        ..Default::default()
    }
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
                position_m: Some(v3(&s.position)),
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
        background_field_t: background_t.map(|b| v3(&b)),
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
                    position_m: Some(v3(&c.position)),
                    axis: Some(v3(&c.axis)),
                    moment_per_ampere,
                    field_per_ampere_t,
                }
            })
            .collect(),
    }
}
