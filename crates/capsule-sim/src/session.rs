//! A whole simulated session: frames and Hall samples in timestamp order, with ground truth.

use std::collections::VecDeque;

use capsule_geometry::Pose;
use nalgebra::Vector3;

use crate::SimError;
use crate::camera::CameraSpec;
use crate::magnetic::{HallReading, MagneticRig};
use crate::noise::mix64;
use crate::render::Renderer;
use crate::stomach::{Stomach, StomachSpec};
use crate::trajectory::Trajectory;

/// Longest session the simulator accepts, seconds (an hour of 30 fps video).
pub const MAX_SECONDS: f64 = 3600.0;

/// What to simulate.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionSpec {
    pub stomach: u32,
    pub camera: u32,
    pub trajectory: u32,
    pub seconds: f64,
    pub seed: u64,
    /// Camera frame rate; `None` takes the camera's own (30 fps for the built-in cameras).
    pub frame_rate_hz: Option<f64>,
    /// Magnetic sample rate, hertz.
    pub hall_rate_hz: f64,
}

impl SessionSpec {
    /// Checks every option, naming the one at fault, without building anything; returns the
    /// frame rate the session will use.
    pub fn validate(&self) -> Result<f64, SimError> {
        let bad = |option: &'static str, reason: String| SimError::InvalidOption { option, reason };
        if !(self.seconds.is_finite() && self.seconds > 0.0 && self.seconds <= MAX_SECONDS) {
            return Err(bad("seconds", format!("must be in (0, {MAX_SECONDS}], got {}", self.seconds)));
        }
        StomachSpec::preset(self.stomach)?;
        let camera = CameraSpec::preset(self.camera)?;
        if !(1..=6).contains(&self.trajectory) {
            return Err(SimError::UnknownTrajectory { level: self.trajectory });
        }
        let frame_rate_hz = self.frame_rate_hz.unwrap_or(camera.frame_rate_hz);
        if !(frame_rate_hz.is_finite() && frame_rate_hz > 0.0 && frame_rate_hz <= 1000.0) {
            return Err(bad("fps", format!("must be in (0, 1000] frames per second, got {frame_rate_hz}")));
        }
        if !(self.hall_rate_hz.is_finite() && self.hall_rate_hz > 0.0 && self.hall_rate_hz <= 10_000.0) {
            return Err(bad("hall-rate", format!("must be in (0, 10000] hertz, got {}", self.hall_rate_hz)));
        }
        Ok(frame_rate_hz)
    }

    /// Frames the session will have (validating it first): `floor(seconds * fps)`, with a
    /// tolerance so that decimal inputs such as 2.3 s at 30 fps give 69, not 68.
    pub fn frame_count(&self) -> Result<u64, SimError> {
        Ok(count(self.seconds, self.validate()?))
    }
}

fn count(seconds: f64, rate_hz: f64) -> u64 {
    (seconds * rate_hz + 1e-6).floor() as u64
}

impl Default for SessionSpec {
    fn default() -> Self {
        Self { stomach: 0, camera: 0, trajectory: 1, seconds: 10.0, seed: 0, frame_rate_hz: None, hall_rate_hz: 100.0 }
    }
}

/// A rendered camera frame with its ground truth.
#[derive(Debug, Clone)]
pub struct SimFrame {
    pub index: u64,
    pub timestamp_ns: u64,
    pub jpeg: Vec<u8>,
    /// Camera -> world.
    pub camera_pose: Pose,
}

/// A Hall-array reading with its ground truth.
#[derive(Debug, Clone)]
pub struct SimHall {
    pub index: u64,
    pub timestamp_ns: u64,
    pub reading: HallReading,
    pub camera_pose: Pose,
}

/// One event of a session, in timestamp order.
#[derive(Debug, Clone)]
pub enum SimEvent {
    Frame(SimFrame),
    Hall(SimHall),
}

impl SimEvent {
    pub fn timestamp_ns(&self) -> u64 {
        match self {
            SimEvent::Frame(f) => f.timestamp_ns,
            SimEvent::Hall(h) => h.timestamp_ns,
        }
    }
}

/// A ready-to-run session.
#[derive(Debug, Clone)]
pub struct Session {
    spec: SessionSpec,
    stomach: Stomach,
    renderer: Renderer,
    trajectory: Trajectory,
    rig: MagneticRig,
    frame_rate_hz: f64,
}

impl Session {
    /// Validates `spec` (naming the offending option) and builds the scene.
    pub fn new(spec: SessionSpec) -> Result<Self, SimError> {
        let frame_rate_hz = spec.validate()?;
        let stomach_spec = StomachSpec::preset(spec.stomach)?;
        let camera = CameraSpec::preset(spec.camera)?;
        let stomach = Stomach::build(stomach_spec, spec.seed);
        let trajectory = Trajectory::new(
            spec.trajectory,
            stomach.centre(),
            Vector3::from(stomach_spec.semi_axes_m),
            mix64(spec.seed ^ u64::from(spec.stomach) << 8 ^ u64::from(spec.camera) << 16),
        )?;
        let mut rig = MagneticRig::default_with_seed(spec.seed);
        rig.rate_hz = spec.hall_rate_hz;
        rig.validate()?;
        Ok(Self { renderer: Renderer::new(camera), spec, stomach, trajectory, rig, frame_rate_hz })
    }

    pub fn spec(&self) -> &SessionSpec {
        &self.spec
    }

    pub fn camera(&self) -> &CameraSpec {
        self.renderer.camera()
    }

    pub fn stomach(&self) -> &Stomach {
        &self.stomach
    }

    pub fn rig(&self) -> &MagneticRig {
        &self.rig
    }

    pub fn trajectory(&self) -> &Trajectory {
        &self.trajectory
    }

    pub fn frame_rate_hz(&self) -> f64 {
        self.frame_rate_hz
    }

    /// Frames in the session, as [`SessionSpec::frame_count`].
    pub fn frame_count(&self) -> u64 {
        count(self.spec.seconds, self.frame_rate_hz)
    }

    /// Hall samples in the session, counted the same way.
    pub fn hall_count(&self) -> u64 {
        count(self.spec.seconds, self.rig.rate_hz)
    }

    /// Frame `k`'s timestamp: `k / fps` seconds, in nanoseconds.
    pub fn frame_time_ns(&self, k: u64) -> u64 {
        (k as f64 * 1e9 / self.frame_rate_hz).round() as u64
    }

    /// Sample `j`'s timestamp: `j / rate` seconds plus half a millisecond (the array is read
    /// between exposures), in nanoseconds.
    pub fn hall_time_ns(&self, j: u64) -> u64 {
        (j as f64 * 1e9 / self.rig.rate_hz).round() as u64 + 500_000
    }

    /// The exact camera pose at a time in nanoseconds.
    pub fn camera_pose_at(&self, t_ns: u64) -> Pose {
        self.trajectory.pose(t_ns as f64 * 1e-9)
    }

    /// Renders and encodes frame `k`.
    pub fn frame(&self, k: u64) -> Result<SimFrame, SimError> {
        let timestamp_ns = self.frame_time_ns(k);
        let camera_pose = self.camera_pose_at(timestamp_ns);
        let rgb = self.renderer.render(&self.stomach, &camera_pose, mix64(self.spec.seed ^ 0xF7A3E ^ k));
        let jpeg = self.renderer.encode_jpeg(&rgb)?;
        Ok(SimFrame { index: k, timestamp_ns, jpeg, camera_pose })
    }

    /// Renders frame `k` without compression (RGB8), for contact sheets and tests.
    pub fn frame_rgb(&self, k: u64) -> Vec<u8> {
        let pose = self.camera_pose_at(self.frame_time_ns(k));
        self.renderer.render(&self.stomach, &pose, mix64(self.spec.seed ^ 0xF7A3E ^ k))
    }

    /// Simulates Hall sample `j`.
    pub fn hall(&self, j: u64) -> SimHall {
        let timestamp_ns = self.hall_time_ns(j);
        let t = timestamp_ns as f64 * 1e-9;
        let camera_pose = self.trajectory.pose(t);
        let reading = self.rig.sample(t, &camera_pose, mix64(self.spec.seed ^ 0x4A11 ^ j));
        SimHall { index: j, timestamp_ns, reading, camera_pose }
    }

    /// Every event of the session in timestamp order (a frame before a sample on a tie),
    /// rendering frames on `threads` threads in small batches so memory stays bounded.
    pub fn events(&self, threads: usize) -> Events<'_> {
        Events { session: self, threads: threads.max(1), next_frame: 0, next_hall: 0, frames: VecDeque::new() }
    }
}

/// Iterator over a session's events; see [`Session::events`].
#[derive(Debug)]
pub struct Events<'a> {
    session: &'a Session,
    threads: usize,
    next_frame: u64,
    next_hall: u64,
    frames: VecDeque<Result<SimFrame, SimError>>,
}

impl Events<'_> {
    fn refill(&mut self) {
        let start = self.next_frame + self.frames.len() as u64;
        let end = (start + 2 * self.threads as u64).min(self.session.frame_count());
        if start >= end {
            return;
        }
        let session = self.session;
        let indices: Vec<u64> = (start..end).collect();
        let per_thread = indices.len().div_ceil(self.threads);
        let mut rendered: Vec<Result<SimFrame, SimError>> = std::thread::scope(|scope| {
            let handles: Vec<_> = indices
                .chunks(per_thread)
                .map(|chunk| scope.spawn(move || chunk.iter().map(|&k| session.frame(k)).collect::<Vec<_>>()))
                .collect();
            handles
                .into_iter()
                .flat_map(|h| match h.join() {
                    Ok(frames) => frames,
                    Err(_) => vec![Err(SimError::Encode("a render thread panicked".into()))],
                })
                .collect()
        });
        self.frames.extend(rendered.drain(..));
    }
}

impl Iterator for Events<'_> {
    type Item = Result<SimEvent, SimError>;

    fn next(&mut self) -> Option<Self::Item> {
        let frames_left = self.next_frame < self.session.frame_count();
        let halls_left = self.next_hall < self.session.hall_count();
        let frame_first = match (frames_left, halls_left) {
            (false, false) => return None,
            (true, false) => true,
            (false, true) => false,
            (true, true) => self.session.frame_time_ns(self.next_frame) <= self.session.hall_time_ns(self.next_hall),
        };
        if frame_first {
            if self.frames.is_empty() {
                self.refill();
            }
            self.next_frame += 1;
            Some(self.frames.pop_front()?.map(SimEvent::Frame))
        } else {
            let h = self.session.hall(self.next_hall);
            self.next_hall += 1;
            Some(Ok(SimEvent::Hall(h)))
        }
    }
}
