//! The magnetic side of a session: the capsule's permanent magnet, the Hall-sensor array, the
//! actuator electromagnets with time-varying currents, the geomagnetic background, and sensor
//! noise, quantization and saturation.
//!
//! Physics: the field at each sensor is the sum of the capsule magnet's point-dipole field, each
//! coil's point-dipole field (moment `moment_per_ampere * current * axis`) and a uniform
//! background. A channel with measuring direction `n`, gain `g` and offset `o` reads
//! `g * (n . B) + o + g * noise`, rounded to the ADC step and clamped at its full scale.

use capsule_geometry::Pose;
use capsule_magnetics::dipole::{MU0, dipole_field};
use capsule_magnetics::{Coil, CoilField, SensorArray};
use nalgebra::{Translation3, UnitQuaternion, Vector3};

use crate::SimError;
use crate::noise::{Rng, gaussian, hash};

/// A cylindrical permanent magnet, axially magnetized.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MagnetSpec {
    pub diameter_m: f64,
    pub length_m: f64,
    /// Remanence, tesla (N45 NdFeB: about 1.32 T).
    pub remanence_t: f64,
}

impl MagnetSpec {
    /// The default capsule magnet: 6 mm x 6 mm N45 NdFeB.
    pub const DEFAULT: MagnetSpec = MagnetSpec { diameter_m: 0.006, length_m: 0.006, remanence_t: 1.32 };

    /// Moment magnitude `|m| = Br V / mu0`, A*m^2.
    pub fn moment_am2(&self) -> f64 {
        let volume = std::f64::consts::PI * 0.25 * self.diameter_m * self.diameter_m * self.length_m;
        self.remanence_t * volume / MU0
    }
}

/// A sinusoidal coil current `amplitude * sin(2 pi f t + phase) + bias`, amperes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CurrentWave {
    pub amplitude_a: f64,
    pub frequency_hz: f64,
    pub phase: f64,
    pub bias_a: f64,
}

impl CurrentWave {
    pub fn at(&self, t: f64) -> f64 {
        self.amplitude_a * (std::f64::consts::TAU * self.frequency_hz * t + self.phase).sin() + self.bias_a
    }
}

/// Everything magnetic in a session.
#[derive(Debug, Clone)]
pub struct MagneticRig {
    pub array: SensorArray,
    /// Actuator coils (dipole approximation) and their currents.
    pub coils: Vec<Coil>,
    pub currents: Vec<CurrentWave>,
    /// Uniform background (geomagnetic) field, world frame, tesla.
    pub background_t: Vector3<f64>,
    pub magnet: MagnetSpec,
    /// Hand-eye calibration: the magnet frame in the camera frame (magnet -> camera). The moment
    /// points along the magnet frame's +z.
    pub camera_from_magnet: Pose,
    /// White sensor noise, tesla RMS per channel.
    pub noise_t: f64,
    /// ADC step, tesla (0: no quantization).
    pub lsb_t: f64,
    /// Sample rate, hertz.
    pub rate_hz: f64,
}

/// One simulated array reading with its ground truth.
#[derive(Debug, Clone, PartialEq)]
pub struct HallReading {
    /// Raw readings, one per channel of the array, in channel order (tesla for unit gain).
    pub values: Vec<f64>,
    pub currents_a: Vec<f64>,
    /// Whether any channel hit its full scale.
    pub saturated: bool,
    /// Ground truth: the magnet's position (m) and moment direction, world frame.
    pub magnet_position_m: Vector3<f64>,
    pub magnet_axis: Vector3<f64>,
}

impl MagneticRig {
    /// The default rig: the 8x8 Hall grid of `capsule-magnetics` (20 mm pitch, plane z = 0,
    /// z-axis sensors, full scale 10 mT), four coils beside the patient at the stomach's height
    /// (2 A*m^2 per ampere, axes towards the centre, currents up to 1.5 A at 0.3-1.1 Hz), a
    /// geomagnetic background of (20, 5, -43) uT, 2 uT noise, 0.1 uT ADC step, 100 Hz, and the
    /// default magnet 12 mm behind the lens along the capsule axis.
    ///
    /// The noise is chosen so that the magnetic-only error is of the order the fusion paper's
    /// magnetic method reports for its Hall array (Son, Yim and Sitti 2016: 2.1 +- 0.8 mm,
    /// 6.7 +- 4.3 deg within 5 cm): with 2 uT the magloc service's defaults give about 0.9 mm RMS
    /// and flag about 13 % of the fits (weak field far from the array) on the simulated
    /// trajectories (`cargo run --release -p capsule-magloc-service --example noise_sweep`).
    /// The simulated error is white noise only (no model mismatch), hence below the paper's.
    pub fn default_with_seed(seed: u64) -> Self {
        let mut rng = Rng::new(seed ^ 0xC011);
        let coil_positions = [
            Vector3::new(0.12, 0.0, 0.07),
            Vector3::new(-0.12, 0.0, 0.07),
            Vector3::new(0.0, 0.12, 0.07),
            Vector3::new(0.0, -0.12, 0.07),
        ];
        let coils = coil_positions
            .iter()
            .map(|p| Coil::dipole(*p, (Vector3::new(0.0, 0.0, 0.07) - p).normalize(), 2.0))
            .collect();
        let currents = (0..4)
            .map(|_| CurrentWave {
                amplitude_a: rng.range(0.8, 1.5),
                frequency_hz: rng.range(0.3, 1.1),
                phase: rng.range(0.0, std::f64::consts::TAU),
                bias_a: 0.0,
            })
            .collect();
        Self {
            array: SensorArray::default_hall_8x8(),
            coils,
            currents,
            background_t: Vector3::new(20e-6, 5e-6, -43e-6),
            magnet: MagnetSpec::DEFAULT,
            camera_from_magnet: Pose::from_parts(Translation3::new(0.0, 0.0, -0.012), UnitQuaternion::identity()),
            noise_t: 2.0e-6,
            lsb_t: 0.1e-6,
            rate_hz: 100.0,
        }
    }

    /// Checks the rig's parameters, naming the one that is wrong.
    pub fn validate(&self) -> Result<(), SimError> {
        if !(self.rate_hz.is_finite() && self.rate_hz > 0.0) {
            return Err(SimError::InvalidOption {
                option: "hall-rate",
                reason: format!("must be a positive number of hertz, got {}", self.rate_hz),
            });
        }
        let bad = |reason: String| Err(SimError::InvalidRig(reason));
        if self.array.channel_count() == 0 {
            return bad("the sensor layout has no sensors".into());
        }
        if self.coils.len() != self.currents.len() {
            return bad(format!("{} coils but {} current waveforms", self.coils.len(), self.currents.len()));
        }
        let channels = self.array.channel_count();
        for (k, coil) in self.coils.iter().enumerate() {
            if let CoilField::Table(t) = &coil.field
                && t.len() != channels
            {
                return bad(format!("coil {k}: calibration table has {} values for {channels} channels", t.len()));
            }
        }
        if !(self.noise_t >= 0.0 && self.lsb_t >= 0.0) {
            return bad(format!("noise ({} T) and ADC step ({} T) must be non-negative", self.noise_t, self.lsb_t));
        }
        Ok(())
    }

    /// The magnet's pose (magnet -> world) for a camera pose.
    pub fn magnet_pose(&self, camera_pose: &Pose) -> Pose {
        camera_pose * self.camera_from_magnet
    }

    /// The array's reading at time `t` with the capsule camera at `camera_pose`;
    /// `noise_key` selects the noise realization.
    pub fn sample(&self, t: f64, camera_pose: &Pose, noise_key: u64) -> HallReading {
        let magnet = self.magnet_pose(camera_pose);
        let position = magnet.translation.vector;
        let axis = magnet.rotation * Vector3::z();
        let moment = axis * self.magnet.moment_am2();
        let currents_a: Vec<f64> = self.currents.iter().map(|c| c.at(t)).collect();
        // Dipole coils by their field; calibration-table coils add their tabulated field per
        // channel below.
        let coil_moments: Vec<(Vector3<f64>, Vector3<f64>)> = self
            .coils
            .iter()
            .zip(&currents_a)
            .filter_map(|(coil, i)| match coil.field {
                CoilField::Dipole { moment_per_ampere } => {
                    Some((coil.position, coil.axis.normalize() * moment_per_ampere * *i))
                }
                CoilField::Table(_) => None,
            })
            .collect();
        let tables: Vec<(&[f64], f64)> = self
            .coils
            .iter()
            .zip(&currents_a)
            .filter_map(|(coil, i)| match &coil.field {
                CoilField::Table(t) => Some((t.as_slice(), *i)),
                CoilField::Dipole { .. } => None,
            })
            .collect();
        let mut saturated = false;
        let values = self
            .array
            .channels()
            .iter()
            .enumerate()
            .map(|(c, ch)| {
                let mut b = dipole_field(&position, &moment, &ch.position) + self.background_t;
                for (p, m) in &coil_moments {
                    b += dipole_field(p, m, &ch.position);
                }
                let tabulated: f64 = tables.iter().map(|(t, i)| t.get(c).copied().unwrap_or(0.0) * i).sum();
                let noise = self.noise_t * f64::from(gaussian(hash(noise_key, c as u64, 7, 0)));
                let mut raw = ch.gain * (ch.direction.dot(&b) + tabulated + noise) + ch.offset;
                if self.lsb_t > 0.0 {
                    let step = self.lsb_t * ch.gain.abs();
                    raw = (raw / step).round() * step;
                }
                if let Some(full) = ch.full_scale
                    && raw.abs() >= full
                {
                    saturated = true;
                    raw = raw.clamp(-full, full);
                }
                raw
            })
            .collect();
        HallReading { values, currents_a, saturated, magnet_position_m: position, magnet_axis: axis }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn default_magnet_moment() {
        // 6 mm x 6 mm, Br 1.32 T: V = 1.696e-7 m^3, |m| = Br V / mu0 = 0.178 A m^2.
        let m = MagnetSpec::DEFAULT.moment_am2();
        assert!((m - 0.1782).abs() < 1e-3, "{m}");
    }

    #[test]
    fn noise_free_reading_is_the_sum_of_the_fields() {
        let mut rig = MagneticRig::default_with_seed(1);
        rig.noise_t = 0.0;
        rig.lsb_t = 0.0;
        let camera = Pose::from_parts(Translation3::new(0.01, 0.0, 0.06), UnitQuaternion::identity());
        let r = rig.sample(0.25, &camera, 9);
        // Remove everything but the magnet, then compare with the dipole alone.
        rig.coils.clear();
        rig.currents.clear();
        rig.background_t = Vector3::zeros();
        let only_magnet = rig.sample(0.25, &camera, 9);
        assert!(r.values.iter().zip(&only_magnet.values).any(|(a, b)| (a - b).abs() > 1e-6));
        let m = r.magnet_axis * rig.magnet.moment_am2();
        for (ch, v) in rig.array.channels().iter().zip(&only_magnet.values) {
            let want = ch.direction.dot(&dipole_field(&r.magnet_position_m, &m, &ch.position));
            assert!((v - want).abs() <= 1e-12 * want.abs().max(1e-9));
        }
        assert!((r.magnet_position_m - Vector3::new(0.01, 0.0, 0.048)).norm() < 1e-12);
    }
}
