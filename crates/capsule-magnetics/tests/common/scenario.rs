//! Simulated default 8 x 8 Hall array with actuator coils: a documented, deterministic scenario.
//!
//! Truth vs. what the localizer is told:
//! - magnet: 0.43 A*m^2 (an N45 cylinder 8 mm x 8 mm), strength known to the localizer; poses
//!   uniform over `Workspace::default_above_grid()` (x, y in [-50, 50] mm, z in [30, 90] mm
//!   above the array), axes uniform on the sphere;
//! - sensor noise: white, 2 uT RMS per reading (a 100 mV/mT linear Hall sensor through a 16-bit
//!   ADC, averaged to 200 Hz), full scale 20 mT; per-sensor residual calibration errors: gain
//!   0.5 % RMS, offset 2 uT RMS;
//! - background: geomagnetic (20, 5, -45) uT is calibrated and subtracted, but the truth also has
//!   a drift (a uniform offset of 3 uT RMS per component, redrawn every 50 samples) and a
//!   curl- and divergence-free gradient from nearby steel, `G (z, z, x + y)` with G = 50 uT/m;
//!   neither is known to the localizer;
//! - four actuator coils 150 mm from the array's centre (at +-x and +-y, 70 mm up), axes towards
//!   the centre, 10 A*m^2 per ampere, sinusoidal currents up to 3 A at 0.7-1.9 Hz (a few mT at
//!   the sensors); the localizer subtracts them with per-channel calibration tables measured
//!   through the sensors at 1 A (100 readings averaged), while the true moment per ampere
//!   wanders by 0.2 % RMS (core heating, hysteresis), redrawn with the drift.
#![allow(clippy::unwrap_used, dead_code)]

use capsule_magnetics::sim::{SimRng, magnet_channel_field};
use capsule_magnetics::{Background, Coil, CoilField, GridSpec, MagnetPose, MagneticSetup, SensorArray, Workspace};
use nalgebra::{Unit, Vector3};

pub const MAGNET_STRENGTH: f64 = 0.43;
pub const NOISE_SIGMA: f64 = 2e-6;
const GEOMAGNETIC: [f64; 3] = [20e-6, 5e-6, -45e-6];
const DRIFT_PERIOD: usize = 50;
const COIL_DISTANCE: f64 = 0.15;
const COIL_HEIGHT: f64 = 0.07;
const COIL_MOMENT_PER_AMPERE: f64 = 10.0;
const MAX_CURRENT: f64 = 3.0;
const SAMPLE_RATE: f64 = 200.0;
/// Readings averaged per coil when its calibration table is measured (at 1 A).
const TABLE_AVERAGING: f64 = 100.0;

/// Error sources, each a standard deviation (SI units).
#[derive(Debug, Clone, Copy)]
pub struct Disturbances {
    /// White noise per reading (T).
    pub noise: f64,
    /// Residual per-sensor gain error (fraction).
    pub gain: f64,
    /// Residual per-sensor offset (T).
    pub offset: f64,
    /// Uniform background drift per component (T), redrawn every `DRIFT_PERIOD` samples.
    pub drift: f64,
    /// Unknown background gradient (T/m) along each axis.
    pub gradient: f64,
    /// Unmodelled, slowly varying change of each coil's moment per ampere (fraction; core
    /// heating and hysteresis), redrawn with the drift.
    pub coil_gain: f64,
}

impl Disturbances {
    /// The documented realistic scenario.
    pub fn realistic() -> Self {
        Self { noise: NOISE_SIGMA, gain: 0.005, offset: 2e-6, drift: 3e-6, gradient: 50e-6, coil_gain: 0.002 }
    }

    /// Noise only.
    pub fn noise_only() -> Self {
        Self { noise: NOISE_SIGMA, gain: 0.0, offset: 0.0, drift: 0.0, gradient: 0.0, coil_gain: 0.0 }
    }
}

pub struct Scenario {
    /// What the localizer is given.
    pub setup: MagneticSetup,
    d: Disturbances,
    coil_gain: [f64; 4],
    true_coils: Vec<Coil>,
    true_gain: Vec<f64>,
    true_offset: Vec<f64>,
    array: SensorArray,
    rng: SimRng,
    drift: Vector3<f64>,
    samples: usize,
    frequencies: [f64; 4],
    phases: [f64; 4],
}

pub struct SimSample {
    pub readings: Vec<f64>,
    pub currents: Vec<f64>,
}

fn coils() -> Vec<Coil> {
    let h = COIL_HEIGHT;
    let d = COIL_DISTANCE;
    [Vector3::new(d, 0.0, h), Vector3::new(-d, 0.0, h), Vector3::new(0.0, d, h), Vector3::new(0.0, -d, h)]
        .into_iter()
        .map(|p| Coil::dipole(p, Vector3::new(0.0, 0.0, h) - p, COIL_MOMENT_PER_AMPERE))
        .collect()
}

impl Scenario {
    pub fn new(seed: u64, d: Disturbances) -> Self {
        let mut rng = SimRng::new(seed);
        let mut spec = GridSpec::default_hall_8x8();
        spec.full_scale = Some(0.02);
        let array = SensorArray::planar_grid(&spec).unwrap();
        let true_coils = coils();
        let n = array.channel_count();
        let true_gain: Vec<f64> = (0..n).map(|_| 1.0 + d.gain * rng.normal()).collect();
        let true_offset = (0..n).map(|_| d.offset * rng.normal()).collect();
        // Each coil's table is measured through the sensors themselves (so it includes their
        // gain errors), at 1 A, averaging TABLE_AVERAGING readings.
        let bare = MagneticSetup::new(array.clone(), Background::None, &true_coils).unwrap();
        let model_coils: Vec<Coil> = true_coils
            .iter()
            .enumerate()
            .map(|(k, c)| {
                let table = bare
                    .coil_field(k)
                    .unwrap()
                    .iter()
                    .zip(&true_gain)
                    .map(|(f, g)| f * g + d.noise / TABLE_AVERAGING.sqrt() * rng.normal())
                    .collect();
                Coil { position: c.position, axis: c.axis, field: CoilField::Table(table) }
            })
            .collect();
        let setup =
            MagneticSetup::new(array.clone(), Background::Uniform(Vector3::from(GEOMAGNETIC)), &model_coils).unwrap();
        let frequencies = [0.7, 1.1, 1.3, 1.9];
        let phases = [0.0, 1.0, 2.0, 3.0];
        Self {
            setup,
            d,
            coil_gain: [0.0; 4],
            true_coils,
            true_gain,
            true_offset,
            array,
            rng,
            drift: Vector3::zeros(),
            samples: 0,
            frequencies,
            phases,
        }
    }

    pub fn workspace() -> Workspace {
        Workspace::default_above_grid()
    }

    pub fn random_pose(&mut self) -> MagnetPose {
        let ws = Self::workspace();
        let position = Vector3::new(
            self.rng.range(ws.min.x, ws.max.x),
            self.rng.range(ws.min.y, ws.max.y),
            self.rng.range(ws.min.z, ws.max.z),
        );
        MagnetPose { position, axis: Unit::new_normalize(self.rng.unit_vector()), strength: MAGNET_STRENGTH }
    }

    /// Raw readings for `pose` at the next time step, and the coil currents of that step.
    pub fn sample(&mut self, pose: &MagnetPose) -> SimSample {
        if self.samples.is_multiple_of(DRIFT_PERIOD) {
            self.drift = Vector3::new(self.rng.normal(), self.rng.normal(), self.rng.normal()) * self.d.drift;
            for g in &mut self.coil_gain {
                *g = self.d.coil_gain * self.rng.normal();
            }
        }
        let t = self.samples as f64 / SAMPLE_RATE;
        self.samples += 1;
        let currents: Vec<f64> = (0..4)
            .map(|k| MAX_CURRENT * (2.0 * std::f64::consts::PI * self.frequencies[k] * t + self.phases[k]).sin())
            .collect();
        let magnet = magnet_channel_field(&self.array, pose);
        let background = Vector3::from(GEOMAGNETIC) + self.drift;
        let mut readings = Vec::with_capacity(magnet.len());
        for (c, ch) in self.array.channels().iter().enumerate() {
            let p = ch.position;
            let mut b =
                magnet[c] + ch.direction.dot(&(background + Vector3::new(p.z, p.z, p.x + p.y) * self.d.gradient));
            for ((coil, i), g) in self.true_coils.iter().zip(&currents).zip(&self.coil_gain) {
                let m = coil.axis.normalize() * (COIL_MOMENT_PER_AMPERE * i * (1.0 + g));
                b += ch.direction.dot(&capsule_magnetics::dipole::dipole_field(&coil.position, &m, &p));
            }
            readings.push(b * self.true_gain[c] + self.true_offset[c] + self.d.noise * self.rng.normal());
        }
        SimSample { readings, currents }
    }
}
