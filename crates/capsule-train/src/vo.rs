//! The classical geometric VO (capsule-vo's [`GeometricVo`], the fusion paper's "EVO"
//! baseline, issue 17) over a session's recorded frames, and the two estimators built on it
//! that `capsule eval` reports beside the networks:
//!
//! - `vo (geometric)`: the VO's keyframe steps chained from the initial pose, each step's
//!   translation scaled by the distance the magnetic Kalman filter says the camera travelled
//!   between the step's two times (the scale reference a deployment has: the VO itself sees the
//!   direction only; capsule-vo's README); after a loss the trajectory restarts from its own
//!   last pose (no magnetic re-anchoring: what drifts is the VO's). At an evaluation keyframe
//!   the pose is the latest VO keyframe's (a keyframe VO has nothing newer).
//! - `ekf-vo`: capsule-filter's `OdometryEkf` over every usable fit at the Hall rate and the VO's increments
//!   at the VO's own keyframes ([`DEFAULT_CLASSICAL_VO_NOISE`]), predicted to each evaluation
//!   keyframe. The VO's rotation is independent of the magnetic input (it comes from the frames
//!   alone), and it is what carries the roll about the magnet's axis that 5-DoF fits cannot
//!   see; its translation's norm is the Kalman filter's, so it is told with a large sigma.
//!
//! Frames are decoded from the recording at full size to grey (the preprocessing service's
//! decoder, [`capsule_vision::decode_frame`]), tracked on the raw frames, the tracks undistorted
//! with the session's Brown-Conrady coefficients before the epipolar geometry.

use std::path::Path;
use std::time::Instant;

use capsule_filter::{EkfConfig, KalmanConfig, ScaledVoEkf, VoNoise};
use capsule_geometry::Pose;
use capsule_record::{SessionEvent, SessionReader};
use capsule_vision::settings::DEFAULT_MAX_FRAME_PIXELS;
use capsule_vo::{BrownConrady, GeometricVo, Intrinsics, StepOutcome, VoConfig, VoStep};
use nalgebra::Vector3;

use crate::TrainError;
use crate::features::{MagneticFix, beyond_limit, filter_fix, seconds_since};
use crate::train::Prepared;

/// The noise `ekf-vo` tells the EKF for a classical-VO increment (capsule-filter's, one
/// definition for the evaluation and the fusion service).
pub use capsule_filter::DEFAULT_CLASSICAL_VO_NOISE;

/// The grid `--tune-vo` searches for the classical VO's noise (every combination).
pub const CLASSICAL_VO_TUNING_GRID: ([f64; 2], [f64; 3], [f64; 3], [f64; 2]) =
    ([3e-4, 1e-3], [0.0, 0.3, 1.0], [0.01, 0.03, 0.1], [0.1, 0.3]);

/// The roll-rate priors (rad/s, [`capsule_filter::EkfConfig::roll_rate_sigma_with_vision`])
/// `--tune-vo` tries with every point of [`CLASSICAL_VO_TUNING_GRID`].
pub const CLASSICAL_VO_ROLL_PRIOR_GRID: [f64; 2] = [1.0, 0.1];

/// The lateral-rotation factors ([`VoNoise::lateral_rotation_factor`]) `--tune-vo` tries with
/// every point of [`CLASSICAL_VO_TUNING_GRID`].
pub const CLASSICAL_VO_LATERAL_GRID: [f64; 3] = [1.0, 3.0, 10.0];

/// What the VO reported, in order. Times are the frames' timestamps.
#[derive(Debug, Clone)]
pub enum VoEvent {
    /// The VO (re)started at this frame: no increment links it to the previous keyframe.
    Start { timestamp_ns: u64 },
    /// A keyframe and the step to it from the previous VO keyframe (`inlier_pairs` dropped).
    Step { from_ns: u64, to_ns: u64, step: VoStep },
}

impl VoEvent {
    fn timestamp_ns(&self) -> u64 {
        match self {
            Self::Start { timestamp_ns } => *timestamp_ns,
            Self::Step { to_ns, .. } => *to_ns,
        }
    }
}

/// The VO over one session.
#[derive(Debug, Clone)]
pub struct SessionVo {
    pub events: Vec<VoEvent>,
    /// Frames given to the VO.
    pub frames: usize,
    /// Frames that did not decode (skipped, as the preprocessing service rejects them).
    pub undecodable: usize,
    /// Keyframe steps and losses (restarts after the first start).
    pub steps: usize,
    pub losses: usize,
    /// Time in the VO itself (decoding excluded), seconds.
    pub vo_seconds: f64,
}

/// The camera of a session header as the VO takes it.
pub fn camera_of(header: &capsule_record::SessionHeader) -> (Intrinsics, BrownConrady) {
    let c = &header.camera;
    (
        Intrinsics { fx: c.fx_px, fy: c.fy_px, cx: c.cx_px, cy: c.cy_px },
        BrownConrady { k1: c.k1, k2: c.k2, p1: c.p1, p2: c.p2, k3: c.k3 },
    )
}

/// Runs the VO over the frames of the recording at `path` (up to `session_seconds` after the
/// first timed event, as the features are cut).
pub fn run_vo(path: &Path, config: &VoConfig, session_seconds: Option<f64>) -> Result<SessionVo, TrainError> {
    let session_err = |m: String| TrainError::Session { path: path.display().to_string(), reason: m };
    let reader = SessionReader::open(path).map_err(|e| session_err(e.to_string()))?;
    let (intrinsics, distortion) = camera_of(reader.header());
    let vo_err = |e: capsule_vo::VoError| session_err(format!("visual odometry: {e}"));
    let build = || -> Result<GeometricVo, TrainError> {
        let mut vo = GeometricVo::new(intrinsics, *config).map_err(vo_err)?;
        if let Some(f) = distortion.undistorter(intrinsics).map_err(vo_err)? {
            vo = vo.with_undistortion(f);
        }
        Ok(vo)
    };
    let mut vo = build()?;
    let mut last_ts: Option<u64> = None;
    let limit_ns = session_seconds.map(|s| (s * 1e9) as u64);
    let mut first_ns: Option<u64> = None;
    let mut t0: Option<u64> = None;
    let mut keyframe_ns = 0u64;
    let mut out = SessionVo { events: Vec::new(), frames: 0, undecodable: 0, steps: 0, losses: 0, vo_seconds: 0.0 };
    for event in reader {
        let event = event.map_err(|e| session_err(e.to_string()))?;
        if beyond_limit(&event, limit_ns, &mut first_ns) {
            break;
        }
        let SessionEvent::Frame(frame) = event else { continue };
        let wire = capsule_wire::vision::frame(&frame);
        let plane = capsule_vision::session::frame_bytes(&wire, DEFAULT_MAX_FRAME_PIXELS)
            .ok()
            .and_then(|bytes| capsule_vision::decode_frame(bytes).ok());
        let Some(plane) = plane else {
            out.undecodable += 1;
            continue;
        };
        let ts = frame.timestamp_ns;
        let start = *t0.get_or_insert(ts);
        if last_ts.is_some_and(|last| ts < last) {
            // Out of order: the VO needs non-decreasing times; skipped as a bad frame (as the
            // preprocessing service rejects it).
            out.undecodable += 1;
            continue;
        }
        last_ts = Some(ts);
        out.frames += 1;
        let clock = Instant::now();
        let pushed = vo.push_frame(seconds_since(ts, start), &plane);
        out.vo_seconds += clock.elapsed().as_secs_f64();
        let Ok(outcome) = pushed else {
            // The VO refused the frame (as the service does: rebuilt, the next frame restarts it).
            out.losses += 1;
            vo = build()?;
            continue;
        };
        match outcome {
            StepOutcome::Started { .. } => {
                out.events.push(VoEvent::Start { timestamp_ns: ts });
                keyframe_ns = ts;
            }
            StepOutcome::Lost { .. } => {
                out.losses += 1;
                out.events.push(VoEvent::Start { timestamp_ns: ts });
                keyframe_ns = ts;
            }
            StepOutcome::Keyframe(mut step) => {
                step.inlier_pairs = Vec::new();
                out.steps += 1;
                out.events.push(VoEvent::Step { from_ns: keyframe_ns, to_ns: ts, step });
                keyframe_ns = ts;
            }
            StepOutcome::Tracking { .. } | StepOutcome::Skipped => {}
        }
    }
    Ok(out)
}

/// The poses of `vo (geometric)` and `ekf-vo` at each keyframe of `s` after the first (see the
/// module documentation), both started at `initial` at keyframe 0's time:
/// [`ScaledVoEkf`] over the fits and the VO's events in time order (fits first at equal times).
pub fn vo_estimates(
    s: &Prepared,
    vo: &SessionVo,
    initial: &Pose,
    kalman_config: KalmanConfig,
    ekf_config: EkfConfig,
    noise: &VoNoise,
) -> Result<(Vec<Pose>, Vec<Pose>), TrainError> {
    let f = &s.features;
    let err = |e: capsule_filter::FilterError| TrainError::Internal(format!("{}: filter: {e}", f.name));
    let t0 = f.keyframes[0].timestamp_ns;
    let mut filter =
        ScaledVoEkf::new(kalman_config, ekf_config, *noise, f.camera_from_magnet, 0.0, initial).map_err(err)?;
    // The fits after keyframe 0 (the Kalman baseline's rule), the VO's events from it.
    let mut feed = Feed {
        fits: &f.magnetic,
        events: &vo.events,
        next_fit: f.magnetic.partition_point(|m| m.timestamp_ns <= t0),
        next_event: vo.events.partition_point(|e| e.timestamp_ns() < t0),
        t0,
    };
    let mut vo_poses = Vec::with_capacity(s.keyframes());
    let mut ekf_poses = Vec::with_capacity(s.keyframes());
    for k in 1..s.keyframes() {
        let tk = f.keyframes[k].timestamp_ns;
        feed.until(&mut filter, tk).map_err(err)?;
        ekf_poses.push(filter.pose_at(seconds_since(tk, t0)).map_err(err)?);
        vo_poses.push(filter.vo_pose());
    }
    Ok((vo_poses, ekf_poses))
}

/// The fits and the VO's events of a session going into a [`ScaledVoEkf`] in time order (fits
/// first at equal times), from the indices given, on a clock starting at `t0` (ns).
struct Feed<'a> {
    fits: &'a [MagneticFix],
    events: &'a [VoEvent],
    next_fit: usize,
    next_event: usize,
    t0: u64,
}

impl Feed<'_> {
    /// Everything up to `until_ns`. A fit the filter refuses leaves it as it was; a step it
    /// refuses restarts the VO's chain there, as the fusion service does.
    fn until(&mut self, filter: &mut ScaledVoEkf, until_ns: u64) -> capsule_filter::Result<()> {
        loop {
            let fit_ts = self.fits.get(self.next_fit).map(|m| m.timestamp_ns).filter(|&t| t <= until_ns);
            let event_ts = self.events.get(self.next_event).map(VoEvent::timestamp_ns).filter(|&t| t <= until_ns);
            let fit_first = match (fit_ts, event_ts) {
                (None, None) => return Ok(()),
                (Some(tf), Some(tv)) => tf <= tv,
                (Some(_), None) => true,
                (None, Some(_)) => false,
            };
            if fit_first {
                let m = &self.fits[self.next_fit];
                self.next_fit += 1;
                if let Some(fix) = filter_fix(m, seconds_since(m.timestamp_ns, self.t0)) {
                    let _ = filter.update_fix(&fix);
                }
                continue;
            }
            let event = &self.events[self.next_event];
            self.next_event += 1;
            match event {
                VoEvent::Start { timestamp_ns } => filter.vo_start(seconds_since(*timestamp_ns, self.t0))?,
                VoEvent::Step { from_ns, to_ns, step } => {
                    // A step from before the start restarts (the filter only knows later times).
                    let (from, to) = (seconds_since(*from_ns, self.t0), seconds_since(*to_ns, self.t0));
                    if filter.vo_step(from, to, &step.rotation, &step.direction).is_err() {
                        filter.vo_start(to)?;
                    }
                }
            }
        }
    }
}

/// `capsule vo`'s result: at every keyframe of the VO (its starts and steps), the scaled VO's
/// pose and the EKF's, and the ground truth when the recording has it.
#[derive(Debug, Clone)]
pub struct VoTrack {
    /// `(timestamp_ns, vo (geometric) pose, ekf-vo pose, truth)`.
    pub poses: Vec<(u64, Pose, Pose, Option<Pose>)>,
    pub run: SessionVo,
    /// Where the estimates started: `"truth"` or `"magnetic"`.
    pub initial: &'static str,
}

/// The classical VO and `ekf-vo` over a whole recording, without the network's features (no
/// ground truth needed): the Hall samples through the magnetic localizer's defaults, the frames
/// through [`run_vo`], both into [`ScaledVoEkf`] in time order, started at the recorded ground
/// truth of the first frame when `from_truth` and the recording has it, else at the first
/// valid fit (roll as the localizer reports it: unobservable).
pub fn vo_track(path: &Path, config: &VoConfig, noise: &VoNoise, from_truth: bool) -> Result<VoTrack, TrainError> {
    let session_err = |m: String| TrainError::Session { path: path.display().to_string(), reason: m };
    let reader = SessionReader::open(path).map_err(|e| session_err(e.to_string()))?;
    let camera_from_magnet = reader
        .header()
        .camera
        .camera_from_magnet
        .as_ref()
        .and_then(capsule_record::pose_from_proto)
        .ok_or_else(|| session_err("the camera description has no valid camera_from_magnet (hand-eye)".into()))?;
    let mut truth = std::collections::HashMap::new();
    for event in reader {
        if let SessionEvent::CameraTruth { timestamp_ns, pose } = event.map_err(|e| session_err(e.to_string()))? {
            truth.insert(timestamp_ns, pose);
        }
    }
    let fits = crate::features::extract_magnetic(path, &crate::features::FeatureConfig::new(80, 60))?;
    let run = run_vo(path, config, None)?;
    let Some(t0) = run.events.first().map(VoEvent::timestamp_ns) else {
        return Err(session_err("no frame could be decoded: the VO has nothing to track".into()));
    };
    let from_fit = || {
        fits.iter().find(|m| m.valid).and_then(|m| {
            capsule_geometry::camera_from_fit(
                &Vector3::from(m.position),
                &Vector3::from(m.axis),
                &camera_from_magnet,
                None,
            )
        })
    };
    let (initial, initial_name) = match (from_truth, truth.get(&t0)) {
        (true, Some(p)) => (*p, "truth"),
        _ => (from_fit().ok_or_else(|| session_err("no valid magnetic fit to start from".into()))?, "magnetic"),
    };
    let err = |e: capsule_filter::FilterError| session_err(format!("filter: {e}"));
    let mut filter = ScaledVoEkf::new(
        KalmanConfig::default(),
        capsule_filter::classical_vo_ekf_config(),
        *noise,
        camera_from_magnet,
        0.0,
        &initial,
    )
    .map_err(err)?;
    // Every fit from the first frame on (as the fusion service weighs them), every VO event.
    let mut feed = Feed {
        fits: &fits,
        events: &run.events,
        next_fit: fits.partition_point(|m| m.timestamp_ns < t0),
        next_event: 0,
        t0,
    };
    let mut poses = Vec::with_capacity(run.events.len());
    for event in &run.events {
        let tv = event.timestamp_ns();
        feed.until(&mut filter, tv).map_err(err)?;
        let ekf = filter.pose_at(seconds_since(tv, t0)).map_err(err)?;
        poses.push((tv, filter.vo_pose(), ekf, truth.get(&tv).copied()));
    }
    Ok(VoTrack { poses, run, initial: initial_name })
}
