//! The synchronous core of a magnetic tracking stream and of a one-off localization, in domain
//! types: descriptions of a layout, coils, magnet and solver options as a client gives them
//! ([`LayoutSpec`], [`CoilSpec`], [`MagnetSpec`], [`SolverOptions`]: not yet validated), the
//! solver's defaults ([`SolverSettings`]), one [`TrackSession`] per stream answering each
//! [`HallSample`] with a fit or a [`SampleRejection`], and [`locate`].
//!
//! The magnetic localizer service runs it per `Track` stream (the wire mapping is
//! `capsule-wire`'s) and the trainer and the CLI run it on recorded sessions.
//!
//! Layout rules: a sensor needs a position and at least one axis; orientation defaults to
//! identity (a quaternion within 1 % of unit length is normalized); `gain`/`offset_t` are
//! empty (1 and 0) or one per axis; axes `[X, Y, Z]` make a three-axis magnetometer, any other
//! list one mono-axial channel per axis, in order; `saturation_t` (0: none) applies to every
//! reading; `background_per_value_t` (one per value) overrides `background_field_t`. When
//! differentiation is on, the layout must be a regular planar grid, listed row by row along the
//! sensors' own x axis (as [`SensorArray::planar_grid`] lays it out).

use std::time::Instant;

use nalgebra::{Quaternion, Unit, UnitQuaternion, Vector3};

use crate::checkpoint::{self, Fnv, StateError, TrackState};
use crate::diff::EdgeHandling;
use crate::error::Error;
use crate::layout::{GridSpec, Sensor, SensorArray};
use crate::selfcal::{SelfCalConfig, SelfCalibration};
use crate::setup::{Background, Coil, CoilField, MagneticSetup, Sample};
use crate::solver::{Estimate, Localizer, LocalizerConfig, MagnetPose, MomentModel, ResidualModel, Tracker, Workspace};

/// Residual model used with differentiation (see [`crate::diff`]).
pub const DIFFERENTIATION: ResidualModel = ResidualModel::WhitenedSecondDerivative(EdgeHandling::Shifted);
/// Default workspace box (m), for clients that send none: the box over the default 8x8 array
/// ([`Workspace::default_above_grid`]).
pub const DEFAULT_WORKSPACE_MIN_M: [f64; 3] = [-0.05, -0.05, 0.03];
/// Upper corner of the default workspace (m).
pub const DEFAULT_WORKSPACE_MAX_M: [f64; 3] = [0.05, 0.05, 0.09];
/// Default LM iteration cap.
pub const DEFAULT_MAX_ITERATIONS: u32 = 300;
/// The most solver iterations a client (or the service's own configuration) may ask for: one
/// fit's cost is bounded by it (a fit converges in tens of iterations; the default is 300).
pub const MAX_SOLVER_ITERATIONS: u32 = 10_000;
/// A sensor quaternion whose norm is within this of 1 is normalized; beyond, it is rejected.
const QUATERNION_NORM_TOLERANCE: f64 = 0.01;
/// Positions agreeing within this (m) are the same grid node.
const GRID_TOLERANCE_M: f64 = 1e-6;

// Limits on what a client may describe (a start's, a `Locate` request's or one sample's own
// layout and coils). Validating a layout, building its setup and every fit cost time in
// proportion to its size, so each count and length is bounded; beyond a limit the description
// is refused (`INVALID_ARGUMENT` for a start or a request, in-band for a sample's layout) with
// a message naming the field, the value and the limit. Lists that must match a sensor's axes
// or the layout's channels (`gain`, `offset_t`, `background_per_value_t`,
// `field_per_ampere_t`, a sample's values) are bounded through those.

/// Most sensors a layout may list: 16 times the default 8x8 array.
pub const MAX_SENSORS: usize = 1024;
/// Most axes one sensor may list (a three-axis magnetometer lists X, Y, Z).
pub const MAX_AXES_PER_SENSOR: usize = 3;
/// Most channels (values per sample) a layout can have: every sensor with every axis.
pub const MAX_CHANNELS: usize = MAX_SENSORS * MAX_AXES_PER_SENSOR;
/// Most actuator coils.
pub const MAX_COILS: usize = 64;
/// Longest layout name, sensor id or coil id, bytes (UTF-8).
pub const MAX_ID_BYTES: usize = 128;

/// Checks a count against its limit: "`field` lists `n` `what`; the limit is `limit`".
fn at_most(field: &str, n: usize, what: &str, limit: usize) -> Result<(), String> {
    if n > limit {
        return Err(format!("{field} lists {n} {what}; the limit is {limit}"));
    }
    Ok(())
}

/// Checks an id's length against [`MAX_ID_BYTES`] (the id itself is not repeated: it may be
/// huge).
fn short_id(field: &str, id: &str) -> Result<(), String> {
    if id.len() > MAX_ID_BYTES {
        return Err(format!("{field} is {} bytes long; the limit is {MAX_ID_BYTES}", id.len()));
    }
    Ok(())
}

/// The solver's defaults, used where a client's [`SolverOptions`] leaves a field out.
#[derive(Debug, Clone, PartialEq)]
pub struct SolverSettings {
    /// Second-order directional differentiation (whitened; planar grids only).
    pub differentiate: bool,
    /// Residual RMS above which a fit is `ResidualTooHigh`, tesla; `None`: a 10 % relative residual.
    pub max_residual_rms_t: Option<f64>,
    /// Lower corner of the workspace, metres.
    pub workspace_min_m: [f64; 3],
    /// Upper corner of the workspace, metres.
    pub workspace_max_m: [f64; 3],
    /// LM iteration cap (evaluations, rounded up to a multiple of parameters + 1).
    pub max_iterations: u32,
    /// Learn the coil tables' scale errors and the background's drift from the stream's own
    /// fits and remove them ([`crate::selfcal`]); `Track` streams only.
    pub self_calibrate: bool,
}

impl Default for SolverSettings {
    fn default() -> Self {
        Self {
            differentiate: false,
            max_residual_rms_t: None,
            workspace_min_m: DEFAULT_WORKSPACE_MIN_M,
            workspace_max_m: DEFAULT_WORKSPACE_MAX_M,
            max_iterations: DEFAULT_MAX_ITERATIONS,
            self_calibrate: true,
        }
    }
}

impl SolverSettings {
    /// Checks a valid box and positive limits.
    pub fn validate(&self) -> Result<(), String> {
        let (lo, hi) = (&self.workspace_min_m, &self.workspace_max_m);
        if (0..3).any(|i| !(lo[i].is_finite() && hi[i].is_finite() && lo[i] < hi[i])) {
            return Err(format!("workspace must be finite with min < max on every axis, got {lo:?} .. {hi:?}"));
        }
        if let Some(r) = self.max_residual_rms_t
            && !(r.is_finite() && r > 0.0)
        {
            return Err(format!("max_residual_rms_t must be positive, got {r}"));
        }
        if self.max_iterations == 0 || self.max_iterations > MAX_SOLVER_ITERATIONS {
            return Err(format!("max_iterations must be 1..={MAX_SOLVER_ITERATIONS}, got {}", self.max_iterations));
        }
        Ok(())
    }
}

/// An axis a sensor measures, as described (an unknown value is kept so it is refused with it).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MeasuredAxis {
    X,
    Y,
    Z,
    /// Not X, Y or Z (the raw value).
    Invalid(i32),
}

/// One sensor as described by a client.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SensorSpec {
    pub id: String,
    pub position_m: Option<Vector3<f64>>,
    /// `(w, x, y, z)`, not yet checked to be unit.
    pub orientation: Option<Quaternion<f64>>,
    pub axes: Vec<MeasuredAxis>,
    pub gain: Vec<f64>,
    pub offset_t: Vec<f64>,
}

/// A sensor layout as described by a client.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LayoutSpec {
    pub name: String,
    pub sensors: Vec<SensorSpec>,
    pub background_field_t: Option<Vector3<f64>>,
    pub background_per_value_t: Vec<f64>,
    pub saturation_t: f64,
}

/// An actuator coil as described by a client.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CoilSpec {
    pub id: String,
    pub position_m: Option<Vector3<f64>>,
    pub axis: Option<Vector3<f64>>,
    pub moment_per_ampere: f64,
    /// One value per layout channel, per ampere; empty: a dipole of `moment_per_ampere`.
    pub field_per_ampere_t: Vec<f64>,
}

/// The capsule's magnet as described by a client.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MagnetSpec {
    pub moment_am2: f64,
    pub fit_moment: bool,
}

/// A client's solver options: each field absent takes the [`SolverSettings`] default.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SolverOptions {
    pub differentiate: Option<bool>,
    pub max_residual_rms_t: Option<f64>,
    pub workspace_min_m: Option<Vector3<f64>>,
    pub workspace_max_m: Option<Vector3<f64>>,
    pub max_iterations: Option<u32>,
    pub self_calibrate: Option<bool>,
}

/// What a tracking stream starts with.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TrackStart {
    pub layout: Option<LayoutSpec>,
    pub coils: Option<Vec<CoilSpec>>,
    pub magnet: Option<MagnetSpec>,
    pub options: Option<SolverOptions>,
}

/// One sample of the array, as it arrives.
#[derive(Debug, Clone, PartialEq)]
pub struct HallSample<'a> {
    pub sequence: u64,
    pub timestamp_ns: u64,
    /// One raw reading per channel, tesla.
    pub values_t: &'a [f64],
    /// One current per coil, amperes.
    pub coil_currents_a: &'a [f64],
    /// A layout for this sample only.
    pub layout: Option<LayoutSpec>,
}

/// A starting point for [`locate`] (position and axis are used; a positive moment overrides
/// the magnet's).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct InitialGuess {
    pub position_m: Option<Vector3<f64>>,
    pub axis: Option<Vector3<f64>>,
    pub moment_am2: f64,
}

/// A one-off localization.
#[derive(Debug, Clone, PartialEq)]
pub struct LocateRequest<'a> {
    pub sample: HallSample<'a>,
    /// The layout, unless the sample carries one.
    pub layout: Option<LayoutSpec>,
    pub coils: Option<Vec<CoilSpec>>,
    pub magnet: Option<MagnetSpec>,
    pub options: Option<SolverOptions>,
    pub initial_guess: Option<InitialGuess>,
}

/// The kind of a per-sample rejection (mapped to the wire's in-band codes at the edge).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RejectKind {
    /// The sample itself is malformed.
    InvalidArgument,
    /// The sample does not fit what came before (order).
    FailedPrecondition,
}

/// Why one sample was rejected: the stream goes on.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SampleRejection {
    pub kind: RejectKind,
    /// A short metric label (`non_finite`, `value_count`, ...).
    pub reason: &'static str,
    /// What is wrong, without the sequence number (see [`SampleRejection::message`]).
    pub detail: String,
}

impl SampleRejection {
    pub fn invalid(reason: &'static str, detail: impl Into<String>) -> Self {
        Self { kind: RejectKind::InvalidArgument, reason, detail: detail.into() }
    }

    pub fn precondition(reason: &'static str, detail: impl Into<String>) -> Self {
        Self { kind: RejectKind::FailedPrecondition, reason, detail: detail.into() }
    }

    /// The message naming the sample: "sample 41: value 3 (s1 axis y) is not finite (NaN)".
    pub fn message(&self, sequence: u64) -> String {
        format!("sample {sequence}: {}", self.detail)
    }
}

/// A validated sensor layout.
#[derive(Debug, Clone)]
pub struct Layout {
    /// The sensors, flattened into channels in description order.
    pub array: SensorArray,
    /// Background to subtract.
    pub background: Background,
    /// `"s3 axis y"` for each channel, for messages.
    pub channel_names: Vec<String>,
    /// The id (or index) of each domain sensor, for messages.
    sensor_names: Vec<String>,
}

fn finite(v: &Vector3<f64>) -> bool {
    v.iter().all(|x| x.is_finite())
}

fn axis_name(a: MeasuredAxis) -> &'static str {
    match a {
        MeasuredAxis::X => "x",
        MeasuredAxis::Y => "y",
        MeasuredAxis::Z => "z",
        MeasuredAxis::Invalid(_) => "?",
    }
}

fn quaternion(q: Option<&Quaternion<f64>>, what: &str) -> Result<UnitQuaternion<f64>, String> {
    let Some(q) = q else { return Ok(UnitQuaternion::identity()) };
    let n = q.norm();
    if !n.is_finite() || (n - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
        return Err(format!("{what} is not a unit quaternion (norm {n})"));
    }
    Ok(UnitQuaternion::new_normalize(*q))
}

impl LayoutSpec {
    /// Validates the layout. `want_grid`: detect a planar grid (needed for differentiation; it
    /// costs building the operators, so only when asked). Errors are sentences naming the
    /// sensor and field.
    pub fn validate(&self, want_grid: bool) -> Result<Layout, String> {
        if self.sensors.is_empty() {
            return Err("layout has no sensors".into());
        }
        at_most("layout.sensors", self.sensors.len(), "sensors", MAX_SENSORS)?;
        short_id("layout.name", &self.name)?;
        for (i, s) in self.sensors.iter().enumerate() {
            short_id(&format!("layout.sensors[{i}].id"), &s.id)?;
            at_most(&format!("layout.sensors[{i}].axes"), s.axes.len(), "axes", MAX_AXES_PER_SENSOR)?;
        }
        let saturation = self.saturation_t;
        if !(saturation.is_finite() && saturation >= 0.0) {
            return Err(format!("layout saturation_t must be finite and >= 0, got {saturation}"));
        }
        let full_scale = (saturation > 0.0).then_some(saturation);
        let mut sensors = Vec::with_capacity(self.sensors.len());
        let mut sensor_names = Vec::with_capacity(self.sensors.len());
        let mut channel_names = Vec::new();
        for (i, s) in self.sensors.iter().enumerate() {
            let name = if s.id.is_empty() { format!("#{i}") } else { s.id.clone() };
            let what = |msg: &str| format!("sensor {i} ({name}): {msg}");
            let position = s.position_m.ok_or_else(|| what("position_m is missing"))?;
            let orientation = quaternion(s.orientation.as_ref(), "orientation").map_err(|e| what(&e))?;
            if s.axes.is_empty() {
                return Err(what("lists no measured axes"));
            }
            if let Some(MeasuredAxis::Invalid(a)) = s.axes.iter().find(|a| matches!(a, MeasuredAxis::Invalid(_))) {
                return Err(what(&format!("axis value {a} is not X, Y or Z")));
            }
            let axes = &s.axes;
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
            for &a in axes {
                channel_names.push(format!("{name} axis {}", axis_name(a)));
            }
            if *axes == [MeasuredAxis::X, MeasuredAxis::Y, MeasuredAxis::Z] {
                let mut sensor = Sensor::triaxial(position, orientation)
                    .with_gain([gain(0), gain(1), gain(2)])
                    .with_offset([offset(0), offset(1), offset(2)]);
                sensor.full_scale = full_scale;
                sensors.push(sensor);
                sensor_names.push(name.clone());
            } else {
                for (k, a) in axes.iter().enumerate() {
                    let dir = match a {
                        MeasuredAxis::X => Vector3::x(),
                        MeasuredAxis::Y => Vector3::y(),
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
        let named = |e: Error| match e {
            Error::InvalidSensor { sensor, reason } => {
                format!("sensor {}: {reason}", sensor_names.get(sensor).map_or("?", String::as_str))
            }
            other => other.to_string(),
        };
        let array = match want_grid.then(|| detect_grid(&sensors)).flatten() {
            Some(spec) => SensorArray::planar_grid(&spec).map_err(named)?,
            None => SensorArray::new(sensors).map_err(named)?,
        };
        let background = if !self.background_per_value_t.is_empty() {
            let n = array.channel_count();
            if self.background_per_value_t.len() != n {
                return Err(format!(
                    "background_per_value_t has {} values but the layout has {n} values per sample",
                    self.background_per_value_t.len()
                ));
            }
            Background::PerChannel(self.background_per_value_t.clone())
        } else if let Some(b) = self.background_field_t {
            if !finite(&b) {
                return Err("background_field_t is not finite".into());
            }
            Background::Uniform(b)
        } else {
            Background::None
        };
        Ok(Layout { array, background, channel_names, sensor_names })
    }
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

/// Validates the actuator coils; returns them with their ids (or indices), for messages.
pub fn validate_coils(coils: Option<&[CoilSpec]>) -> Result<(Vec<Coil>, Vec<String>), String> {
    let Some(coils) = coils else { return Ok((Vec::new(), Vec::new())) };
    at_most("coils", coils.len(), "coils", MAX_COILS)?;
    for (i, c) in coils.iter().enumerate() {
        short_id(&format!("coils[{i}].id"), &c.id)?;
        at_most(&format!("coils[{i}].field_per_ampere_t"), c.field_per_ampere_t.len(), "values", MAX_CHANNELS)?;
    }
    let mut out = Vec::with_capacity(coils.len());
    let mut names = Vec::with_capacity(coils.len());
    for (i, c) in coils.iter().enumerate() {
        let name = if c.id.is_empty() { format!("#{i}") } else { c.id.clone() };
        let what = |msg: &str| format!("coil {i} ({name}): {msg}");
        let position = c.position_m.ok_or_else(|| what("position_m is missing"))?;
        let axis = c.axis.ok_or_else(|| what("axis is missing"))?;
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

/// Names a domain error from building a setup or validating a sample with the described ids.
pub fn describe(e: &Error, layout: &Layout, coil_names: &[String]) -> String {
    let channel = |c: usize| layout.channel_names.get(c).map_or("?", String::as_str).to_owned();
    match e {
        Error::NonFiniteReading { channel: c, value } => {
            format!("value {c} ({}) is not finite ({value})", channel(*c))
        }
        Error::Saturated { channel: c, value, full_scale } => {
            format!("value {c} ({}) = {value} T is saturated (saturation_t {full_scale} T)", channel(*c))
        }
        Error::WrongReadingCount { expected, got } => {
            format!("has {got} values but its layout has {expected} (one per sensor axis)")
        }
        Error::WrongCurrentCount { expected, got } => {
            format!("has {got} coil currents but the stream has {expected} coils")
        }
        Error::NonFiniteCurrent { coil, value } => {
            format!(
                "coil current {coil} ({}) is not finite ({value})",
                coil_names.get(*coil).map_or("?", String::as_str)
            )
        }
        Error::InvalidCoil { coil, reason } => {
            format!("coil {}: {reason}", coil_names.get(*coil).map_or("?", String::as_str))
        }
        Error::InvalidSensor { sensor, reason } => {
            format!("sensor {}: {reason}", layout.sensor_names.get(*sensor).map_or("?", String::as_str))
        }
        other => other.to_string(),
    }
}

/// The metric label of a sample error.
pub fn reason(e: &Error) -> &'static str {
    match e {
        Error::NonFiniteReading { .. } | Error::NonFiniteCurrent { .. } => "non_finite",
        Error::Saturated { .. } => "saturated",
        Error::WrongReadingCount { .. } => "value_count",
        Error::WrongCurrentCount { .. } => "current_count",
        _ => "other",
    }
}

/// Whether differentiation is on for these options.
pub fn differentiate(options: Option<&SolverOptions>, defaults: &SolverSettings) -> bool {
    options.and_then(|o| o.differentiate).unwrap_or(defaults.differentiate)
}

/// Builds the solver configuration from the magnet, the options and the defaults.
pub fn localizer_config(
    magnet: Option<&MagnetSpec>,
    options: Option<&SolverOptions>,
    defaults: &SolverSettings,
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
    let (min, max) = match options.map(|o| (o.workspace_min_m, o.workspace_max_m)) {
        Some((Some(lo), Some(hi))) => (lo, hi),
        Some((None, None)) | None => (Vector3::from(defaults.workspace_min_m), Vector3::from(defaults.workspace_max_m)),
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
    if iterations == 0 || iterations > MAX_SOLVER_ITERATIONS {
        return Err(format!("options: max_iterations must be 1..={MAX_SOLVER_ITERATIONS}, got {iterations}"));
    }
    let params = match moment {
        MomentModel::Known(_) => 5,
        MomentModel::Free => 6,
    };
    config.patience = (iterations as usize).div_ceil(params + 1).max(1);
    Ok(config)
}

/// A validated starting point (position and axis are used).
pub fn initial_guess(guess: &InitialGuess, strength: f64) -> Result<MagnetPose, String> {
    let position = guess.position_m.ok_or("initial_guess.position_m is missing")?;
    let axis = guess.axis.ok_or("initial_guess.axis is missing")?;
    // A finite axis whose norm overflows (components near 1e200) would normalize to zero.
    let norm = axis.norm();
    if !(finite(&position) && finite(&axis) && norm >= 1e-9 && norm.is_finite()) {
        return Err("initial_guess: position and axis must be finite, the axis non-zero and its norm finite".into());
    }
    let strength = if guess.moment_am2.is_finite() && guess.moment_am2 > 0.0 { guess.moment_am2 } else { strength };
    Ok(MagnetPose { position, axis: Unit::new_normalize(axis), strength })
}

/// The fixed parts of a stream (or of one sample with its own layout): layout and setup.
#[derive(Debug, Clone)]
struct Setup {
    layout: Layout,
    setup: MagneticSetup,
}

fn build_setup(layout: &LayoutSpec, coils: &[Coil], coil_names: &[String], want_grid: bool) -> Result<Setup, String> {
    let layout = layout.validate(want_grid)?;
    if want_grid && layout.array.second_derivative(EdgeHandling::Shifted, true).is_err() {
        return Err(format!(
            "differentiation needs a regular planar grid of at least 3x3 identical sensors listed row by row \
             along their x axis; this layout of {} sensors is not one (turn differentiate off)",
            layout.array.sensors().len()
        ));
    }
    let setup = MagneticSetup::new(layout.array.clone(), layout.background.clone(), coils)
        .map_err(|e| describe(&e, &layout, coil_names))?;
    Ok(Setup { layout, setup })
}

/// A fit and how long it took.
#[derive(Debug, Clone)]
pub struct Fit {
    pub estimate: Estimate,
    /// Wall time of the fit, nanoseconds.
    pub latency_ns: u64,
}

fn nanos_since(started: Instant) -> u64 {
    u64::try_from(started.elapsed().as_nanos()).unwrap_or(u64::MAX)
}

/// One tracking stream's state.
#[derive(Debug, Clone)]
pub struct TrackSession {
    coils: Vec<Coil>,
    coil_names: Vec<String>,
    differentiate: bool,
    stream: Setup,
    /// The last sample's own layout and its setup, reused while the samples repeat that layout
    /// (a setup is rebuilt only when a sample's layout changes).
    own: Option<(LayoutSpec, Setup)>,
    tracker: Tracker,
    /// Sequence and timestamp of the last fitted sample (a rejected sample never moves it).
    last: Option<(u64, u64)>,
}

impl TrackSession {
    /// Validates a start; the error ([`Error::InvalidSetup`]) is a sentence naming the field.
    pub fn from_start(start: &TrackStart, defaults: &SolverSettings) -> Result<Self, Error> {
        let layout = start.layout.as_ref().ok_or_else(|| Error::InvalidSetup("it has no sensor layout".into()))?;
        let differentiate = differentiate(start.options.as_ref(), defaults);
        let (coils, coil_names) = validate_coils(start.coils.as_deref()).map_err(Error::InvalidSetup)?;
        let stream = build_setup(layout, &coils, &coil_names, differentiate).map_err(Error::InvalidSetup)?;
        let config =
            localizer_config(start.magnet.as_ref(), start.options.as_ref(), defaults).map_err(Error::InvalidSetup)?;
        let localizer = Localizer::new(config).map_err(|e| Error::InvalidSetup(e.to_string()))?;
        let self_calibrate = start.options.as_ref().and_then(|o| o.self_calibrate).unwrap_or(defaults.self_calibrate);
        let tracker = if self_calibrate {
            Tracker::with_self_calibration(localizer, SelfCalConfig::default(), &stream.setup)
                .map_err(|e| Error::InvalidSetup(e.to_string()))?
        } else {
            Tracker::new(localizer)
        };
        Ok(Self { coils, coil_names, differentiate, stream, own: None, tracker, last: None })
    }

    /// A stream started from `start` and restored from `state`, a [`TrackSession::checkpoint`]
    /// of a stream with the same start: it goes on bit for bit as that stream would have. The
    /// error is the start's ([`Error::InvalidSetup`]) or the state's
    /// ([`Error::InvalidResumeState`]: damaged, another version, another layout or options).
    pub fn resume(start: &TrackStart, defaults: &SolverSettings, state: &[u8]) -> Result<Self, Error> {
        let mut session = Self::from_start(start, defaults)?;
        let decoded = checkpoint::decode(state)?;
        let channels = session.stream.setup.array().channel_count();
        if decoded.channels != channels {
            return Err(StateError::Channels { state: decoded.channels, start: channels }.into());
        }
        let calibrating = session.tracker.self_calibration().is_some();
        if decoded.selfcal.is_some() != calibrating {
            return Err(StateError::SelfCalibration { state: decoded.selfcal.is_some(), start: calibrating }.into());
        }
        let fingerprint = session.fingerprint();
        if decoded.fingerprint != fingerprint || decoded.coils != session.stream.setup.coil_count() {
            return Err(StateError::Fingerprint { state: decoded.fingerprint, start: fingerprint }.into());
        }
        session.tracker.restore(decoded.prior, decoded.samples, decoded.selfcal.as_ref());
        session.last = decoded.last;
        Ok(session)
    }

    /// Sequence and timestamp (ns) of the last fitted sample, if any.
    pub fn last_sample(&self) -> Option<(u64, u64)> {
        self.last
    }

    /// The stream's state as an opaque, versioned blob ([`crate::checkpoint`], a little over a
    /// kilobyte): [`TrackSession::resume`] continues from it exactly. Cheap (no fit).
    pub fn checkpoint(&self) -> Vec<u8> {
        let selfcal = self.tracker.self_calibration().map(SelfCalibration::state);
        checkpoint::encode(&TrackState {
            fingerprint: self.fingerprint(),
            channels: self.stream.setup.array().channel_count(),
            coils: self.stream.setup.coil_count(),
            last: self.last,
            samples: self.tracker.samples(),
            prior: self.tracker.last().copied(),
            selfcal,
        })
    }

    /// What a checkpoint must have been taken with: the stream's channels (geometry, gains,
    /// offsets, full scales), background, coil fields, and the solver's and self-calibration's
    /// settings.
    fn fingerprint(&self) -> u64 {
        let mut h = Fnv::default();
        let setup = &self.stream.setup;
        h.u64(setup.array().channel_count() as u64);
        for ch in setup.array().channels() {
            for v in ch.position.iter().chain(ch.direction.iter()) {
                h.f64(*v);
            }
            h.f64(ch.gain);
            h.f64(ch.offset);
            h.f64(ch.full_scale.unwrap_or(-1.0));
        }
        for v in setup.background() {
            h.f64(*v);
        }
        h.u64(setup.coil_count() as u64);
        for k in 0..setup.coil_count() {
            for v in setup.coil_field(k).unwrap_or(&[]) {
                h.f64(*v);
            }
        }
        // The settings' Debug text: every field, floats in their shortest exact form.
        h.bytes(format!("{:?}", self.tracker.localizer().config()).as_bytes());
        h.bytes(format!("{:?}", self.tracker.self_calibration().map(SelfCalibration::config)).as_bytes());
        h.u64(u64::from(self.differentiate));
        h.finish()
    }

    /// Answers one sample: a fit (whatever its status), or a rejection. Never fails otherwise.
    /// A rejected sample changes no state: neither the order reference (sequence, timestamp)
    /// nor the tracker's prior.
    pub fn process(&mut self, sample: &HallSample<'_>) -> Result<Fit, SampleRejection> {
        let (seq, ts) = (sample.sequence, sample.timestamp_ns);
        if let Some((last_seq, last_ts)) = self.last {
            if seq <= last_seq {
                return Err(SampleRejection::precondition(
                    "sequence",
                    format!("sequence number does not increase (previous sample was {last_seq})"),
                ));
            }
            if ts < last_ts {
                return Err(SampleRejection::precondition(
                    "timestamp",
                    format!("timestamp {ts} ns goes backwards (previous sample {last_seq} was at {last_ts} ns)"),
                ));
            }
        }
        // The order reference and the tracker's prior move only with a fitted sample (below):
        // a sample rejected for its content (a corrupt sequence number with it) changes nothing.
        let (setup, calibrate) = match &sample.layout {
            None => (&self.stream, true),
            Some(layout) => match &self.own {
                Some((spec, setup)) if spec == layout => (setup, false),
                _ => {
                    let built = build_setup(layout, &self.coils, &self.coil_names, self.differentiate)
                        .map_err(|e| SampleRejection::invalid("layout", format!("its layout is invalid: {e}")))?;
                    (&self.own.insert((layout.clone(), built)).1, false)
                }
            },
        };
        let started = Instant::now();
        let raw = Sample::with_currents(sample.values_t, sample.coil_currents_a);
        // The self-calibration is the stream layout's: a sample with a layout of its own is
        // fitted without it (and teaches it nothing).
        let result = if calibrate {
            self.tracker.update_at(&setup.setup, &raw, ts as f64 * 1e-9)
        } else {
            self.tracker.update_uncalibrated(&setup.setup, &raw)
        };
        let latency_ns = nanos_since(started);
        let estimate =
            result.map_err(|e| SampleRejection::invalid(reason(&e), describe(&e, &setup.layout, &self.coil_names)))?;
        self.last = Some((seq, ts));
        Ok(Fit { estimate, latency_ns })
    }
}

/// A one-off localization: global initialization, or a fit from `initial_guess`. The error
/// ([`Error::InvalidSetup`]) is a sentence naming the field, or the sample and its problem.
pub fn locate(request: &LocateRequest<'_>, defaults: &SolverSettings) -> Result<Fit, Error> {
    let invalid = Error::InvalidSetup;
    let sample = &request.sample;
    let layout = sample
        .layout
        .as_ref()
        .or(request.layout.as_ref())
        .ok_or_else(|| invalid("it has no sensor layout (in the request or its sample)".into()))?;
    let differentiate = differentiate(request.options.as_ref(), defaults);
    let (coils, coil_names) = validate_coils(request.coils.as_deref()).map_err(invalid)?;
    let setup = build_setup(layout, &coils, &coil_names, differentiate).map_err(invalid)?;
    let config = localizer_config(request.magnet.as_ref(), request.options.as_ref(), defaults).map_err(invalid)?;
    let strength = match config.moment {
        MomentModel::Known(s) => s,
        MomentModel::Free => f64::NAN,
    };
    let localizer = Localizer::new(config).map_err(|e| invalid(e.to_string()))?;
    let prior = request.initial_guess.as_ref().map(|g| initial_guess(g, strength)).transpose().map_err(invalid)?;
    let readings = Sample::with_currents(sample.values_t, sample.coil_currents_a);
    let started = Instant::now();
    let result = match prior {
        Some(prior) => localizer.track(&setup.setup, &readings, &prior),
        None => localizer.locate(&setup.setup, &readings),
    };
    let latency_ns = nanos_since(started);
    let estimate = result
        .map_err(|e| invalid(format!("sample {}: {}", sample.sequence, describe(&e, &setup.layout, &coil_names))))?;
    Ok(Fit { estimate, latency_ns })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    /// `n` mono-axial sensors on a line 1 cm apart, measuring z.
    fn line(n: usize) -> LayoutSpec {
        let sensors = (0..n)
            .map(|i| SensorSpec {
                id: format!("s{i}"),
                position_m: Some(Vector3::new(0.01 * i as f64, 0.0, 0.0)),
                axes: vec![MeasuredAxis::Z],
                ..Default::default()
            })
            .collect();
        LayoutSpec { name: "line".into(), sensors, ..Default::default() }
    }

    fn coil(i: usize) -> CoilSpec {
        CoilSpec {
            id: format!("c{i}"),
            position_m: Some(Vector3::new(0.0, 0.1 + 0.01 * i as f64, 0.0)),
            axis: Some(Vector3::z()),
            moment_per_ampere: 1.0,
            field_per_ampere_t: Vec::new(),
        }
    }

    #[test]
    fn counts_and_lengths_are_bounded() {
        assert!(line(MAX_SENSORS).validate(false).is_ok());
        let e = line(100_000).validate(false).unwrap_err();
        assert_eq!(e, "layout.sensors lists 100000 sensors; the limit is 1024");
        let mut l = line(4);
        l.sensors[2].id = "x".repeat(1000);
        assert_eq!(l.validate(false).unwrap_err(), "layout.sensors[2].id is 1000 bytes long; the limit is 128");
        let mut l = line(4);
        l.name = "n".repeat(129);
        assert_eq!(l.validate(false).unwrap_err(), "layout.name is 129 bytes long; the limit is 128");
        let mut l = line(4);
        l.sensors[1].axes = vec![MeasuredAxis::Z; 4];
        assert_eq!(l.validate(false).unwrap_err(), "layout.sensors[1].axes lists 4 axes; the limit is 3");

        let coils: Vec<CoilSpec> = (0..MAX_COILS + 1).map(coil).collect();
        assert_eq!(validate_coils(Some(&coils)).unwrap_err(), "coils lists 65 coils; the limit is 64");
        assert!(validate_coils(Some(&coils[..MAX_COILS])).is_ok());
        let mut c = vec![coil(0)];
        c[0].id = "c".repeat(200);
        assert_eq!(validate_coils(Some(&c)).unwrap_err(), "coils[0].id is 200 bytes long; the limit is 128");
        c[0] = CoilSpec { field_per_ampere_t: vec![0.0; MAX_CHANNELS + 1], ..coil(0) };
        assert_eq!(
            validate_coils(Some(&c)).unwrap_err(),
            "coils[0].field_per_ampere_t lists 3073 values; the limit is 3072"
        );

        // A start is refused, a sample's own layout rejected in-band.
        let start = TrackStart { layout: Some(line(MAX_SENSORS + 1)), ..Default::default() };
        let e = TrackSession::from_start(&start, &SolverSettings::default()).unwrap_err();
        assert!(e.to_string().contains("layout.sensors lists 1025 sensors; the limit is 1024"), "{e}");
        let start = TrackStart { layout: Some(line(8)), ..Default::default() };
        let mut session = TrackSession::from_start(&start, &SolverSettings::default()).unwrap();
        let values = vec![0.0; 8];
        let sample = HallSample {
            sequence: 1,
            timestamp_ns: 1,
            values_t: &values,
            coil_currents_a: &[],
            layout: Some(line(5000)),
        };
        let e = session.process(&sample).unwrap_err();
        assert_eq!((e.kind, e.reason), (RejectKind::InvalidArgument, "layout"));
        assert!(e.message(1).ends_with("layout.sensors lists 5000 sensors; the limit is 1024"), "{}", e.message(1));
    }

    /// An 8 x 8 grid of z sensors (the default array's positions) and four actuation coils.
    fn grid_start(self_calibrate: bool) -> TrackStart {
        let sensors = SensorArray::default_hall_8x8()
            .channels()
            .iter()
            .enumerate()
            .map(|(i, ch)| SensorSpec {
                id: format!("s{i}"),
                position_m: Some(ch.position),
                axes: vec![MeasuredAxis::Z],
                ..Default::default()
            })
            .collect();
        let coils = [(0.15, 0.0), (-0.15, 0.0), (0.0, 0.15), (0.0, -0.15)]
            .iter()
            .enumerate()
            .map(|(i, &(x, y))| CoilSpec {
                id: format!("c{i}"),
                position_m: Some(Vector3::new(x, y, 0.05)),
                axis: Some(Vector3::new(-x, -y, 0.0)),
                moment_per_ampere: 2.0,
                field_per_ampere_t: Vec::new(),
            })
            .collect();
        TrackStart {
            layout: Some(LayoutSpec { name: "grid".into(), sensors, ..Default::default() }),
            coils: Some(coils),
            magnet: Some(MagnetSpec { moment_am2: 0.25, fit_moment: false }),
            options: Some(SolverOptions { self_calibrate: Some(self_calibrate), ..Default::default() }),
        }
    }

    /// Sample `j` (100 Hz) of a moving magnet, coils driven with tables 2 % off, 2 uT noise.
    fn grid_sample(session: &TrackSession, rng: &mut crate::sim::SimRng, j: u64) -> (Vec<f64>, Vec<f64>) {
        let t = j as f64 * 0.01;
        let truth = MagnetPose {
            position: Vector3::new(0.02 * (0.3 * t).sin(), 0.015 * (0.21 * t).cos(), 0.06),
            axis: Unit::new_normalize(Vector3::new((0.25 * t).sin(), 0.3, 1.0)),
            strength: 0.25,
        };
        let setup = &session.stream.setup;
        let currents: Vec<f64> = [0.37, 0.61, 0.83, 1.07].iter().map(|f| (f * t).sin()).collect();
        let field = crate::sim::magnet_channel_field(setup.array(), &truth);
        let readings = (0..field.len())
            .map(|c| {
                let coils: f64 = (0..4).map(|k| 1.02 * setup.coil_field(k).unwrap()[c] * currents[k]).sum();
                field[c] + coils + 2e-6 * rng.normal()
            })
            .collect();
        (readings, currents)
    }

    fn feed(session: &mut TrackSession, rng: &mut crate::sim::SimRng, range: std::ops::Range<u64>) -> Vec<Estimate> {
        range
            .map(|j| {
                let (values, currents) = grid_sample(session, rng, j);
                let sample = HallSample {
                    sequence: j + 1,
                    timestamp_ns: j * 10_000_000,
                    values_t: &values,
                    coil_currents_a: &currents,
                    layout: None,
                };
                session.process(&sample).unwrap().estimate
            })
            .collect()
    }

    #[test]
    fn a_resumed_stream_continues_bit_for_bit() {
        for calibrate in [true, false] {
            let start = grid_start(calibrate);
            let defaults = SolverSettings::default();
            let mut original = TrackSession::from_start(&start, &defaults).unwrap();
            let mut rng = crate::sim::SimRng::new(3);
            feed(&mut original, &mut rng, 0..150);
            let state = original.checkpoint();
            assert_eq!(state.len(), checkpoint::STATE_LEN);
            let mut resumed = TrackSession::resume(&start, &defaults, &state).unwrap();
            assert_eq!(resumed.checkpoint(), state, "the restored state is the state");
            let (mut a, mut b, mut c) = (rng.clone(), rng.clone(), rng);
            let expected = feed(&mut original, &mut a, 150..300);
            let got = feed(&mut resumed, &mut b, 150..300);
            assert_eq!(got, expected, "self-calibration {calibrate}");
            assert_eq!(resumed.checkpoint(), original.checkpoint());
            // A fresh stream given the same samples differs, so the test can tell.
            let mut fresh = TrackSession::from_start(&start, &defaults).unwrap();
            let fresh_fits = feed(&mut fresh, &mut c, 150..300);
            assert_ne!(fresh_fits, expected);
            // The order reference came along: an old sample is still refused.
            let values = vec![0.0; 64];
            let old = HallSample {
                sequence: 10,
                timestamp_ns: 0,
                values_t: &values,
                coil_currents_a: &[0.0; 4],
                layout: None,
            };
            assert_eq!(resumed.process(&old).unwrap_err().reason, "sequence");
        }
    }

    #[test]
    fn a_damaged_or_foreign_state_is_refused_never_a_panic() {
        let start = grid_start(true);
        let defaults = SolverSettings::default();
        let mut session = TrackSession::from_start(&start, &defaults).unwrap();
        feed(&mut session, &mut crate::sim::SimRng::new(5), 0..60);
        let state = session.checkpoint();
        let refused = |bytes: &[u8], start: &TrackStart| match TrackSession::resume(start, &defaults, bytes) {
            Err(Error::InvalidResumeState(e)) => e,
            other => panic!("not refused: {other:?}"),
        };
        for i in 0..state.len() {
            let mut b = state.clone();
            b[i] ^= 0x10;
            let e = refused(&b, &start);
            assert!(
                matches!(e, StateError::NotAState | StateError::Version(_) | StateError::Checksum),
                "byte {i}: {e:?}"
            );
            refused(&state[..i], &start);
        }
        assert!(matches!(refused(&vec![0u8; 100_000], &start), StateError::TooLarge { len: 100_000 }));
        let mut padded = state.clone();
        padded.push(0);
        assert!(matches!(refused(&padded, &start), StateError::Length { .. }));
        // A NaN with a valid checksum.
        let mut nan = state.clone();
        nan[116..124].copy_from_slice(&f64::NAN.to_le_bytes());
        let body = nan.len() - 8;
        let mut sum = Fnv::default();
        sum.bytes(&nan[..body]);
        nan[body..].copy_from_slice(&sum.finish().to_le_bytes());
        assert!(matches!(refused(&nan, &start), StateError::NonFinite(_)), "{:?}", refused(&nan, &start));
        // Another stream's state.
        let mut smaller = grid_start(true);
        if let Some(l) = smaller.layout.as_mut() {
            l.sensors.truncate(32);
        }
        let e = refused(&state, &smaller);
        assert_eq!(e, StateError::Channels { state: 64, start: 32 });
        assert!(e.to_string().contains("64 channels and this start's layout has 32"), "{e}");
        assert_eq!(refused(&state, &grid_start(false)), StateError::SelfCalibration { state: true, start: false });
        let mut moved = grid_start(true);
        if let Some(c) = moved.coils.as_mut() {
            c[0].moment_per_ampere = 2.5;
        }
        assert!(matches!(refused(&state, &moved), StateError::Fingerprint { .. }));
        // The message says what to do.
        let e = TrackSession::resume(&start, &defaults, b"junk").unwrap_err();
        assert_eq!(
            e.to_string(),
            "resume_state cannot be restored: it is not a checkpoint of this localizer (no CMTS magic)"
        );
    }
}
