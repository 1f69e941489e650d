//! A whole simulated session: frames and Hall samples in timestamp order, with ground truth.

use std::collections::BTreeMap;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;

use capsule_geometry::Pose;
use nalgebra::Vector3;

use crate::SimError;
use crate::camera::CameraSpec;
use crate::clinical::{ClinicalWorld, MagneticWorld};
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

/// A ready-to-run session. Cloning is cheap: the surface maps and camera tables are shared.
#[derive(Debug, Clone)]
pub struct Session {
    spec: SessionSpec,
    stomach: Arc<Stomach>,
    renderer: Arc<Renderer>,
    trajectory: Trajectory,
    rig: MagneticRig,
    frame_rate_hz: f64,
    world: MagneticWorld,
    /// The clinical world's errors, if the session is simulated in it (`None`: the ideal rig's
    /// readings, exactly).
    clinical: Option<ClinicalWorld>,
}

impl Session {
    /// Validates `spec` (naming the offending option) and builds the scene, in the ideal
    /// magnetic world.
    pub fn new(spec: SessionSpec) -> Result<Self, SimError> {
        Self::with_magnetics(spec, MagneticWorld::Ideal)
    }

    /// As [`Session::new`], in the magnetic world `world` (see [`crate::clinical`]).
    pub fn with_magnetics(spec: SessionSpec, world: MagneticWorld) -> Result<Self, SimError> {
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
        let clinical = match world {
            MagneticWorld::Clinical(params) => {
                Some(ClinicalWorld::new(params, &rig, spec.seconds, mix64(spec.seed ^ 0xC1_1A1C))?)
            }
            MagneticWorld::Ideal => None,
        };
        Ok(Self {
            world,
            clinical,
            renderer: Arc::new(Renderer::new(camera)),
            spec,
            stomach: Arc::new(stomach),
            trajectory,
            rig,
            frame_rate_hz,
        })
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

    /// The magnetic world the session is simulated in.
    pub fn magnetic_world(&self) -> &MagneticWorld {
        &self.world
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
        let key = mix64(self.spec.seed ^ 0x4A11 ^ j);
        let reading = match &self.clinical {
            None => self.rig.sample(t, &camera_pose, key),
            // The Hall clock runs off the camera's: the sample stamped `t` was taken at
            // `sample_time`. The ground truth stays on the camera's clock.
            Some(world) => {
                let taken = world.sample_time(t, j);
                world.sample(&self.rig, taken, &self.trajectory.pose(taken), key)
            }
        };
        SimHall { index: j, timestamp_ns, reading, camera_pose }
    }

    /// Every event of the session in timestamp order (a frame before a sample on a tie),
    /// rendering frames on `threads` threads (1: on the caller's) at most `2 * threads` frames
    /// ahead of the consumer, so memory stays bounded. Frames are the same whatever `threads`.
    pub fn events(&self, threads: usize) -> Events<'_> {
        Events { session: self, threads: threads.max(1), next_frame: 0, next_hall: 0, pipeline: None }
    }
}

/// Iterator over a session's events; see [`Session::events`].
#[derive(Debug)]
pub struct Events<'a> {
    session: &'a Session,
    threads: usize,
    next_frame: u64,
    next_hall: u64,
    /// The render workers, started at the first frame (with more than one thread).
    pipeline: Option<Pipeline>,
}

/// Render workers that take the next frame index from a shared counter and leave the result
/// for the consumer, which takes frames in order; workers stay at most `window` frames ahead.
#[derive(Debug)]
struct Pipeline {
    shared: Arc<Shared>,
    workers: Vec<JoinHandle<()>>,
}

#[derive(Debug)]
struct Shared {
    state: Mutex<PipelineState>,
    /// Signalled when work may be claimed (the consumer moved on, or stop).
    work: Condvar,
    /// Signalled when a frame is done.
    done: Condvar,
}

#[derive(Debug)]
struct PipelineState {
    /// Next frame to claim, and the first frame the consumer has not taken yet.
    claim: u64,
    consumed: u64,
    end: u64,
    window: u64,
    stop: bool,
    finished: BTreeMap<u64, Result<SimFrame, SimError>>,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, PipelineState> {
        // Frames are rendered outside the lock, so a poisoned lock still holds consistent state.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }
}

impl Pipeline {
    fn start(session: &Session, threads: usize, first: u64) -> Self {
        let shared = Arc::new(Shared {
            state: Mutex::new(PipelineState {
                claim: first,
                consumed: first,
                end: session.frame_count(),
                window: 2 * threads as u64,
                stop: false,
                finished: BTreeMap::new(),
            }),
            work: Condvar::new(),
            done: Condvar::new(),
        });
        let workers = (0..threads)
            .map(|_| {
                let (shared, session) = (Arc::clone(&shared), session.clone());
                std::thread::spawn(move || worker(&shared, &session))
            })
            .collect();
        Self { shared, workers }
    }

    /// Frame `k`, the next one in order, waiting for it.
    fn take(&self, k: u64) -> Result<SimFrame, SimError> {
        let mut state = self.shared.lock();
        loop {
            if let Some(frame) = state.finished.remove(&k) {
                state.consumed = k + 1;
                self.shared.work.notify_all();
                return frame;
            }
            if self.workers.iter().all(|w| w.is_finished()) {
                return Err(SimError::Encode("the render threads stopped".into()));
            }
            // A timeout as well as the signal: a worker that died outside its frame (it cannot
            // panic there short of a bug) is then noticed above instead of waited for.
            state = match self.shared.done.wait_timeout(state, std::time::Duration::from_millis(200)) {
                Ok((state, _)) => state,
                Err(e) => e.into_inner().0,
            };
        }
    }
}

fn worker(shared: &Shared, session: &Session) {
    loop {
        let k = {
            let mut state = shared.lock();
            loop {
                if state.stop || state.claim >= state.end {
                    // Wake the consumer in case it waits for a frame nobody will render.
                    shared.done.notify_all();
                    return;
                }
                if state.claim < state.consumed + state.window {
                    break;
                }
                state = shared.work.wait(state).unwrap_or_else(|e| e.into_inner());
            }
            state.claim += 1;
            state.claim - 1
        };
        let frame = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| session.frame(k)))
            .unwrap_or_else(|_| Err(SimError::Encode("a render thread panicked".into())));
        shared.lock().finished.insert(k, frame);
        shared.done.notify_all();
    }
}

impl Drop for Pipeline {
    fn drop(&mut self) {
        self.shared.lock().stop = true;
        self.shared.work.notify_all();
        for w in self.workers.drain(..) {
            // A worker's panic was already turned into an error frame.
            let _ = w.join();
        }
    }
}

impl Events<'_> {
    fn next_frame_result(&mut self) -> Result<SimFrame, SimError> {
        let k = self.next_frame;
        if self.threads == 1 {
            return self.session.frame(k);
        }
        let (session, threads) = (self.session, self.threads);
        self.pipeline.get_or_insert_with(|| Pipeline::start(session, threads, k)).take(k)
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
            let frame = self.next_frame_result();
            self.next_frame += 1;
            Some(frame.map(SimEvent::Frame))
        } else {
            let h = self.session.hall(self.next_hall);
            self.next_hall += 1;
            Some(Ok(SimEvent::Hall(h)))
        }
    }
}
