//! A capsule session held in memory: its header, its inputs (frames and Hall samples, in
//! timestamp order) and its ground truth, from the simulator or from a session file; and the
//! session file written back with the estimates a run produced.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use capsule_geometry::Pose;
use capsule_proto::v1;
use capsule_record::{SessionEvent, SessionHeader, SessionReader, SessionWriter, pose_to_proto};
use capsule_sim::{Session, SessionSpec, SimEvent};

use crate::ClusterError;

/// One input of a session, as the client sends it.
#[derive(Debug, Clone, PartialEq)]
pub enum Input {
    Frame(v1::Frame),
    Hall(v1::HallSample),
}

impl Input {
    pub fn timestamp_ns(&self) -> u64 {
        match self {
            Input::Frame(f) => f.timestamp_ns,
            Input::Hall(h) => h.timestamp_ns,
        }
    }

    /// The `SessionInput` carrying this input.
    pub fn to_message(&self) -> v1::SessionInput {
        let input = match self {
            Input::Frame(f) => v1::session_input::Input::Frame(f.clone()),
            Input::Hall(h) => v1::session_input::Input::HallSample(h.clone()),
        };
        v1::SessionInput { input: Some(input) }
    }
}

/// A whole session in memory.
#[derive(Debug, Clone, Default)]
pub struct RecordedSession {
    pub header: SessionHeader,
    /// Frames and Hall samples in non-decreasing timestamp order.
    pub inputs: Vec<Input>,
    /// Exact camera poses (camera -> world) by timestamp, ns: at every frame and every sample.
    pub camera_truth: Vec<(u64, Pose)>,
    /// Exact magnet poses (magnet -> world) by timestamp, ns.
    pub magnet_truth: Vec<(u64, Pose)>,
}

impl RecordedSession {
    /// Simulates `spec` (rendering on `threads` threads), calling `on_frame` after each frame.
    pub fn simulate(
        spec: SessionSpec,
        session_id: &str,
        threads: usize,
        on_frame: &mut dyn FnMut(),
    ) -> Result<Self, ClusterError> {
        let session = Session::new(spec)?;
        let header = session_header(&session, session_id)?;
        let (width, height) = (session.camera().width, session.camera().height);
        let rig = session.rig();
        let mut me = Self { header, ..Self::default() };
        for event in session.events(threads.max(1)) {
            match event? {
                SimEvent::Frame(f) => {
                    me.inputs.push(Input::Frame(v1::Frame {
                        sequence: f.index,
                        timestamp_ns: f.timestamp_ns,
                        encoding: v1::FrameEncoding::Jpeg as i32,
                        width,
                        height,
                        data: f.jpeg,
                    }));
                    me.camera_truth.push((f.timestamp_ns, f.camera_pose));
                    on_frame();
                }
                SimEvent::Hall(h) => {
                    me.inputs.push(Input::Hall(v1::HallSample {
                        sequence: h.index,
                        timestamp_ns: h.timestamp_ns,
                        values_t: h.reading.values,
                        coil_currents_a: h.reading.currents_a,
                        layout: None,
                    }));
                    me.camera_truth.push((h.timestamp_ns, h.camera_pose));
                    me.magnet_truth.push((h.timestamp_ns, rig.magnet_pose(&h.camera_pose)));
                }
            }
        }
        me.camera_truth.dedup_by_key(|(t, _)| *t);
        Ok(me)
    }

    /// Reads a session file (estimates it may hold are ignored).
    pub fn read(path: &Path) -> Result<Self, ClusterError> {
        let reader = SessionReader::open(path)?;
        let mut me = Self { header: reader.header().clone(), ..Self::default() };
        for event in reader {
            match event? {
                SessionEvent::Frame(f) => me.inputs.push(Input::Frame(f)),
                SessionEvent::Hall(h) => me.inputs.push(Input::Hall(h)),
                SessionEvent::CameraTruth { timestamp_ns, pose } => me.camera_truth.push((timestamp_ns, pose)),
                SessionEvent::MagnetTruth { timestamp_ns, pose } => me.magnet_truth.push((timestamp_ns, pose)),
                SessionEvent::Estimate(_) => {}
            }
        }
        me.camera_truth.dedup_by_key(|(t, _)| *t);
        if me.frames().next().is_none() {
            return Err(ClusterError::Session(format!("{} has no camera frames", path.display())));
        }
        Ok(me)
    }

    /// The frames, in order.
    pub fn frames(&self) -> impl Iterator<Item = &v1::Frame> {
        self.inputs.iter().filter_map(|i| match i {
            Input::Frame(f) => Some(f),
            Input::Hall(_) => None,
        })
    }

    /// The Hall samples, in order.
    pub fn hall_samples(&self) -> impl Iterator<Item = &v1::HallSample> {
        self.inputs.iter().filter_map(|i| match i {
            Input::Hall(h) => Some(h),
            Input::Frame(_) => None,
        })
    }

    /// The session id stored in the header, else `fallback`.
    pub fn session_id(&self, fallback: &str) -> String {
        self.header.metadata.get("session_id").cloned().unwrap_or_else(|| fallback.to_string())
    }

    /// The exact camera pose at `t_ns`, if the truth has that timestamp.
    pub fn truth_at(&self, t_ns: u64) -> Option<Pose> {
        self.camera_truth.binary_search_by_key(&t_ns, |(t, _)| *t).ok().map(|i| self.camera_truth[i].1)
    }

    /// The `start` message for this session.
    pub fn start_message(
        &self,
        session_id: &str,
        model_version: &str,
        initial_pose: Option<&Pose>,
        record: bool,
    ) -> v1::SessionStart {
        let first_ts = self.inputs.first().map_or(0, Input::timestamp_ns);
        v1::SessionStart {
            session_id: session_id.to_string(),
            camera: Some(self.header.camera.clone()),
            sensor_layout: Some(self.header.sensor_layout.clone()),
            coil_layout: Some(self.header.coil_layout.clone()),
            magnet: Some(self.header.magnet),
            model_version: model_version.to_string(),
            initial_pose: initial_pose.map(|p| pose_to_proto(first_ts, p)),
            record,
            ..Default::default()
        }
    }

    /// The `TrackStart` a magnetic-only client sends to `MagneticLocalizer.Track`.
    pub fn track_start(&self) -> v1::TrackStart {
        v1::TrackStart {
            layout: Some(self.header.sensor_layout.clone()),
            coils: Some(self.header.coil_layout.clone()),
            magnet: Some(self.header.magnet),
            options: None,
            resume_state: Vec::new(),
        }
    }

    /// Writes the session (inputs, ground truth and `estimates`, each logged at its own
    /// timestamp) as a session file.
    pub fn write(&self, path: &Path, estimates: &[v1::PoseEstimate]) -> Result<(), ClusterError> {
        enum Item<'a> {
            Input(&'a Input),
            Camera(&'a Pose),
            Magnet(&'a Pose),
            Estimate(&'a v1::PoseEstimate),
        }
        // Stable merge by timestamp: inputs first at equal times, then truth, then estimates.
        let mut items: Vec<(u64, u8, Item<'_>)> = Vec::new();
        items.extend(self.inputs.iter().map(|i| (i.timestamp_ns(), 0, Item::Input(i))));
        items.extend(self.camera_truth.iter().map(|(t, p)| (*t, 1, Item::Camera(p))));
        items.extend(self.magnet_truth.iter().map(|(t, p)| (*t, 2, Item::Magnet(p))));
        items.extend(estimates.iter().map(|e| (e.timestamp_ns, 3, Item::Estimate(e))));
        items.sort_by_key(|(t, rank, _)| (*t, *rank));
        let mut writer = SessionWriter::create(path, &self.header)?;
        for (t, _, item) in items {
            match item {
                Item::Input(Input::Frame(f)) => writer.write_frame(f)?,
                Item::Input(Input::Hall(h)) => writer.write_hall(h)?,
                Item::Camera(p) => writer.write_camera_truth(t, p)?,
                Item::Magnet(p) => writer.write_magnet_truth(t, p)?,
                Item::Estimate(e) => writer.write_estimate(e, t.max(writer.last_log_time()))?,
            }
        }
        writer.finish()?;
        Ok(())
    }
}

/// The session file's header for a simulated session: camera, Hall array, coils and magnet
/// from the simulator's rig (through `capsule_wire::magnetics`, the one domain -> wire layout
/// conversion), and the simulation parameters as metadata.
pub fn session_header(session: &Session, session_id: &str) -> Result<SessionHeader, ClusterError> {
    let c = session.camera();
    let rig = session.rig();
    let spec = session.spec();
    let metadata: BTreeMap<String, String> = [
        ("session_id", session_id.to_string()),
        ("generator", format!("capsule-sim {}", env!("CARGO_PKG_VERSION"))),
        ("stomach", format!("{} ({})", spec.stomach, session.stomach().spec().name)),
        ("camera", format!("{} ({})", spec.camera, c.name)),
        ("trajectory", spec.trajectory.to_string()),
        ("seconds", spec.seconds.to_string()),
        ("seed", spec.seed.to_string()),
        ("frame_rate_hz", session.frame_rate_hz().to_string()),
        ("hall_rate_hz", spec.hall_rate_hz.to_string()),
    ]
    .into_iter()
    // The ideal world is the default and is not written, so its files stay as they were.
    .chain(match session.magnetic_world() {
        capsule_sim::MagneticWorld::Ideal => None,
        capsule_sim::MagneticWorld::Clinical(params) => Some(("magnetics", format!("clinical {params:?}"))),
    })
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    Ok(SessionHeader {
        camera: v1::CameraDescription {
            name: c.name.into(),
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
            frame_rate_hz: session.frame_rate_hz(),
            camera_from_magnet: Some(pose_to_proto(0, &rig.camera_from_magnet)),
        },
        sensor_layout: capsule_wire::magnetics::layout_to_proto(&rig.array, "hall-8x8", Some(rig.background_t)),
        coil_layout: capsule_wire::magnetics::coils_to_proto(&rig.coils),
        magnet: v1::MagnetDescription { moment_am2: rig.magnet.moment_am2(), fit_moment: false },
        metadata,
    })
}

/// A recorded clip replayed forwards, then backwards, and so on (the motion stays continuous),
/// with fresh sequence numbers and timestamps, for `total_ns` of session time: an endless
/// session from a few seconds of frames, at the cost of copying them.
#[derive(Debug, Clone)]
pub struct Replay {
    clip: Arc<Vec<Input>>,
    first_ns: u64,
    last_ns: u64,
    period_ns: u64,
    total_ns: u64,
    cycle: u64,
    index: usize,
    frames: u64,
    samples: u64,
}

impl Replay {
    /// `clip`'s inputs, in timestamp order; `frame_interval_ns` separates the last input of a
    /// pass from the first of the next.
    pub fn new(clip: Arc<Vec<Input>>, frame_interval_ns: u64, total_ns: u64) -> Self {
        let first_ns = clip.first().map_or(0, Input::timestamp_ns);
        let last_ns = clip.last().map_or(0, Input::timestamp_ns);
        let period_ns = last_ns - first_ns + frame_interval_ns;
        Self { clip, first_ns, last_ns, period_ns, total_ns, cycle: 0, index: 0, frames: 0, samples: 0 }
    }
}

impl Iterator for Replay {
    type Item = Input;

    fn next(&mut self) -> Option<Input> {
        if self.clip.is_empty() {
            return None;
        }
        if self.index == self.clip.len() {
            self.index = 0;
            self.cycle += 1;
        }
        let forward = self.cycle.is_multiple_of(2);
        let i = if forward { self.index } else { self.clip.len() - 1 - self.index };
        self.index += 1;
        let ts = self.clip[i].timestamp_ns();
        let offset = if forward { ts - self.first_ns } else { self.last_ns - ts };
        let t = self.cycle * self.period_ns + offset;
        if t > self.total_ns {
            return None;
        }
        Some(match &self.clip[i] {
            Input::Frame(f) => {
                self.frames += 1;
                Input::Frame(v1::Frame { sequence: self.frames - 1, timestamp_ns: t, ..f.clone() })
            }
            Input::Hall(h) => {
                self.samples += 1;
                Input::Hall(v1::HallSample { sequence: self.samples - 1, timestamp_ns: t, ..h.clone() })
            }
        })
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn frame(seq: u64, ts: u64, byte: u8) -> Input {
        Input::Frame(v1::Frame { sequence: seq, timestamp_ns: ts, data: vec![byte], ..Default::default() })
    }

    #[test]
    fn replay_goes_back_and_forth_with_fresh_numbers() {
        let clip = Arc::new(vec![
            frame(7, 100, 0),
            Input::Hall(v1::HallSample { sequence: 3, timestamp_ns: 110, ..Default::default() }),
            frame(8, 133, 1),
            frame(9, 166, 2),
        ]);
        let out: Vec<Input> = Replay::new(clip, 33, 300).collect();
        let frames: Vec<(u64, u64, u8)> = out
            .iter()
            .filter_map(|i| match i {
                Input::Frame(f) => Some((f.sequence, f.timestamp_ns, f.data[0])),
                Input::Hall(_) => None,
            })
            .collect();
        // Forwards (0, 33, 66), backwards from 99 (the last frame again, then 1 and 0), forwards.
        assert_eq!(&frames[..6], &[(0, 0, 0), (1, 33, 1), (2, 66, 2), (3, 99, 2), (4, 132, 1), (5, 165, 0)]);
        let ts: Vec<u64> = out.iter().map(Input::timestamp_ns).collect();
        assert!(ts.windows(2).all(|w| w[0] <= w[1]), "{ts:?}");
        assert!(ts.iter().all(|&t| t <= 300));
        let halls: Vec<u64> =
            out.iter().filter_map(|i| if let Input::Hall(h) = i { Some(h.sequence) } else { None }).collect();
        assert_eq!(&halls[..3], &[0, 1, 2]);
    }
}
