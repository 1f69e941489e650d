//! Writing session files.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Seek, Write};
use std::path::Path;

use capsule_geometry::Pose;
use capsule_proto::{FILE_DESCRIPTOR_SET, v1};
use foxglove::Encode;
use foxglove::messages::{CompressedImage, PoseInFrame, RawImage, Timestamp};
use mcap::records::MessageHeader;
use mcap::{Attachment, WriteOptions, Writer};
use prost::Message;

use crate::*;

/// Chunk size before compression: about 30 JPEG frames.
const CHUNK_SIZE: u64 = 1 << 20;

/// Writes one session file. Call [`SessionWriter::finish`] at the end: an unfinished file
/// still reads back up to its last flushed chunk, but has no summary section.
pub struct SessionWriter<W: Write + Seek> {
    writer: Writer<W>,
    image_compressed: u16,
    image_raw: u16,
    camera_truth: u16,
    magnet_truth: u16,
    hall: u16,
    estimate: u16,
    estimate_camera: u16,
    sequence: u32,
    last_log_time: u64,
}

impl<W: Write + Seek> std::fmt::Debug for SessionWriter<W> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SessionWriter").field("messages", &self.sequence).finish_non_exhaustive()
    }
}

impl SessionWriter<BufWriter<File>> {
    /// Creates (or replaces) `path`.
    pub fn create(path: &Path, header: &SessionHeader) -> Result<Self, RecordError> {
        let file = File::create(path).map_err(|source| RecordError::Io { path: path.display().to_string(), source })?;
        Self::new(BufWriter::with_capacity(1 << 20, file), header)
    }
}

fn foxglove_schema<T: Encode>(writer: &mut Writer<impl Write + Seek>) -> Result<u16, RecordError> {
    let schema = T::get_schema().ok_or_else(|| RecordError::Invalid("a Foxglove type has no schema".into()))?;
    Ok(writer.add_schema(&schema.name, &schema.encoding, &schema.data)?)
}

fn timestamp(ns: u64) -> Timestamp {
    let sec = u32::try_from(ns / 1_000_000_000).unwrap_or(u32::MAX);
    Timestamp::new(sec, (ns % 1_000_000_000) as u32)
}

fn foxglove_pose(pose: &Pose) -> foxglove::messages::Pose {
    let t = pose.translation.vector;
    let q = pose.rotation;
    foxglove::messages::Pose {
        position: Some(foxglove::messages::Vector3 { x: t.x, y: t.y, z: t.z }),
        orientation: Some(foxglove::messages::Quaternion { x: q.i, y: q.j, z: q.k, w: q.w }),
    }
}

impl<W: Write + Seek> SessionWriter<W> {
    /// Starts a session file on `w`, writing the schemas, channels and the session header.
    pub fn new(w: W, header: &SessionHeader) -> Result<Self, RecordError> {
        let mut writer = WriteOptions::new()
            .compression(None)
            .chunk_size(Some(CHUNK_SIZE))
            .profile("")
            .library(concat!("capsule-record ", env!("CARGO_PKG_VERSION")))
            .create(w)?;
        let no_meta = BTreeMap::new();
        let compressed = foxglove_schema::<CompressedImage>(&mut writer)?;
        let raw = foxglove_schema::<RawImage>(&mut writer)?;
        let pose = foxglove_schema::<PoseInFrame>(&mut writer)?;
        let hall_schema = writer.add_schema("capsule.v1.HallSample", "protobuf", FILE_DESCRIPTOR_SET)?;
        let estimate_schema = writer.add_schema("capsule.v1.PoseEstimate", "protobuf", FILE_DESCRIPTOR_SET)?;
        let mut me = Self {
            image_compressed: writer.add_channel(compressed, TOPIC_IMAGE, "protobuf", &no_meta)?,
            image_raw: writer.add_channel(raw, TOPIC_IMAGE_RAW, "protobuf", &no_meta)?,
            camera_truth: writer.add_channel(pose, TOPIC_CAMERA_TRUTH, "protobuf", &no_meta)?,
            magnet_truth: writer.add_channel(pose, TOPIC_MAGNET_TRUTH, "protobuf", &no_meta)?,
            hall: writer.add_channel(hall_schema, TOPIC_HALL, "protobuf", &no_meta)?,
            estimate: writer.add_channel(estimate_schema, TOPIC_ESTIMATE, "protobuf", &no_meta)?,
            estimate_camera: writer.add_channel(pose, TOPIC_ESTIMATE_CAMERA, "protobuf", &no_meta)?,
            writer,
            sequence: 0,
            last_log_time: 0,
        };
        for (name, proto, data) in [
            (ATTACH_CAMERA, "capsule.v1.CameraDescription", header.camera.encode_to_vec()),
            (ATTACH_SENSORS, "capsule.v1.SensorLayout", header.sensor_layout.encode_to_vec()),
            (ATTACH_COILS, "capsule.v1.CoilLayout", header.coil_layout.encode_to_vec()),
            (ATTACH_MAGNET, "capsule.v1.MagnetDescription", header.magnet.encode_to_vec()),
        ] {
            me.writer.attach(&Attachment {
                log_time: 0,
                create_time: 0,
                name: name.into(),
                media_type: format!("application/x-protobuf; proto={proto}"),
                data: data.into(),
            })?;
        }
        me.writer.write_metadata(&mcap::records::Metadata {
            name: METADATA_SESSION.into(),
            metadata: header.metadata.clone(),
        })?;
        Ok(me)
    }

    fn write(&mut self, channel_id: u16, log_time: u64, data: &[u8]) -> Result<(), RecordError> {
        self.sequence = self.sequence.wrapping_add(1);
        self.write_with_sequence(channel_id, log_time, self.sequence, data)
    }

    fn write_with_sequence(
        &mut self,
        channel_id: u16,
        log_time: u64,
        sequence: u32,
        data: &[u8],
    ) -> Result<(), RecordError> {
        if log_time < self.last_log_time {
            return Err(RecordError::Invalid(format!(
                "messages must be written in time order: {log_time} ns after {} ns",
                self.last_log_time
            )));
        }
        self.last_log_time = log_time;
        let header = MessageHeader { channel_id, sequence, log_time, publish_time: log_time };
        Ok(self.writer.write_to_known_channel(&header, data)?)
    }

    /// The latest `log_time` written, ns (a recorder writing estimates late can log them at
    /// this time; their own timestamp says when they are valid).
    pub fn last_log_time(&self) -> u64 {
        self.last_log_time
    }

    /// A camera frame: JPEG and PNG as `foxglove.CompressedImage`, raw RGB8/gray8 as
    /// `foxglove.RawImage`; the frame's sequence number (below 2^32) is the MCAP message's.
    pub fn write_frame(&mut self, frame: &v1::Frame) -> Result<(), RecordError> {
        let sequence = u32::try_from(frame.sequence).map_err(|_| {
            RecordError::Invalid(format!("frame {}: sequence numbers above 2^32 cannot be recorded", frame.sequence))
        })?;
        let ts = Some(timestamp(frame.timestamp_ns));
        let encoding = v1::FrameEncoding::try_from(frame.encoding).unwrap_or(v1::FrameEncoding::Unspecified);
        let (channel, data) = match encoding {
            v1::FrameEncoding::Jpeg | v1::FrameEncoding::Png => {
                let format = if encoding == v1::FrameEncoding::Jpeg { "jpeg" } else { "png" };
                let msg = CompressedImage {
                    timestamp: ts,
                    frame_id: "camera".into(),
                    data: frame.data.clone().into(),
                    format: format.into(),
                };
                (self.image_compressed, msg.encode_to_vec())
            }
            v1::FrameEncoding::RawRgb8 | v1::FrameEncoding::RawGray8 => {
                let (enc, bpp) = if encoding == v1::FrameEncoding::RawRgb8 { ("rgb8", 3u32) } else { ("mono8", 1) };
                let step = frame.width.checked_mul(bpp);
                let expected = step.and_then(|s| (s as usize).checked_mul(frame.height as usize));
                if expected != Some(frame.data.len()) || frame.width == 0 || frame.height == 0 {
                    return Err(RecordError::Invalid(format!(
                        "frame {}: {}x{} {enc} does not match its {} bytes",
                        frame.sequence,
                        frame.width,
                        frame.height,
                        frame.data.len()
                    )));
                }
                let msg = RawImage {
                    timestamp: ts,
                    frame_id: "camera".into(),
                    width: frame.width,
                    height: frame.height,
                    encoding: enc.into(),
                    step: step.unwrap_or(0),
                    data: frame.data.clone().into(),
                };
                (self.image_raw, msg.encode_to_vec())
            }
            v1::FrameEncoding::Unspecified => {
                return Err(RecordError::Invalid(format!("frame {}: encoding unspecified", frame.sequence)));
            }
        };
        self.write_with_sequence(channel, frame.timestamp_ns, sequence, &data)
    }

    pub fn write_hall(&mut self, sample: &v1::HallSample) -> Result<(), RecordError> {
        let data = sample.encode_to_vec();
        self.write(self.hall, sample.timestamp_ns, &data)
    }

    /// The exact camera pose (camera -> world) at `timestamp_ns`.
    pub fn write_camera_truth(&mut self, timestamp_ns: u64, pose: &Pose) -> Result<(), RecordError> {
        self.write_pose(self.camera_truth, "world", timestamp_ns, timestamp_ns, pose)
    }

    /// The exact magnet pose (magnet -> world) at `timestamp_ns`.
    pub fn write_magnet_truth(&mut self, timestamp_ns: u64, pose: &Pose) -> Result<(), RecordError> {
        self.write_pose(self.magnet_truth, "world", timestamp_ns, timestamp_ns, pose)
    }

    fn write_pose(
        &mut self,
        channel: u16,
        frame: &str,
        ts: u64,
        log_time: u64,
        pose: &Pose,
    ) -> Result<(), RecordError> {
        let msg =
            PoseInFrame { timestamp: Some(timestamp(ts)), frame_id: frame.into(), pose: Some(foxglove_pose(pose)) };
        self.write(channel, log_time, &msg.encode_to_vec())
    }

    /// An estimate, logged at `log_time` (no earlier than what was last written), also as a
    /// `foxglove.PoseInFrame` when it carries a pose.
    pub fn write_estimate(&mut self, estimate: &v1::PoseEstimate, log_time: u64) -> Result<(), RecordError> {
        self.write(self.estimate, log_time, &estimate.encode_to_vec())?;
        if let Some(pose) = estimate.pose.as_ref().and_then(pose_from_proto) {
            self.write_pose(self.estimate_camera, "world", estimate.timestamp_ns, log_time, &pose)?;
        }
        Ok(())
    }

    /// Closes the current chunk and flushes it to the file.
    pub fn flush(&mut self) -> Result<(), RecordError> {
        Ok(self.writer.flush()?)
    }

    /// Writes the summary and footer and returns the underlying writer.
    pub fn finish(mut self) -> Result<W, RecordError> {
        self.writer.finish()?;
        Ok(self.writer.into_inner())
    }
}
