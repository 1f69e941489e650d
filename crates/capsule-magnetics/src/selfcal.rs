//! Online self-calibration: the calibration errors a tracking stream can learn from its own
//! fits, without being told the truth.
//!
//! A clinical rig's actuation coils are subtracted with a table of their field per ampere that
//! is off by about 1 % (measured once, at one current and temperature), and the room's field
//! drifts after the background was captured. Both leave a pattern over the whole array that the
//! magnet's pose cannot explain: each coil's error follows its current (known, and varying at its
//! own frequency), the background change is uniform. In capsule-sim's clinical world the
//! per-coil scale error alone moves the fits by about 1.7 mm (`crates/capsule-magnetics/README.md`).
//!
//! **Model.** With `y` the magnet's field per channel after the nominal calibration, background
//! and coil subtraction ([`crate::MagneticSetup::magnet_field`]), `b(p)` the field the solver's
//! magnet model predicts at pose `p`, and `psi` the global unknowns:
//!
//! ```text
//! y = b(p) + Phi psi + noise,   Phi[c] = [ I_1 k_1,c, ..., I_K k_K,c,  n_c ]
//! ```
//!
//! `psi = [s_1..s_K, B]`: each coil's relative table error `s_k` (`k_k,c` its tabulated field per
//! ampere along channel `c`, `I_k` its current) and the uniform background change `B` (T, world;
//! `n_c` the channel's direction). `psi` is estimated by least squares over the stream's fits
//! with the pose **marginalized** at each fit: linearizing at the fitted pose `p` (Jacobian `J`),
//! a sample adds `Phi^T (I - P_J) Phi` to the information and `Phi^T (I - P_J) z` to its vector,
//! `z = y - b(p)`, `P_J = J (J^T J)^-1 J^T`, so only what no pose change can explain teaches it.
//! (Per-channel gains, offsets and axis errors are not in the model. A joint estimate of all of
//! them with the pose marginalized, 256 more unknowns for the 8 x 8 array, was built and
//! measured: over a 20 s session its posterior uncertainty is as large as the errors themselves
//! (0.6-1.4 deg on an axis, 0.3 % on a gain), and it made capsule-sim's clinical fits worse,
//! 3.0 against 1.6 mm; see the README.) Information is forgotten with the time constant
//! [`SelfCalConfig::memory_s`] (a drifting background is followed), a ridge prior
//! ([`SelfCalConfig::prior_sigmas`]) bounds what little data says, and a sample whose projected
//! residual is far beyond the running scale (an interference burst, a wrong fit) is down-weighted
//! (Huber). Before each fit the current `Phi psi` is removed from the readings: sample `n` is
//! corrected with what the samples before it taught (causal).

use nalgebra::{SMatrix, SVector, Vector3};

use crate::cylinder::cylinder_field_and_pose_jacobian;
use crate::dipole::{chart_centred_on, dipole_field_and_pose_jacobian};
use crate::error::{Error, Result};
use crate::setup::{MagneticSetup, Sample};
use crate::solver::{Estimate, FitStatus, MagnetModel, MomentModel};

/// Most coils whose table error is learnt; a setup with more coils has the first
/// [`MAX_SELFCAL_COILS`] calibrated.
pub const MAX_SELFCAL_COILS: usize = 8;
/// Global unknowns: the coils' scale errors, then the uniform background change.
const G: usize = MAX_SELFCAL_COILS + 3;
type Mat = SMatrix<f64, G, G>;
type GVec = SVector<f64, G>;

/// Settings of [`SelfCalibration`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SelfCalConfig {
    /// Memory of the estimate (s): information older than this is forgotten exponentially (> 0).
    pub memory_s: f64,
    /// Prior standard deviations: a coil table's relative error, the background change (T) (> 0).
    pub prior_sigmas: [f64; 2],
    /// The per-channel noise the information is weighted with (T, > 0).
    pub noise_sigma_t: f64,
    /// A sample whose projected residual RMS exceeds this many running scales is down-weighted
    /// (Huber, > 0).
    pub huber_k: f64,
    /// Fits learnt from before any correction is applied (the first ones barely determine the
    /// unknowns: one fit moved a coil's estimate by 0.7 %, and the demo's session lost 0.17 mm
    /// to that transient before this existed). 50 and 200 both remove that transient (demo
    /// ekf-vo 0.28 mm with either); 50 corrects the clinical world 1.5 s sooner (test split
    /// ekf-vo 1.698 against 1.731 mm with 200, 1.670 with none; models/README.md).
    pub warm_up_fits: u64,
}

impl Default for SelfCalConfig {
    /// Two minutes of memory; prior 5 % on a coil table, 20 uT on the background; 2 uT noise
    /// (the rig's); Huber at 3; 50 fits (0.5 s at 100 Hz) of warm-up.
    fn default() -> Self {
        Self { memory_s: 120.0, prior_sigmas: [0.05, 2e-5], noise_sigma_t: 2e-6, huber_k: 3.0, warm_up_fits: 50 }
    }
}

impl SelfCalConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<()> {
        let ok = |v: f64| v.is_finite() && v > 0.0;
        if !(ok(self.memory_s)
            && self.prior_sigmas.iter().all(|s| ok(*s))
            && ok(self.noise_sigma_t)
            && ok(self.huber_k))
        {
            return Err(Error::InvalidConfig("self-calibration settings must be finite and positive".into()));
        }
        Ok(())
    }
}

/// The self-calibration of one tracking stream; see the module docs.
#[derive(Debug, Clone)]
pub struct SelfCalibration {
    config: SelfCalConfig,
    channels: usize,
    /// Data information and vector (forgotten; the prior is added when solving).
    info: Mat,
    rhs: GVec,
    prior: GVec,
    psi: GVec,
    /// Running mean square of the projected residual per channel (T^2).
    scale2: f64,
    last_time_s: Option<f64>,
    updates: u64,
    /// Scratch.
    phi: Vec<GVec>,
    nominal: Vec<f64>,
}

impl SelfCalibration {
    /// A self-calibration for `setup`, knowing nothing yet.
    pub fn new(config: SelfCalConfig, setup: &MagneticSetup) -> Result<Self> {
        config.validate()?;
        let [coil, background] = config.prior_sigmas;
        let mut prior = GVec::zeros();
        for k in 0..MAX_SELFCAL_COILS {
            prior[k] = 1.0 / (coil * coil);
        }
        for i in 0..3 {
            prior[MAX_SELFCAL_COILS + i] = 1.0 / (background * background);
        }
        let n = setup.array().channel_count();
        Ok(Self {
            config,
            channels: n,
            info: Mat::zeros(),
            rhs: GVec::zeros(),
            prior,
            psi: GVec::zeros(),
            scale2: config.noise_sigma_t * config.noise_sigma_t,
            last_time_s: None,
            updates: 0,
            phi: vec![GVec::zeros(); n],
            nominal: std::vec::Vec::with_capacity(n),
        })
    }

    /// Channels it was sized for.
    pub fn channel_count(&self) -> usize {
        self.channels
    }

    /// Fits learnt from so far.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// The current estimate: each coil table's relative error (one per coil slot, up to
    /// [`MAX_SELFCAL_COILS`]; slots beyond the setup's coils stay 0) and the uniform background
    /// change (T, world).
    pub fn estimate(&self) -> ([f64; MAX_SELFCAL_COILS], Vector3<f64>) {
        let mut coils = [0.0; MAX_SELFCAL_COILS];
        coils.copy_from_slice(&self.psi.as_slice()[..MAX_SELFCAL_COILS]);
        let o = MAX_SELFCAL_COILS;
        (coils, Vector3::new(self.psi[o], self.psi[o + 1], self.psi[o + 2]))
    }

    /// `Phi` for `sample` into `self.phi`.
    fn regressors(&mut self, setup: &MagneticSetup, sample: &Sample<'_>) {
        let coils = setup.coil_count().min(MAX_SELFCAL_COILS).min(sample.currents.len());
        for (c, ch) in setup.array().channels().iter().enumerate() {
            let phi = &mut self.phi[c];
            *phi = GVec::zeros();
            for k in 0..coils {
                phi[k] = setup.coil_field(k).map_or(0.0, |f| f[c]) * sample.currents[k];
            }
            let n = ch.direction.into_inner();
            phi.fixed_rows_mut::<3>(MAX_SELFCAL_COILS).copy_from(&n);
        }
    }

    /// Checks `sample` as the setup does (its error is the setup's: a saturated reading stays
    /// refused even when the correction would bring it under full scale), keeps its nominal
    /// field for [`SelfCalibration::observe`], and writes its readings with the current
    /// correction removed (raw units, channel order) into `out`.
    pub fn correct_into(&mut self, setup: &MagneticSetup, sample: &Sample<'_>, out: &mut Vec<f64>) -> Result<()> {
        setup.magnet_field_into(sample, &mut self.nominal)?;
        self.regressors(setup, sample);
        out.clear();
        // Warm-up: the first fits barely determine the unknowns (one fit moved a coil's estimate
        // by 0.7 %), so nothing is removed until `warm_up_fits` have taught it.
        let warm = self.updates >= self.config.warm_up_fits;
        for (c, (ch, &raw)) in setup.array().channels().iter().zip(sample.readings).enumerate() {
            let correction = if warm { self.phi[c].dot(&self.psi) } else { 0.0 };
            out.push(if correction.is_finite() { raw - correction * ch.gain } else { raw });
        }
        Ok(())
    }

    /// Learns from the fit `estimate` of the sample last given to
    /// [`SelfCalibration::correct_into`] (whose nominal field it kept), taken at `time_s`
    /// (seconds, non-decreasing). Only fits that converged inside the workspace teach (`Ok`,
    /// `ResidualTooHigh`, `Ambiguous`).
    pub fn observe(
        &mut self,
        setup: &MagneticSetup,
        estimate: &Estimate,
        magnet: MagnetModel,
        moment: MomentModel,
        time_s: f64,
    ) {
        let usable = matches!(estimate.status, FitStatus::Ok | FitStatus::ResidualTooHigh | FitStatus::Ambiguous);
        if !usable || !time_s.is_finite() || self.last_time_s.is_some_and(|t| time_s < t) {
            return;
        }
        if self.nominal.len() != self.channels {
            return;
        }
        let pose = estimate.pose;
        let chart = chart_centred_on(&pose.axis);
        let theta = std::f64::consts::FRAC_PI_2;
        let n_pose = match moment {
            MomentModel::Known(_) => 5,
            MomentModel::Free => 6,
        };
        // `self.phi` holds this sample's regressors (computed by `correct_into`; they do not depend on the pose).
        // Accumulate J^T J, J^T Phi, J^T z, Phi^T Phi, Phi^T z, z^T z over the channels.
        let mut jtj = SMatrix::<f64, 6, 6>::zeros();
        let mut jtphi = SMatrix::<f64, 6, G>::zeros();
        let mut jtz = SVector::<f64, 6>::zeros();
        let mut phitphi = Mat::zeros();
        let mut phitz = GVec::zeros();
        let mut ztz = 0.0;
        for (c, ch) in setup.array().channels().iter().enumerate() {
            let (b, j) = match magnet {
                MagnetModel::PointDipole => {
                    dipole_field_and_pose_jacobian(&ch.position, &pose.position, &chart, theta, 0.0, pose.strength)
                }
                MagnetModel::Cylinder { radius, length } => cylinder_field_and_pose_jacobian(
                    &ch.position,
                    &pose.position,
                    &chart,
                    theta,
                    0.0,
                    pose.strength,
                    radius,
                    length,
                ),
            };
            let d = ch.direction.into_inner();
            let row = j.tr_mul(&d);
            let mut jrow = SVector::<f64, 6>::zeros();
            jrow.rows_mut(0, n_pose).copy_from(&row.rows(0, n_pose));
            let z = self.nominal[c] - d.dot(&b);
            let phi = self.phi[c];
            if !(z.is_finite() && jrow.iter().all(|v| v.is_finite())) {
                return;
            }
            jtj += jrow * jrow.transpose();
            jtphi += jrow * phi.transpose();
            jtz += jrow * z;
            phitphi += phi * phi.transpose();
            phitz += phi * z;
            ztz += z * z;
        }
        // Marginalize the pose (its unused sixth coordinate has a unit diagonal, no coupling).
        for i in n_pose..6 {
            jtj[(i, i)] = 1.0;
        }
        let Some(chol) = jtj.cholesky() else { return };
        let g_phi = chol.solve(&jtphi);
        let g_z = chol.solve(&jtz);
        let info = phitphi - jtphi.transpose() * g_phi;
        let rhs = phitz - jtphi.transpose() * g_z;
        // The projected residual's mean square per channel, after the current correction.
        let residual2 = ((ztz - jtz.dot(&g_z)) - 2.0 * rhs.dot(&self.psi) + self.psi.dot(&(info * self.psi)))
            / (self.channels.saturating_sub(n_pose).max(1)) as f64;
        if !residual2.is_finite() {
            return;
        }
        let scale2 = self.scale2;
        let k2 = self.config.huber_k * self.config.huber_k * scale2;
        let w = if residual2 > k2 { (k2 / residual2).sqrt() } else { 1.0 };
        const RATE: f64 = 1.0 / 200.0;
        let floor = 0.25 * self.config.noise_sigma_t * self.config.noise_sigma_t;
        self.scale2 = ((1.0 - RATE) * scale2 + RATE * residual2.min(100.0 * scale2)).max(floor);
        let dt = self.last_time_s.map_or(0.0, |t| time_s - t);
        self.last_time_s = Some(time_s);
        let forget = (-dt / self.config.memory_s).exp();
        let inv_noise2 = 1.0 / (self.config.noise_sigma_t * self.config.noise_sigma_t);
        self.info = self.info * forget + info * (w * inv_noise2);
        self.rhs = self.rhs * forget + rhs * (w * inv_noise2);
        let mut a = self.info;
        for i in 0..G {
            a[(i, i)] += self.prior[i];
        }
        if let Some(chol) = a.cholesky() {
            let psi = chol.solve(&self.rhs);
            if psi.iter().all(|v| v.is_finite()) {
                self.psi = psi;
            }
        }
        self.updates += 1;
    }
}

/// The part of a [`SelfCalibration`] that the samples taught (everything but its settings, its
/// sizes and its scratch): what a checkpoint carries ([`crate::track::TrackSession::checkpoint`]).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct SelfCalState {
    /// The forgotten data information, column-major (G x G).
    pub(crate) info: [f64; G * G],
    pub(crate) rhs: [f64; G],
    pub(crate) psi: [f64; G],
    pub(crate) scale2: f64,
    pub(crate) last_time_s: Option<f64>,
    pub(crate) updates: u64,
}

/// Number of global unknowns a [`SelfCalState`] holds.
pub(crate) const STATE_UNKNOWNS: usize = G;

impl SelfCalibration {
    /// Its learnt state.
    pub(crate) fn state(&self) -> SelfCalState {
        let mut info = [0.0; G * G];
        info.copy_from_slice(self.info.as_slice());
        let mut rhs = [0.0; G];
        rhs.copy_from_slice(self.rhs.as_slice());
        let mut psi = [0.0; G];
        psi.copy_from_slice(self.psi.as_slice());
        SelfCalState { info, rhs, psi, scale2: self.scale2, last_time_s: self.last_time_s, updates: self.updates }
    }

    /// Replaces its learnt state (the caller checked the values are finite).
    pub(crate) fn restore(&mut self, state: &SelfCalState) {
        self.info = Mat::from_column_slice(&state.info);
        self.rhs = GVec::from_column_slice(&state.rhs);
        self.psi = GVec::from_column_slice(&state.psi);
        self.scale2 = state.scale2;
        self.last_time_s = state.last_time_s;
        self.updates = state.updates;
    }

    /// Its settings.
    pub(crate) fn config(&self) -> &SelfCalConfig {
        &self.config
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::dipole::dipole_field;
    use crate::layout::SensorArray;
    use crate::setup::{Background, Coil};
    use crate::sim::{SimRng, magnet_channel_field};
    use crate::solver::{Localizer, LocalizerConfig, MagnetPose, Tracker, Workspace};
    use nalgebra::Unit;

    const STRENGTH: f64 = 0.25;

    /// Four actuation coils around the array, as a clinical rig has them.
    fn coils() -> Vec<Coil> {
        [(0.15, 0.0, 0.05), (-0.15, 0.0, 0.05), (0.0, 0.15, 0.05), (0.0, -0.15, 0.05)]
            .iter()
            .map(|&(x, y, z)| Coil::dipole(Vector3::new(x, y, z), Vector3::new(-x, -y, 0.0), 2.0))
            .collect()
    }

    /// A 20 s stream at 100 Hz of a magnet moving over the array, with the coils driven at
    /// their own frequencies, their true fields `1 + scale_errors[k]` times the table's, and the
    /// background changed by `background_change`; 2 uT noise. Returns the RMS position error
    /// (m) of the last 10 s of fits, and the tracker.
    fn run(scale_errors: [f64; 4], background_change: Vector3<f64>, calibrate: bool) -> (f64, Tracker) {
        let array = SensorArray::default_hall_8x8();
        let coils = coils();
        let setup = MagneticSetup::new(array.clone(), Background::None, &coils).unwrap();
        let config = LocalizerConfig::new(Workspace::default_above_grid(), MomentModel::Known(STRENGTH));
        let localizer = Localizer::new(config).unwrap();
        let mut tracker = if calibrate {
            Tracker::with_self_calibration(localizer, SelfCalConfig::default(), &setup).unwrap()
        } else {
            Tracker::new(localizer)
        };
        let mut rng = SimRng::new(7);
        let (mut sum2, mut count) = (0.0, 0);
        for j in 0..2000 {
            let t = j as f64 * 0.01;
            let truth = MagnetPose {
                position: Vector3::new(
                    0.02 * (0.3 * t).sin(),
                    0.015 * (0.21 * t).cos(),
                    0.06 + 0.01 * (0.17 * t).sin(),
                ),
                axis: Unit::new_normalize(Vector3::new((0.25 * t).sin(), 0.4 * (0.2 * t).cos(), 1.0)),
                strength: STRENGTH,
            };
            let currents: Vec<f64> = [0.37, 0.61, 0.83, 1.07]
                .iter()
                .enumerate()
                .map(|(k, f)| (1.0 + 0.1 * k as f64) * (f * t).sin())
                .collect();
            let field = magnet_channel_field(&array, &truth);
            let readings: Vec<f64> = array
                .channels()
                .iter()
                .enumerate()
                .map(|(c, ch)| {
                    let mut b = field[c] + ch.direction.dot(&background_change) + 2e-6 * rng.normal();
                    for (k, coil) in coils.iter().enumerate() {
                        let moment = coil.axis.normalize() * 2.0;
                        let per_ampere = ch.direction.dot(&dipole_field(&coil.position, &moment, &ch.position));
                        b += (1.0 + scale_errors[k]) * per_ampere * currents[k];
                    }
                    b
                })
                .collect();
            let e = tracker.update_at(&setup, &Sample::with_currents(&readings, &currents), t).unwrap();
            if t >= 10.0 {
                sum2 += (e.pose.position - truth.position).norm_squared();
                count += 1;
            }
        }
        ((sum2 / f64::from(count)).sqrt(), tracker)
    }

    #[test]
    fn learns_coil_table_errors_and_a_background_change_and_the_fits_recover() {
        let errors = [0.02, -0.015, 0.01, -0.005];
        let background = Vector3::new(3e-6, -2e-6, 4e-6);
        let (plain, _) = run(errors, background, false);
        let (calibrated, tracker) = run(errors, background, true);
        let (coils, b) = tracker.self_calibration().unwrap().estimate();
        for k in 0..4 {
            assert!((coils[k] - errors[k]).abs() < 1e-3, "coil {k}: learnt {} against {}", coils[k], errors[k]);
        }
        assert!(coils[4..].iter().all(|s| *s == 0.0), "unused coil slots stay 0: {coils:?}");
        // The default array measures only the normal (z) component: x and y of a uniform change
        // are not observable, and stay at the prior's 0.
        assert!((b.z - background.z).abs() < 0.3e-6, "background: learnt {b:?} against {background:?}");
        assert!(b.x.abs() < 1e-9 && b.y.abs() < 1e-9, "unobservable background components moved: {b:?}");
        assert!(calibrated < 0.5 * plain, "position RMS {calibrated} m with, {plain} m without");
    }

    #[test]
    fn a_calibrated_rig_stays_calibrated() {
        let (plain, _) = run([0.0; 4], Vector3::zeros(), false);
        let (calibrated, tracker) = run([0.0; 4], Vector3::zeros(), true);
        let (coils, b) = tracker.self_calibration().unwrap().estimate();
        assert!(coils.iter().all(|s| s.abs() < 5e-4), "{coils:?}");
        assert!(b.norm() < 0.3e-6, "{b:?}");
        assert!(calibrated < 1.1 * plain, "position RMS {calibrated} m with, {plain} m without");
    }

    /// A calibrated stream still refuses what the setup refuses, and goes on after it.
    #[test]
    fn bad_samples_stay_refused_with_the_calibration_on() {
        let (_, mut tracker) = run([0.02, -0.015, 0.01, -0.005], Vector3::zeros(), true);
        let setup = MagneticSetup::new(SensorArray::default_hall_8x8(), Background::None, &coils()).unwrap();
        let currents = [1.0, 1.1, 1.2, 1.3];
        let mut readings = vec![1e-4; 64];
        readings[5] = 0.01; // the default array's full scale: saturated
        let e = tracker.update_at(&setup, &Sample::with_currents(&readings, &currents), 20.0).unwrap_err();
        assert!(matches!(e, Error::Saturated { channel: 5, .. }), "{e:?}");
        readings[5] = f64::NAN;
        assert!(matches!(
            tracker.update_at(&setup, &Sample::with_currents(&readings, &currents), 20.01),
            Err(Error::NonFiniteReading { channel: 5, .. })
        ));
        assert!(tracker.update_at(&setup, &Sample::with_currents(&readings[..10], &currents), 20.02).is_err());
        assert!(tracker.update_at(&setup, &Sample::with_currents(&[1e-4; 64], &currents[..2]), 20.03).is_err());
    }

    #[test]
    fn bad_settings_are_refused() {
        let setup = MagneticSetup::bare(SensorArray::default_hall_8x8());
        for bad in [
            SelfCalConfig { memory_s: 0.0, ..SelfCalConfig::default() },
            SelfCalConfig { prior_sigmas: [f64::NAN, 1e-5], ..SelfCalConfig::default() },
            SelfCalConfig { noise_sigma_t: -1.0, ..SelfCalConfig::default() },
            SelfCalConfig { huber_k: f64::INFINITY, ..SelfCalConfig::default() },
        ] {
            assert!(SelfCalibration::new(bad, &setup).is_err(), "{bad:?}");
        }
    }
}
