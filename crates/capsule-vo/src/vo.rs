//! A keyframe visual odometry over a frame sequence: corners tracked frame to frame by
//! pyramidal Lucas-Kanade with the forward-backward check, a keyframe when the tracks' median
//! displacement since the last keyframe reaches `keyframe_parallax_px` (or too few tracks are
//! left), the relative pose between consecutive keyframes by RANSAC on the essential matrix,
//! corners re-detected at a keyframe when fewer than `min_tracks` survive.
//!
//! Scale: a monocular VO sees the translation's direction only. [`GeometricVo`] reports
//! unit-direction steps ([`VoStep`]); [`VoTrajectory`] chains them with the translation norm of
//! each step supplied by the caller from a reference: the distance the camera travelled between
//! the two keyframes' times, taken from ground truth for evaluation or from the magnetic fits'
//! positions in use (the crate README says which figures use which).
//!
//! Output for `capsule-filter`'s `OdometryEkf`: every [`VoKeyframe`] has its time and the
//! camera pose (`world_from_camera`, starting from the pose the caller gives, so an odometry
//! pose to pass to `OdometryEkf::keyframe`) and its increment from the previous keyframe in that
//! keyframe's camera frame; after [`StepOutcome::Lost`] the caller restarts the trajectory
//! (`OdometryEkf::restart_odometry`).

use capsule_vision::Plane;
use nalgebra::{Isometry3, Point2, Rotation3, Translation3, Unit, UnitQuaternion, Vector3};

use crate::corners::{CornerParams, good_features_to_track_excluding};
use crate::epipolar::{Intrinsics, RansacParams, estimate_relative_pose};
use crate::error::{Result, VoError};
use crate::klt::{LkParams, LkTracker, Pyramid};

/// The VO's parameters.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct VoConfig {
    /// Corner detection (default: at most 400 corners, quality 0.01, 8 px apart).
    pub corners: CornerParams,
    /// The tracker (OpenCV's defaults, forward-backward threshold 1 px; `gain_bias` off: on
    /// three simulated sessions it helped one and hurt another, BENCHMARKS.md).
    pub lk: LkParams,
    /// RANSAC on the essential matrix (defaults, threshold 1 px, but points up to 10^4
    /// baselines away count as in front: keyframes a millimetre apart see a wall centimetres
    /// away).
    pub ransac: RansacParams,
    /// Re-detect corners at a keyframe when fewer tracks than this survive; a keyframe is
    /// forced when fewer remain (default 100).
    pub min_tracks: usize,
    /// A keyframe when the median displacement of the tracks since the last keyframe reaches
    /// this, pixels (default 12).
    pub keyframe_parallax_px: f32,
    /// A step needs this many inliers in front of both cameras (default 15).
    pub min_inliers: usize,
    /// Integer reduction of the frames before tracking (area average; 1: full resolution,
    /// default). Tracks are mapped back to full-resolution pixels before undistortion and the
    /// epipolar geometry (the intrinsics stay the full frame's), and the parallax rule and
    /// the RANSAC threshold are in full-resolution pixels; corner spacing and the tracker's
    /// window are in reduced pixels. 2 costs about a quarter of the tracking time.
    pub input_reduction: u32,
    /// Track every `frame_stride`-th frame only (1: every frame). The others are answered
    /// [`StepOutcome::Skipped`] at no cost; the tracker then bridges `frame_stride` frames'
    /// motion (its pyramid handles tens of pixels).
    pub frame_stride: u32,
}

impl Default for VoConfig {
    fn default() -> Self {
        Self {
            corners: CornerParams { max_corners: 400, quality_level: 0.01, min_distance: 8.0, block_size: 3 },
            lk: LkParams::default(),
            ransac: RansacParams { max_depth_baselines: 1e4, ..RansacParams::default() },
            min_tracks: 100,
            keyframe_parallax_px: 12.0,
            min_inliers: 15,
            input_reduction: 1,
            frame_stride: 1,
        }
    }
}

impl VoConfig {
    /// Checks every part.
    pub fn validate(&self) -> Result<()> {
        self.corners.validate()?;
        self.lk.validate()?;
        self.ransac.validate()?;
        if !(self.keyframe_parallax_px.is_finite() && self.keyframe_parallax_px > 0.0) {
            return Err(VoError::InvalidParameter {
                name: "keyframe_parallax_px",
                reason: format!("{} is not a finite value > 0", self.keyframe_parallax_px),
            });
        }
        if !(1..=10).contains(&self.frame_stride) {
            return Err(VoError::InvalidParameter {
                name: "frame_stride",
                reason: format!("{} is not in 1..=10", self.frame_stride),
            });
        }
        if !(1..=8).contains(&self.input_reduction) {
            return Err(VoError::InvalidParameter {
                name: "input_reduction",
                reason: format!("{} is not in 1..=8", self.input_reduction),
            });
        }
        if self.min_inliers < 8 {
            return Err(VoError::InvalidParameter { name: "min_inliers", reason: format!("{} < 8", self.min_inliers) });
        }
        Ok(())
    }
}

/// The relative motion between two consecutive keyframes, translation up to scale.
#[derive(Debug, Clone, PartialEq)]
pub struct VoStep {
    /// The earlier keyframe's time, seconds.
    pub from_time_s: f64,
    /// The later keyframe's time.
    pub to_time_s: f64,
    /// The later camera's orientation in the earlier camera's frame.
    pub rotation: UnitQuaternion<f64>,
    /// Direction of the later camera's centre in the earlier camera's frame (unit).
    pub direction: Unit<Vector3<f64>>,
    /// Tracks between the two keyframes.
    pub tracked: usize,
    /// Of them, inliers of the pose (RANSAC and cheirality).
    pub inliers: usize,
    /// Median track displacement, pixels.
    pub parallax_px: f32,
    /// First-order standard deviation of the rotation, degrees (worst axis; NaN: unknown).
    pub rotation_sigma_deg: f64,
    /// First-order standard deviation of the translation direction, degrees (worst axis;
    /// large when the data hardly constrain the translation, NaN: unknown).
    pub direction_sigma_deg: f64,
    /// The inliers' positions (as tracked, before undistortion, in full-resolution pixels) in
    /// the earlier and in the later keyframe: the correspondences behind the step.
    pub inlier_pairs: Vec<(Point2<f32>, Point2<f32>)>,
}

impl VoStep {
    /// The increment `T_earlier_later` (maps later-camera coordinates to earlier-camera ones)
    /// with the translation scaled to `translation_norm_m`.
    pub fn increment(&self, translation_norm_m: f64) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::from(self.direction.into_inner() * translation_norm_m), self.rotation)
    }
}

/// What one frame gave.
#[derive(Debug, Clone, PartialEq)]
pub enum StepOutcome {
    /// The first frame (or the first after a loss): the keyframe, with its corner count.
    Started {
        /// Corners detected.
        corners: usize,
    },
    /// Not looked at (`VoConfig::frame_stride`).
    Skipped,
    /// Tracked, not a keyframe.
    Tracking {
        /// Tracks alive since the keyframe.
        tracked: usize,
        /// Their median displacement since the keyframe, pixels.
        parallax_px: f32,
    },
    /// A new keyframe and the step to it from the previous keyframe.
    Keyframe(VoStep),
    /// The pose to this frame could not be estimated; the VO restarted here (this frame is
    /// the new first keyframe). The caller's trajectory restarts too.
    Lost {
        /// Why.
        reason: String,
        /// Corners detected for the restart.
        corners: usize,
    },
}

struct KeyState {
    time_s: f64,
    /// Track positions in the keyframe and in the latest frame.
    at_keyframe: Vec<Point2<f32>>,
    current: Vec<Point2<f32>>,
}

/// The geometric VO (see the module documentation).
pub struct GeometricVo {
    intrinsics: Intrinsics,
    config: VoConfig,
    tracker: LkTracker,
    state: Option<KeyState>,
    previous: Option<Pyramid>,
    spare: Option<Pyramid>,
    last_time_s: Option<f64>,
    /// Frames given since the VO (re)started, for the stride.
    frames_since_start: u64,
    undistort: Option<Undistort>,
}

/// Maps a tracked (distorted) pixel to its undistorted pixel under the VO's intrinsics.
pub type Undistort = Box<dyn Fn(Point2<f32>) -> Point2<f32> + Send + Sync>;

impl std::fmt::Debug for GeometricVo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GeometricVo")
            .field("intrinsics", &self.intrinsics)
            .field("tracks", &self.state.as_ref().map(|s| s.current.len()))
            .finish_non_exhaustive()
    }
}

/// A pixel of a frame reduced `r` times in the full frame (pixel centres aligned).
fn to_full(p: &Point2<f32>, r: usize) -> Point2<f32> {
    if r == 1 {
        return *p;
    }
    let r = r as f32;
    Point2::new((p.x + 0.5) * r - 0.5, (p.y + 0.5) * r - 0.5)
}

fn median(mut v: Vec<f32>) -> f32 {
    if v.is_empty() {
        return 0.0;
    }
    let mid = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, f32::total_cmp);
    *m
}

impl GeometricVo {
    /// A VO for a camera with `intrinsics` (frames undistorted, or distortion negligible).
    pub fn new(intrinsics: Intrinsics, config: VoConfig) -> Result<Self> {
        intrinsics.validate()?;
        config.validate()?;
        Ok(Self {
            intrinsics,
            tracker: LkTracker::new(config.lk)?,
            config,
            state: None,
            previous: None,
            spare: None,
            last_time_s: None,
            frames_since_start: 0,
            undistort: None,
        })
    }

    /// Tracks are undistorted by `f` before the pose is estimated (tracking itself runs on the
    /// raw frames).
    pub fn with_undistortion(mut self, f: Undistort) -> Self {
        self.undistort = Some(f);
        self
    }

    /// The configuration.
    pub fn config(&self) -> &VoConfig {
        &self.config
    }

    /// The tracks alive (their positions in the latest frame).
    pub fn tracks(&self) -> &[Point2<f32>] {
        self.state.as_ref().map_or(&[], |s| &s.current)
    }

    /// Processes the next frame (grey, 0..255; the same size as the previous ones unless the
    /// VO restarts) taken at `time_s` (seconds, non-decreasing).
    pub fn push_frame(&mut self, time_s: f64, frame: &Plane) -> Result<StepOutcome> {
        if !time_s.is_finite() {
            return Err(VoError::NonFinite("frame time"));
        }
        // The caller's CPU budget (capsule_vision::budget: a frame deadline, a cancelled
        // stream), checked here and after tracking; no budget set: never stops.
        capsule_vision::budget::check()?;
        if let Some(previous_s) = self.last_time_s
            && time_s < previous_s
        {
            return Err(VoError::TimeOrder { time_s, previous_s });
        }
        if self.state.is_some() && self.previous.is_some() {
            self.frames_since_start += 1;
            if !self.frames_since_start.is_multiple_of(u64::from(self.config.frame_stride.max(1))) {
                self.last_time_s = Some(time_s);
                return Ok(StepOutcome::Skipped);
            }
        }
        let r = self.config.input_reduction.max(1) as usize;
        let reduced;
        let frame = if r > 1 {
            let (w, h) = ((frame.width() / r).max(1), (frame.height() / r).max(1));
            reduced = capsule_vision::resize::resize_area(frame, w, h)?;
            &reduced
        } else {
            frame
        };
        let pyramid = match self.spare.take() {
            Some(mut p) => {
                p.rebuild(frame, &self.config.lk)?;
                p
            }
            None => self.tracker.pyramid(frame)?,
        };
        self.last_time_s = Some(time_s);
        let (Some(previous), Some(state)) = (self.previous.as_ref(), self.state.as_mut()) else {
            let corners = self.start(time_s, frame, pyramid, &[])?;
            return Ok(StepOutcome::Started { corners });
        };
        if previous.size() != pyramid.size() {
            let corners = self.start(time_s, frame, pyramid, &[])?;
            return Ok(StepOutcome::Lost { reason: "the frame size changed".into(), corners });
        }
        let tracks = self.tracker.track_checked(previous, &pyramid, &state.current)?;
        capsule_vision::budget::check()?;
        let mut kept_kf = Vec::with_capacity(tracks.len());
        let mut kept_cur = Vec::with_capacity(tracks.len());
        for (t, k) in tracks.iter().zip(&state.at_keyframe) {
            if t.ok() {
                kept_kf.push(*k);
                kept_cur.push(t.point);
            }
        }
        state.at_keyframe = kept_kf;
        state.current = kept_cur;
        // In full-resolution pixels.
        let parallax =
            median(state.at_keyframe.iter().zip(&state.current).map(|(a, b)| (b - a).norm()).collect()) * r as f32;
        let tracked = state.current.len();
        let keyframe = parallax >= self.config.keyframe_parallax_px || tracked < self.config.min_tracks;
        if !keyframe {
            self.recycle(pyramid);
            return Ok(StepOutcome::Tracking { tracked, parallax_px: parallax });
        }
        let estimate = if tracked < self.config.min_inliers {
            Err(VoError::TooFewPoints { what: "tracks", got: tracked, need: self.config.min_inliers })
        } else {
            // Tracked (reduced) pixels to the full frame's, then undistorted.
            let full = |p: &Point2<f32>| to_full(p, r);
            let map = |p: &Point2<f32>| match &self.undistort {
                Some(f) => f(full(p)),
                None => full(p),
            };
            let a: Vec<Point2<f32>> = state.at_keyframe.iter().map(map).collect();
            let b: Vec<Point2<f32>> = state.current.iter().map(map).collect();
            let mut ransac = self.config.ransac;
            ransac.threshold_px *= r as f64;
            estimate_relative_pose(&self.intrinsics, &a, &b, &ransac)
        };
        let pose = match estimate {
            Ok(p) if p.cheirality_inliers >= self.config.min_inliers => p,
            Ok(p) => {
                let reason = format!("{} inliers, {} needed", p.cheirality_inliers, self.config.min_inliers);
                let corners = self.start(time_s, frame, pyramid, &[])?;
                return Ok(StepOutcome::Lost { reason, corners });
            }
            Err(e) => {
                let corners = self.start(time_s, frame, pyramid, &[])?;
                return Ok(StepOutcome::Lost { reason: e.to_string(), corners });
            }
        };
        let inlier_pairs: Vec<(Point2<f32>, Point2<f32>)> = state
            .at_keyframe
            .iter()
            .zip(&state.current)
            .zip(&pose.inliers)
            .filter(|(_, m)| **m)
            .map(|((a, b), _)| (to_full(a, r), to_full(b, r)))
            .collect();
        let iso = pose.second_in_first(1.0);
        let step = VoStep {
            from_time_s: state.time_s,
            to_time_s: time_s,
            rotation: iso.rotation,
            direction: Unit::new_normalize(iso.translation.vector),
            tracked,
            inliers: pose.cheirality_inliers,
            parallax_px: parallax,
            rotation_sigma_deg: pose.rotation_sigma_deg,
            direction_sigma_deg: pose.direction_sigma_deg,
            inlier_pairs,
        };
        // The inliers carry over into the new keyframe; corners are added if too few.
        let survivors: Vec<Point2<f32>> =
            state.current.iter().zip(&pose.inliers).filter(|(_, m)| **m).map(|(p, _)| *p).collect();
        self.start(time_s, frame, pyramid, &survivors)?;
        Ok(StepOutcome::Keyframe(step))
    }

    /// Makes `frame` the keyframe with `survivors` as tracks, topped up with new corners when
    /// fewer than `min_tracks`. Returns the number of tracks.
    fn start(&mut self, time_s: f64, frame: &Plane, pyramid: Pyramid, survivors: &[Point2<f32>]) -> Result<usize> {
        if survivors.is_empty() {
            // A (re)start: the stride counts from here.
            self.frames_since_start = 0;
        }
        let mut points = survivors.to_vec();
        if points.len() < self.config.min_tracks {
            let fresh = good_features_to_track_excluding(frame, &self.config.corners, &points)?;
            points.extend(fresh);
        }
        let n = points.len();
        self.state = Some(KeyState { time_s, at_keyframe: points.clone(), current: points });
        self.recycle(pyramid);
        Ok(n)
    }

    /// The latest pyramid becomes the previous one; the one before is kept for reuse.
    fn recycle(&mut self, pyramid: Pyramid) {
        self.spare = self.previous.replace(pyramid);
    }
}

/// One keyframe of a scaled trajectory.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VoKeyframe {
    /// Time, seconds.
    pub time_s: f64,
    /// The camera pose (`world_from_camera`; the world is the frame of the pose the trajectory
    /// started from).
    pub pose: Isometry3<f64>,
    /// The increment from the previous keyframe, `T_previous_this` (identity at a start).
    pub increment: Isometry3<f64>,
    /// True at a start or a restart (no increment).
    pub restart: bool,
}

/// Keyframe poses chained from [`VoStep`]s, each scaled by a reference translation norm.
#[derive(Debug, Clone, Default)]
pub struct VoTrajectory {
    keyframes: Vec<VoKeyframe>,
}

impl VoTrajectory {
    /// An empty trajectory.
    pub fn new() -> Self {
        Self::default()
    }

    /// Starts (or restarts, after [`StepOutcome::Lost`]) at `pose` at `time_s`.
    pub fn restart(&mut self, time_s: f64, pose: Isometry3<f64>) -> Result<&VoKeyframe> {
        if !time_s.is_finite() {
            return Err(VoError::NonFinite("keyframe time"));
        }
        self.keyframes.push(VoKeyframe { time_s, pose, increment: Isometry3::identity(), restart: true });
        self.keyframes.last().ok_or(VoError::Degenerate("empty trajectory"))
    }

    /// Appends `step`, its translation scaled to `translation_norm_m` (the reference's
    /// distance between the step's two times, metres, finite and >= 0). The step must start at
    /// the last keyframe's time.
    pub fn push(&mut self, step: &VoStep, translation_norm_m: f64) -> Result<&VoKeyframe> {
        if !(translation_norm_m.is_finite() && translation_norm_m >= 0.0) {
            return Err(VoError::InvalidParameter {
                name: "translation_norm_m",
                reason: format!("{translation_norm_m} is not a finite norm >= 0"),
            });
        }
        let Some(last) = self.keyframes.last() else {
            return Err(VoError::InvalidParameter { name: "trajectory", reason: "not started".into() });
        };
        if (last.time_s - step.from_time_s).abs() > 1e-9 {
            return Err(VoError::InvalidParameter {
                name: "step",
                reason: format!(
                    "starts at {} s, the trajectory's last keyframe is at {} s",
                    step.from_time_s, last.time_s
                ),
            });
        }
        let increment = step.increment(translation_norm_m);
        let pose = last.pose * increment;
        self.keyframes.push(VoKeyframe { time_s: step.to_time_s, pose, increment, restart: false });
        self.keyframes.last().ok_or(VoError::Degenerate("empty trajectory"))
    }

    /// The keyframes so far.
    pub fn keyframes(&self) -> &[VoKeyframe] {
        &self.keyframes
    }
}

/// The rotation angle between two orientations, degrees (a test and evaluation helper).
pub fn rotation_error_deg(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
    Rotation3::from(a.inverse() * b).angle().to_degrees()
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    const K: Intrinsics = Intrinsics { fx: 110.0, fy: 110.0, cx: 79.5, cy: 59.5 };

    /// A camera inside a textured tube (radius 1, axis z): depth varies across the image as
    /// in a lumen. `pose`: world_from_camera.
    fn render(pose: &Isometry3<f64>) -> Plane {
        let (w, h) = (160usize, 120usize);
        let mut d = Vec::with_capacity(w * h);
        let o = pose.translation.vector;
        for v in 0..h {
            for u in 0..w {
                let ray = pose.rotation * Vector3::new((u as f64 - K.cx) / K.fx, (v as f64 - K.cy) / K.fy, 1.0);
                let (a, b) = (ray.x * ray.x + ray.y * ray.y, 2.0 * (o.x * ray.x + o.y * ray.y));
                let c = o.x * o.x + o.y * o.y - 1.0;
                let disc = b * b - 4.0 * a * c;
                // The tube is closed by a textured disc at z = 6 (no horizon to alias).
                let cap = if ray.z > 1e-9 { (6.0 - o.z) / ray.z } else { f64::INFINITY };
                let wall = if a > 1e-12 && disc >= 0.0 { (-b + disc.sqrt()) / (2.0 * a) } else { f64::INFINITY };
                let value = if wall < cap {
                    let p = o + ray * wall;
                    let th = p.y.atan2(p.x);
                    let tex = (th * 7.0).sin() * (p.z * 6.0).sin()
                        + 0.5 * (th * 13.0 + p.z * 3.0).cos()
                        + 0.4 * (p.z * 11.0 - th * 3.0).sin();
                    128.0 + 60.0 * tex
                } else if cap.is_finite() {
                    let p = o + ray * cap;
                    128.0 + 60.0 * ((p.x * 5.0).sin() * (p.y * 5.0).sin() + 0.5 * (p.x * 7.0 + p.y * 3.0).cos())
                } else {
                    128.0
                };
                d.push(value as f32);
            }
        }
        Plane::from_vec(w, h, d).unwrap()
    }

    fn truth(k: usize) -> Isometry3<f64> {
        let s = k as f64;
        let t = Translation3::new(0.15 * (0.1 * s).sin(), 0.1 * (0.07 * s).cos() - 0.1, 0.04 * s);
        let r = UnitQuaternion::from_euler_angles(0.004 * s, 0.006 * s, 0.01 * s);
        Isometry3::from_parts(t, r)
    }

    #[test]
    fn tracks_a_camera_in_a_tube_with_truth_scale() {
        let mut vo =
            GeometricVo::new(K, VoConfig { min_tracks: 60, keyframe_parallax_px: 6.0, ..VoConfig::default() }).unwrap();
        let mut traj = VoTrajectory::new();
        let mut steps = 0;
        let n = 40;
        for k in 0..n {
            let time = k as f64 / 10.0;
            let frame = render(&truth(k));
            match vo.push_frame(time, &frame).unwrap() {
                StepOutcome::Started { corners } => {
                    assert!(corners > 60, "{corners} corners");
                    traj.restart(time, truth(k)).unwrap();
                }
                StepOutcome::Keyframe(step) => {
                    let from = truth((step.from_time_s * 10.0).round() as usize);
                    let norm = (truth(k).translation.vector - from.translation.vector).norm();
                    let kf = traj.push(&step, norm).unwrap();
                    steps += 1;
                    let inc = from.inverse() * truth(k);
                    let dir = step.direction.angle(&Unit::new_normalize(inc.translation.vector)).to_degrees();
                    let rot = rotation_error_deg(&step.rotation, &inc.rotation);
                    // Measured: 0.4-0.7 deg and 4.6-6.9 deg. The poses from exact projections of
                    // this scene are exact (1e-5 deg); what is left is the tracks' error under
                    // the patches' perspective change (KLT's translation-only model).
                    assert!(
                        rot < 1.0 && dir < 10.0,
                        "step to {time}: rotation {rot} deg, direction {dir} deg, {step:?}"
                    );
                    assert!(!kf.restart && step.inliers >= 15 && step.inlier_pairs.len() == step.inliers);
                }
                StepOutcome::Tracking { .. } | StepOutcome::Skipped => {}
                StepOutcome::Lost { reason, .. } => panic!("lost at {time}: {reason}"),
            }
        }
        assert!(steps >= 4, "{steps} keyframes");
        let last = traj.keyframes().last().unwrap();
        let k = (last.time_s * 10.0).round() as usize;
        let path: f64 = (1..=k).map(|i| (truth(i).translation.vector - truth(i - 1).translation.vector).norm()).sum();
        let err = (last.pose.translation.vector - truth(k).translation.vector).norm();
        let rot = rotation_error_deg(&last.pose.rotation, &truth(k).rotation);
        eprintln!("end: {steps} keyframes, position error {err:.4} over a path of {path:.3}, rotation {rot:.2} deg");
        assert!(err < 0.1 * path, "end error {err} over a path of {path}");
        assert!(rot < 4.0, "end rotation error {rot} deg");
    }

    /// With a stride of 2 every other frame is skipped, the tube is still tracked (the tracker
    /// bridges two frames' motion), and a reduced input tracks it too; bad values are refused.
    #[test]
    fn a_frame_stride_and_a_reduced_input_still_track() {
        for config in [
            VoConfig { min_tracks: 60, keyframe_parallax_px: 6.0, frame_stride: 2, ..VoConfig::default() },
            VoConfig { min_tracks: 30, keyframe_parallax_px: 6.0, input_reduction: 2, ..VoConfig::default() },
        ] {
            let mut vo = GeometricVo::new(K, config).unwrap();
            let (mut skipped, mut steps) = (0, 0);
            for k in 0..40 {
                match vo.push_frame(k as f64 / 10.0, &render(&truth(k))).unwrap() {
                    StepOutcome::Skipped => skipped += 1,
                    StepOutcome::Keyframe(step) => {
                        steps += 1;
                        let inc = truth(0).inverse() * truth(1);
                        assert!(step.inliers >= 15 && step.rotation.angle() < 0.2 + 10.0 * inc.rotation.angle());
                    }
                    StepOutcome::Lost { reason, .. } => panic!("lost at frame {k}: {reason} ({config:?})"),
                    _ => {}
                }
            }
            if config.frame_stride == 2 {
                assert_eq!(skipped, 20, "frames 1, 3, ..., 39");
            } else {
                assert_eq!(skipped, 0);
            }
            assert!(steps >= 2, "{steps} steps with {config:?}");
        }
        assert!(GeometricVo::new(K, VoConfig { frame_stride: 0, ..VoConfig::default() }).is_err());
        assert!(GeometricVo::new(K, VoConfig { input_reduction: 9, ..VoConfig::default() }).is_err());
    }

    #[test]
    fn bad_input_is_typed_and_a_flat_sequence_is_lost_not_a_panic() {
        assert!(GeometricVo::new(Intrinsics { fx: -1.0, ..K }, VoConfig::default()).is_err());
        assert!(GeometricVo::new(K, VoConfig { min_inliers: 3, ..VoConfig::default() }).is_err());
        let mut vo = GeometricVo::new(K, VoConfig::default()).unwrap();
        let flat = Plane::filled(64, 48, 50.0).unwrap();
        assert_eq!(vo.push_frame(0.0, &flat).unwrap(), StepOutcome::Started { corners: 0 });
        assert!(matches!(vo.push_frame(0.1, &flat).unwrap(), StepOutcome::Lost { .. }));
        assert!(matches!(vo.push_frame(0.05, &flat), Err(VoError::TimeOrder { .. })));
        assert!(vo.push_frame(f64::NAN, &flat).is_err());
        // A size change restarts.
        let other = render(&truth(0));
        assert!(matches!(vo.push_frame(0.2, &other).unwrap(), StepOutcome::Lost { .. }));
        let mut nan = other.clone();
        nan.data_mut()[5] = f32::NAN;
        assert!(vo.push_frame(0.3, &nan).is_err());
        // Frames of any size, down to one pixel, give outcomes, not panics.
        for (w, h) in [(1, 1), (2, 3), (5, 40), (30, 2)] {
            let mut vo = GeometricVo::new(K, VoConfig::default()).unwrap();
            let f = Plane::filled(w, h, 10.0).unwrap();
            assert!(matches!(vo.push_frame(0.0, &f).unwrap(), StepOutcome::Started { .. }));
            assert!(matches!(vo.push_frame(0.1, &f).unwrap(), StepOutcome::Lost { .. }));
        }
        // Trajectories check their input.
        let mut traj = VoTrajectory::new();
        let step = VoStep {
            from_time_s: 0.0,
            to_time_s: 0.1,
            rotation: UnitQuaternion::identity(),
            direction: Vector3::z_axis(),
            tracked: 10,
            inliers: 10,
            parallax_px: 1.0,
            rotation_sigma_deg: f64::NAN,
            direction_sigma_deg: f64::NAN,
            inlier_pairs: Vec::new(),
        };
        assert!(traj.push(&step, 1.0).is_err());
        traj.restart(0.0, Isometry3::identity()).unwrap();
        assert!(traj.push(&step, f64::NAN).is_err());
        let kf = traj.push(&step, 2.0).unwrap();
        assert!((kf.pose.translation.vector - Vector3::new(0.0, 0.0, 2.0)).norm() < 1e-12);
        assert!(traj.push(&step, 1.0).is_err(), "the step starts before the last keyframe");
    }
}
