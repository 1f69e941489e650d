//! Sensor layouts: where each sensor is, how it is turned, which field components it measures and
//! how its raw readings map to tesla.
//!
//! A layout is flattened into **channels**, one per measured component, in sensor order (a
//! mono-axial Hall sensor gives one channel, a three-axis magnetometer three, in x, y, z order of
//! its own frame). A sample carries one raw reading per channel, in that order.
//!
//! Calibration model of channel `c` with unit measuring direction `n_c` (world frame):
//! `raw_c = gain_c * (n_c . B_world(p_c)) + offset_c`, so the field estimate is
//! `(raw_c - offset_c) / gain_c` (tesla). A gain of `1e6` therefore reads microtesla.

use nalgebra::{Unit, UnitQuaternion, Vector3};

pub use crate::diff::GridInfo;
use crate::diff::{EdgeHandling, SecondDerivative};
use crate::error::{Error, Result};

/// Which field components a sensor measures, in its own frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SensorAxes {
    /// One component along this direction (sensor frame; normalized on validation). A
    /// mono-axial Hall sensor is `Single(Vector3::z())`.
    Single(Vector3<f64>),
    /// Three components along the sensor frame's x, y and z axes.
    Triaxial,
}

impl SensorAxes {
    /// Number of channels this sensor contributes.
    pub fn count(&self) -> usize {
        match self {
            SensorAxes::Single(_) => 1,
            SensorAxes::Triaxial => 3,
        }
    }
}

/// One sensor.
#[derive(Debug, Clone, PartialEq)]
pub struct Sensor {
    /// Position of the sensing element (m, world frame).
    pub position: Vector3<f64>,
    /// Rotation taking sensor-frame vectors to the world frame.
    pub orientation: UnitQuaternion<f64>,
    /// Measured components.
    pub axes: SensorAxes,
    /// Per-channel gain (raw units per tesla); only the first `axes.count()` entries are used.
    pub gain: [f64; 3],
    /// Per-channel offset (raw units); only the first `axes.count()` entries are used.
    pub offset: [f64; 3],
    /// Raw magnitude at or above which a reading is saturated (`None`: never).
    pub full_scale: Option<f64>,
}

impl Sensor {
    /// A mono-axial sensor measuring `axis` (sensor frame), reading tesla (gain 1, offset 0).
    pub fn single_axis(position: Vector3<f64>, orientation: UnitQuaternion<f64>, axis: Vector3<f64>) -> Self {
        Self {
            position,
            orientation,
            axes: SensorAxes::Single(axis),
            gain: [1.0; 3],
            offset: [0.0; 3],
            full_scale: None,
        }
    }

    /// A three-axis magnetometer reading tesla (gain 1, offset 0).
    pub fn triaxial(position: Vector3<f64>, orientation: UnitQuaternion<f64>) -> Self {
        Self { position, orientation, axes: SensorAxes::Triaxial, gain: [1.0; 3], offset: [0.0; 3], full_scale: None }
    }

    /// Sets per-channel gains (raw units per tesla).
    #[must_use]
    pub fn with_gain(mut self, gain: [f64; 3]) -> Self {
        self.gain = gain;
        self
    }

    /// Sets per-channel offsets (raw units).
    #[must_use]
    pub fn with_offset(mut self, offset: [f64; 3]) -> Self {
        self.offset = offset;
        self
    }

    /// Sets the saturation threshold (raw units).
    #[must_use]
    pub fn with_full_scale(mut self, full_scale: f64) -> Self {
        self.full_scale = Some(full_scale);
        self
    }
}

/// One measured component, flattened from the layout.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Channel {
    /// Index of the sensor this channel belongs to.
    pub sensor: usize,
    /// Sensing position (m, world).
    pub position: Vector3<f64>,
    /// Measuring direction (world).
    pub direction: Unit<Vector3<f64>>,
    /// Raw units per tesla.
    pub gain: f64,
    /// Raw units.
    pub offset: f64,
    /// Saturation threshold (raw units).
    pub full_scale: Option<f64>,
}

/// A regular planar grid of identical, identically oriented sensors.
///
/// Node `(i, j)` (`i < nx` along the grid's x, `j < ny` along its y) is sensor `j * nx + i`, at
/// `centre + frame * ((i - (nx-1)/2) pitch_x, (j - (ny-1)/2) pitch_y, 0)`. The grid's normal is
/// `frame * z`.
#[derive(Debug, Clone, PartialEq)]
pub struct GridSpec {
    /// Nodes along x (>= 3 for differentiation).
    pub nx: usize,
    /// Nodes along y (>= 3 for differentiation).
    pub ny: usize,
    /// Spacing along x (m).
    pub pitch_x: f64,
    /// Spacing along y (m).
    pub pitch_y: f64,
    /// Centre of the grid (m, world).
    pub centre: Vector3<f64>,
    /// Rotation from the grid frame to the world; every sensor's orientation.
    pub frame: UnitQuaternion<f64>,
    /// Sensor template: axes, gain, offset and full scale are copied to every node.
    pub axes: SensorAxes,
    /// Gain copied to every node.
    pub gain: [f64; 3],
    /// Offset copied to every node.
    pub offset: [f64; 3],
    /// Full scale copied to every node.
    pub full_scale: Option<f64>,
}

impl GridSpec {
    /// Pitch of [`GridSpec::default_hall_8x8`] (m).
    pub const DEFAULT_PITCH: f64 = 0.02;

    /// The default array: 8 x 8 mono-axial Hall sensors measuring the normal (world z)
    /// component, 20 mm pitch (140 mm x 140 mm), centred on the world origin in the plane z = 0,
    /// reading tesla, full scale 10 mT. The magnet is expected above it (z > 0); see
    /// [`crate::Workspace::default_above_grid`].
    pub fn default_hall_8x8() -> Self {
        Self {
            nx: 8,
            ny: 8,
            pitch_x: Self::DEFAULT_PITCH,
            pitch_y: Self::DEFAULT_PITCH,
            centre: Vector3::zeros(),
            frame: UnitQuaternion::identity(),
            axes: SensorAxes::Single(Vector3::z()),
            gain: [1.0; 3],
            offset: [0.0; 3],
            full_scale: Some(0.01),
        }
    }
}

/// A validated sensor layout.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorArray {
    sensors: Vec<Sensor>,
    channels: Vec<Channel>,
    grid: Option<GridInfo>,
    /// Differentiation operators `[InteriorOnly, Shifted]`, then their whitened versions,
    /// built once with the grid.
    operators: Option<Box<[SecondDerivative; 4]>>,
}

fn finite3(v: &Vector3<f64>) -> bool {
    v.iter().all(|x| x.is_finite())
}

impl SensorArray {
    /// Validates `sensors` and flattens them into channels.
    ///
    /// Rejects: an empty list; non-finite positions or orientations; zero or non-finite axes;
    /// zero or non-finite gains; non-finite offsets; non-positive full scales.
    pub fn new(sensors: Vec<Sensor>) -> Result<Self> {
        if sensors.is_empty() {
            return Err(Error::EmptyLayout);
        }
        let mut channels = Vec::with_capacity(sensors.len() * 3);
        for (index, sensor) in sensors.iter().enumerate() {
            let invalid = |reason: &str| Error::InvalidSensor { sensor: index, reason: reason.to_owned() };
            if !finite3(&sensor.position) {
                return Err(invalid("position is not finite"));
            }
            let q = sensor.orientation.quaternion();
            if !q.coords.iter().all(|x| x.is_finite()) || (q.norm() - 1.0).abs() > 1e-6 {
                return Err(invalid("orientation is not a finite unit quaternion"));
            }
            let local_axes: Vec<Vector3<f64>> = match sensor.axes {
                SensorAxes::Single(axis) => {
                    let norm = axis.norm();
                    if !finite3(&axis) || norm < 1e-12 {
                        return Err(invalid("measuring axis is zero or not finite"));
                    }
                    vec![axis / norm]
                }
                SensorAxes::Triaxial => vec![Vector3::x(), Vector3::y(), Vector3::z()],
            };
            if let Some(fs) = sensor.full_scale
                && !(fs.is_finite() && fs > 0.0)
            {
                return Err(invalid("full scale must be finite and positive"));
            }
            for (k, axis) in local_axes.iter().enumerate() {
                let gain = sensor.gain[k];
                let offset = sensor.offset[k];
                if !gain.is_finite() || gain.abs() < f64::MIN_POSITIVE {
                    return Err(invalid("gain must be finite and non-zero"));
                }
                if !offset.is_finite() {
                    return Err(invalid("offset is not finite"));
                }
                channels.push(Channel {
                    sensor: index,
                    position: sensor.position,
                    direction: Unit::new_normalize(sensor.orientation * axis),
                    gain,
                    offset,
                    full_scale: sensor.full_scale,
                });
            }
        }
        Ok(Self { sensors, channels, grid: None, operators: None })
    }

    /// Builds a planar grid (see [`GridSpec`]); second-order differentiation needs this.
    pub fn planar_grid(spec: &GridSpec) -> Result<Self> {
        if spec.nx < 1 || spec.ny < 1 {
            return Err(Error::InvalidGrid("the grid needs at least one node".into()));
        }
        let valid_pitch = |h: f64| h.is_finite() && h > 0.0;
        if !valid_pitch(spec.pitch_x) || !valid_pitch(spec.pitch_y) {
            return Err(Error::InvalidGrid("pitches must be finite and positive".into()));
        }
        if !finite3(&spec.centre) {
            return Err(Error::InvalidGrid("centre is not finite".into()));
        }
        let mut sensors = Vec::with_capacity(spec.nx * spec.ny);
        let cx = (spec.nx as f64 - 1.0) / 2.0;
        let cy = (spec.ny as f64 - 1.0) / 2.0;
        for j in 0..spec.ny {
            for i in 0..spec.nx {
                let local = Vector3::new((i as f64 - cx) * spec.pitch_x, (j as f64 - cy) * spec.pitch_y, 0.0);
                sensors.push(Sensor {
                    position: spec.centre + spec.frame * local,
                    orientation: spec.frame,
                    axes: spec.axes,
                    gain: spec.gain,
                    offset: spec.offset,
                    full_scale: spec.full_scale,
                });
            }
        }
        let mut array = Self::new(sensors)?;
        let grid = GridInfo {
            nx: spec.nx,
            ny: spec.ny,
            pitch_x: spec.pitch_x,
            pitch_y: spec.pitch_y,
            channels_per_node: spec.axes.count(),
        };
        // Grids too small to differentiate are still valid layouts for raw fitting.
        if let (Ok(interior), Ok(shifted)) = (
            SecondDerivative::new(&grid, EdgeHandling::InteriorOnly),
            SecondDerivative::new(&grid, EdgeHandling::Shifted),
        ) && let (Some(interior_w), Some(shifted_w)) = (interior.whitened(), shifted.whitened())
        {
            array.operators = Some(Box::new([interior, shifted, interior_w, shifted_w]));
        }
        array.grid = Some(grid);
        Ok(array)
    }

    /// The default 8 x 8 Hall array of [`GridSpec::default_hall_8x8`].
    pub fn default_hall_8x8() -> Self {
        // The default spec is valid by construction; fall back to an explicit error-free path.
        match Self::planar_grid(&GridSpec::default_hall_8x8()) {
            Ok(array) => array,
            Err(_) => unreachable!("the default grid specification is valid"),
        }
    }

    /// The sensors, as given.
    pub fn sensors(&self) -> &[Sensor] {
        &self.sensors
    }

    /// The flattened channels (one per reading).
    pub fn channels(&self) -> &[Channel] {
        &self.channels
    }

    /// Number of readings a sample must carry.
    pub fn channel_count(&self) -> usize {
        self.channels.len()
    }

    /// Grid metadata, if the array was built as a planar grid.
    pub fn grid(&self) -> Option<&GridInfo> {
        self.grid.as_ref()
    }

    /// The second-order differentiation operator of this grid (see [`crate::diff`]), plain or
    /// whitened ([`SecondDerivative::whitened`]).
    ///
    /// Errors with [`Error::NotAGrid`] unless the array is a planar grid of at least 3 x 3.
    pub fn second_derivative(&self, edges: EdgeHandling, whitened: bool) -> Result<&SecondDerivative> {
        let ops = self.operators.as_ref().ok_or(Error::NotAGrid)?;
        let index = match edges {
            EdgeHandling::InteriorOnly => 0,
            EdgeHandling::Shifted => 1,
        } + if whitened { 2 } else { 0 };
        Ok(&ops[index])
    }

    /// Smallest axis-aligned box holding every sensor (m).
    pub fn bounding_box(&self) -> (Vector3<f64>, Vector3<f64>) {
        let mut lo = Vector3::repeat(f64::INFINITY);
        let mut hi = Vector3::repeat(f64::NEG_INFINITY);
        for s in &self.sensors {
            lo = lo.inf(&s.position);
            hi = hi.sup(&s.position);
        }
        (lo, hi)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn default_grid_has_64_normal_channels() {
        let a = SensorArray::default_hall_8x8();
        assert_eq!(a.channel_count(), 64);
        assert!(a.channels().iter().all(|c| (c.direction.into_inner() - Vector3::z()).norm() < 1e-12));
        let (lo, hi) = a.bounding_box();
        assert!((lo.x + 0.07).abs() < 1e-12 && (hi.y - 0.07).abs() < 1e-12);
        assert_eq!(a.sensors()[9].position, Vector3::new(-0.05, -0.05, 0.0));
    }

    #[test]
    fn invalid_sensors_are_rejected() {
        let q = UnitQuaternion::identity();
        assert_eq!(SensorArray::new(vec![]), Err(Error::EmptyLayout));
        let bad = Sensor::triaxial(Vector3::new(f64::NAN, 0.0, 0.0), q);
        assert!(matches!(SensorArray::new(vec![bad]), Err(Error::InvalidSensor { sensor: 0, .. })));
        let bad = Sensor::single_axis(Vector3::zeros(), q, Vector3::zeros());
        assert!(SensorArray::new(vec![bad]).is_err());
        let bad = Sensor::triaxial(Vector3::zeros(), q).with_gain([1.0, 0.0, 1.0]);
        assert!(SensorArray::new(vec![bad]).is_err());
        let bad = Sensor::triaxial(Vector3::zeros(), q).with_full_scale(-1.0);
        assert!(SensorArray::new(vec![bad]).is_err());
        let q_nan = UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(f64::NAN, 0.0, 0.0, 0.0));
        assert!(SensorArray::new(vec![Sensor::triaxial(Vector3::zeros(), q_nan)]).is_err());
        let mut spec = GridSpec::default_hall_8x8();
        spec.pitch_x = 0.0;
        assert!(matches!(SensorArray::planar_grid(&spec), Err(Error::InvalidGrid(_))));
    }
}
