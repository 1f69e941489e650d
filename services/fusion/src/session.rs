//! The synchronous core of one session: magnetic poses and keyframe features in, estimates out.
//! It decides what the model must compute (a [`Step`], run elsewhere, batched with other
//! sessions) and turns the result into a `PoseEstimate`. No gRPC, no async: unit-testable.
//!
//! Rules (see `docs/model.md` and `fusion.proto`):
//! - Every fitted magnetic pose (status other than REJECTED) steps the magnetic LSTM once, in
//!   order, with `valid` 1 for an OK fit and 0 otherwise; all those at or before a keyframe's
//!   timestamp are applied before that keyframe's core step. A REJECTED pose is answered in-band.
//! - The first keyframe starts the session (`INITIAL`) at `initial_pose`, else at the first
//!   valid fit received through the hand-eye calibration (roll 0; the service waits up to
//!   `magnetic_timeout` for it, see [`SessionCore::waiting_for_first_fit`]); with neither, it
//!   gets an in-band error and the next keyframe tries again.
//! - A later keyframe with a usable flow runs the core step: `FUSED` when a valid fit at most
//!   `magnetic_timeout` old was applied (fusion models), else `VISION_ONLY`.
//! - A keyframe without a usable flow (missing, or of the wrong size, bins or values) takes the
//!   latest recent valid fit through the hand-eye calibration with the previous estimate's roll
//!   (`MAGNETIC_ONLY`); that pose becomes the current pose. With no recent valid fit either, it
//!   gets an in-band error (`ABORTED`) and the pose is kept.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Duration;

use capsule_geometry::Pose;
use capsule_model::{Flow, MagneticInput, Model, State, Variant};
use capsule_proto::v1;
use nalgebra::{Quaternion, Translation3, UnitQuaternion};

use crate::convert::SessionSetup;
use crate::error::InBand;
use crate::filter::{Estimator, KalmanTrack, MAX_VO_EVENTS_PER_KEYFRAME, OdometryTrack, VoTrack};
use crate::resume::{CoreSnapshot, ModelState};

/// Model work for one session: magnetic steps in order, then (optionally) one core step.
#[derive(Debug)]
pub struct Step {
    /// The session's model.
    pub model: Model,
    /// The session's state (moved in, given back with the result).
    pub state: State,
    /// Magnetic inputs, applied in order before the core step.
    pub magnetic: Vec<MagneticInput>,
    /// The core step's flow (planar bins as f32), if any.
    pub flow: Option<Vec<f32>>,
}

impl Step {
    /// Runs the step alone (the batcher runs several at once; this is the reference).
    pub fn run(&mut self) -> Result<(), String> {
        for input in &self.magnetic {
            self.model.step_magnetic(&mut [(&mut self.state, *input)]).map_err(|e| e.to_string())?;
        }
        if let Some(flow) = &self.flow {
            self.model.step_core(&mut [(&mut self.state, Flow::PlanarF32(flow))]).map_err(|e| e.to_string())?;
        }
        Ok(())
    }
}

/// A finished step.
#[derive(Debug)]
pub struct StepDone {
    /// The state after the step (unchanged if it failed).
    pub state: State,
    /// Why it failed, if it did.
    pub error: Option<String>,
    /// Time the model ran (the whole batch the step was part of).
    pub ran: Duration,
}

/// What a keyframe turns into once its step (if any) is done.
#[derive(Debug, Clone)]
enum Then {
    /// The session starts here at this pose.
    Initial { pose: Pose, magnetic: Option<v1::MagneticPose> },
    /// The core step ran; the pose is the state's.
    Core,
    /// No usable flow: the magnetic pose through the hand-eye calibration.
    MagneticOnly { pose: Pose, magnetic: v1::MagneticPose },
    /// A built-in filter's estimate (`magnetic-kalman`), with the latest valid fit it weighed.
    Filtered { pose: Pose, magnetic: Option<v1::MagneticPose>, source: v1::PoseSource },
    /// No estimate: an in-band error.
    Error(InBand),
}

/// A keyframe in progress: the step to run, then how to finish.
#[derive(Debug)]
pub struct KeyframeWork {
    /// The model work, if any (take it, run it, pass the result to [`SessionCore::end_keyframe`]).
    pub step: Option<Step>,
    then: Then,
    sequence: u64,
    timestamp_ns: u64,
    latency: v1::StageLatency,
}

/// One session's fusion state.
#[derive(Debug)]
pub struct SessionCore {
    /// The network, `None` for a built-in filter.
    model: Option<Model>,
    /// The version estimates carry.
    version: String,
    /// The built-in Kalman filter, for a `magnetic-kalman` session.
    kalman: Option<KalmanTrack>,
    /// The EKF over the network's poses and the fits, for a `<bundle>+ekf` session.
    odometry: Option<OdometryTrack>,
    /// The EKF over the classical VO's steps and the fits, for an `ekf-vo` session.
    vo: Option<VoTrack>,
    setup: Arc<SessionSetup>,
    magnetic_timeout_ns: u64,
    max_pending: usize,
    /// `None` before the first keyframe with an initial pose, and while a step runs.
    state: Option<State>,
    initialized: bool,
    /// The latest estimate's pose and source.
    pose: Option<Pose>,
    source: v1::PoseSource,
    /// The latest keyframe estimate's covariance (its filter's; `None` without a filter).
    covariance: Option<v1::PoseCovariance>,
    /// Fitted magnetic poses not yet stepped, in order.
    pending: VecDeque<v1::MagneticPose>,
    /// Timestamp of the previous stepped magnetic pose.
    last_stepped_ns: Option<u64>,
    /// The latest valid fit applied.
    latest_valid: Option<v1::MagneticPose>,
    /// The first valid fit received (for the initial pose).
    first_valid: Option<v1::MagneticPose>,
}

fn pose_values(p: &Pose) -> [f32; 7] {
    let t = p.translation.vector;
    let q = p.rotation;
    [t.x as f32, t.y as f32, t.z as f32, q.w as f32, q.i as f32, q.j as f32, q.k as f32]
}

fn pose_from_values(v: &[f32; 7]) -> Option<Pose> {
    if !v.iter().all(|x| x.is_finite()) {
        return None;
    }
    let q = Quaternion::new(f64::from(v[3]), f64::from(v[4]), f64::from(v[5]), f64::from(v[6]));
    if q.norm() < 1e-6 {
        return None;
    }
    Some(Pose::from_parts(
        Translation3::new(f64::from(v[0]), f64::from(v[1]), f64::from(v[2])),
        UnitQuaternion::new_normalize(q),
    ))
}

fn is_ok(m: &v1::MagneticPose) -> bool {
    m.status == v1::FitStatus::Ok as i32 && capsule_wire::magnetics::fit_position_axis(m).is_some()
}

impl SessionCore {
    /// A session using `estimator`, set up by `setup`. A filter session needs the hand-eye
    /// calibration (a magnetic stream); without it every keyframe gets an in-band error.
    pub fn new(estimator: Estimator, setup: Arc<SessionSetup>, magnetic_timeout: Duration, max_pending: usize) -> Self {
        let version = estimator.version().to_string();
        let (model, kalman, odometry, vo) = match estimator {
            Estimator::Network(m) => (Some(m), None, None, None),
            Estimator::MagneticKalman => (None, setup.camera_from_magnet.map(KalmanTrack::new), None, None),
            Estimator::OdometryEkf { model, .. } => {
                (Some(model), None, setup.camera_from_magnet.map(OdometryTrack::new), None)
            }
            Estimator::ClassicalVo => (None, None, None, setup.camera_from_magnet.map(VoTrack::new)),
        };
        Self {
            model,
            version,
            kalman,
            odometry,
            vo,
            setup,
            magnetic_timeout_ns: u64::try_from(magnetic_timeout.as_nanos()).unwrap_or(u64::MAX),
            max_pending: max_pending.max(2),
            state: None,
            initialized: false,
            pose: None,
            source: v1::PoseSource::Unspecified,
            covariance: None,
            pending: VecDeque::new(),
            last_stepped_ns: None,
            latest_valid: None,
            first_valid: None,
        }
    }

    /// The core's state for a session snapshot, taken between keyframes (`None` while a step
    /// runs: the state is then with the batcher).
    pub fn snapshot(&self) -> Option<CoreSnapshot> {
        if self.model.is_some() && self.initialized && self.state.is_none() {
            return None;
        }
        let pose = self.pose.map(|p| {
            let (t, q) = (p.translation.vector, p.rotation);
            vec![t.x, t.y, t.z, q.w, q.i, q.j, q.k]
        });
        Some(CoreSnapshot {
            initialized: self.initialized,
            pose: pose.unwrap_or_default(),
            source: self.source as i32,
            pending: self.pending.iter().cloned().collect(),
            last_stepped_ns: self.last_stepped_ns,
            latest_valid: self.latest_valid.clone(),
            first_valid: self.first_valid.clone(),
            state: self.state.as_ref().map(|s| ModelState {
                pose: s.pose.to_vec(),
                mag_h: s.mag_h.clone(),
                mag_c: s.mag_c.clone(),
                core_h: s.core_h.clone(),
                core_c: s.core_c.clone(),
                anchor: s.anchor.to_vec(),
            }),
            kalman: self.kalman.as_ref().map(KalmanTrack::snapshot),
            filter_started: self.odometry.as_ref().is_some_and(OdometryTrack::started)
                || self.vo.as_ref().is_some_and(VoTrack::started),
        })
    }

    /// The session a snapshot described, continuing after its keyframe at `keyframe_ns`.
    /// Exact for a network and for `magnetic-kalman`; the EKF of `<bundle>+ekf` and `ekf-vo`
    /// restarts at the snapshot's estimate (`Ok((core, true))`: its covariance and the VO's
    /// chain are not carried). An inconsistent snapshot (state sizes not the model's, values not
    /// finite) is an error sentence.
    pub fn restore(
        estimator: Estimator,
        setup: Arc<SessionSetup>,
        magnetic_timeout: Duration,
        max_pending: usize,
        snap: &CoreSnapshot,
        keyframe_ns: u64,
    ) -> Result<(Self, bool), String> {
        let mut core = Self::new(estimator, setup, magnetic_timeout, max_pending);
        core.initialized = snap.initialized;
        core.pose = match snap.pose.as_slice() {
            [] => None,
            [x, y, z, w, i, j, k] if snap.pose.iter().all(|v| v.is_finite()) => {
                let q = Quaternion::new(*w, *i, *j, *k);
                if (q.norm() - 1.0).abs() > 1e-6 {
                    return Err("the snapshot's pose has no unit quaternion".into());
                }
                Some(Pose::from_parts(Translation3::new(*x, *y, *z), UnitQuaternion::new_unchecked(q)))
            }
            _ => return Err("the snapshot's pose is not 7 finite numbers".into()),
        };
        core.source = v1::PoseSource::try_from(snap.source).unwrap_or(v1::PoseSource::Unspecified);
        core.pending = snap.pending.iter().cloned().collect();
        core.last_stepped_ns = snap.last_stepped_ns;
        core.latest_valid = snap.latest_valid.clone();
        core.first_valid = snap.first_valid.clone();
        if let Some(model) = &core.model {
            core.state = match &snap.state {
                None if core.initialized => return Err("the snapshot has no network state".into()),
                None => None,
                Some(m) => {
                    let fresh = model.new_state(pose_values(&Pose::identity())).map_err(|e| e.to_string())?;
                    let same = |a: &[f32], b: &[f32]| a.len() == b.len();
                    if !(same(&m.mag_h, &fresh.mag_h)
                        && same(&m.mag_c, &fresh.mag_c)
                        && same(&m.core_h, &fresh.core_h)
                        && same(&m.core_c, &fresh.core_c))
                    {
                        return Err(format!("the snapshot's network state does not fit model {}", model.version()));
                    }
                    let all = [&m.pose, &m.mag_h, &m.mag_c, &m.core_h, &m.core_c, &m.anchor];
                    if !all.iter().all(|v| v.iter().all(|x| x.is_finite())) {
                        return Err("the snapshot's network state is not finite".into());
                    }
                    Some(State {
                        pose: m
                            .pose
                            .as_slice()
                            .try_into()
                            .map_err(|_| "the snapshot's network pose is not 7 numbers")?,
                        mag_h: m.mag_h.clone(),
                        mag_c: m.mag_c.clone(),
                        core_h: m.core_h.clone(),
                        core_c: m.core_c.clone(),
                        anchor: m
                            .anchor
                            .as_slice()
                            .try_into()
                            .map_err(|_| "the snapshot's magnetic anchor has the wrong size")?,
                    })
                }
            };
        }
        if core.kalman.is_some() {
            let hand_eye = core.setup.camera_from_magnet.ok_or("the magnetic-kalman snapshot has no hand-eye")?;
            let k = snap.kalman.as_ref().ok_or("the snapshot has no Kalman filter state")?;
            core.kalman = Some(KalmanTrack::restore(hand_eye, k)?);
        }
        let mut approximate = false;
        if snap.filter_started
            && let Some(pose) = core.pose
        {
            approximate = true;
            if let Some(track) = core.odometry.as_mut() {
                let network = core.state.as_ref().and_then(|s| pose_from_values(&s.pose)).unwrap_or(pose);
                track.start(&pose, keyframe_ns, &network)?;
            }
            if let Some(v) = core.vo.as_mut() {
                v.start(&pose, keyframe_ns)?;
            }
        }
        Ok((core, approximate))
    }

    /// The model's version.
    pub fn model_version(&self) -> &str {
        &self.version
    }

    /// Whether the session has started (its first estimate was made).
    pub fn initialized(&self) -> bool {
        self.initialized
    }

    /// Whether the session cannot start yet for want of its first valid magnetic fit (no
    /// `initial_pose`, a magnetic stream, no valid fit so far).
    pub fn waiting_for_first_fit(&self) -> bool {
        !self.initialized
            && self.setup.initial_pose.is_none()
            && self.setup.camera_from_magnet.is_some()
            && self.first_valid.is_none()
    }

    /// Takes one magnetic pose from the localizer. A rejected sample gives its in-band error.
    pub fn on_magnetic(&mut self, m: v1::MagneticPose) -> Option<InBand> {
        if m.status == v1::FitStatus::Rejected as i32 {
            let message = m
                .error
                .as_ref()
                .map(|e| e.message.clone())
                .unwrap_or_else(|| format!("sample {}: rejected by the magnetic localizer", m.sequence));
            let code = m
                .error
                .as_ref()
                .and_then(|e| v1::ErrorCode::try_from(e.code).ok())
                .unwrap_or(v1::ErrorCode::InvalidArgument);
            return Some(InBand {
                code,
                reason: "sample",
                message,
                sequence: m.sequence,
                timestamp_ns: m.timestamp_ns,
            });
        }
        if self.first_valid.is_none() && is_ok(&m) {
            self.first_valid = Some(m.clone());
        }
        self.pending.push_back(m);
        if !self.initialized && self.pending.len() > self.max_pending {
            // Nothing to step yet; keep the newest.
            self.pending.pop_front();
        }
        if (self.kalman.is_some() || self.vo.is_some()) && self.initialized && self.pending.len() > self.max_pending {
            // The filter needs no batcher: apply the oldest now.
            let n = self.pending.len() - self.max_pending / 2;
            self.kalman_apply(None, n);
        }
        None
    }

    /// Whether so many magnetic poses wait that the oldest should be applied now
    /// ([`SessionCore::begin_flush`]).
    pub fn needs_flush(&self) -> bool {
        self.initialized && self.state.is_some() && self.pending.len() > self.max_pending
    }

    /// Magnetic inputs for the pending poses at or before `until_ns` (all of them for `None`,
    /// at most `limit`), in order; updates the latest valid fit.
    fn take_magnetic(&mut self, until_ns: Option<u64>, limit: usize) -> Vec<MagneticInput> {
        let mut inputs = Vec::new();
        while let Some(front) = self.pending.front() {
            if inputs.len() >= limit || until_ns.is_some_and(|t| front.timestamp_ns > t) {
                break;
            }
            let Some(m) = self.pending.pop_front() else { break };
            let dt_s = match self.last_stepped_ns {
                Some(prev) => (m.timestamp_ns.saturating_sub(prev) as f64 * 1e-9).clamp(0.0, 1.0) as f32,
                None => 0.0,
            };
            self.last_stepped_ns = Some(m.timestamp_ns);
            if let Some(track) = self.odometry.as_mut() {
                track.apply(&m);
            }
            let input = match capsule_wire::magnetics::fit_position_axis(&m).filter(|_| is_ok(&m)) {
                Some((p, a)) => MagneticInput {
                    position_m: [p.x as f32, p.y as f32, p.z as f32],
                    axis: [a.x as f32, a.y as f32, a.z as f32],
                    valid: true,
                    dt_s,
                    // The anchor: the camera position through the hand-eye, with the fit's own
                    // roll convention, as the trainer computes it.
                    camera_position_m: self.setup.camera_from_magnet.as_ref().and_then(|hand_eye| {
                        capsule_wire::magnetics::camera_from_magnetic(&m, hand_eye, None)
                            .map(|c| c.translation.vector.map(|v| v as f32).into())
                    }),
                },
                None => MagneticInput::invalid(dt_s),
            };
            if input.valid {
                self.latest_valid = Some(m);
            }
            inputs.push(input);
        }
        if self.model.as_ref().is_some_and(|m| m.variant() == Variant::Dvo) {
            // The DVO network has no magnetic path; the fits still serve the fallbacks.
            inputs.clear();
        }
        inputs
    }

    /// The latest valid fit applied, if recent at `t_ns`.
    fn recent_valid(&self, t_ns: u64) -> Option<&v1::MagneticPose> {
        self.latest_valid.as_ref().filter(|m| t_ns.saturating_sub(m.timestamp_ns) <= self.magnetic_timeout_ns)
    }

    /// Applies the oldest pending magnetic poses now (half the cap), without waiting for a
    /// keyframe; `None` when there is nothing to do.
    pub fn begin_flush(&mut self) -> Option<Step> {
        if !self.needs_flush() {
            return None;
        }
        let n = self.pending.len() - self.max_pending / 2;
        let model = self.model.clone()?;
        let magnetic = self.take_magnetic(None, n);
        let state = self.state.take()?;
        Some(Step { model, state, magnetic, flow: None })
    }

    /// Takes back the state after a flush.
    pub fn end_flush(&mut self, done: StepDone) -> Option<String> {
        self.state = Some(done.state);
        done.error
    }

    /// Starts a keyframe: what to compute and how to finish. `features` is a keyframe without
    /// an in-band error.
    pub fn begin_keyframe(&mut self, features: &v1::FrameFeatures) -> KeyframeWork {
        let (seq, t) = (features.sequence, features.timestamp_ns);
        let mut latency = features.latency.unwrap_or_default();
        latency.total_ns = 0;
        let work = |step: Option<Step>, then: Then, latency: v1::StageLatency| KeyframeWork {
            step,
            then,
            sequence: seq,
            timestamp_ns: t,
            latency,
        };
        if self.kalman.is_some() || self.vo.is_some() {
            let (then, latency) = self.kalman_keyframe(seq, t, &features.vo_events, latency);
            return work(None, then, latency);
        }
        let Some(model) = self.model.clone() else {
            let e = InBand {
                code: v1::ErrorCode::FailedPrecondition,
                reason: "other",
                message: format!(
                    "frame {seq}: the {} filter needs a magnetic stream (sensor_layout and camera.camera_from_magnet)",
                    self.version
                ),
                sequence: seq,
                timestamp_ns: t,
            };
            return work(None, Then::Error(e), latency);
        };
        if !self.initialized {
            let from_magnetic = match (&self.setup.initial_pose, &self.setup.camera_from_magnet, &self.first_valid) {
                (Some(p), _, _) => Some((*p, None)),
                (None, Some(hand_eye), Some(m)) => {
                    capsule_wire::magnetics::camera_from_magnetic(m, hand_eye, None).map(|p| (p, Some(m.clone())))
                }
                _ => None,
            };
            let Some((pose, magnetic)) = from_magnetic else {
                let e = InBand {
                    code: v1::ErrorCode::FailedPrecondition,
                    reason: "no_initial_pose",
                    message: format!(
                        "frame {seq}: no initial pose yet (the start has no initial_pose and no valid magnetic fit \
                         has arrived); the session starts at the next keyframe that has one"
                    ),
                    sequence: seq,
                    timestamp_ns: t,
                };
                return work(None, Then::Error(e), latency);
            };
            // The network's state and, for `<bundle>+ekf`, the EKF both start at the pose.
            let started = model.new_state(pose_values(&pose)).map_err(|e| e.to_string()).and_then(|state| {
                match self.odometry.as_mut() {
                    Some(track) => track.start(&pose, t, &pose).map(|()| state),
                    None => Ok(state),
                }
            });
            let state = match started {
                Ok(s) => s,
                Err(why) => {
                    let e = InBand {
                        code: v1::ErrorCode::InvalidArgument,
                        reason: "no_initial_pose",
                        message: format!("frame {seq}: the initial pose is unusable: {why}"),
                        sequence: seq,
                        timestamp_ns: t,
                    };
                    return work(None, Then::Error(e), latency);
                }
            };
            self.initialized = true;
            // The magnetic stream up to the first keyframe steps the fresh state.
            let magnetic_inputs = self.take_magnetic(Some(t), usize::MAX);
            let step = if magnetic_inputs.is_empty() {
                self.state = Some(state);
                None
            } else {
                Some(Step { model, state, magnetic: magnetic_inputs, flow: None })
            };
            return work(step, Then::Initial { pose, magnetic }, latency);
        }
        let magnetic_inputs = self.take_magnetic(Some(t), usize::MAX);
        if let Some(m) = self.recent_valid(t) {
            latency.magnetic_ns = m.fit_latency_ns;
        }
        let config = model.config();
        let flow = match &features.flow {
            None => Err("the keyframe has no flow".to_string()),
            Some(f) => capsule_wire::vision::flow_to_planar(
                f,
                config.flow_width,
                config.flow_height,
                config.bins,
                config.range_px,
            ),
        };
        let then = match &flow {
            Ok(_) => Then::Core,
            Err(why) => match (self.recent_valid(t).cloned(), &self.setup.camera_from_magnet) {
                (Some(m), Some(hand_eye)) => {
                    match capsule_wire::magnetics::camera_from_magnetic(&m, hand_eye, self.pose.as_ref()) {
                        Some(pose) => Then::MagneticOnly { pose, magnetic: m },
                        None => Then::Error(self.no_estimate(seq, t, why)),
                    }
                }
                _ => Then::Error(self.no_estimate(seq, t, why)),
            },
        };
        let flow = flow.ok();
        let Some(state) = self.state.take() else {
            let e = InBand {
                code: v1::ErrorCode::Internal,
                reason: "other",
                message: format!("frame {seq}: the session's state is missing (a previous step failed)"),
                sequence: seq,
                timestamp_ns: t,
            };
            return work(None, Then::Error(e), latency);
        };
        if magnetic_inputs.is_empty() && flow.is_none() {
            self.state = Some(state);
            return work(None, then, latency);
        }
        work(Some(Step { model, state, magnetic: magnetic_inputs, flow }), then, latency)
    }

    /// Applies the pending poses at or before `until_ns` (all for `None`, at most `limit`) to
    /// the session's filter (`magnetic-kalman` or `ekf-vo`), in order; updates the latest valid fit.
    fn kalman_apply(&mut self, until_ns: Option<u64>, limit: usize) {
        let mut applied = 0;
        while let Some(front) = self.pending.front() {
            if applied >= limit || until_ns.is_some_and(|t| front.timestamp_ns > t) {
                break;
            }
            let Some(m) = self.pending.pop_front() else { break };
            applied += 1;
            if let Some(k) = self.kalman.as_mut() {
                k.apply(&m);
            }
            if let Some(v) = self.vo.as_mut() {
                v.apply(&m);
            }
            if is_ok(&m) {
                self.latest_valid = Some(m);
            }
        }
    }

    /// The classical VO's events of a keyframe, each after the fits at or before it (`ekf-vo`).
    fn vo_events_apply(&mut self, events: &[v1::VoEvent]) {
        if self.vo.is_none() {
            return;
        }
        // Bounded whatever the preprocessing service sends: the newest, the first as a restart.
        let skip = events.len().saturating_sub(MAX_VO_EVENTS_PER_KEYFRAME);
        for (i, e) in events[skip..].iter().enumerate() {
            self.kalman_apply(Some(e.timestamp_ns), usize::MAX);
            let restart;
            let e = if i == 0 && skip > 0 {
                restart = v1::VoEvent { timestamp_ns: e.timestamp_ns, restart: true, ..Default::default() };
                &restart
            } else {
                e
            };
            if let Some(v) = self.vo.as_mut() {
                v.vo_event(e);
            }
        }
    }

    /// A `magnetic-kalman` or `ekf-vo` keyframe: the filter started (at `initial_pose`, else the
    /// first valid fit with roll 0), the fits up to the keyframe weighed (for `ekf-vo` in time
    /// order with the classical VO's events the keyframe carries), its camera pose predicted to it.
    fn kalman_keyframe(
        &mut self,
        seq: u64,
        t: u64,
        vo_events: &[v1::VoEvent],
        mut latency: v1::StageLatency,
    ) -> (Then, v1::StageLatency) {
        let error = |code: v1::ErrorCode, reason: &'static str, message: String| {
            Then::Error(InBand { code, reason, message, sequence: seq, timestamp_ns: t })
        };
        let started =
            self.kalman.as_ref().is_some_and(KalmanTrack::started) || self.vo.as_ref().is_some_and(VoTrack::started);
        if !started {
            let from = match (&self.setup.initial_pose, &self.setup.camera_from_magnet, &self.first_valid) {
                (Some(p), _, _) => {
                    // From the oldest fit waiting, so that all of them are weighed.
                    let since = self.pending.front().map_or(t, |m| m.timestamp_ns.min(t));
                    Some((*p, since, None))
                }
                (None, Some(hand_eye), Some(m)) => capsule_wire::magnetics::camera_from_magnetic(m, hand_eye, None)
                    .map(|p| (p, m.timestamp_ns, Some(m.clone()))),
                _ => None,
            };
            let Some((pose, since_ns, magnetic)) = from else {
                let message = format!(
                    "frame {seq}: no initial pose yet (the start has no initial_pose and no valid magnetic fit has \
                     arrived); the session starts at the next keyframe that has one"
                );
                return (error(v1::ErrorCode::FailedPrecondition, "no_initial_pose", message), latency);
            };
            let result = match (self.kalman.as_mut(), self.vo.as_mut()) {
                (Some(k), _) => k.start(&pose, since_ns as f64 * 1e-9),
                (None, Some(v)) => v.start(&pose, since_ns),
                (None, None) => {
                    return (error(v1::ErrorCode::Internal, "other", format!("frame {seq}: no filter")), latency);
                }
            };
            if let Err(why) = result {
                let message = format!("frame {seq}: the initial pose is unusable: {why}");
                return (error(v1::ErrorCode::InvalidArgument, "no_initial_pose", message), latency);
            }
            self.initialized = true;
            self.vo_events_apply(vo_events);
            self.kalman_apply(Some(t), usize::MAX);
            return (Then::Initial { pose, magnetic }, latency);
        }
        self.vo_events_apply(vo_events);
        self.kalman_apply(Some(t), usize::MAX);
        let used = self.recent_valid(t).cloned();
        if let Some(m) = &used {
            latency.magnetic_ns = m.fit_latency_ns;
        }
        if let Some(v) = self.vo.as_mut() {
            // FUSED while the VO's steps are being weighed; the fits' alone otherwise (no
            // events: a VO that stays lost, or a preprocessing replica without it).
            let source = if v.vision_recent(t) { v1::PoseSource::Fused } else { v1::PoseSource::MagneticOnly };
            return match v.pose_at(t) {
                Ok(pose) => (Then::Filtered { pose, magnetic: used, source }, latency),
                Err(why) => (Then::Error(self.filter_failed(seq, t, &why)), latency),
            };
        }
        match self.kalman.as_ref().and_then(|k| k.camera_at(t as f64 * 1e-9)) {
            Some(pose) => (Then::Filtered { pose, magnetic: used, source: v1::PoseSource::MagneticOnly }, latency),
            None => {
                let message = format!("frame {seq}: the magnetic filter has no finite estimate");
                (error(v1::ErrorCode::Internal, "other", message), latency)
            }
        }
    }

    fn filter_failed(&self, seq: u64, t: u64, why: &str) -> InBand {
        InBand {
            code: v1::ErrorCode::Internal,
            reason: "other",
            message: format!("frame {seq}: the {} filter failed: {why}", self.version),
            sequence: seq,
            timestamp_ns: t,
        }
    }

    fn no_estimate(&self, seq: u64, t: u64, why: &str) -> InBand {
        InBand {
            code: v1::ErrorCode::Aborted,
            reason: "no_estimate",
            message: format!(
                "frame {seq}: no estimate: no usable flow ({why}) and no valid magnetic fit in the last {} ms",
                self.magnetic_timeout_ns / 1_000_000
            ),
            sequence: seq,
            timestamp_ns: t,
        }
    }

    /// Finishes a keyframe with its step's result: the estimate (without `total_ns`), or the
    /// in-band error.
    pub fn end_keyframe(&mut self, mut work: KeyframeWork, done: Option<StepDone>) -> Result<v1::PoseEstimate, InBand> {
        let (seq, t) = (work.sequence, work.timestamp_ns);
        if let Some(done) = done {
            work.latency.inference_ns = u64::try_from(done.ran.as_nanos()).unwrap_or(u64::MAX);
            let failed = done.error.clone();
            self.state = Some(done.state);
            if let Some(why) = failed {
                return Err(InBand {
                    code: v1::ErrorCode::Internal,
                    reason: "other",
                    message: format!("frame {seq}: the model step failed: {why}"),
                    sequence: seq,
                    timestamp_ns: t,
                });
            }
        }
        let (pose, source, magnetic) = match work.then {
            Then::Error(e) => return Err(e),
            Then::Initial { pose, magnetic } => (pose, v1::PoseSource::Initial, magnetic),
            Then::MagneticOnly { pose, magnetic } => {
                if let Some(state) = self.state.as_mut() {
                    state.pose = pose_values(&pose);
                }
                work.latency.magnetic_ns = magnetic.fit_latency_ns;
                // The network restarts from the fit; the EKF weighs no increment across it.
                let pose = match self.odometry.as_mut() {
                    Some(track) => track.keyframe(t, &pose, true).map_err(|why| self.filter_failed(seq, t, &why))?,
                    None => pose,
                };
                (pose, v1::PoseSource::MagneticOnly, Some(magnetic))
            }
            Then::Filtered { pose, magnetic, source } => (pose, source, magnetic),
            Then::Core => {
                let pose = self.state.as_ref().and_then(|s| pose_from_values(&s.pose));
                let Some(pose) = pose else {
                    return Err(InBand {
                        code: v1::ErrorCode::Internal,
                        reason: "other",
                        message: format!("frame {seq}: the model produced a non-finite pose"),
                        sequence: seq,
                        timestamp_ns: t,
                    });
                };
                let used = self.recent_valid(t).cloned();
                if let Some(track) = self.odometry.as_mut() {
                    let fused = track.keyframe(t, &pose, false).map_err(|why| self.filter_failed(seq, t, &why))?;
                    let source = if used.is_some() { v1::PoseSource::Fused } else { v1::PoseSource::VisionOnly };
                    if used.is_none() {
                        work.latency.magnetic_ns = 0;
                    }
                    (fused, source, used)
                } else {
                    match (&used, self.model.as_ref().map(Model::variant)) {
                        (Some(_), Some(Variant::Fusion)) => (pose, v1::PoseSource::Fused, used),
                        _ => {
                            work.latency.magnetic_ns = 0;
                            (pose, v1::PoseSource::VisionOnly, None)
                        }
                    }
                }
            }
        };
        self.pose = Some(pose);
        self.source = source;
        self.covariance = self.filter_covariance(t);
        Ok(v1::PoseEstimate {
            sequence: seq,
            timestamp_ns: t,
            pose: Some(capsule_wire::geometry::pose_to_proto(t, &pose)),
            source: source as i32,
            latency: Some(work.latency),
            model_version: self.version.clone(),
            magnetic,
            error: None,
            keyframe: true,
            covariance: self.covariance.clone(),
        })
    }

    /// The covariance of the estimate just made at `t_ns` by the session's filter (the EKFs'
    /// current state, the Kalman filter predicted there); `None` for a network without one.
    fn filter_covariance(&self, t_ns: u64) -> Option<v1::PoseCovariance> {
        if let Some(v) = &self.vo {
            return v.covariance();
        }
        if let Some(o) = &self.odometry {
            return o.covariance();
        }
        self.kalman.as_ref().and_then(|k| k.covariance_at(t_ns as f64 * 1e-9))
    }

    /// The estimate for a frame that is not a keyframe: the latest pose, if the session has one.
    pub fn held(&self, features: &v1::FrameFeatures) -> Option<v1::PoseEstimate> {
        let pose = self.pose?;
        let mut latency = features.latency.unwrap_or_default();
        latency.total_ns = 0;
        Some(v1::PoseEstimate {
            sequence: features.sequence,
            timestamp_ns: features.timestamp_ns,
            pose: Some(capsule_wire::geometry::pose_to_proto(features.timestamp_ns, &pose)),
            source: self.source as i32,
            latency: Some(latency),
            model_version: self.version.clone(),
            magnetic: None,
            error: None,
            keyframe: false,
            // The latest keyframe's pose, with its covariance (as of that keyframe).
            covariance: self.covariance.clone(),
        })
    }
}

/// The wire answer for an in-band error.
pub fn error_estimate(e: &InBand, model_version: &str) -> v1::PoseEstimate {
    v1::PoseEstimate {
        sequence: e.sequence,
        timestamp_ns: e.timestamp_ns,
        model_version: model_version.to_string(),
        error: Some(e.to_proto()),
        ..Default::default()
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use capsule_model::{NetConfig, Normalization, RuntimeOptions, Weights};
    use nalgebra::Vector3;

    use super::*;

    fn model(variant: Variant) -> Model {
        let w = Weights::random(NetConfig::default_for(variant), Normalization::default(), 3).unwrap();
        Model::from_weights(&w, &RuntimeOptions { batch_sizes: vec![1] }).unwrap()
    }

    fn hand_eye() -> Pose {
        Pose::from_parts(Translation3::new(0.0, 0.0, -0.012), UnitQuaternion::identity())
    }

    fn setup(initial_pose: Option<Pose>) -> Arc<SessionSetup> {
        Arc::new(SessionSetup {
            session_id: "t".into(),
            camera: v1::CameraDescription::default(),
            camera_from_magnet: Some(hand_eye()),
            track_start: None,
            model_version: String::new(),
            initial_pose,
            record: false,
            patient_id: None,
            procedure_id: None,
        })
    }

    fn fit(seq: u64, ts_ms: u64, status: v1::FitStatus) -> v1::MagneticPose {
        v1::MagneticPose {
            sequence: seq,
            timestamp_ns: ts_ms * 1_000_000,
            status: status as i32,
            position_m: Some(v1::Vector3 { x: 0.01, y: 0.0, z: 0.06 + seq as f64 * 1e-4 }),
            axis: Some(v1::Vector3 { x: 0.0, y: 0.0, z: 1.0 }),
            fit_latency_ns: 50_000,
            ..Default::default()
        }
    }

    fn keyframe(seq: u64, ts_ms: u64, bins: u32) -> v1::FrameFeatures {
        v1::FrameFeatures {
            sequence: seq,
            timestamp_ns: ts_ms * 1_000_000,
            is_keyframe: true,
            flow: (seq > 0).then(|| v1::QuantizedFlow {
                width: 80,
                height: 60,
                bins,
                values: vec![bins / 2 + 3; 2 * 80 * 60],
                range_px: 800.0,
            }),
            latency: Some(v1::StageLatency { decode_ns: 1_000, preprocess_ns: 2_000, ..Default::default() }),
            ..Default::default()
        }
    }

    fn step(core: &mut SessionCore, features: &v1::FrameFeatures) -> Result<v1::PoseEstimate, InBand> {
        let mut work = core.begin_keyframe(features);
        let done = work.step.take().map(|mut s| {
            let error = s.run().err();
            StepDone { state: s.state, error, ran: Duration::from_micros(5) }
        });
        core.end_keyframe(work, done)
    }

    fn vo_restart(ts_ms: u64) -> v1::VoEvent {
        v1::VoEvent { timestamp_ns: ts_ms * 1_000_000, restart: true, ..Default::default() }
    }

    /// A VO step turning the camera by `angle` rad about its own z axis, moving along x.
    fn vo_step(from_ms: u64, to_ms: u64, angle: f64) -> v1::VoEvent {
        let q = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), angle);
        v1::VoEvent {
            timestamp_ns: to_ms * 1_000_000,
            restart: false,
            from_timestamp_ns: from_ms * 1_000_000,
            rotation: Some(v1::Quaternion { w: q.w, x: q.i, y: q.j, z: q.k }),
            direction: Some(v1::Vector3 { x: 1.0, y: 0.0, z: 0.0 }),
            inliers: 100,
        }
    }

    fn roll_of(e: &v1::PoseEstimate) -> f64 {
        pose_from_proto_est(e).rotation.euler_angles().2
    }

    fn pose_from_proto_est(e: &v1::PoseEstimate) -> Pose {
        capsule_wire::geometry::pose_from_proto(e.pose.as_ref().unwrap()).unwrap()
    }

    /// `ekf-vo`: the keyframes' VO events are weighed in order (the roll follows the VO's turn,
    /// which no fit shows), unusable values are skipped and restart the chain, and without a
    /// usable step for 2 s the estimate says it is the fits' alone.
    #[test]
    fn ekf_vo_weighs_the_vo_events_and_says_when_vision_is_missing() {
        let start = Pose::from_parts(Translation3::new(0.01, 0.0, 0.072), UnitQuaternion::identity());
        let mut core = SessionCore::new(Estimator::ClassicalVo, setup(Some(start)), Duration::from_millis(100), 64);
        assert_eq!(core.model_version(), "ekf-vo");
        let mut k0 = keyframe(0, 0, 1024);
        k0.vo_events = vec![vo_restart(0)];
        let e = step(&mut core, &k0).unwrap();
        assert_eq!(e.source, v1::PoseSource::Initial as i32);
        let mut last = e;
        for k in 1..=10u64 {
            let mut kf = keyframe(k, k * 100, 1024);
            kf.vo_events = vec![vo_step((k - 1) * 100, k * 100, 0.05)];
            last = step(&mut core, &kf).unwrap();
            assert_eq!(last.source, v1::PoseSource::Fused as i32, "keyframe {k}");
            assert_eq!(last.model_version, "ekf-vo");
        }
        let roll = roll_of(&last);
        assert!((0.35..0.55).contains(&roll), "roll {roll} rad, the VO's 0.5");
        // Non-unit values (a huge quaternion, a zero direction) are skipped: no step is chained
        // (the roll goes on at the filter's rate only: 0.1 rad over the 200 ms to this keyframe).
        let mut bad = vo_step(1000, 1100, 0.05);
        bad.rotation = Some(v1::Quaternion { w: 1e200, x: 1e200, y: 0.0, z: 0.0 });
        let mut zero = vo_step(1100, 1200, 0.05);
        zero.direction = Some(v1::Vector3 { x: 0.0, y: 0.0, z: 0.0 });
        let mut kf = keyframe(11, 1200, 1024);
        kf.vo_events = vec![bad, zero];
        let e = step(&mut core, &kf).unwrap();
        assert!((roll_of(&e) - roll - 0.1).abs() < 0.03, "{} vs {roll}", roll_of(&e));
        assert_eq!(core.vo.as_ref().unwrap().skipped_events, 2);
        // Keyframes without events: after 2 s without a usable step, the fits' alone.
        let quiet = step(&mut core, &keyframe(12, 3200, 1024)).unwrap();
        assert_eq!(quiet.source, v1::PoseSource::MagneticOnly as i32);
        // A step from the last restart chains again.
        let mut kf = keyframe(13, 3300, 1024);
        kf.vo_events = vec![vo_step(1200, 3300, 0.05)];
        assert_eq!(step(&mut core, &kf).unwrap().source, v1::PoseSource::Fused as i32);
        // An overlong list is cut to its newest MAX_VO_EVENTS_PER_KEYFRAME, the first a restart.
        let mut kf = keyframe(14, 3400 + 200, 1024);
        kf.vo_events = (0..200u64).map(|i| vo_step(3300 + i, 3301 + i, 0.0)).collect();
        assert!(step(&mut core, &kf).is_ok());
    }

    #[test]
    fn sources_follow_the_rules() {
        let mut core =
            SessionCore::new(Estimator::Network(model(Variant::Fusion)), setup(None), Duration::from_millis(100), 64);
        // No fit yet: the first keyframe cannot start the session.
        let e = step(&mut core, &keyframe(0, 0, 1024)).unwrap_err();
        assert_eq!(e.reason, "no_initial_pose");
        assert!(!core.initialized());
        // A rejected sample is answered in-band; a diverged fit is stepped as invalid.
        let mut rejected = fit(0, 1, v1::FitStatus::Rejected);
        rejected.error = Some(v1::InBandError { code: 3, message: "sample 0: bad".into(), sequence: 0 });
        assert_eq!(core.on_magnetic(rejected).unwrap().message, "sample 0: bad");
        assert!(core.on_magnetic(fit(1, 5, v1::FitStatus::Diverged)).is_none());
        assert!(core.on_magnetic(fit(2, 15, v1::FitStatus::Ok)).is_none());
        // The session starts at the first valid fit through the hand-eye calibration.
        let e = step(&mut core, &keyframe(1, 10, 1024)).unwrap();
        assert_eq!(e.source, v1::PoseSource::Initial as i32);
        assert_eq!(e.magnetic.as_ref().unwrap().sequence, 2);
        let p = e.pose.unwrap().position_m.unwrap();
        assert!((p.z - (0.0602 + 0.012)).abs() < 1e-12, "{p:?}");
        // The fit at 15 ms is after the keyframe at 10 ms: still waiting.
        assert_eq!(core.pending.len(), 1);
        // Fused at 20 ms: both poses applied first, the latest valid one reported.
        assert!(core.on_magnetic(fit(3, 25, v1::FitStatus::Ok)).is_none());
        let e = step(&mut core, &keyframe(2, 20, 1024)).unwrap();
        assert_eq!(e.source, v1::PoseSource::Fused as i32, "{e:?}");
        assert_eq!(e.magnetic.as_ref().unwrap().sequence, 2);
        let l = e.latency.unwrap();
        assert_eq!((l.decode_ns, l.preprocess_ns, l.magnetic_ns, l.inference_ns), (1_000, 2_000, 50_000, 5_000));
        assert_eq!(core.pending.len(), 1);
        // 200 ms later without a new fit: vision only.
        let e = step(&mut core, &keyframe(3, 225, 1024)).unwrap();
        assert_eq!(e.source, v1::PoseSource::VisionOnly as i32);
        assert!(e.magnetic.is_none());
        // A flow with the wrong bins: the recent fit through the hand-eye calibration.
        assert!(core.on_magnetic(fit(4, 240, v1::FitStatus::Ok)).is_none());
        let prev = core.pose.unwrap();
        let e = step(&mut core, &keyframe(4, 250, 512)).unwrap();
        assert_eq!(e.source, v1::PoseSource::MagneticOnly as i32);
        let expected =
            capsule_wire::magnetics::camera_from_magnetic(&fit(4, 240, v1::FitStatus::Ok), &hand_eye(), Some(&prev))
                .unwrap();
        let got = capsule_record::pose_from_proto(e.pose.as_ref().unwrap()).unwrap();
        assert!((got.translation.vector - expected.translation.vector).norm() < 1e-6);
        assert!(got.rotation.angle_to(&expected.rotation) < 1e-6);
        // ... which becomes the current pose the next step starts from.
        let s = core.state.as_ref().unwrap();
        assert!((f64::from(s.pose[2]) - expected.translation.z).abs() < 1e-6);
        // No usable flow and no recent fit: no estimate.
        let e = step(&mut core, &keyframe(5, 900, 7)).unwrap_err();
        assert_eq!(e.reason, "no_estimate");
        assert!(e.message.contains("frame 5: no estimate: no usable flow (flow has 7 bins"), "{}", e.message);
        // The session goes on.
        assert!(step(&mut core, &keyframe(6, 950, 1024)).is_ok());
    }

    #[test]
    fn an_initial_pose_and_a_dvo_model_give_vision_only() {
        let start = Pose::from_parts(Translation3::new(0.0, 0.01, 0.07), UnitQuaternion::identity());
        let mut core = SessionCore::new(
            Estimator::Network(model(Variant::Dvo)),
            setup(Some(start)),
            Duration::from_millis(100),
            64,
        );
        assert!(core.on_magnetic(fit(0, 1, v1::FitStatus::Ok)).is_none());
        let e = step(&mut core, &keyframe(0, 2, 1024)).unwrap();
        assert_eq!(e.source, v1::PoseSource::Initial as i32);
        let p = e.pose.unwrap().position_m.unwrap();
        assert_eq!((p.x, p.y, p.z), (0.0, 0.01, 0.07));
        assert!(core.on_magnetic(fit(1, 3, v1::FitStatus::Ok)).is_none());
        let e = step(&mut core, &keyframe(1, 4, 1024)).unwrap();
        assert_eq!(e.source, v1::PoseSource::VisionOnly as i32);
        let moved = capsule_record::pose_from_proto(e.pose.as_ref().unwrap()).unwrap();
        assert!((moved.translation.vector - Vector3::new(0.0, 0.01, 0.07)).norm() < 0.05);
    }

    /// A core rebuilt from its snapshot (through the file format) continues exactly as the
    /// original: a network (its LSTM states) and `magnetic-kalman` (its filter); the EKFs say
    /// they restart.
    #[test]
    fn a_restored_core_continues_exactly() {
        let start = Pose::from_parts(Translation3::new(0.01, 0.0, 0.072), UnitQuaternion::identity());
        let feed = |core: &mut SessionCore, k: u64| {
            assert!(core.on_magnetic(fit(2 * k, 20 * k, v1::FitStatus::Ok)).is_none());
            assert!(core.on_magnetic(fit(2 * k + 1, 20 * k + 15, v1::FitStatus::Ok)).is_none());
            step(core, &keyframe(k, 20 * k + 10, 1024)).unwrap()
        };
        let estimators = [
            (Estimator::Network(model(Variant::Fusion)), false),
            (Estimator::MagneticKalman, false),
            (Estimator::OdometryEkf { model: model(Variant::Fusion), version: "x+ekf".into() }, true),
        ];
        for (estimator, approximate) in estimators {
            let version = estimator.version().to_string();
            let new = || SessionCore::new(estimator.clone(), setup(Some(start)), Duration::from_millis(100), 64);
            let mut a = new();
            for k in 0..5 {
                feed(&mut a, k);
            }
            let snap = crate::resume::Snapshot {
                start: Some(v1::SessionStart::default()),
                core: Some(a.snapshot().unwrap()),
                ..Default::default()
            };
            let snap = crate::resume::decode(&crate::resume::encode(&snap)).unwrap().core.unwrap();
            let (mut b, approx) = SessionCore::restore(
                estimator.clone(),
                setup(Some(start)),
                Duration::from_millis(100),
                64,
                &snap,
                80_000_000,
            )
            .unwrap();
            assert_eq!(approx, approximate, "{version}");
            assert_eq!(b.pending.len(), a.pending.len());
            for k in 5..10 {
                let (ea, eb) = (feed(&mut a, k), feed(&mut b, k));
                if !approximate {
                    assert_eq!(ea, eb, "{version}: keyframe {k}");
                }
            }
            // A snapshot of the wrong model's state is refused, never a panic.
            if let Estimator::Network(_) = estimator {
                let dvo = Estimator::Network(model(Variant::Dvo));
                let mut bad = snap.clone();
                bad.state.as_mut().unwrap().mag_h.push(0.0);
                let e = SessionCore::restore(estimator.clone(), setup(None), Duration::ZERO, 64, &bad, 0).unwrap_err();
                assert!(e.contains("does not fit"), "{e}");
                let _ = SessionCore::restore(dvo, setup(None), Duration::ZERO, 64, &snap, 0);
                let mut nan = snap.clone();
                nan.pose = vec![f64::NAN; 7];
                assert!(SessionCore::restore(estimator.clone(), setup(None), Duration::ZERO, 64, &nan, 0).is_err());
            }
        }
    }

    #[test]
    fn waiting_magnetic_poses_are_bounded() {
        let mut core =
            SessionCore::new(Estimator::Network(model(Variant::Fusion)), setup(None), Duration::from_millis(100), 8);
        for j in 0..20 {
            assert!(core.on_magnetic(fit(j, j, v1::FitStatus::Ok)).is_none());
        }
        assert!(core.pending.len() <= 8, "before the session starts, the newest are kept");
        step(&mut core, &keyframe(0, 0, 1024)).unwrap();
        for j in 20..40 {
            assert!(core.on_magnetic(fit(j, j, v1::FitStatus::Ok)).is_none());
            if let Some(mut s) = core.begin_flush() {
                assert!(s.flow.is_none() && !s.magnetic.is_empty());
                let error = s.run().err();
                assert!(core.end_flush(StepDone { state: s.state, error, ran: Duration::ZERO }).is_none());
            }
            assert!(core.pending.len() <= 8);
        }
    }
}
