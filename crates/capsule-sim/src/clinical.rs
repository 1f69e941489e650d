//! The clinical magnetic world: what a real Hall array beside a patient adds to the ideal
//! rig, none of which the solver is told.
//!
//! In [`MagneticWorld::Ideal`] the readings are exactly the ideal rig's ([`MagneticRig::sample`]
//! with a point-dipole magnet, exact calibration and white noise). In
//! [`MagneticWorld::Clinical`] the layout, coils and background handed to the solver (the
//! session header) keep their **nominal** values, while the readings are simulated with:
//!
//! - per-channel calibration residuals: gain, offset and axis misalignment left after a
//!   calibration;
//! - the capsule magnet as a finite axially-magnetized cylinder (exact field,
//!   `capsule_magnetics::cylinder`) of the rig's [`crate::MagnetSpec`] size;
//! - actuation coils driven during the session (the ideal rig's currents) whose field differs
//!   from the tabulated (nominal) one by about 1 %: a per-coil scale error and a per-coil,
//!   per-channel error;
//! - a slowly drifting uniform background plus a slow per-channel offset drift (thermal);
//! - interference bursts: a ferromagnetic instrument passing the array, a transient dipole
//!   moving on a straight line;
//! - a clock offset and jitter of the Hall stream against the camera's clock.
//!
//! Everything is deterministic per seed. [`ClinicalParams::default`] documents each value and
//! its source; see also the crate README's "Magnetic worlds" section.

use capsule_geometry::Pose;
use capsule_magnetics::CoilField;
use capsule_magnetics::cylinder::cylinder_field;
use capsule_magnetics::dipole::dipole_field;
use nalgebra::{UnitQuaternion, Vector3};

use crate::SimError;
use crate::magnetic::{HallReading, MagneticRig};
use crate::noise::{Rng, gaussian, hash};

/// Which magnetic world a session is simulated in.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum MagneticWorld {
    /// Today's rig: point-dipole magnet, exact calibration, white noise (byte-identical to the
    /// simulator before the clinical world existed).
    #[default]
    Ideal,
    /// The clinical world with these parameters.
    Clinical(ClinicalParams),
}

impl MagneticWorld {
    /// The clinical world with [`ClinicalParams::default`].
    pub fn clinical() -> Self {
        Self::Clinical(ClinicalParams::default())
    }

    /// `ideal` or `clinical`, as the command line and the session metadata spell it.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Ideal => "ideal",
            Self::Clinical(_) => "clinical",
        }
    }

    /// Parses `ideal` / `clinical` (the latter with the default parameters).
    pub fn from_name(name: &str) -> Result<Self, SimError> {
        match name {
            "ideal" => Ok(Self::Ideal),
            "clinical" => Ok(Self::clinical()),
            other => Err(SimError::InvalidOption {
                option: "magnetics",
                reason: format!("must be ideal or clinical, got {other:?}"),
            }),
        }
    }
}

/// The clinical world's parameters. Standard deviations unless said otherwise; every value is
/// drawn once per session from the session's seed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClinicalParams {
    /// Relative gain error per channel after calibration.
    pub gain_sigma: f64,
    /// Offset error per channel after calibration, tesla.
    pub offset_sigma_t: f64,
    /// Misalignment of each channel's measuring axis, radians (the angle per tangent axis).
    pub misalignment_sigma_rad: f64,
    /// Simulate the magnet as the finite cylinder of the rig's `MagnetSpec` (else a point
    /// dipole).
    pub finite_magnet: bool,
    /// Relative error of each coil's tabulated field, common to all channels.
    pub coil_scale_sigma: f64,
    /// Relative error of each coil's tabulated field, per channel.
    pub coil_channel_sigma: f64,
    /// Amplitude (per axis) of the uniform background drift, tesla.
    pub background_drift_t: f64,
    /// Periods of the background drift's components, seconds (drawn in this range).
    pub background_drift_period_s: (f64, f64),
    /// Amplitude of the slow per-channel offset drift (thermal), tesla.
    pub offset_drift_t: f64,
    /// Mean interval between interference bursts, seconds (0: none).
    pub burst_interval_s: f64,
    /// Range of a passing instrument's induced moment, A*m^2 (log-uniform).
    pub burst_moment_am2: (f64, f64),
    /// Range of its closest distance to the array's centre, m.
    pub burst_distance_m: (f64, f64),
    /// Range of its speed, m/s.
    pub burst_speed_m_s: (f64, f64),
    /// Offset of the Hall stream's clock against the camera's (the sample stamped `t` was taken
    /// at `t - offset`), seconds; drawn in `[-x, x]`.
    pub clock_offset_s: f64,
    /// Jitter of each Hall timestamp, seconds.
    pub clock_jitter_s: f64,
}

impl Default for ClinicalParams {
    /// Values and sources (J: a judgement call); the crate README's table has the details:
    ///
    /// - gain 0.5 % and misalignment 0.5 deg: the low end of the 0.5-1 % and 0.5-1 deg left
    ///   after an ellipsoid / rotation calibration of Hall or magnetoresistive sensors (Renaudin,
    ///   Afzal and Lachapelle 2010, "Complete triaxis magnetometer calibration in the magnetic
    ///   domain"; Son, Yim and Sitti 2016 calibrate their Hall array against a known magnet);
    /// - static offset 0.5 uT: calibrated offsets are good to a few uT, but the per-session
    ///   background capture (magnet away; Son et al. subtract it) absorbs static offsets, so what
    ///   remains is that capture's error (J) plus the offset drift below;
    /// - the capsule magnet as its real shape, the rig's 6 x 6 mm cylinder (exact field: Derby
    ///   and Olbert 2010);
    /// - coil table error 0.6 % per coil + 0.5 % per channel (about 0.8 % total): the issue's
    ///   "off by about 1 %" (J: a table measured once at a reference current; heating and core
    ///   non-linearity);
    /// - background drift 1.5 uT per axis over 1-10 min periods (J: moving hospital equipment;
    ///   the geomagnetic diurnal variation itself is only tens of nT) and a 1 uT per-channel
    ///   offset drift (J: Hall offset drift is of the order of uT/K);
    /// - bursts every 15 s on average, 0.02-0.2 A*m^2 at 10-25 cm, 0.1-0.4 m/s (J: a steel
    ///   instrument of a few cm^3 magnetized by the earth's and the coils' fields);
    /// - clock offset up to 5 ms and 1 ms jitter (J: two free-running USB devices with host
    ///   timestamps).
    ///
    /// With literature-high values (gain 0.8 %, offset 3 uT, misalignment 0.8 deg, coils 1 %)
    /// the magloc service's 10 % relative-residual test flags almost every fit
    /// (`crates/capsule-filter/README.md`, clinical section).
    fn default() -> Self {
        Self {
            gain_sigma: 0.005,
            offset_sigma_t: 0.5e-6,
            misalignment_sigma_rad: 0.5f64.to_radians(),
            finite_magnet: true,
            coil_scale_sigma: 0.006,
            coil_channel_sigma: 0.005,
            background_drift_t: 1.5e-6,
            background_drift_period_s: (60.0, 600.0),
            offset_drift_t: 1e-6,
            burst_interval_s: 15.0,
            burst_moment_am2: (0.02, 0.2),
            burst_distance_m: (0.10, 0.25),
            burst_speed_m_s: (0.1, 0.4),
            clock_offset_s: 0.005,
            clock_jitter_s: 0.001,
        }
    }
}

impl ClinicalParams {
    /// These parameters with every static and slowly varying error (calibration residuals,
    /// coil-table error, drifts) multiplied by `k`; the finite magnet, bursts and clock are
    /// kept. For sensitivity studies (`filter_eval --clinical-scale`).
    #[must_use]
    pub fn scaled(mut self, k: f64) -> Self {
        self.gain_sigma *= k;
        self.offset_sigma_t *= k;
        self.misalignment_sigma_rad *= k;
        self.coil_scale_sigma *= k;
        self.coil_channel_sigma *= k;
        self.background_drift_t *= k;
        self.offset_drift_t *= k;
        self
    }

    /// Checks every parameter (finite, non-negative, ranges ordered and positive where needed).
    pub fn validate(&self) -> Result<(), SimError> {
        let scalars = [
            self.gain_sigma,
            self.offset_sigma_t,
            self.misalignment_sigma_rad,
            self.coil_scale_sigma,
            self.coil_channel_sigma,
            self.background_drift_t,
            self.offset_drift_t,
            self.burst_interval_s,
            self.clock_offset_s,
            self.clock_jitter_s,
        ];
        if scalars.iter().any(|x| !(x.is_finite() && *x >= 0.0)) {
            return Err(SimError::InvalidRig("clinical parameters must be finite and non-negative".into()));
        }
        for (name, (lo, hi)) in [
            ("background drift period", self.background_drift_period_s),
            ("burst moment", self.burst_moment_am2),
            ("burst distance", self.burst_distance_m),
            ("burst speed", self.burst_speed_m_s),
        ] {
            if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && lo <= hi) {
                return Err(SimError::InvalidRig(format!("clinical {name} range must be positive with lo <= hi")));
            }
        }
        Ok(())
    }
}

/// A passing instrument: a dipole moving on a straight line.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Burst {
    /// Time of closest approach, s.
    t0: f64,
    /// Position at `t0` (world, m).
    closest: Vector3<f64>,
    velocity: Vector3<f64>,
    moment: Vector3<f64>,
}

impl Burst {
    /// Seconds around `t0` during which the instrument's field is simulated (beyond, it is
    /// more than a metre away or its field below 1 % of its peak).
    const HALF_WINDOW_S: f64 = 4.0;
}

/// One sinusoidal drift component per axis.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Drift {
    amplitude: Vector3<f64>,
    omega: f64,
    phase: Vector3<f64>,
}

/// The clinical world realized for one session: every error drawn from the seed.
#[derive(Debug, Clone, PartialEq)]
pub struct ClinicalWorld {
    params: ClinicalParams,
    /// Per channel: true measuring direction, gain factor, offset error (T), offset drift
    /// amplitude (T), rate (rad/s) and phase.
    directions: Vec<Vector3<f64>>,
    gains: Vec<f64>,
    offsets_t: Vec<f64>,
    offset_drift: Vec<(f64, f64, f64)>,
    /// Per coil: per-channel factor of its true field against the nominal one.
    coil_factors: Vec<Vec<f64>>,
    drift: Vec<Drift>,
    bursts: Vec<Burst>,
    clock_offset_s: f64,
    seed: u64,
}

impl ClinicalWorld {
    /// Draws the world's errors for `rig` (whose layout and coils are the nominal ones) and a
    /// session of `seconds`.
    pub fn new(params: ClinicalParams, rig: &MagneticRig, seconds: f64, seed: u64) -> Result<Self, SimError> {
        params.validate()?;
        let mut rng = Rng::new(seed ^ 0xC11_41CA1);
        let channels = rig.array.channels();
        let mut directions = Vec::with_capacity(channels.len());
        let mut gains = Vec::with_capacity(channels.len());
        let mut offsets_t = Vec::with_capacity(channels.len());
        let mut offset_drift = Vec::with_capacity(channels.len());
        for ch in channels {
            let n = ch.direction.into_inner();
            let helper = if n.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
            let t1 = (helper - n * n.dot(&helper)).normalize();
            let t2 = n.cross(&t1);
            let tilt = t1 * (params.misalignment_sigma_rad * rng.normal())
                + t2 * (params.misalignment_sigma_rad * rng.normal());
            directions.push(UnitQuaternion::from_scaled_axis(tilt) * n);
            gains.push(1.0 + params.gain_sigma * rng.normal());
            offsets_t.push(params.offset_sigma_t * rng.normal());
            let period = rng.range(params.background_drift_period_s.0, params.background_drift_period_s.1);
            offset_drift.push((
                params.offset_drift_t * rng.normal(),
                std::f64::consts::TAU / period,
                rng.range(0.0, std::f64::consts::TAU),
            ));
        }
        let coil_factors = rig
            .coils
            .iter()
            .map(|_| {
                let common = params.coil_scale_sigma * rng.normal();
                (0..channels.len()).map(|_| 1.0 + common + params.coil_channel_sigma * rng.normal()).collect()
            })
            .collect();
        let drift = (0..3)
            .map(|_| {
                let period = rng.range(params.background_drift_period_s.0, params.background_drift_period_s.1);
                let amplitude =
                    Vector3::new(rng.normal(), rng.normal(), rng.normal()) * (params.background_drift_t / 3f64.sqrt());
                let phase = Vector3::new(rng.range(0.0, 6.3), rng.range(0.0, 6.3), rng.range(0.0, 6.3));
                Drift { amplitude, omega: std::f64::consts::TAU / period, phase }
            })
            .collect();
        let mut bursts = Vec::new();
        if params.burst_interval_s > 0.0 {
            // Poisson arrivals over the session (and a window before it, so a session may
            // start during one).
            let mut t = -Burst::HALF_WINDOW_S;
            loop {
                t += -params.burst_interval_s * (1.0 - rng.uniform()).ln();
                if t > seconds + Burst::HALF_WINDOW_S {
                    break;
                }
                let azimuth = rng.range(0.0, std::f64::consts::TAU);
                let elevation = rng.range(0.2, 1.2);
                let distance = rng.range(params.burst_distance_m.0, params.burst_distance_m.1);
                let closest = Vector3::new(
                    distance * elevation.cos() * azimuth.cos(),
                    distance * elevation.cos() * azimuth.sin(),
                    distance * elevation.sin(),
                );
                // Moving horizontally, perpendicular to the closest-approach direction.
                let along = Vector3::new(-azimuth.sin(), azimuth.cos(), 0.0);
                let speed = rng.range(params.burst_speed_m_s.0, params.burst_speed_m_s.1);
                let (lo, hi) = params.burst_moment_am2;
                let strength = (lo.ln() + (hi.ln() - lo.ln()) * rng.uniform()).exp();
                let dir = Vector3::new(rng.normal(), rng.normal(), rng.normal());
                let moment = if dir.norm() > 1e-9 { dir.normalize() * strength } else { Vector3::z() * strength };
                bursts.push(Burst { t0: t, closest, velocity: along * speed, moment });
            }
        }
        let clock_offset_s = rng.range(-params.clock_offset_s, params.clock_offset_s);
        Ok(Self {
            params,
            directions,
            gains,
            offsets_t,
            offset_drift,
            coil_factors,
            drift,
            bursts,
            clock_offset_s,
            seed,
        })
    }

    /// The parameters it was drawn from.
    pub fn params(&self) -> &ClinicalParams {
        &self.params
    }

    /// The clock offset drawn for this session, seconds.
    pub fn clock_offset_s(&self) -> f64 {
        self.clock_offset_s
    }

    /// Number of interference bursts (including those centred just outside the session).
    pub fn burst_count(&self) -> usize {
        self.bursts.len()
    }

    /// Whether an instrument is within its simulated window at `t`.
    pub fn burst_active(&self, t: f64) -> bool {
        self.bursts.iter().any(|b| (t - b.t0).abs() < 1.5)
    }

    /// The instant (s, the Hall array's physical time) at which Hall sample `j`, stamped `t`
    /// on the camera's clock, was taken.
    pub fn sample_time(&self, t: f64, j: u64) -> f64 {
        let jitter = self.params.clock_jitter_s * f64::from(gaussian(hash(self.seed, j, 0xC10C, 1)));
        (t - self.clock_offset_s - jitter).max(0.0)
    }

    /// The uniform background drift at `t` (T).
    fn background_drift(&self, t: f64) -> Vector3<f64> {
        let mut out = Vector3::zeros();
        for d in &self.drift {
            for k in 0..3 {
                // Zero at t = 0: the background is measured at the session's start.
                out[k] += d.amplitude[k] * ((d.omega * t + d.phase[k]).sin() - d.phase[k].sin());
            }
        }
        out
    }

    /// The array's reading at physical time `t` with the camera at `camera_pose`, as
    /// [`MagneticRig::sample`] does in the ideal world.
    pub fn sample(&self, rig: &MagneticRig, t: f64, camera_pose: &Pose, noise_key: u64) -> HallReading {
        let magnet = rig.magnet_pose(camera_pose);
        let position = magnet.translation.vector;
        let axis = magnet.rotation * Vector3::z();
        let moment = axis * rig.magnet.moment_am2();
        let currents_a: Vec<f64> = rig.currents.iter().map(|c| c.at(t)).collect();
        let background = rig.background_t + self.background_drift(t);
        let bursts: Vec<(Vector3<f64>, Vector3<f64>)> = self
            .bursts
            .iter()
            .filter(|b| (t - b.t0).abs() < Burst::HALF_WINDOW_S)
            .map(|b| (b.closest + b.velocity * (t - b.t0), b.moment))
            .collect();
        let mut saturated = false;
        let values = rig
            .array
            .channels()
            .iter()
            .enumerate()
            .map(|(c, ch)| {
                let magnet_b = if self.params.finite_magnet {
                    cylinder_field(&position, &moment, &ch.position, 0.5 * rig.magnet.diameter_m, rig.magnet.length_m)
                } else {
                    dipole_field(&position, &moment, &ch.position)
                };
                let mut b = magnet_b + background;
                for (p, m) in &bursts {
                    b += dipole_field(p, m, &ch.position);
                }
                let n = self.directions[c];
                let mut along = n.dot(&b);
                for (k, (coil, i)) in rig.coils.iter().zip(&currents_a).enumerate() {
                    let nominal = match &coil.field {
                        CoilField::Dipole { moment_per_ampere } => n.dot(&dipole_field(
                            &coil.position,
                            &(coil.axis.normalize() * *moment_per_ampere),
                            &ch.position,
                        )),
                        CoilField::Table(table) => table.get(c).copied().unwrap_or(0.0),
                    };
                    let factor = self.coil_factors.get(k).and_then(|f| f.get(c)).copied().unwrap_or(1.0);
                    along += nominal * factor * i;
                }
                let (drift_amp, drift_rate, drift_phase) = self.offset_drift[c];
                let offset_t =
                    self.offsets_t[c] + drift_amp * ((drift_rate * t + drift_phase).sin() - drift_phase.sin());
                let noise = rig.noise_t * f64::from(gaussian(hash(noise_key, c as u64, 7, 0)));
                let gain = ch.gain * self.gains[c];
                let mut raw = gain * (along + noise) + ch.offset + ch.gain * offset_t;
                if rig.lsb_t > 0.0 {
                    let step = rig.lsb_t * ch.gain.abs();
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
    use nalgebra::Translation3;

    fn world(params: ClinicalParams, seed: u64) -> (MagneticRig, ClinicalWorld) {
        let rig = MagneticRig::default_with_seed(seed);
        let w = ClinicalWorld::new(params, &rig, 60.0, seed).unwrap();
        (rig, w)
    }

    #[test]
    fn deterministic_per_seed() {
        let (rig, a) = world(ClinicalParams::default(), 5);
        let (_, b) = world(ClinicalParams::default(), 5);
        let (_, c) = world(ClinicalParams::default(), 6);
        assert_eq!(a, b);
        assert_ne!(a, c);
        let pose = Pose::from_parts(Translation3::new(0.01, 0.0, 0.06), UnitQuaternion::identity());
        assert_eq!(a.sample(&rig, 1.0, &pose, 3), b.sample(&rig, 1.0, &pose, 3));
    }

    #[test]
    fn without_errors_it_is_the_ideal_rig() {
        let zero = ClinicalParams {
            gain_sigma: 0.0,
            offset_sigma_t: 0.0,
            misalignment_sigma_rad: 0.0,
            finite_magnet: false,
            coil_scale_sigma: 0.0,
            coil_channel_sigma: 0.0,
            background_drift_t: 0.0,
            offset_drift_t: 0.0,
            burst_interval_s: 0.0,
            clock_offset_s: 0.0,
            clock_jitter_s: 0.0,
            ..ClinicalParams::default()
        };
        let (rig, w) = world(zero, 9);
        let pose =
            Pose::from_parts(Translation3::new(0.01, -0.02, 0.07), UnitQuaternion::from_euler_angles(0.3, 0.2, 0.1));
        for t in [0.0, 0.7, 13.1] {
            let ideal = rig.sample(t, &pose, 11);
            let clinical = w.sample(&rig, t, &pose, 11);
            for (a, b) in ideal.values.iter().zip(&clinical.values) {
                assert!((a - b).abs() <= 1e-12 + 1e-9 * a.abs(), "{a} vs {b}");
            }
            assert_eq!(w.sample_time(t, 4), t);
        }
    }

    #[test]
    fn errors_have_the_stated_size() {
        let (rig, w) = world(ClinicalParams::default(), 21);
        let n = w.gains.len() as f64;
        let gain_rms = (w.gains.iter().map(|g| (g - 1.0).powi(2)).sum::<f64>() / n).sqrt();
        assert!(gain_rms > 0.003 && gain_rms < 0.007, "{gain_rms}");
        let tilt: Vec<f64> = rig
            .array
            .channels()
            .iter()
            .zip(&w.directions)
            .map(|(ch, d)| ch.direction.dot(d).clamp(-1.0, 1.0).acos().to_degrees())
            .collect();
        let tilt_rms = (tilt.iter().map(|x| x * x).sum::<f64>() / n).sqrt();
        // Two tangent components of 0.5 deg each: about 0.71 deg RMS.
        assert!(tilt_rms > 0.5 && tilt_rms < 0.95, "{tilt_rms}");
        assert!(w.burst_count() >= 1);
        assert!(w.clock_offset_s().abs() <= 0.005);
        assert!(w.background_drift(0.0).norm() < 1e-18);
    }

    #[test]
    fn invalid_parameters_are_refused() {
        let rig = MagneticRig::default_with_seed(1);
        let bad = ClinicalParams { gain_sigma: f64::NAN, ..ClinicalParams::default() };
        assert!(ClinicalWorld::new(bad, &rig, 10.0, 1).is_err());
        let bad = ClinicalParams { burst_distance_m: (0.3, 0.1), ..ClinicalParams::default() };
        assert!(ClinicalWorld::new(bad, &rig, 10.0, 1).is_err());
        assert!(MagneticWorld::from_name("lab").is_err());
        assert_eq!(MagneticWorld::from_name("clinical").unwrap().name(), "clinical");
    }
}
