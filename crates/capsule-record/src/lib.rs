//! Capsule session files: MCAP (https://mcap.dev) with every schema embedded, so the MCAP CLI
//! and Foxglove open them as they are.
//!
//! | topic | schema (protobuf) | what |
//! | --- | --- | --- |
//! | `/camera/image` | `foxglove.CompressedImage` (JPEG/PNG) | camera frames; `frame_id` `camera`; the MCAP message sequence is the frame's sequence number |
//! | `/camera/image_raw` | `foxglove.RawImage` (rgb8/mono8) | uncompressed camera frames, likewise |
//! | `/camera/groundtruth` | `foxglove.PoseInFrame` | exact camera pose, camera -> world; `frame_id` `world` |
//! | `/magnet/groundtruth` | `foxglove.PoseInFrame` | exact magnet pose, magnet -> world (moment along its +z) |
//! | `/hall` | `capsule.v1.HallSample` | Hall-array readings and coil currents |
//! | `/estimate/pose` | `capsule.v1.PoseEstimate` | estimates written by the fusion service |
//! | `/estimate/camera` | `foxglove.PoseInFrame` | the same estimates, for Foxglove's 3-D panel |
//!
//! The session's description is stored before any message, as attachments holding protobuf
//! messages (`camera.pb`: `capsule.v1.CameraDescription`, `sensor_layout.pb`:
//! `capsule.v1.SensorLayout`, `coil_layout.pb`: `capsule.v1.CoilLayout`, `magnet.pb`:
//! `capsule.v1.MagnetDescription`) and a metadata record `session` (free-form key/value pairs,
//! such as the simulator's stomach, camera, trajectory and seed).
//!
//! Messages are written in non-decreasing `log_time` (nanoseconds on the session clock; the
//! writer refuses to go back in time), so a linear read streams the session in timestamp
//! order (the reader checks it). Each message's own `timestamp` field is its time of validity.
//!
//! Chunks (about 1 MiB) are left uncompressed: JPEG frames, nearly all of a session's bytes, do
//! not compress, and an uncompressed chunk lets the [`SessionReader`] yield every complete
//! message of a damaged copy of a file up to the damage, then report the truncation. A
//! recorder that crashes leaves its open chunk without its length (the writer fills that in
//! when it closes the chunk), so what is lost on a crash is what came after the last
//! [`SessionWriter::flush`], which closes the chunk: a recorder that flushes every second loses
//! at most the last second.

mod reader;
mod writer;

/// The pose conversions are `capsule-wire`'s, re-exported for the session-file API.
pub use capsule_wire::geometry::{pose_from_proto, pose_to_proto};
pub use reader::{SessionEvent, SessionReader};
pub use writer::SessionWriter;

use std::collections::BTreeMap;

use capsule_proto::v1;

pub const TOPIC_IMAGE: &str = "/camera/image";
pub const TOPIC_IMAGE_RAW: &str = "/camera/image_raw";
pub const TOPIC_CAMERA_TRUTH: &str = "/camera/groundtruth";
pub const TOPIC_MAGNET_TRUTH: &str = "/magnet/groundtruth";
pub const TOPIC_HALL: &str = "/hall";
pub const TOPIC_ESTIMATE: &str = "/estimate/pose";
pub const TOPIC_ESTIMATE_CAMERA: &str = "/estimate/camera";

const ATTACH_CAMERA: &str = "camera.pb";
const ATTACH_SENSORS: &str = "sensor_layout.pb";
const ATTACH_COILS: &str = "coil_layout.pb";
const ATTACH_MAGNET: &str = "magnet.pb";
const METADATA_SESSION: &str = "session";

/// What a session file says about itself, stored ahead of its messages.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SessionHeader {
    pub camera: v1::CameraDescription,
    pub sensor_layout: v1::SensorLayout,
    pub coil_layout: v1::CoilLayout,
    pub magnet: v1::MagnetDescription,
    /// Free-form description (`session_id`, simulator parameters, ...).
    pub metadata: BTreeMap<String, String>,
}

/// Why a session file could not be written or read. Messages say what is wrong and where.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error(
        "file is corrupt after {messages} complete messages: message at {log_time} ns comes after one at {previous} ns (session files are in time order)"
    )]
    OutOfOrder { messages: u64, log_time: u64, previous: u64 },
    #[error("{0}")]
    Mcap(String),
    #[error("file is truncated after {messages} complete messages ({detail})")]
    Truncated { messages: u64, detail: String },
    #[error("file is corrupt after {messages} complete messages: {detail}")]
    Corrupt { messages: u64, detail: String },
    #[error("not a capsule session: {0}")]
    NotASession(String),
    #[error("message {sequence} on {topic} cannot be decoded: {detail}")]
    Decode { topic: String, sequence: u32, detail: String },
    #[error("cannot record: {0}")]
    Invalid(String),
}

impl From<mcap::McapError> for RecordError {
    fn from(e: mcap::McapError) -> Self {
        // With its causes: mcap's I/O error hides the operating system's reason ("No space
        // left on device") in its source.
        let mut text = e.to_string();
        let mut cause = std::error::Error::source(&e);
        while let Some(c) = cause {
            text.push_str(": ");
            text.push_str(&c.to_string());
            cause = c.source();
        }
        RecordError::Mcap(text)
    }
}
