//! Built-in estimators served as models of their own: `magnetic-kalman` runs
//! `capsule_filter::MagneticKalman` over the session's fitted magnetic poses (no network, no
//! model step). Measured on simulated sessions (capsule-filter's README) it is about three
//! times more accurate in translation than the raw latest fit or the fusion network.
//! `<bundle>+ekf` runs a network bundle as usual and feeds its keyframe poses, as visual
//! odometry, with every fit to capsule-filter's `OdometryEkf` (the `ekf-*` methods of
//! `capsule eval`): the estimate is the EKF's. `ekf-vo` asks the preprocessing service to run
//! the classical VO on the frames (`PreprocessConfig.classical_vo`) and weighs its steps with
//! every fit in capsule-filter's `ScaledVoEkf` (`capsule eval`'s `ekf-vo`, `capsule vo`): the
//! lowest translation and rotation ATE on the ideal world's test split (models/README.md).

use capsule_filter::{
    DEFAULT_CLASSICAL_VO_NOISE, EkfConfig, KalmanConfig, MagneticKalman, OdometryEkf, ScaledVoEkf, StepUse, VoNoise,
    classical_vo_ekf_config,
};
use capsule_geometry::Pose;
use capsule_proto::v1;
use nalgebra::{Matrix3, Matrix6, SMatrix, Unit, UnitQuaternion, Vector3};

use capsule_wire::magnetics::{magnetic_fix, magnetic_fix_at};

/// The version name of the magnetic Kalman filter.
pub const MAGNETIC_KALMAN: &str = "magnetic-kalman";
/// The version name of the classical VO + magnetic EKF.
pub const CLASSICAL_VO: &str = "ekf-vo";

/// What a session runs: a loaded network bundle or a built-in filter.
#[derive(Debug, Clone)]
pub enum Estimator {
    /// A network bundle (its steps go through the engine's batcher).
    Network(capsule_model::Model),
    /// `magnetic-kalman`.
    MagneticKalman,
    /// `<bundle>+ekf`: the bundle's poses as odometry in the EKF with the fits.
    OdometryEkf { model: capsule_model::Model, version: String },
    /// `ekf-vo`: the classical VO's steps (from the preprocessing service) in the EKF with the fits.
    ClassicalVo,
}

/// What names the EKF over a bundle: `<bundle version>+ekf`.
pub const EKF_SUFFIX: &str = "+ekf";

/// The served name of the EKF over the bundle `version`.
pub fn ekf_version(version: &str) -> String {
    format!("{version}{EKF_SUFFIX}")
}

impl Estimator {
    /// The version name estimates carry.
    pub fn version(&self) -> &str {
        match self {
            Self::Network(m) => m.version(),
            Self::MagneticKalman => MAGNETIC_KALMAN,
            Self::OdometryEkf { version, .. } => version,
            Self::ClassicalVo => CLASSICAL_VO,
        }
    }
}

/// One session's Kalman filter over its fits.
#[derive(Debug, Clone)]
pub struct KalmanTrack {
    hand_eye: Pose,
    filter: Option<MagneticKalman>,
    /// Time of the latest fix applied, seconds (older ones are skipped).
    last_s: Option<f64>,
}

impl KalmanTrack {
    /// A filter for a session with the hand-eye calibration `hand_eye` (not started yet).
    pub fn new(hand_eye: Pose) -> Self {
        Self { hand_eye, filter: None, last_s: None }
    }

    /// Whether the filter has started.
    pub fn started(&self) -> bool {
        self.filter.is_some()
    }

    /// Starts the filter at `camera` (the session's initial pose, or the first valid fit's
    /// with roll 0) at `time_s`. An unusable pose is an error sentence.
    pub fn start(&mut self, camera: &Pose, time_s: f64) -> Result<(), String> {
        let f = MagneticKalman::with_initial_pose(KalmanConfig::default(), self.hand_eye, time_s, camera)
            .map_err(|e| e.to_string())?;
        self.filter = Some(f);
        self.last_s = Some(time_s);
        Ok(())
    }

    /// Weighs one magnetic pose (skipped when the filter has not started, when the fit is not
    /// usable — rejected, diverged, no covariance — or when it is older than the last one).
    pub fn apply(&mut self, m: &v1::MagneticPose) {
        let Some(filter) = self.filter.as_mut() else { return };
        let Some(fix) = magnetic_fix(m) else { return };
        if self.last_s.is_some_and(|t| fix.time_s() < t) {
            return;
        }
        match filter.update(&fix) {
            Ok(_) => self.last_s = Some(fix.time_s()),
            Err(e) => tracing::debug!(sequence = m.sequence, error = %e, "magnetic fix not applied"),
        }
    }

    /// The filter, exactly, for a session snapshot.
    pub fn snapshot(&self) -> crate::resume::KalmanSnapshot {
        let mut out =
            crate::resume::KalmanSnapshot { started: self.filter.is_some(), last_s: self.last_s, ..Default::default() };
        if let Some(f) = &self.filter {
            let carry = f.carry();
            let q = carry.camera_rotation.quaternion();
            out.camera_rotation = vec![q.w, q.i, q.j, q.k];
            out.rejections = carry.rejections;
            if let Some(s) = carry.state {
                out.has_state = true;
                out.values.push(s.time_s);
                for v in
                    [s.position, s.velocity, s.axis.into_inner(), s.axis_rate, s.tangent_basis[0], s.tangent_basis[1]]
                {
                    out.values.extend(v.iter());
                }
                out.values.extend(s.covariance.iter());
            }
        }
        out
    }

    /// The filter a snapshot described (for a session with the hand-eye calibration
    /// `hand_eye`); an inconsistent snapshot is an error sentence.
    pub fn restore(hand_eye: Pose, s: &crate::resume::KalmanSnapshot) -> Result<Self, String> {
        let mut track = Self::new(hand_eye);
        track.last_s = s.last_s;
        if !s.started {
            return Ok(track);
        }
        let [w, x, y, z] = <[f64; 4]>::try_from(s.camera_rotation.as_slice())
            .map_err(|_| "the Kalman snapshot's camera rotation is not 4 numbers".to_string())?;
        let state = if s.has_state {
            let n = 1 + 6 * 3 + capsule_filter::KALMAN_DIM * capsule_filter::KALMAN_DIM;
            if s.values.len() != n {
                return Err(format!("the Kalman snapshot has {} values where {n} are expected", s.values.len()));
            }
            let v3 = |i: usize| Vector3::new(s.values[i], s.values[i + 1], s.values[i + 2]);
            Some(capsule_filter::KalmanState {
                time_s: s.values[0],
                position: v3(1),
                velocity: v3(4),
                axis: Unit::new_unchecked(v3(7)),
                axis_rate: v3(10),
                tangent_basis: [v3(13), v3(16)],
                covariance: nalgebra::SMatrix::from_column_slice(&s.values[19..]),
            })
        } else {
            None
        };
        let carry = capsule_filter::KalmanCarry {
            state,
            camera_rotation: UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(w, x, y, z)),
            rejections: s.rejections,
        };
        let filter =
            MagneticKalman::from_carry(KalmanConfig::default(), hand_eye, &carry).map_err(|e| e.to_string())?;
        track.filter = Some(filter);
        Ok(track)
    }

    /// The camera pose predicted to `time_s` (the filter itself is not moved), if started.
    pub fn camera_at(&self, time_s: f64) -> Option<Pose> {
        let mut f = self.filter.clone()?;
        if self.last_s.is_none_or(|t| time_s > t) {
            f.predict(time_s).ok()?;
        }
        f.camera_pose()
    }

    /// The covariance of the camera position predicted to `time_s` (the filter is not moved):
    /// the filter's magnet position and axis covariance carried through the hand-eye
    /// calibration to first order. Position only: the filter does not estimate the roll about
    /// the magnet's axis (it carries it), so it has no rotation covariance to give.
    pub fn covariance_at(&self, time_s: f64) -> Option<v1::PoseCovariance> {
        let mut f = self.filter.clone()?;
        if self.last_s.is_none_or(|t| time_s > t) {
            f.predict(time_s).ok()?;
        }
        let state = f.state()?;
        let camera = f.camera_pose()?;
        let rotation = camera.rotation;
        let [ta, tb] = state.tangent_basis;
        let position_of = |dp: Vector3<f64>, da: f64, db: f64| {
            let tangent = ta * da + tb * db;
            let angle = tangent.norm();
            let axis = if angle > 0.0 {
                Unit::new_normalize(state.axis.into_inner() * angle.cos() + tangent / angle * angle.sin())
            } else {
                state.axis
            };
            capsule_filter::camera_pose_from_magnet(&(state.position + dp), &axis, &self.hand_eye, &rotation)
                .translation
                .vector
        };
        // d camera position / d [p(3), e_a, e_b], central differences (the map is smooth).
        const H: f64 = 1e-6;
        let mut jacobian = SMatrix::<f64, 3, 5>::zeros();
        for k in 0..5 {
            let step = |h: f64| match k {
                0..=2 => position_of(Vector3::ith(k, h), 0.0, 0.0),
                3 => position_of(Vector3::zeros(), h, 0.0),
                _ => position_of(Vector3::zeros(), 0.0, h),
            };
            jacobian.set_column(k, &((step(H) - step(-H)) / (2.0 * H)));
        }
        // The filter's order is [p(3), v(3), e_a, e_b, r_a, r_b].
        let index = [0, 1, 2, 6, 7];
        let p5 = SMatrix::<f64, 5, 5>::from_fn(|r, c| state.covariance[(index[r], index[c])]);
        position_covariance(&(jacobian * p5 * jacobian.transpose()))
    }
}

/// Relative tolerance on a covariance's negative eigenvalues (rounding), of its largest one.
const PSD_TOLERANCE: f64 = 1e-9;

/// `c` symmetrized, if finite and positive semi-definite (to rounding).
fn checked_psd<const N: usize>(c: &SMatrix<f64, N, N>) -> Option<SMatrix<f64, N, N>> {
    if !c.iter().all(|v| v.is_finite()) {
        return None;
    }
    let c = (c + c.transpose()) * 0.5;
    let eigen = nalgebra::DMatrix::from_column_slice(N, N, c.as_slice()).symmetric_eigenvalues();
    let largest = eigen.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    eigen.iter().all(|&v| v >= -PSD_TOLERANCE * largest).then_some(c)
}

fn sigmas(c: &Matrix3<f64>) -> v1::Vector3 {
    let s = |i: usize| c[(i, i)].max(0.0).sqrt();
    v1::Vector3 { x: s(0), y: s(1), z: s(2) }
}

fn row_major<const N: usize>(c: &SMatrix<f64, N, N>) -> Vec<f64> {
    (0..N).flat_map(|r| (0..N).map(move |k| (r, k))).map(|(r, k)| c[(r, k)]).collect()
}

/// The wire form of a camera pose covariance over `[dp (world, m), dtheta (camera, rad, right
/// perturbation)]`; `None` when it is not finite and positive semi-definite (never sent made up).
pub fn pose_covariance(c: &Matrix6<f64>) -> Option<v1::PoseCovariance> {
    let c = checked_psd(c)?;
    let position: Matrix3<f64> = c.fixed_view::<3, 3>(0, 0).into_owned();
    let rotation: Matrix3<f64> = c.fixed_view::<3, 3>(3, 3).into_owned();
    Some(v1::PoseCovariance {
        pose: row_major(&c),
        position: row_major(&position),
        position_sigma_m: Some(sigmas(&position)),
        rotation_sigma_rad: Some(sigmas(&rotation)),
    })
}

/// The wire form of a camera position covariance alone (world, m^2); `None` as for
/// [`pose_covariance`].
pub fn position_covariance(c: &Matrix3<f64>) -> Option<v1::PoseCovariance> {
    let c = checked_psd(c)?;
    Some(v1::PoseCovariance {
        pose: Vec::new(),
        position: row_major(&c),
        position_sigma_m: Some(sigmas(&c)),
        rotation_sigma_rad: None,
    })
}

/// Weighs the magnetic pose `m` at `t` seconds with `update` unless it is older than `last_s`
/// or unusable; `last_s` moves to `t` when the filter took it.
fn weigh_fix(
    m: &v1::MagneticPose,
    t: f64,
    last_s: &mut f64,
    update: impl FnOnce(&capsule_filter::MagneticFix) -> capsule_filter::Result<()>,
) {
    if t < *last_s {
        return;
    }
    let Some(fix) = magnetic_fix_at(m, t) else { return };
    match update(&fix) {
        Ok(()) => *last_s = t,
        Err(e) => tracing::debug!(sequence = m.sequence, error = %e, "magnetic fix not applied"),
    }
}

/// One session's EKF over its fits and its network's keyframe poses. Times are seconds since
/// the session's first keyframe.
#[derive(Debug, Clone)]
pub struct OdometryTrack {
    hand_eye: Pose,
    filter: Option<OdometryEkf>,
    /// The first keyframe's timestamp, nanoseconds.
    t0_ns: u64,
    /// Time of the latest fix applied, seconds (older ones are skipped).
    last_s: f64,
}

impl OdometryTrack {
    /// A filter for a session with the hand-eye calibration `hand_eye` (not started yet).
    pub fn new(hand_eye: Pose) -> Self {
        Self { hand_eye, filter: None, t0_ns: 0, last_s: 0.0 }
    }

    fn seconds(&self, t_ns: u64) -> f64 {
        (i128::from(t_ns) - i128::from(self.t0_ns)) as f64 * 1e-9
    }

    /// Whether the filter has started.
    pub fn started(&self) -> bool {
        self.filter.is_some()
    }

    /// Starts at the camera pose `camera` at the keyframe `t_ns`, where the network's own pose
    /// is `odometry`. An unusable pose is an error sentence.
    pub fn start(&mut self, camera: &Pose, t_ns: u64, odometry: &Pose) -> Result<(), String> {
        let f = OdometryEkf::new(EkfConfig::default(), VoNoise::default(), self.hand_eye, 0.0, camera, Some(odometry))
            .map_err(|e| e.to_string())?;
        self.filter = Some(f);
        self.t0_ns = t_ns;
        self.last_s = 0.0;
        Ok(())
    }

    /// Weighs one magnetic pose (skipped before the start, when unusable, or when it is older
    /// than the filter).
    pub fn apply(&mut self, m: &v1::MagneticPose) {
        let t = self.seconds(m.timestamp_ns);
        let Some(filter) = self.filter.as_mut() else { return };
        weigh_fix(m, t, &mut self.last_s, |fix| filter.update_fix(fix).map(|_| ()));
    }

    /// A keyframe at `t_ns` whose network pose is `odometry` (`reset`: the network's pose was
    /// just reset there, so no increment is weighed): the filter's camera pose.
    pub fn keyframe(&mut self, t_ns: u64, odometry: &Pose, reset: bool) -> Result<Pose, String> {
        let t = self.seconds(t_ns).max(self.last_s);
        let filter = self.filter.as_mut().ok_or("the filter has not started")?;
        let pose = if reset { filter.restart_odometry(t, odometry) } else { filter.keyframe(t, Some(odometry)) }
            .map_err(|e| e.to_string())?;
        self.last_s = t;
        Ok(pose)
    }

    /// The covariance of the EKF's current camera pose (after [`OdometryTrack::keyframe`]: at
    /// that keyframe), if started.
    pub fn covariance(&self) -> Option<v1::PoseCovariance> {
        pose_covariance(&self.filter.as_ref()?.ekf().state().pose_covariance)
    }
}

/// Most VO events a keyframe may bring that fusion weighs (the preprocessing service sends at
/// most this many; a longer list keeps its newest, the first of them as a restart).
pub const MAX_VO_EVENTS_PER_KEYFRAME: usize = 64;

/// A VO step used within this many seconds makes an `ekf-vo` estimate `FUSED`; without one
/// the estimate is the fits' alone and says `MAGNETIC_ONLY`.
pub const VO_RECENT_S: f64 = 2.0;

/// One session's `ekf-vo` filter: the fits and the classical VO's events into
/// `capsule_filter::ScaledVoEkf`. Times are seconds since the filter's start.
#[derive(Debug, Clone)]
pub struct VoTrack {
    hand_eye: Pose,
    filter: Option<ScaledVoEkf>,
    t0_ns: u64,
    /// Time of the latest input applied, seconds (older ones are skipped).
    last_s: f64,
    /// When a VO step was last used (scaled, chained and weighed).
    last_step_s: Option<f64>,
    /// VO events not applied (older than the filter, unusable values, refused): for the logs.
    pub skipped_events: u64,
}

impl VoTrack {
    /// A filter for a session with the hand-eye calibration `hand_eye` (not started yet).
    pub fn new(hand_eye: Pose) -> Self {
        Self { hand_eye, filter: None, t0_ns: 0, last_s: 0.0, last_step_s: None, skipped_events: 0 }
    }

    /// Whether the filter has started.
    pub fn started(&self) -> bool {
        self.filter.is_some()
    }

    /// Whether a VO step was used within [`VO_RECENT_S`] before `t_ns`.
    pub fn vision_recent(&self, t_ns: u64) -> bool {
        let t = self.seconds(t_ns);
        self.last_step_s.is_some_and(|s| t - s <= VO_RECENT_S)
    }

    fn seconds(&self, t_ns: u64) -> f64 {
        (i128::from(t_ns) - i128::from(self.t0_ns)) as f64 * 1e-9
    }

    /// Starts at `camera` at `t_ns`. An unusable pose is an error sentence.
    pub fn start(&mut self, camera: &Pose, t_ns: u64) -> Result<(), String> {
        let f = ScaledVoEkf::new(
            KalmanConfig::default(),
            classical_vo_ekf_config(),
            DEFAULT_CLASSICAL_VO_NOISE,
            self.hand_eye,
            0.0,
            camera,
        )
        .map_err(|e| e.to_string())?;
        self.filter = Some(f);
        self.t0_ns = t_ns;
        self.last_s = 0.0;
        Ok(())
    }

    /// Weighs one magnetic pose (skipped before the start, when unusable, or when older than
    /// the filter).
    pub fn apply(&mut self, m: &v1::MagneticPose) {
        let t = self.seconds(m.timestamp_ns);
        let Some(filter) = self.filter.as_mut() else { return };
        weigh_fix(m, t, &mut self.last_s, |fix| filter.update_fix(fix).map(|_| ()));
    }

    /// Weighs one event of the classical VO (skipped before the start or when older than the
    /// filter; a step that cannot be used restarts the VO's chain).
    pub fn vo_event(&mut self, e: &v1::VoEvent) {
        let (t, from) = (self.seconds(e.timestamp_ns), self.seconds(e.from_timestamp_ns));
        let Some(filter) = self.filter.as_mut() else { return };
        if t < self.last_s {
            self.skipped_events += 1;
            return;
        }
        let step = (!e.restart)
            .then(|| {
                let q = e.rotation.as_ref()?;
                let d = e.direction.as_ref()?;
                let q = nalgebra::Quaternion::new(q.w, q.x, q.y, q.z);
                let d = Vector3::new(d.x, d.y, d.z);
                // The preprocessing service sends unit values; anything else (NaN, huge, zero,
                // a stray scale) is refused and the VO's chain restarts here.
                let unit = |n: f64| n.is_finite() && (n - 1.0).abs() < 1e-3;
                (unit(q.norm()) && unit(d.norm())).then(|| (UnitQuaternion::from_quaternion(q), Unit::new_normalize(d)))
            })
            .flatten();
        if step.is_none() && !e.restart {
            self.skipped_events += 1;
        }
        let result = match step {
            Some((rotation, direction)) => filter.vo_step(from, t, &rotation, &direction),
            None => filter.vo_start(t).map(|()| StepUse::Restarted),
        };
        match result {
            Ok(used) => {
                self.last_s = t;
                if matches!(used, StepUse::Used { .. }) {
                    self.last_step_s = Some(t);
                }
            }
            Err(err) => {
                self.skipped_events += 1;
                tracing::debug!(timestamp_ns = e.timestamp_ns, error = %err, "VO event not applied");
            }
        }
    }

    /// The camera pose at `t_ns` (the filter predicted there).
    pub fn pose_at(&mut self, t_ns: u64) -> Result<Pose, String> {
        let t = self.seconds(t_ns).max(self.last_s);
        let filter = self.filter.as_mut().ok_or("the filter has not started")?;
        let pose = filter.pose_at(t).map_err(|e| e.to_string())?;
        self.last_s = t;
        Ok(pose)
    }

    /// The covariance of the EKF's current camera pose (after [`VoTrack::pose_at`]: at that
    /// time), if started.
    pub fn covariance(&self) -> Option<v1::PoseCovariance> {
        pose_covariance(&self.filter.as_ref()?.odometry_ekf().ekf().state().pose_covariance)
    }
}
