//! `VisualMagneticEkf`: an error-state EKF on the camera pose fusing 5-DoF magnetic fixes with
//! visual-odometry increments.
//!
//! **Nominal state**: camera position `p` (world, m), orientation `R` (camera -> world),
//! velocity `v` (world, m/s), angular velocity `w` (camera frame, rad/s), a clone
//! `(p_k, R_k)` of the pose at the last keyframe, and the scale `s` of the visual odometry's
//! translations (1 for metric VO; monocular VO, or a network trained on other cameras, is off
//! by an unknown factor that the absolute magnetic positions make observable).
//!
//! **Error state** (19): `[dp, dtheta, dv, dw, dp_k, dtheta_k, ds]`, with **right** perturbations
//! of every rotation, `R = R_hat Exp(dtheta)`, everywhere (prediction, both measurements, the
//! increments' noise).
//!
//! **Motion model**: constant velocity and constant body angular rate, driven by white
//! acceleration (`accel_psd`, m^2/s^3) and white angular acceleration (`angular_accel_psd`,
//! rad^2/s^3). Prediction: `p += v dt`, `R = R Exp(w dt)`; `dtheta' = Exp(w dt)^T dtheta + dt dw`.
//!
//! **Magnetic fix** (5-DoF, absolute): with the hand-eye calibration `T_cm` (magnet -> camera),
//! `magnet position = p + R t_cm` and `magnet axis = R R_cm e_z`. Jacobians:
//! `d pos / d dp = I`, `d pos / d dtheta = -R [t_cm]x`, `d axis / d dtheta = -R [R_cm e_z]x`,
//! the axis residual taken as the geodesic from the predicted to the measured axis in a tangent
//! basis at the prediction. Rotation about the magnet axis leaves both unchanged: the fix says
//! nothing about that roll, as it should. The fix's gain is **observability-constrained**: its
//! components about the magnet axis (of the orientation, the angular rate and the clone's
//! orientation) are removed before it is applied, with the Joseph form keeping the covariance
//! that of the estimate. An unconstrained gain still turned the roll through the correlations
//! the linearization builds between tilt and roll, so the roll random-walked with the fits'
//! noise (5 deg in 10 s of a nearly still clinical session without a VO step).
//!
//! **Visual odometry** by stochastic cloning, not as the motion model: an increment relates two
//! keyframe poses 0.1-0.3 s apart while fixes arrive every 10 ms, so it cannot drive the
//! prediction at the Hall rate; and as a measurement between the cloned keyframe pose and the
//! current pose it is weighed against the fixes with both covariances, and gated like them. The
//! measurement is `dp = s R_k^T (p - p_k)` and `dR = R_k^T R`, Jacobians
//! `d dp / d dp = s R_k^T`, `d dp / d dp_k = -s R_k^T`, `d dp / d dtheta_k = s [R_k^T (p - p_k)]x`,
//! `d dp / d ds = R_k^T (p - p_k)`, `d dR / d dtheta = I`, `d dR / d dtheta_k = -dR^T`. The scale
//! is a random walk (`vo_scale_psd`). After each increment the current pose is
//! cloned as the next keyframe. This is what carries the roll about the magnet's axis.
//!
//! **Without vision** (no increment for `vision_timeout_s`), the roll about the magnet axis is
//! unobservable and the constant-rate model would let it wander; each fix then comes with a
//! pseudo-measurement `w . (R_cm e_z) = 0` of sigma `roll_rate_sigma` (the camera turns about
//! the magnet axis only as much as it must), which is the continuity rule of the magnetic-only
//! baseline and of [`crate::MagneticKalman`] written as a measurement.
//!
//! **Robustness**: Joseph-form updates, symmetrized covariances checked positive definite after
//! every update (an update that breaks it is undone and reported), chi-square gates, typed
//! errors for every non-finite or degenerate input. Static matrices only: no allocation per
//! step.

use capsule_geometry::{Pose, exp_so3, log_so3};
use nalgebra::{Matrix3, SMatrix, SVector, Translation3, Unit, UnitQuaternion, Vector3};

use crate::error::{FilterError, Result};
use crate::input::{MagneticFix, VoIncrement, check_pose, finite_time, skew, tangent_basis};
use crate::kalman::{UpdateOutcome, carry_covariance, log_sphere};
use crate::linalg::{Gated, chi2_999, constrained_update, gated_update};
use crate::pose::camera_pose_from_magnet;

/// Error-state dimension.
pub const EKF_DIM: usize = 19;
type Mat = SMatrix<f64, EKF_DIM, EKF_DIM>;

/// Tolerance when matching an increment's start to the clone's time, seconds.
const KEYFRAME_TIME_TOLERANCE_S: f64 = 1e-6;

/// Settings of [`VisualMagneticEkf`]. `Default` holds the values tuned by
/// `examples/filter_eval.rs` (see the crate's README).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EkfConfig {
    /// White-acceleration power spectral density, m^2/s^3 per axis.
    pub accel_psd: f64,
    /// White angular-acceleration power spectral density (camera frame), rad^2/s^3 per axis.
    pub angular_accel_psd: f64,
    /// A flagged fix's sigmas are multiplied by this, >= 1.
    pub flagged_sigma_scale: f64,
    /// Gate for magnetic fixes (squared Mahalanobis distance, 5 degrees of freedom).
    pub gate_fix_chi2: f64,
    /// Gate for visual-odometry increments (6 degrees of freedom).
    pub gate_vo_chi2: f64,
    /// Rejected fixes in a row after which the position and axis restart from the next fix
    /// (the roll, velocity and rates are kept).
    pub max_consecutive_rejections: u32,
    /// Initial standard deviations: position (m), orientation (rad), velocity (m/s), angular
    /// velocity (rad/s).
    pub initial_sigmas: [f64; 4],
    /// Initial standard deviation of the VO scale (about 1).
    pub vo_scale_sigma: f64,
    /// Random-walk power spectral density of the VO scale, 1/s.
    pub vo_scale_psd: f64,
    /// Without an increment for this long (s), the zero roll-rate pseudo-measurement is applied.
    pub vision_timeout_s: f64,
    /// Sigma of that pseudo-measurement, rad/s.
    pub roll_rate_sigma: f64,
    /// Sigma of the same pseudo-measurement while vision is present (rad/s; infinity: none). A
    /// prior that the capsule rarely turns about its own axis, weighed against the increments'
    /// rotation noise; tuned (README).
    pub roll_rate_sigma_with_vision: f64,
}

/// Tuned default of [`EkfConfig::accel_psd`].
pub const DEFAULT_EKF_ACCEL_PSD: f64 = 1e-5;
/// Tuned default of [`EkfConfig::roll_rate_sigma`].
pub const DEFAULT_EKF_ROLL_RATE_SIGMA: f64 = 1e-4;
/// Tuned default of [`EkfConfig::roll_rate_sigma_with_vision`].
pub const DEFAULT_EKF_ROLL_RATE_SIGMA_WITH_VISION: f64 = 1.0;
/// Tuned default of [`EkfConfig::angular_accel_psd`].
pub const DEFAULT_EKF_ANGULAR_ACCEL_PSD: f64 = 3.162e-2;

impl Default for EkfConfig {
    fn default() -> Self {
        Self {
            accel_psd: DEFAULT_EKF_ACCEL_PSD,
            angular_accel_psd: DEFAULT_EKF_ANGULAR_ACCEL_PSD,
            flagged_sigma_scale: 1.0,
            gate_fix_chi2: chi2_999::DOF5,
            gate_vo_chi2: chi2_999::DOF6,
            max_consecutive_rejections: 25,
            initial_sigmas: [0.002, 0.02, 0.02, 0.5],
            vo_scale_sigma: 0.3,
            vo_scale_psd: 1e-4,
            vision_timeout_s: 0.5,
            roll_rate_sigma: DEFAULT_EKF_ROLL_RATE_SIGMA,
            roll_rate_sigma_with_vision: DEFAULT_EKF_ROLL_RATE_SIGMA_WITH_VISION,
        }
    }
}

impl EkfConfig {
    /// Checks every field, naming the one at fault.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &'static str, reason: &str| Err(FilterError::InvalidConfig { field, reason: reason.into() });
        if !(self.accel_psd.is_finite() && self.accel_psd > 0.0) {
            return bad("accel_psd", "must be finite and > 0");
        }
        if !(self.angular_accel_psd.is_finite() && self.angular_accel_psd > 0.0) {
            return bad("angular_accel_psd", "must be finite and > 0");
        }
        if !(self.flagged_sigma_scale.is_finite() && self.flagged_sigma_scale >= 1.0) {
            return bad("flagged_sigma_scale", "must be finite and >= 1");
        }
        if !(self.gate_fix_chi2 > 0.0 && self.gate_vo_chi2 > 0.0) {
            return bad("gate_fix_chi2/gate_vo_chi2", "must be > 0 (infinity disables the gate)");
        }
        if self.max_consecutive_rejections == 0 {
            return bad("max_consecutive_rejections", "must be >= 1");
        }
        if !self.initial_sigmas.iter().all(|s| s.is_finite() && *s > 0.0) {
            return bad("initial_sigmas", "must be finite and > 0");
        }
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !(positive(self.vo_scale_sigma) && positive(self.vo_scale_psd)) {
            return bad("vo_scale_sigma/vo_scale_psd", "must be finite and > 0");
        }
        if !(self.vision_timeout_s >= 0.0 && positive(self.roll_rate_sigma)) {
            return bad("vision_timeout_s/roll_rate_sigma", "must be >= 0 (timeout, may be infinite) and > 0 (sigma)");
        }
        if self.roll_rate_sigma_with_vision.is_nan() || self.roll_rate_sigma_with_vision <= 0.0 {
            return bad("roll_rate_sigma_with_vision", "must be > 0 (infinity: no prior)");
        }
        Ok(())
    }
}

/// A snapshot of the EKF's estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EkfState {
    /// Time, seconds.
    pub time_s: f64,
    /// Camera pose (camera -> world).
    pub pose: Pose,
    /// Velocity (world, m/s).
    pub velocity: Vector3<f64>,
    /// Angular velocity (camera frame, rad/s).
    pub angular_velocity: Vector3<f64>,
    /// Covariance of `[dp, dtheta]` (right perturbation).
    pub pose_covariance: SMatrix<f64, 6, 6>,
    /// The VO translation scale and its standard deviation.
    pub vo_scale: (f64, f64),
}

/// The nominal state and its covariance (copied whole so an update can be undone).
#[derive(Debug, Clone, Copy)]
struct Nominal {
    time_s: f64,
    p: Vector3<f64>,
    rot: UnitQuaternion<f64>,
    v: Vector3<f64>,
    w: Vector3<f64>,
    clone: Option<(f64, Vector3<f64>, UnitQuaternion<f64>)>,
    scale: f64,
    /// Time of the last increment (or of the start).
    last_vo: f64,
    cov: Mat,
}

/// Error-state EKF on the camera pose; see the module documentation.
#[derive(Debug, Clone)]
pub struct VisualMagneticEkf {
    config: EkfConfig,
    /// Magnet position in the camera frame (`t_cm`) and axis in the camera frame (`R_cm e_z`).
    t_cm: Vector3<f64>,
    m_c: Vector3<f64>,
    camera_from_magnet: Pose,
    s: Nominal,
    rejections: u32,
}

impl VisualMagneticEkf {
    /// Starts at a known camera pose at `time_s`, at rest, with the configured initial sigmas;
    /// the pose is cloned as the first keyframe.
    pub fn new(config: EkfConfig, camera_from_magnet: Pose, time_s: f64, initial_camera: &Pose) -> Result<Self> {
        config.validate()?;
        check_pose(&camera_from_magnet, "camera_from_magnet")?;
        check_pose(initial_camera, "initial camera pose")?;
        let time_s = finite_time(time_s)?;
        let [sp, sr, sv, sw] = config.initial_sigmas;
        let mut d = SVector::<f64, EKF_DIM>::zeros();
        for i in 0..3 {
            d[i] = sp * sp;
            d[3 + i] = sr * sr;
            d[6 + i] = sv * sv;
            d[9 + i] = sw * sw;
        }
        d[18] = config.vo_scale_sigma * config.vo_scale_sigma;
        let mut s = Nominal {
            time_s,
            p: initial_camera.translation.vector,
            rot: initial_camera.rotation,
            v: Vector3::zeros(),
            w: Vector3::zeros(),
            clone: None,
            scale: 1.0,
            last_vo: time_s,
            cov: Mat::from_diagonal(&d),
        };
        clone_pose(&mut s);
        Ok(Self {
            config,
            t_cm: camera_from_magnet.translation.vector,
            m_c: camera_from_magnet.rotation * Vector3::z(),
            camera_from_magnet,
            s,
            rejections: 0,
        })
    }

    /// Starts from a first fix when no initial pose is known: the roll about the axis is the
    /// closest to the identity and its sigma is 180 degrees (only vision can then fix it, up
    /// to the unobservable absolute roll).
    pub fn from_fix(config: EkfConfig, camera_from_magnet: Pose, fix: &MagneticFix) -> Result<Self> {
        check_pose(&camera_from_magnet, "camera_from_magnet")?;
        let pose = camera_pose_from_magnet(&fix.position, &fix.axis, &camera_from_magnet, &UnitQuaternion::identity());
        let mut f = Self::new(config, camera_from_magnet, fix.time_s, &pose)?;
        let roll_axis = pose.rotation.inverse() * fix.axis.into_inner();
        let roll = roll_axis * roll_axis.transpose() * (std::f64::consts::PI * std::f64::consts::PI);
        let mut rot_block = f.s.cov.fixed_view::<3, 3>(3, 3).into_owned();
        rot_block += roll;
        f.s.cov.fixed_view_mut::<3, 3>(3, 3).copy_from(&rot_block);
        clone_pose(&mut f.s);
        Ok(f)
    }

    /// The configuration.
    pub fn config(&self) -> &EkfConfig {
        &self.config
    }

    /// Predicts to `time_s` (no measurement).
    pub fn predict(&mut self, time_s: f64) -> Result<()> {
        let time_s = finite_time(time_s)?;
        if time_s < self.s.time_s {
            return Err(FilterError::OutOfOrder { now: self.s.time_s, got: time_s });
        }
        let dt = time_s - self.s.time_s;
        if dt > 0.0 {
            propagate(&mut self.s, dt, &self.config);
        }
        Ok(())
    }

    /// The predicted magnetic measurement (magnet position, axis) of the current state.
    fn predicted_magnet(&self) -> (Vector3<f64>, Unit<Vector3<f64>>) {
        magnet_of(&self.s.p, &self.s.rot, &self.t_cm, &self.m_c)
    }

    /// The 5x18 Jacobian of the magnetic measurement `[position; axis in basis]`.
    fn magnetic_jacobian(&self, basis: &[Vector3<f64>; 2]) -> SMatrix<f64, 5, EKF_DIM> {
        magnetic_jacobian(&self.s.rot, &self.t_cm, &self.m_c, basis)
    }

    /// Predicts to the fix's time and weighs it.
    pub fn update_fix(&mut self, fix: &MagneticFix) -> Result<UpdateOutcome> {
        self.predict(fix.time_s)?;
        let r5 = fix.weighted_covariance(self.config.flagged_sigma_scale);
        let (pos, axis) = self.predicted_magnet();
        let basis = tangent_basis(&axis);
        let mut y = SVector::<f64, 5>::zeros();
        y.fixed_rows_mut::<3>(0).copy_from(&(fix.position - pos));
        let g = log_sphere(&axis, &fix.axis);
        y[3] = basis[0].dot(&g);
        y[4] = basis[1].dot(&g);
        let r = carry_covariance(&r5, &basis, &fix.tangent);
        let h = self.magnetic_jacobian(&basis);
        let m_c = self.m_c;
        let keep_roll = |k: &mut SMatrix<f64, EKF_DIM, 5>| without_roll(k, &m_c);
        match constrained_update(&self.s.cov, &h, &r, &y, self.config.gate_fix_chi2, "ekf magnetic update", keep_roll)?
        {
            Gated::Rejected { d2 } => {
                self.rejections += 1;
                if self.rejections > self.config.max_consecutive_rejections {
                    self.restart_from(fix, &r5);
                    return Ok(UpdateOutcome::Restarted);
                }
                Ok(UpdateOutcome::Rejected { d2 })
            }
            Gated::Accepted { dx, p, d2 } => {
                self.rejections = 0;
                inject(&mut self.s, &dx, p);
                let sigma = if self.s.time_s - self.s.last_vo > self.config.vision_timeout_s {
                    self.config.roll_rate_sigma
                } else {
                    self.config.roll_rate_sigma_with_vision
                };
                if sigma.is_finite() {
                    self.roll_rate_prior(sigma)?;
                }
                Ok(UpdateOutcome::Accepted { d2 })
            }
        }
    }

    /// The zero roll-rate pseudo-measurement (see the module documentation).
    fn roll_rate_prior(&mut self, sigma: f64) -> Result<()> {
        let mut h = SMatrix::<f64, 1, EKF_DIM>::zeros();
        h.fixed_view_mut::<1, 3>(0, 9).copy_from(&self.m_c.transpose());
        let y = SVector::<f64, 1>::new(-self.s.w.dot(&self.m_c));
        let r = SMatrix::<f64, 1, 1>::new(sigma * sigma);
        if let Gated::Accepted { dx, p, .. } = gated_update(&self.s.cov, &h, &r, &y, f64::INFINITY, "ekf roll prior")? {
            inject(&mut self.s, &dx, p);
        }
        Ok(())
    }

    /// Lost: the position and axis jump to the fix (roll kept by continuity), velocities are
    /// zeroed and the covariance restarted.
    fn restart_from(&mut self, fix: &MagneticFix, r5: &nalgebra::Matrix5<f64>) {
        let pose = camera_pose_from_magnet(&fix.position, &fix.axis, &self.camera_from_magnet, &self.s.rot);
        let sigma_p = r5.fixed_view::<3, 3>(0, 0).diagonal().max().sqrt();
        let [_, sr, sv, sw] = self.config.initial_sigmas;
        let mut d = SVector::<f64, EKF_DIM>::zeros();
        for i in 0..3 {
            d[i] = sigma_p * sigma_p;
            d[3 + i] = sr * sr;
            d[6 + i] = sv * sv;
            d[9 + i] = sw * sw;
        }
        d[18] = self.s.cov[(18, 18)];
        self.s.p = pose.translation.vector;
        self.s.rot = pose.rotation;
        self.s.v = Vector3::zeros();
        self.s.w = Vector3::zeros();
        self.s.cov = Mat::from_diagonal(&d);
        clone_pose(&mut self.s);
        self.rejections = 0;
    }

    /// Clones the pose at `time_s` (predicting to it) as the keyframe the next increment starts
    /// from. Not needed between consecutive increments (each update re-clones).
    pub fn set_keyframe(&mut self, time_s: f64) -> Result<()> {
        self.predict(time_s)?;
        clone_pose(&mut self.s);
        Ok(())
    }

    /// Time of the keyframe clone, if any.
    pub fn keyframe_time(&self) -> Option<f64> {
        self.s.clone.map(|c| c.0)
    }

    /// Weighs an increment from the cloned keyframe (`increment.t0` must be its time) to
    /// `increment.t1` (predicting to it), then clones the pose at `t1` for the next one. A gated
    /// increment still re-clones, so the next increment can be used. After a restart (the
    /// filter lost the fixes and jumped to them) the clone is the restart's pose, and an
    /// increment from an older keyframe is a [`FilterError::KeyframeMismatch`]: call
    /// [`Self::set_keyframe`] at the increment's end and go on.
    pub fn update_vo(&mut self, increment: &VoIncrement) -> Result<UpdateOutcome> {
        let Some((tk, pk, rk)) = self.s.clone else {
            return Err(FilterError::KeyframeMismatch { clone: None, got: increment.t0 });
        };
        if (tk - increment.t0).abs() > KEYFRAME_TIME_TOLERANCE_S {
            return Err(FilterError::KeyframeMismatch { clone: Some(tk), got: increment.t0 });
        }
        self.predict(increment.t1)?;
        let (dp_hat, dr_hat) = relative_of(&pk, &rk, &self.s.p, &self.s.rot);
        let mut y = SVector::<f64, 6>::zeros();
        y.fixed_rows_mut::<3>(0).copy_from(&(increment.relative.translation.vector - dp_hat * self.s.scale));
        y.fixed_rows_mut::<3>(3).copy_from(&log_so3(&(dr_hat.inverse() * increment.relative.rotation)));
        let h = vo_jacobian(&rk, &dp_hat, &dr_hat, self.s.scale);
        self.s.last_vo = self.s.time_s;
        let outcome = match gated_update(
            &self.s.cov,
            &h,
            &increment.covariance,
            &y,
            self.config.gate_vo_chi2,
            "ekf vo update",
        )? {
            Gated::Rejected { d2 } => UpdateOutcome::Rejected { d2 },
            Gated::Accepted { dx, p, d2 } => {
                inject(&mut self.s, &dx, p);
                UpdateOutcome::Accepted { d2 }
            }
        };
        clone_pose(&mut self.s);
        Ok(outcome)
    }

    /// The current camera pose.
    pub fn camera_pose(&self) -> Pose {
        Pose::from_parts(Translation3::from(self.s.p), self.s.rot)
    }

    /// The current estimate with the pose covariance.
    pub fn state(&self) -> EkfState {
        EkfState {
            time_s: self.s.time_s,
            pose: self.camera_pose(),
            velocity: self.s.v,
            angular_velocity: self.s.w,
            pose_covariance: self.s.cov.fixed_view::<6, 6>(0, 0).into_owned(),
            vo_scale: (self.s.scale, self.s.cov[(18, 18)].sqrt()),
        }
    }

    /// The whole error-state covariance `[dp, dtheta, dv, dw, dp_k, dtheta_k, ds]`.
    pub fn covariance(&self) -> SMatrix<f64, EKF_DIM, EKF_DIM> {
        self.s.cov
    }
}

/// Magnet position and axis of a camera pose.
fn magnet_of(
    p: &Vector3<f64>,
    rot: &UnitQuaternion<f64>,
    t_cm: &Vector3<f64>,
    m_c: &Vector3<f64>,
) -> (Vector3<f64>, Unit<Vector3<f64>>) {
    (p + rot * t_cm, Unit::new_normalize(rot * m_c))
}

fn magnetic_jacobian(
    rot: &UnitQuaternion<f64>,
    t_cm: &Vector3<f64>,
    m_c: &Vector3<f64>,
    basis: &[Vector3<f64>; 2],
) -> SMatrix<f64, 5, EKF_DIM> {
    let r = rot.to_rotation_matrix().into_inner();
    let mut h = SMatrix::<f64, 5, EKF_DIM>::zeros();
    h.fixed_view_mut::<3, 3>(0, 0).copy_from(&Matrix3::identity());
    h.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-r * skew(t_cm)));
    let du = -r * skew(m_c);
    for (row, t) in basis.iter().enumerate() {
        h.fixed_view_mut::<1, 3>(3 + row, 3).copy_from(&(t.transpose() * du));
    }
    h
}

/// The relative pose `(R_k^T (p - p_k), R_k^T R)`.
fn relative_of(
    pk: &Vector3<f64>,
    rk: &UnitQuaternion<f64>,
    p: &Vector3<f64>,
    rot: &UnitQuaternion<f64>,
) -> (Vector3<f64>, UnitQuaternion<f64>) {
    (rk.inverse() * (p - pk), rk.inverse() * rot)
}

/// The 6x19 Jacobian of the increment `[s dp; dR]`; `dp` unscaled.
fn vo_jacobian(
    rk: &UnitQuaternion<f64>,
    dp: &Vector3<f64>,
    dr: &UnitQuaternion<f64>,
    scale: f64,
) -> SMatrix<f64, 6, EKF_DIM> {
    let rk_t = rk.to_rotation_matrix().into_inner().transpose();
    let dr_t = dr.to_rotation_matrix().into_inner().transpose();
    let mut h = SMatrix::<f64, 6, EKF_DIM>::zeros();
    h.fixed_view_mut::<3, 3>(0, 0).copy_from(&(rk_t * scale));
    h.fixed_view_mut::<3, 3>(0, 12).copy_from(&(-rk_t * scale));
    h.fixed_view_mut::<3, 3>(0, 15).copy_from(&(skew(dp) * scale));
    h.fixed_view_mut::<3, 1>(0, 18).copy_from(dp);
    h.fixed_view_mut::<3, 3>(3, 3).copy_from(&Matrix3::identity());
    h.fixed_view_mut::<3, 3>(3, 15).copy_from(&(-dr_t));
    h
}

/// Removes from a fix's gain every correction about the magnet's axis `m_c` (camera frame) of
/// the orientation, the angular rate and the keyframe clone's orientation (error-state rows
/// 3-5, 9-11, 15-17; right perturbations, so the axis is `m_c` in each): a 5-DoF fix cannot
/// observe that roll, and an unconstrained gain corrects it anyway through the correlations
/// the linearization builds (the tilt and the roll mix as the state turns), so each noisy fix
/// nudged the roll and the roll random-walked with the fits' noise.
fn without_roll<const M: usize>(k: &mut SMatrix<f64, EKF_DIM, M>, m_c: &Vector3<f64>) {
    for block in [3usize, 9, 15] {
        let mut rows = k.fixed_view_mut::<3, M>(block, 0);
        let along = m_c.transpose() * &rows;
        rows -= m_c * along;
    }
}

/// Clones the current pose into the keyframe slot, with its covariance and correlations.
fn clone_pose(s: &mut Nominal) {
    s.clone = Some((s.time_s, s.p, s.rot));
    let pose_rows = s.cov.fixed_view::<6, EKF_DIM>(0, 0).into_owned();
    s.cov.fixed_view_mut::<6, EKF_DIM>(12, 0).copy_from(&pose_rows);
    let pose_cols = s.cov.fixed_view::<EKF_DIM, 6>(0, 0).into_owned();
    s.cov.fixed_view_mut::<EKF_DIM, 6>(0, 12).copy_from(&pose_cols);
    let block = s.cov.fixed_view::<6, 6>(0, 0).into_owned();
    s.cov.fixed_view_mut::<6, 6>(12, 12).copy_from(&block);
}

fn propagate(s: &mut Nominal, dt: f64, config: &EkfConfig) {
    let step = exp_so3(&(s.w * dt));
    s.p += s.v * dt;
    s.rot *= step;
    s.rot.renormalize();
    s.time_s += dt;
    let mut f = Mat::identity();
    let step_t = step.to_rotation_matrix().into_inner().transpose();
    f.fixed_view_mut::<3, 3>(3, 3).copy_from(&step_t);
    for i in 0..3 {
        f[(i, 6 + i)] = dt;
        f[(3 + i, 9 + i)] = dt;
    }
    let mut q = Mat::zeros();
    q[(18, 18)] = config.vo_scale_psd * dt;
    let (d3, d2) = (dt * dt * dt / 3.0, dt * dt / 2.0);
    for i in 0..3 {
        for (a, b, psd) in [(i, 6 + i, config.accel_psd), (3 + i, 9 + i, config.angular_accel_psd)] {
            q[(a, a)] = psd * d3;
            q[(a, b)] = psd * d2;
            q[(b, a)] = psd * d2;
            q[(b, b)] = psd * dt;
        }
    }
    let p = f * s.cov * f.transpose() + q;
    s.cov = (p + p.transpose()) * 0.5;
}

/// Applies an error-state correction (the clone's part moves the clone) and the new covariance.
/// The covariance is not re-projected for the reset (its Jacobian is I to first order).
fn inject(s: &mut Nominal, dx: &SVector<f64, EKF_DIM>, cov: Mat) {
    s.p += dx.fixed_rows::<3>(0);
    s.rot *= exp_so3(&dx.fixed_rows::<3>(3).into_owned());
    s.rot.renormalize();
    s.v += dx.fixed_rows::<3>(6);
    s.w += dx.fixed_rows::<3>(9);
    if let Some((_, pk, rk)) = s.clone.as_mut() {
        *pk += dx.fixed_rows::<3>(12);
        *rk *= exp_so3(&dx.fixed_rows::<3>(15).into_owned());
        rk.renormalize();
    }
    s.scale += dx[18];
    s.cov = cov;
}

#[cfg(test)]
pub(crate) mod testing {
    //! Hooks for the Jacobian checks.
    use super::*;

    /// The predicted magnet, the magnetic Jacobian and the tangent basis it uses.
    pub(crate) type Linearized = ((Vector3<f64>, Unit<Vector3<f64>>), SMatrix<f64, 5, EKF_DIM>, [Vector3<f64>; 2]);

    /// `(h_mag(x), H_mag)` at a pose, basis at the predicted axis.
    pub(crate) fn magnetic(
        p: &Vector3<f64>,
        rot: &UnitQuaternion<f64>,
        t_cm: &Vector3<f64>,
        m_c: &Vector3<f64>,
    ) -> Linearized {
        let m = magnet_of(p, rot, t_cm, m_c);
        let basis = tangent_basis(&m.1);
        (m, magnetic_jacobian(rot, t_cm, m_c, &basis), basis)
    }

    pub(crate) fn magnet(
        p: &Vector3<f64>,
        rot: &UnitQuaternion<f64>,
        t_cm: &Vector3<f64>,
        m_c: &Vector3<f64>,
    ) -> (Vector3<f64>, Unit<Vector3<f64>>) {
        magnet_of(p, rot, t_cm, m_c)
    }

    pub(crate) fn relative(
        pk: &Vector3<f64>,
        rk: &UnitQuaternion<f64>,
        p: &Vector3<f64>,
        rot: &UnitQuaternion<f64>,
        scale: f64,
    ) -> (Vector3<f64>, UnitQuaternion<f64>, SMatrix<f64, 6, EKF_DIM>) {
        let (dp, dr) = relative_of(pk, rk, p, rot);
        (dp * scale, dr, vo_jacobian(rk, &dp, &dr, scale))
    }
}
