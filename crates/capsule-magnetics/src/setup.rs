//! A measurement setup: a sensor array, the background field and the actuator coils, and the
//! preprocessing that turns a raw sample into the magnet's field alone.
//!
//! For channel `c` (see [`crate::layout`]):
//!
//! ```text
//! magnet_c = (raw_c - offset_c) / gain_c - background_c - sum_k current_k * coil_k,c
//! ```
//!
//! where `coil_k,c` is coil `k`'s field per ampere along channel `c` (T/A), from its dipole
//! approximation or its calibration table.

use nalgebra::Vector3;

use crate::dipole::dipole_field;
use crate::error::{Error, Result};
use crate::layout::SensorArray;

/// The field present without the magnet and with the coils off.
#[derive(Debug, Clone, PartialEq, Default)]
pub enum Background {
    /// None (or already removed from the readings).
    #[default]
    None,
    /// A uniform field (T, world frame), e.g. the geomagnetic field.
    Uniform(Vector3<f64>),
    /// One value per channel (T, along the channel's direction, after gain and offset), e.g.
    /// recorded with the magnet away.
    PerChannel(Vec<f64>),
}

/// How a coil's field per ampere is known.
#[derive(Debug, Clone, PartialEq)]
pub enum CoilField {
    /// Point-dipole approximation: moment `moment_per_ampere * axis` per ampere (A*m^2/A).
    Dipole {
        /// Dipole moment per ampere of current (A*m^2/A).
        moment_per_ampere: f64,
    },
    /// Calibration table: field per ampere along each channel (T/A), in channel order.
    Table(Vec<f64>),
}

/// An actuator electromagnet whose field is subtracted given each sample's current.
#[derive(Debug, Clone, PartialEq)]
pub struct Coil {
    /// Centre (m, world).
    pub position: Vector3<f64>,
    /// Axis (world; normalized on validation). Positive current makes a moment along it.
    pub axis: Vector3<f64>,
    /// Field per ampere.
    pub field: CoilField,
}

impl Coil {
    /// A coil modelled as a point dipole.
    pub fn dipole(position: Vector3<f64>, axis: Vector3<f64>, moment_per_ampere: f64) -> Self {
        Self { position, axis, field: CoilField::Dipole { moment_per_ampere } }
    }
}

/// One raw sample: a reading per channel, a current per coil.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample<'a> {
    /// Raw readings, one per channel of the layout, in channel order.
    pub readings: &'a [f64],
    /// Coil currents (A), one per coil of the setup, in coil order.
    pub currents: &'a [f64],
}

impl<'a> Sample<'a> {
    /// A sample with no coil currents.
    pub fn new(readings: &'a [f64]) -> Self {
        Self { readings, currents: &[] }
    }

    /// A sample with coil currents.
    pub fn with_currents(readings: &'a [f64], currents: &'a [f64]) -> Self {
        Self { readings, currents }
    }
}

/// A validated array + background + coils.
#[derive(Debug, Clone, PartialEq)]
pub struct MagneticSetup {
    array: SensorArray,
    background: Vec<f64>,
    /// `coil_fields[k][c]`: coil `k`'s field per ampere along channel `c` (T/A).
    coil_fields: Vec<Vec<f64>>,
}

impl MagneticSetup {
    /// Validates and precomputes the background and each coil's field per ampere per channel.
    pub fn new(array: SensorArray, background: Background, coils: &[Coil]) -> Result<Self> {
        let n = array.channel_count();
        let background = match background {
            Background::None => vec![0.0; n],
            Background::Uniform(b) => {
                if !b.iter().all(|x| x.is_finite()) {
                    return Err(Error::InvalidBackground("uniform field is not finite".into()));
                }
                array.channels().iter().map(|c| c.direction.dot(&b)).collect()
            }
            Background::PerChannel(values) => {
                if values.len() != n {
                    return Err(Error::InvalidBackground(format!("{} values for {} channels", values.len(), n)));
                }
                if let Some(i) = values.iter().position(|x| !x.is_finite()) {
                    return Err(Error::InvalidBackground(format!("value {i} is not finite")));
                }
                values
            }
        };
        let mut coil_fields = Vec::with_capacity(coils.len());
        for (k, coil) in coils.iter().enumerate() {
            let invalid = |reason: String| Error::InvalidCoil { coil: k, reason };
            if !coil.position.iter().all(|x| x.is_finite()) {
                return Err(invalid("position is not finite".into()));
            }
            let norm = coil.axis.norm();
            if !(norm.is_finite() && norm > 1e-12) {
                return Err(invalid("axis is zero or not finite".into()));
            }
            let axis = coil.axis / norm;
            let per_channel = match &coil.field {
                CoilField::Dipole { moment_per_ampere } => {
                    if !moment_per_ampere.is_finite() {
                        return Err(invalid("moment per ampere is not finite".into()));
                    }
                    let moment = axis * *moment_per_ampere;
                    let mut out = Vec::with_capacity(n);
                    for (c, ch) in array.channels().iter().enumerate() {
                        if (ch.position - coil.position).norm() < 1e-6 {
                            return Err(invalid(format!(
                                "coincides with channel {c}'s sensor: the dipole model is singular there"
                            )));
                        }
                        out.push(ch.direction.dot(&dipole_field(&coil.position, &moment, &ch.position)));
                    }
                    out
                }
                CoilField::Table(values) => {
                    if values.len() != n {
                        return Err(invalid(format!(
                            "calibration table has {} values for {} channels",
                            values.len(),
                            n
                        )));
                    }
                    if values.iter().any(|x| !x.is_finite()) {
                        return Err(invalid("calibration table is not finite".into()));
                    }
                    values.clone()
                }
            };
            coil_fields.push(per_channel);
        }
        Ok(Self { array, background, coil_fields })
    }

    /// A setup with no background and no coils.
    pub fn bare(array: SensorArray) -> Self {
        Self { background: vec![0.0; array.channel_count()], array, coil_fields: Vec::new() }
    }

    /// The sensor array.
    pub fn array(&self) -> &SensorArray {
        &self.array
    }

    /// Number of coils.
    pub fn coil_count(&self) -> usize {
        self.coil_fields.len()
    }

    /// Background per channel (T).
    pub fn background(&self) -> &[f64] {
        &self.background
    }

    /// Coil `k`'s field per ampere along each channel (T/A).
    pub fn coil_field(&self, k: usize) -> Option<&[f64]> {
        self.coil_fields.get(k).map(Vec::as_slice)
    }

    /// Validates a sample and returns the magnet's field along each channel (T): calibrated,
    /// background and coil fields subtracted.
    ///
    /// Errors: wrong reading or current count, a non-finite value, a saturated reading
    /// (`|raw| >= full_scale`); the first offending channel or coil is named.
    pub fn magnet_field(&self, sample: &Sample<'_>) -> Result<Vec<f64>> {
        let mut out = Vec::with_capacity(self.array.channel_count());
        self.magnet_field_into(sample, &mut out)?;
        Ok(out)
    }

    /// As [`MagneticSetup::magnet_field`], reusing `out`'s allocation.
    pub fn magnet_field_into(&self, sample: &Sample<'_>, out: &mut Vec<f64>) -> Result<()> {
        let channels = self.array.channels();
        if sample.readings.len() != channels.len() {
            return Err(Error::WrongReadingCount { expected: channels.len(), got: sample.readings.len() });
        }
        if sample.currents.len() != self.coil_fields.len() {
            return Err(Error::WrongCurrentCount { expected: self.coil_fields.len(), got: sample.currents.len() });
        }
        if let Some((coil, &value)) = sample.currents.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(Error::NonFiniteCurrent { coil, value });
        }
        out.clear();
        for (c, (ch, &raw)) in channels.iter().zip(sample.readings).enumerate() {
            if !raw.is_finite() {
                return Err(Error::NonFiniteReading { channel: c, value: raw });
            }
            if let Some(full_scale) = ch.full_scale
                && raw.abs() >= full_scale
            {
                return Err(Error::Saturated { channel: c, value: raw, full_scale });
            }
            let mut b = (raw - ch.offset) / ch.gain - self.background[c];
            for (field, current) in self.coil_fields.iter().zip(sample.currents) {
                b -= current * field[c];
            }
            out.push(b);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::layout::{Sensor, SensorArray};
    use nalgebra::UnitQuaternion;

    fn array() -> SensorArray {
        SensorArray::new(vec![
            Sensor::triaxial(Vector3::new(0.0, 0.0, 0.0), UnitQuaternion::identity())
                .with_gain([1e6; 3])
                .with_offset([1.0, 2.0, 3.0])
                .with_full_scale(5000.0),
            Sensor::single_axis(Vector3::new(0.01, 0.0, 0.0), UnitQuaternion::identity(), Vector3::z()),
        ])
        .unwrap()
    }

    #[test]
    fn subtracts_calibration_background_and_coils() {
        let coil = Coil::dipole(Vector3::new(0.0, 0.0, -0.1), Vector3::z(), 2.0);
        let table = Coil {
            position: Vector3::zeros(),
            axis: Vector3::x(),
            field: CoilField::Table(vec![1e-6, 0.0, 0.0, 2e-6]),
        };
        let setup =
            MagneticSetup::new(array(), Background::Uniform(Vector3::new(0.0, 0.0, 5e-5)), &[coil.clone(), table])
                .unwrap();
        let bz0 = dipole_field(&coil.position, &(Vector3::z() * 2.0), &Vector3::zeros()).z;
        let readings = [11.0, 22.0, 3.0 + 1e6 * (5e-5 + 0.5 * bz0), 0.0];
        let out = setup.magnet_field(&Sample::with_currents(&readings, &[0.5, 1.0])).unwrap();
        assert!((out[0] - (10e-6 - 1e-6)).abs() < 1e-15);
        assert!((out[1] - 20e-6).abs() < 1e-15);
        assert!(out[2].abs() < 1e-12);
    }

    #[test]
    fn bad_samples_are_named() {
        let setup = MagneticSetup::bare(array());
        let ok = [0.0; 4];
        assert!(setup.magnet_field(&Sample::new(&ok)).is_ok());
        assert_eq!(setup.magnet_field(&Sample::new(&[0.0; 3])), Err(Error::WrongReadingCount { expected: 4, got: 3 }));
        assert!(matches!(
            setup.magnet_field(&Sample::new(&[0.0, f64::NAN, 0.0, 0.0])),
            Err(Error::NonFiniteReading { channel: 1, .. })
        ));
        assert!(matches!(
            setup.magnet_field(&Sample::new(&[0.0, 0.0, -6000.0, 0.0])),
            Err(Error::Saturated { channel: 2, .. })
        ));
        assert!(matches!(
            setup.magnet_field(&Sample::with_currents(&ok, &[1.0])),
            Err(Error::WrongCurrentCount { expected: 0, got: 1 })
        ));
        assert!(MagneticSetup::new(array(), Background::PerChannel(vec![0.0; 3]), &[]).is_err());
        let bad = Coil::dipole(Vector3::zeros(), Vector3::z(), 1.0);
        assert!(matches!(
            MagneticSetup::new(array(), Background::None, &[bad]),
            Err(Error::InvalidCoil { coil: 0, .. })
        ));
    }
}
