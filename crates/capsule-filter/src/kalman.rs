//! `MagneticKalman`: a causal constant-velocity Kalman filter over the magnetic fixes.
//!
//! **State** (10 error coordinates): position `p` and velocity `v` (world, m and m/s), the
//! moment axis `u` on the unit sphere and its rate `r` (the axis tip's velocity, tangent to the
//! sphere, rad/s). The axis is kept as a unit vector with a tangent basis `[t_a, t_b]`; its error
//! `(e_a, e_b)` and the rate's coordinates live in that basis. Order
//! `[p(3), v(3), e_a, e_b, r_a, r_b]`.
//!
//! **Why an axis rate and not a random walk.** The capsule turns smoothly (the trajectories are
//! closed-form, and a real capsule is dragged by peristalsis or a steering magnet): between
//! fixes 10 ms apart the axis moves along a great circle at a nearly constant rate, so a
//! constant-rate model predicts it without lag, where a random walk lags the motion by about
//! `sigma / sqrt(q)` and needs a larger noise to follow it, which filters less. The prediction
//! rotates `u` and `r` about `u x r` (parallel transport along the geodesic), and the basis with
//! them, so the covariance's coordinates stay valid to first order.
//!
//! **Noise.** Continuous white acceleration of power spectral density `accel_psd` (m^2/s^3)
//! per axis on `(p, v)`, and `axis_accel_psd` (rad^2/s^3) per tangent direction on `(e, r)`:
//! the discrete block `q [dt^3/3, dt^2/2; dt^2/2, dt]`. Each fix is weighted by its own
//! covariance (flagged fits with `flagged_sigma_scale`^2 times it), its axis part carried into
//! the filter's basis.
//!
//! **Gating.** An innovation whose squared Mahalanobis distance exceeds `gate_chi2` (the 0.999
//! quantile of chi-square with 5 degrees of freedom by default) is dropped. Between fixes (gaps,
//! dropped or refused fits) the filter predicts only, so its covariance grows and the gate opens
//! by itself; after `max_consecutive_rejections` rejected fixes in a row the filter restarts
//! from the next one (it was lost, or the motion broke the model).

use capsule_geometry::Pose;
use nalgebra::{Matrix2, Matrix3, SMatrix, SVector, Unit, UnitQuaternion, Vector3};

use crate::error::{FilterError, Result};
use crate::input::{MagneticFix, basis_change, check_pose, finite_time, tangent_basis, transport};
use crate::linalg::{Gated, chi2_999, gated_update};
use crate::pose::camera_pose_from_magnet;

/// Error-state dimension.
pub const KALMAN_DIM: usize = 10;
type Mat = SMatrix<f64, KALMAN_DIM, KALMAN_DIM>;
type Vec10 = SVector<f64, KALMAN_DIM>;

/// Settings of [`MagneticKalman`]. `Default` holds the values tuned by
/// `examples/filter_eval.rs` on simulated sessions (see the crate's README).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KalmanConfig {
    /// White-acceleration power spectral density of the position, m^2/s^3 per axis.
    pub accel_psd: f64,
    /// White angular-acceleration power spectral density of the axis, rad^2/s^3 per direction.
    pub axis_accel_psd: f64,
    /// A flagged fix's sigmas are multiplied by this (its covariance by the square), >= 1.
    pub flagged_sigma_scale: f64,
    /// Squared Mahalanobis distance above which a fix is dropped (> 0; infinity disables).
    pub gate_chi2: f64,
    /// Rejected fixes in a row after which the filter restarts from the next fix (>= 1).
    pub max_consecutive_rejections: u32,
    /// Initial standard deviations: position (m), velocity (m/s), axis (rad), axis rate (rad/s).
    pub initial_sigmas: [f64; 4],
}

/// Tuned defaults (README: `filter_eval --tune`).
pub const DEFAULT_KALMAN_ACCEL_PSD: f64 = 1e-5;
/// Tuned default of [`KalmanConfig::axis_accel_psd`].
pub const DEFAULT_KALMAN_AXIS_ACCEL_PSD: f64 = 3.162e-2;

impl Default for KalmanConfig {
    fn default() -> Self {
        Self {
            accel_psd: DEFAULT_KALMAN_ACCEL_PSD,
            axis_accel_psd: DEFAULT_KALMAN_AXIS_ACCEL_PSD,
            flagged_sigma_scale: 1.0,
            gate_chi2: chi2_999::DOF5,
            max_consecutive_rejections: 25,
            initial_sigmas: [0.002, 0.02, 0.05, 0.5],
        }
    }
}

impl KalmanConfig {
    /// Checks every field, naming the one at fault.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &'static str, reason: &str| Err(FilterError::InvalidConfig { field, reason: reason.into() });
        if !(self.accel_psd.is_finite() && self.accel_psd > 0.0) {
            return bad("accel_psd", "must be finite and > 0");
        }
        if !(self.axis_accel_psd.is_finite() && self.axis_accel_psd > 0.0) {
            return bad("axis_accel_psd", "must be finite and > 0");
        }
        if !(self.flagged_sigma_scale.is_finite() && self.flagged_sigma_scale >= 1.0) {
            return bad("flagged_sigma_scale", "must be finite and >= 1");
        }
        if self.gate_chi2.is_nan() || self.gate_chi2 <= 0.0 {
            return bad("gate_chi2", "must be > 0 (infinity disables the gate)");
        }
        if self.max_consecutive_rejections == 0 {
            return bad("max_consecutive_rejections", "must be >= 1");
        }
        if !self.initial_sigmas.iter().all(|s| s.is_finite() && *s > 0.0) {
            return bad("initial_sigmas", "must be finite and > 0");
        }
        Ok(())
    }
}

/// What an update did with a fix.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum UpdateOutcome {
    /// The filter had no state: it starts from this measurement.
    Initialized,
    /// Used; the squared Mahalanobis distance of its innovation.
    Accepted { d2: f64 },
    /// Dropped by the gate.
    Rejected { d2: f64 },
    /// Too many rejections in a row: the filter restarted from this measurement.
    Restarted,
}

/// A snapshot of the filter's estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KalmanState {
    /// Time of the estimate, seconds.
    pub time_s: f64,
    /// Magnet position (m, world).
    pub position: Vector3<f64>,
    /// Velocity (m/s).
    pub velocity: Vector3<f64>,
    /// Moment axis.
    pub axis: Unit<Vector3<f64>>,
    /// Axis tip velocity (rad/s, tangent to the sphere at `axis`).
    pub axis_rate: Vector3<f64>,
    /// Tangent basis of the axis coordinates of `covariance`.
    pub tangent_basis: [Vector3<f64>; 2],
    /// Covariance, order `[p, v, e_a, e_b, r_a, r_b]`.
    pub covariance: SMatrix<f64, KALMAN_DIM, KALMAN_DIM>,
}

#[derive(Debug, Clone, Copy)]
struct Nominal {
    time_s: f64,
    p: Vector3<f64>,
    v: Vector3<f64>,
    u: Unit<Vector3<f64>>,
    r: Vector3<f64>,
    basis: [Vector3<f64>; 2],
    cov: Mat,
}

/// Constant-velocity Kalman filter on the magnet's position and axis; see the module docs.
#[derive(Debug, Clone)]
pub struct MagneticKalman {
    config: KalmanConfig,
    camera_from_magnet: Pose,
    state: Option<Nominal>,
    /// The camera orientation the roll is continued from.
    camera_rotation: UnitQuaternion<f64>,
    rejections: u32,
}

impl MagneticKalman {
    /// A filter with no state: the first fix initializes it, and the roll is seeded with the
    /// identity.
    pub fn new(config: KalmanConfig, camera_from_magnet: Pose) -> Result<Self> {
        config.validate()?;
        check_pose(&camera_from_magnet, "camera_from_magnet")?;
        Ok(Self { config, camera_from_magnet, state: None, camera_rotation: UnitQuaternion::identity(), rejections: 0 })
    }

    /// A filter started at a known camera pose at `time_s` (at rest, with the configured
    /// initial sigmas); the roll is continued from it.
    pub fn with_initial_pose(
        config: KalmanConfig,
        camera_from_magnet: Pose,
        time_s: f64,
        initial_camera: &Pose,
    ) -> Result<Self> {
        let mut f = Self::new(config, camera_from_magnet)?;
        let time_s = finite_time(time_s)?;
        check_pose(initial_camera, "initial camera pose")?;
        let magnet = initial_camera * camera_from_magnet;
        let u = Unit::new_normalize(magnet.rotation * Vector3::z());
        f.state = Some(f.fresh(time_s, magnet.translation.vector, u));
        f.camera_rotation = initial_camera.rotation;
        Ok(f)
    }

    fn fresh(&self, time_s: f64, p: Vector3<f64>, u: Unit<Vector3<f64>>) -> Nominal {
        let [sp, sv, su, sr] = self.config.initial_sigmas;
        let mut d = Vec10::zeros();
        for i in 0..3 {
            d[i] = sp * sp;
            d[3 + i] = sv * sv;
        }
        d[6] = su * su;
        d[7] = su * su;
        d[8] = sr * sr;
        d[9] = sr * sr;
        Nominal {
            time_s,
            p,
            v: Vector3::zeros(),
            u,
            r: Vector3::zeros(),
            basis: tangent_basis(&u),
            cov: Mat::from_diagonal(&d),
        }
    }

    /// The configuration.
    pub fn config(&self) -> &KalmanConfig {
        &self.config
    }

    /// Predicts to `time_s` without a measurement (a gap, or an output between fixes).
    pub fn predict(&mut self, time_s: f64) -> Result<()> {
        let time_s = finite_time(time_s)?;
        let Some(s) = self.state.as_mut() else { return Ok(()) };
        if time_s < s.time_s {
            return Err(FilterError::OutOfOrder { now: s.time_s, got: time_s });
        }
        let dt = time_s - s.time_s;
        if dt > 0.0 {
            propagate(s, dt, &self.config);
            self.camera_rotation =
                camera_pose_from_magnet(&s.p, &s.u, &self.camera_from_magnet, &self.camera_rotation).rotation;
        }
        Ok(())
    }

    /// Predicts to the fix's time and weighs it (or initializes from it).
    pub fn update(&mut self, fix: &MagneticFix) -> Result<UpdateOutcome> {
        let r5 = fix.weighted_covariance(self.config.flagged_sigma_scale);
        let Some(_) = self.state else {
            self.restart(fix, &r5);
            return Ok(UpdateOutcome::Initialized);
        };
        self.predict(fix.time_s)?;
        let Some(s) = self.state.as_mut() else { return Err(FilterError::Numerical("kalman state")) };
        // Innovation: position difference, and the geodesic from the predicted axis to the
        // fix's, in the filter's basis.
        let mut y = SVector::<f64, 5>::zeros();
        y.fixed_rows_mut::<3>(0).copy_from(&(fix.position - s.p));
        let w = log_sphere(&s.u, &fix.axis);
        y[3] = s.basis[0].dot(&w);
        y[4] = s.basis[1].dot(&w);
        let r = carry_covariance(&r5, &s.basis, &fix.tangent);
        let mut h = SMatrix::<f64, 5, KALMAN_DIM>::zeros();
        h.fixed_view_mut::<3, 3>(0, 0).copy_from(&Matrix3::identity());
        h.fixed_view_mut::<2, 2>(3, 6).copy_from(&Matrix2::identity());
        match gated_update(&s.cov, &h, &r, &y, self.config.gate_chi2, "kalman update")? {
            Gated::Rejected { d2 } => {
                self.rejections += 1;
                if self.rejections > self.config.max_consecutive_rejections {
                    self.restart(fix, &r5);
                    return Ok(UpdateOutcome::Restarted);
                }
                Ok(UpdateOutcome::Rejected { d2 })
            }
            Gated::Accepted { dx, p, d2 } => {
                self.rejections = 0;
                s.p += dx.fixed_rows::<3>(0);
                s.v += dx.fixed_rows::<3>(3);
                let e = s.basis[0] * dx[6] + s.basis[1] * dx[7];
                let new_u = rotate_along(&s.u, &e);
                let q = transport(&s.u, &new_u);
                s.basis = [q * s.basis[0], q * s.basis[1]];
                let r_new = q * s.r + s.basis[0] * dx[8] + s.basis[1] * dx[9];
                s.r = r_new - new_u.into_inner() * new_u.dot(&r_new);
                s.u = new_u;
                s.cov = p;
                self.camera_rotation =
                    camera_pose_from_magnet(&s.p, &s.u, &self.camera_from_magnet, &self.camera_rotation).rotation;
                Ok(UpdateOutcome::Accepted { d2 })
            }
        }
    }

    fn restart(&mut self, fix: &MagneticFix, r5: &nalgebra::Matrix5<f64>) {
        let mut s = self.fresh(fix.time_s, fix.position, fix.axis);
        s.basis = fix.tangent;
        s.cov.fixed_view_mut::<3, 3>(0, 0).copy_from(&r5.fixed_view::<3, 3>(0, 0));
        s.cov.fixed_view_mut::<2, 2>(6, 6).copy_from(&r5.fixed_view::<2, 2>(3, 3));
        s.cov.fixed_view_mut::<3, 2>(0, 6).copy_from(&r5.fixed_view::<3, 2>(0, 3));
        s.cov.fixed_view_mut::<2, 3>(6, 0).copy_from(&r5.fixed_view::<2, 3>(3, 0));
        self.camera_rotation =
            camera_pose_from_magnet(&s.p, &s.u, &self.camera_from_magnet, &self.camera_rotation).rotation;
        self.state = Some(s);
        self.rejections = 0;
    }

    /// The current estimate, if initialized.
    pub fn state(&self) -> Option<KalmanState> {
        self.state.map(|s| KalmanState {
            time_s: s.time_s,
            position: s.p,
            velocity: s.v,
            axis: s.u,
            axis_rate: s.r,
            tangent_basis: s.basis,
            covariance: s.cov,
        })
    }

    /// The camera pose through the hand-eye calibration, the roll carried by continuity
    /// ([`camera_pose_from_magnet`]) from the initial pose.
    pub fn camera_pose(&self) -> Option<Pose> {
        self.state.map(|s| camera_pose_from_magnet(&s.p, &s.u, &self.camera_from_magnet, &self.camera_rotation))
    }

    /// Everything the filter holds besides its configuration and hand-eye calibration: with
    /// [`MagneticKalman::from_carry`], the same filter in another process (fusion's session
    /// snapshots), bit for bit.
    pub fn carry(&self) -> KalmanCarry {
        KalmanCarry { state: self.state(), camera_rotation: self.camera_rotation, rejections: self.rejections }
    }

    /// The filter [`MagneticKalman::carry`] described. Values that are not finite, or a
    /// rotation or axis that is not unit, are refused (nothing from outside makes it panic).
    pub fn from_carry(config: KalmanConfig, camera_from_magnet: Pose, carry: &KalmanCarry) -> Result<Self> {
        let mut f = Self::new(config, camera_from_magnet)?;
        let unit = |n: f64| n.is_finite() && (n - 1.0).abs() < 1e-6;
        if !unit(carry.camera_rotation.quaternion().norm()) {
            return Err(FilterError::Degenerate("carried camera rotation"));
        }
        f.camera_rotation = carry.camera_rotation;
        f.rejections = carry.rejections;
        if let Some(s) = &carry.state {
            let finite = [s.position, s.velocity, s.axis_rate, s.tangent_basis[0], s.tangent_basis[1]]
                .iter()
                .all(|v| v.iter().all(|x| x.is_finite()))
                && s.covariance.iter().all(|x| x.is_finite())
                && s.time_s.is_finite();
            if !finite {
                return Err(FilterError::NonFinite("carried kalman state"));
            }
            if !unit(s.axis.norm()) {
                return Err(FilterError::Degenerate("carried axis"));
            }
            f.state = Some(Nominal {
                time_s: s.time_s,
                p: s.position,
                v: s.velocity,
                u: s.axis,
                r: s.axis_rate,
                basis: s.tangent_basis,
                cov: s.covariance,
            });
        }
        Ok(f)
    }
}

/// What [`MagneticKalman::carry`] returns: the estimate (if initialized), the camera rotation
/// the roll continues from, and the count of consecutive rejections.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KalmanCarry {
    pub state: Option<KalmanState>,
    pub camera_rotation: UnitQuaternion<f64>,
    pub rejections: u32,
}

/// The CV prediction of a nominal state and its covariance.
fn propagate(s: &mut Nominal, dt: f64, config: &KalmanConfig) {
    s.p += s.v * dt;
    let speed = s.r.norm();
    if speed * dt > 0.0 {
        let normal = s.u.cross(&s.r);
        if let Some(n) = Unit::try_new(normal, 1e-15) {
            let q = UnitQuaternion::from_axis_angle(&n, speed * dt);
            s.u = Unit::new_normalize(q * s.u.into_inner());
            s.r = q * s.r;
            s.basis = [q * s.basis[0], q * s.basis[1]];
        }
    }
    s.time_s += dt;
    let mut f = Mat::identity();
    for i in 0..3 {
        f[(i, 3 + i)] = dt;
    }
    f[(6, 8)] = dt;
    f[(7, 9)] = dt;
    let mut q = Mat::zeros();
    let (d3, d2) = (dt * dt * dt / 3.0, dt * dt / 2.0);
    for (i, j, psd) in [(0, 3, config.accel_psd), (1, 4, config.accel_psd), (2, 5, config.accel_psd)]
        .into_iter()
        .chain([(6, 8, config.axis_accel_psd), (7, 9, config.axis_accel_psd)])
    {
        q[(i, i)] = psd * d3;
        q[(i, j)] = psd * d2;
        q[(j, i)] = psd * d2;
        q[(j, j)] = psd * dt;
    }
    let p = f * s.cov * f.transpose() + q;
    s.cov = (p + p.transpose()) * 0.5;
}

/// The tangent vector at `from` of the geodesic to `to` (length = the angle between them).
pub(crate) fn log_sphere(from: &Unit<Vector3<f64>>, to: &Unit<Vector3<f64>>) -> Vector3<f64> {
    let c = from.dot(to).clamp(-1.0, 1.0);
    let perp = to.into_inner() - from.into_inner() * c;
    let s = perp.norm();
    if s < 1e-15 {
        // Equal, or exactly opposite: then any tangent direction, at length pi (so the gate
        // sees a half turn, not a perfect match).
        return if c > 0.0 { Vector3::zeros() } else { tangent_basis(from)[0] * std::f64::consts::PI };
    }
    perp * (s.atan2(c) / s)
}

/// `u` moved along the geodesic by the tangent vector `e`.
pub(crate) fn rotate_along(u: &Unit<Vector3<f64>>, e: &Vector3<f64>) -> Unit<Vector3<f64>> {
    let angle = e.norm();
    if angle < 1e-300 {
        return *u;
    }
    Unit::new_normalize(u.into_inner() * angle.cos() + e * (angle.sin() / angle))
}

/// A fix's covariance `[x, y, z, a, b]` (axis part in `from`'s basis) with its axis part
/// carried into the basis `to` (the two tangent planes are close: projection).
pub(crate) fn carry_covariance(
    c: &nalgebra::Matrix5<f64>,
    to: &[Vector3<f64>; 2],
    from: &[Vector3<f64>; 2],
) -> nalgebra::Matrix5<f64> {
    let mut t = nalgebra::Matrix5::<f64>::identity();
    t.fixed_view_mut::<2, 2>(3, 3).copy_from(&basis_change(to, from));
    let r = t * c * t.transpose();
    (r + r.transpose()) * 0.5
}
