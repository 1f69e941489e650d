//! The synchronous core of a `Process` stream is the vision crate's
//! [`capsule_vision::PreprocessSession`] (domain frames in, domain answers out; the trainer runs
//! the same one), with, when the stream's config asks for it (`classical_vo`), capsule-vo's
//! [`GeometricVo`] on the same decoded frames ([`VoStream`]); [`answer`] is this service's
//! wire side of it. Runs on the CPU pool.

use std::time::Instant;

use capsule_proto::v1;
use capsule_vision::Plane;
pub use capsule_vision::PreprocessSession;
pub use capsule_vision::session::Outcome;
use capsule_vo::{BrownConrady, GeometricVo, Intrinsics, StepOutcome, VoConfig};

/// Most VO events one keyframe carries; when more accumulate between keyframes the oldest are
/// dropped and the first kept becomes a restart (so no step is chained across the gap).
pub const MAX_VO_EVENTS: usize = 64;

/// One stream's state: the preprocessing and, if asked for, the classical VO.
#[derive(Debug)]
pub struct StreamCore {
    pub session: PreprocessSession,
    pub vo: Option<VoStream>,
}

/// The classical VO of one stream and its events since the last keyframe answer.
pub struct VoStream {
    intrinsics: Intrinsics,
    distortion: BrownConrady,
    vo: GeometricVo,
    config: VoConfig,
    /// The first frame's timestamp (the VO's clock starts there).
    t0_ns: Option<u64>,
    /// The VO's current keyframe.
    keyframe_ns: u64,
    pending: Vec<v1::VoEvent>,
}

impl std::fmt::Debug for VoStream {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VoStream").field("intrinsics", &self.intrinsics).field("pending", &self.pending.len()).finish()
    }
}

fn build_vo(intrinsics: Intrinsics, distortion: &BrownConrady, config: VoConfig) -> Result<GeometricVo, String> {
    let mut vo = GeometricVo::new(intrinsics, config).map_err(|e| e.to_string())?;
    if let Some(f) = distortion.undistorter(intrinsics).map_err(|e| e.to_string())? {
        vo = vo.with_undistortion(f);
    }
    Ok(vo)
}

impl VoStream {
    /// A VO for frames of `camera` with capsule-vo's default configuration. Errors are
    /// sentences naming the field.
    pub fn new(camera: Option<&v1::CameraDescription>) -> Result<Self, String> {
        Self::with_config(camera, VoConfig::default())
    }

    /// A VO for frames of `camera` with `config` (the service's `--vo-*` flags).
    pub fn with_config(camera: Option<&v1::CameraDescription>, config: VoConfig) -> Result<Self, String> {
        let c = camera.ok_or("classical_vo needs camera (its intrinsics fx_px, fy_px, cx_px, cy_px)")?;
        let intrinsics = Intrinsics { fx: c.fx_px, fy: c.fy_px, cx: c.cx_px, cy: c.cy_px };
        let distortion = BrownConrady { k1: c.k1, k2: c.k2, p1: c.p1, p2: c.p2, k3: c.k3 };
        let vo = build_vo(intrinsics, &distortion, config).map_err(|e| format!("camera: {e}"))?;
        Ok(Self { intrinsics, distortion, vo, config, t0_ns: None, keyframe_ns: 0, pending: Vec::new() })
    }

    /// One accepted frame at `timestamp_ns`.
    pub fn push(&mut self, timestamp_ns: u64, frame: &Plane) {
        let t0 = *self.t0_ns.get_or_insert(timestamp_ns);
        let time_s = timestamp_ns.saturating_sub(t0) as f64 * 1e-9;
        let outcome = match self.vo.push_frame(time_s, frame) {
            Ok(o) => o,
            Err(e) => {
                // The VO refused this frame (a size it cannot track, say): restart it; the next
                // accepted frame starts it again and is reported as a restart.
                tracing::debug!(timestamp_ns, error = %e, "classical VO restarted");
                match build_vo(self.intrinsics, &self.distortion, self.config) {
                    Ok(vo) => self.vo = vo,
                    Err(why) => tracing::warn!(error = %why, "classical VO could not be rebuilt"),
                }
                return;
            }
        };
        let event = match outcome {
            StepOutcome::Tracking { .. } | StepOutcome::Skipped => return,
            StepOutcome::Started { .. } | StepOutcome::Lost { .. } => {
                v1::VoEvent { timestamp_ns, restart: true, ..Default::default() }
            }
            StepOutcome::Keyframe(step) => {
                let q = step.rotation.quaternion();
                let d = step.direction.into_inner();
                v1::VoEvent {
                    timestamp_ns,
                    restart: false,
                    from_timestamp_ns: self.keyframe_ns,
                    rotation: Some(v1::Quaternion { w: q.w, x: q.i, y: q.j, z: q.k }),
                    direction: Some(v1::Vector3 { x: d.x, y: d.y, z: d.z }),
                    inliers: u32::try_from(step.inliers).unwrap_or(u32::MAX),
                }
            }
        };
        self.keyframe_ns = timestamp_ns;
        self.pending.push(event);
        if self.pending.len() > MAX_VO_EVENTS {
            let drop = self.pending.len() - MAX_VO_EVENTS;
            self.pending.drain(..drop);
            let first = &mut self.pending[0];
            *first = v1::VoEvent { timestamp_ns: first.timestamp_ns, restart: true, ..Default::default() };
        }
    }

    /// The events since the last call, oldest first.
    pub fn take(&mut self) -> Vec<v1::VoEvent> {
        std::mem::take(&mut self.pending)
    }
}

impl StreamCore {
    /// A stream with `session` and the VO `config` asks for.
    pub fn new(session: PreprocessSession, config: Option<&v1::PreprocessConfig>) -> Result<Self, String> {
        Self::with_vo_config(session, config, VoConfig::default())
    }

    /// [`StreamCore::new`] with the classical VO configured by `vo` (the service's flags).
    pub fn with_vo_config(
        session: PreprocessSession,
        config: Option<&v1::PreprocessConfig>,
        vo: VoConfig,
    ) -> Result<Self, String> {
        let vo = match config {
            Some(c) if c.classical_vo => Some(VoStream::with_config(c.camera.as_ref(), vo)?),
            _ => None,
        };
        Ok(Self { session, vo })
    }
}

/// Answers one wire frame: its features (on a keyframe with the VO's events since the last),
/// or an in-band error. Never fails. `received` is when the frame arrived;
/// `latency.total_ns` is measured from it up to the return (the caller may refresh it just
/// before sending).
pub fn answer(core: &mut StreamCore, frame: &v1::Frame, received: Instant) -> (v1::FrameFeatures, Outcome) {
    let StreamCore { session, vo } = core;
    let ts = frame.timestamp_ns;
    let mut visit = |plane: &Plane| {
        if let Some(vo) = vo.as_mut() {
            vo.push(ts, plane);
        }
    };
    let (answer, outcome) = session.process_visit(&capsule_wire::vision::frame(frame), received, &mut visit);
    let mut features = capsule_wire::vision::features_to_proto(&answer);
    if features.is_keyframe
        && let Some(vo) = vo.as_mut()
    {
        features.vo_events = vo.take();
    }
    (features, outcome)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::config::PipelineDefaults;
    use crate::convert;

    fn texture(w: u32, h: u32, dx: f32) -> Vec<u8> {
        (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32 - dx, (i / w) as f32);
                (128.0 + 60.0 * (x * 0.21).sin() * (y * 0.17).cos() + 30.0 * (x * 0.07 + y * 0.05).sin()) as u8
            })
            .collect()
    }

    fn gray(seq: u64, ts: u64, w: u32, h: u32, data: Vec<u8>) -> v1::Frame {
        v1::Frame {
            sequence: seq,
            timestamp_ns: ts,
            encoding: v1::FrameEncoding::RawGray8 as i32,
            width: w,
            height: h,
            data,
        }
    }

    fn camera(w: u32, h: u32) -> v1::CameraDescription {
        v1::CameraDescription {
            width: w,
            height: h,
            fx_px: 120.0,
            fy_px: 120.0,
            cx_px: f64::from(w) / 2.0,
            cy_px: f64::from(h) / 2.0,
            ..Default::default()
        }
    }

    /// With `classical_vo` the VO runs on the decoded frames; keyframes carry its events
    /// (the first its start), other frames none; without a camera the config is refused.
    #[test]
    fn the_classical_vo_reports_on_keyframes() {
        let defaults = PipelineDefaults { keyframe_threshold_px: 2.5, vessel_gain: 0.0, ..PipelineDefaults::default() };
        let (w, h) = (160, 120);
        let wire = v1::PreprocessConfig { classical_vo: true, camera: Some(camera(w, h)), ..Default::default() };
        let session = PreprocessSession::new(convert::pipeline_config(&defaults, Some(&wire)).unwrap()).unwrap();
        let mut s = StreamCore::new(session, Some(&wire)).unwrap();
        assert!(s.vo.is_some());
        let (f, _) = answer(&mut s, &gray(1, 0, w, h, texture(w, h, 0.0)), Instant::now());
        assert!(f.is_keyframe);
        assert_eq!(f.vo_events.len(), 1, "{:?}", f.vo_events);
        assert!(f.vo_events[0].restart && f.vo_events[0].timestamp_ns == 0);
        let mut events = 0;
        for i in 1..12u64 {
            let (f, _) = answer(&mut s, &gray(1 + i, i * 33, w, h, texture(w, h, i as f32 * 0.7)), Instant::now());
            assert!(f.is_keyframe || f.vo_events.is_empty(), "a non-keyframe carries no VO events");
            events += f.vo_events.len();
            for e in &f.vo_events {
                assert!(e.timestamp_ns <= f.timestamp_ns);
            }
        }
        // At most one event per frame (the rest are the VO's own until a keyframe takes them).
        let pending = s.vo.as_mut().unwrap().take().len();
        assert!(events + pending <= 11, "{events} + {pending}");
        let refused = StreamCore::new(
            PreprocessSession::new(convert::pipeline_config(&defaults, None).unwrap()).unwrap(),
            Some(&v1::PreprocessConfig { classical_vo: true, ..Default::default() }),
        );
        assert!(refused.unwrap_err().contains("camera"));
    }

    /// On rendered capsule frames (JPEG, a moving camera) the VO's steps come through: unit
    /// rotations and directions, each starting at the previous event, every event on the next
    /// keyframe at or after it, none lost.
    #[test]
    fn the_classical_vo_steps_reach_the_keyframes_in_order() {
        let every = vo_steps_on_rendered_frames(VoConfig::default());
        // The service's `--vo-frame-stride 2`: the same contract, every step between tracked
        // frames (even frame indices since the start; frames are 1/30 s apart).
        let defaults = PipelineDefaults { vo_frame_stride: 2, ..PipelineDefaults::default() };
        let strided = vo_steps_on_rendered_frames(defaults.vo_config().unwrap());
        assert!(strided.len() >= 3, "{} steps with the stride", strided.len());
        let frame_ns = 1e9 / 30.0;
        for e in &strided {
            let frames = e.timestamp_ns as f64 / frame_ns;
            assert!((frames.round() as u64).is_multiple_of(2), "a step at frame {frames:.2}, which was not tracked");
        }
        assert_ne!(
            every.iter().map(|e| e.timestamp_ns).collect::<Vec<_>>(),
            strided.iter().map(|e| e.timestamp_ns).collect::<Vec<_>>(),
            "the stride reached the VO"
        );
    }

    /// Streams a rendered session through a stream whose VO is configured by `vo` and checks
    /// the events; returns the steps.
    fn vo_steps_on_rendered_frames(vo: VoConfig) -> Vec<v1::VoEvent> {
        use capsule_sim::{Session, SessionSpec, SimEvent};
        let spec = SessionSpec { stomach: 4, camera: 1, trajectory: 6, seconds: 2.0, seed: 3, ..Default::default() };
        let sim = Session::new(spec).unwrap();
        let c = sim.camera().clone();
        let camera = v1::CameraDescription {
            width: c.width,
            height: c.height,
            fx_px: c.fx,
            fy_px: c.fy,
            cx_px: c.cx,
            cy_px: c.cy,
            k1: c.k1,
            k2: c.k2,
            p1: c.p1,
            p2: c.p2,
            k3: c.k3,
            ..Default::default()
        };
        let defaults = PipelineDefaults::default();
        let wire = v1::PreprocessConfig {
            classical_vo: true,
            camera: Some(camera),
            keyframe_threshold_px: Some(8.0),
            ..Default::default()
        };
        let session = PreprocessSession::new(convert::pipeline_config(&defaults, Some(&wire)).unwrap()).unwrap();
        let mut s = StreamCore::with_vo_config(session, Some(&wire), vo).unwrap();
        let mut events: Vec<v1::VoEvent> = Vec::new();
        let mut last_keyframe_ts = 0;
        for event in sim.events(2) {
            let SimEvent::Frame(f) = event.unwrap() else { continue };
            let frame = v1::Frame {
                sequence: f.index + 1,
                timestamp_ns: f.timestamp_ns,
                encoding: v1::FrameEncoding::Jpeg as i32,
                width: c.width,
                height: c.height,
                data: f.jpeg,
            };
            let (features, _) = answer(&mut s, &frame, Instant::now());
            assert!(features.error.is_none(), "{:?}", features.error);
            if features.is_keyframe {
                for e in &features.vo_events {
                    let in_window = e.timestamp_ns <= features.timestamp_ns && e.timestamp_ns > last_keyframe_ts;
                    assert!(in_window || events.is_empty(), "event {} outside its keyframe's window", e.timestamp_ns);
                }
                last_keyframe_ts = features.timestamp_ns;
                events.extend(features.vo_events);
            } else {
                assert!(features.vo_events.is_empty());
            }
        }
        let steps: Vec<&v1::VoEvent> = events.iter().filter(|e| !e.restart).collect();
        assert!(events[0].restart, "the first event is the VO's start");
        assert!(steps.len() >= 3, "{} steps in {} events", steps.len(), events.len());
        for pair in events.windows(2) {
            assert!(pair[1].timestamp_ns > pair[0].timestamp_ns);
            if !pair[1].restart {
                assert_eq!(pair[1].from_timestamp_ns, pair[0].timestamp_ns, "a step starts at the previous event");
            }
        }
        for e in &steps {
            let q = e.rotation.unwrap();
            let d = e.direction.unwrap();
            assert!(((q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z).sqrt() - 1.0).abs() < 1e-9);
            assert!(((d.x * d.x + d.y * d.y + d.z * d.z).sqrt() - 1.0).abs() < 1e-9);
            assert!(e.inliers >= 15);
        }
        steps.into_iter().cloned().collect()
    }

    #[test]
    fn vo_events_between_keyframes_are_bounded() {
        let mut vo = VoStream::new(Some(&camera(160, 120))).unwrap();
        let plane = capsule_vision::Plane::filled(160, 120, 0.0).unwrap();
        // A flat frame: every push is a (re)start, one event each.
        for i in 0..(MAX_VO_EVENTS as u64 + 10) {
            vo.push(i * 1000, &plane);
        }
        let events = vo.take();
        assert_eq!(events.len(), MAX_VO_EVENTS);
        assert!(events[0].restart);
        assert_eq!(events[0].timestamp_ns, 10 * 1000, "the oldest 10 dropped");
        assert!(vo.take().is_empty());
    }

    #[test]
    fn keyframes_references_and_rejections() {
        let defaults = PipelineDefaults { keyframe_threshold_px: 2.5, vessel_gain: 0.0, ..PipelineDefaults::default() };
        let config = convert::pipeline_config(&defaults, None).unwrap();
        let mut s = StreamCore { session: PreprocessSession::new(config).unwrap(), vo: None };
        let (w, h) = (160, 120);
        let now = Instant::now;
        let (f, o) = answer(&mut s, &gray(10, 100, w, h, texture(w, h, 0.0)), now());
        assert!(f.is_keyframe && f.reference_sequence == 10 && f.flow.is_none(), "{f:?}");
        assert!(matches!(o, Outcome::First(_)));
        let (f, _) = answer(&mut s, &gray(11, 100, w, h, texture(w, h, 1.0)), now());
        assert!(!f.is_keyframe && f.reference_sequence == 10 && f.error.is_none());
        let (f, o) = answer(&mut s, &gray(11, 200, w, h, texture(w, h, 1.0)), now());
        assert_eq!(o, Outcome::Rejected("sequence"));
        assert!(f.error.unwrap().message.starts_with("frame 11: sequence number"));
        let (_, o) = answer(&mut s, &gray(12, 50, w, h, texture(w, h, 1.0)), now());
        assert_eq!(o, Outcome::Rejected("timestamp"));
        let (_, o) = answer(&mut s, &gray(13, 300, 80, 60, texture(80, 60, 1.0)), now());
        assert_eq!(o, Outcome::Rejected("frame_size"));
        let (f, o) = answer(&mut s, &gray(14, 400, w, h, texture(w, h, 4.0)), now());
        assert!(matches!(o, Outcome::Keyframe(_)), "{o:?}");
        assert_eq!((f.keyframe_index, f.reference_sequence), (1, 10));
        let q = f.flow.unwrap();
        assert_eq!((q.width, q.height, q.bins, q.values.len()), (160, 120, 1024, 160 * 120 * 2));
        let (f, _) = answer(&mut s, &gray(15, 500, w, h, texture(w, h, 4.5)), now());
        assert_eq!(f.reference_sequence, 14);
    }
}
