//! Reading session files as a stream, robust to truncation and corruption.

use std::collections::HashMap;
use std::fs::File;
use std::io::Read;
use std::path::Path;

use capsule_geometry::Pose;
use capsule_proto::v1;
use foxglove::messages::{CompressedImage, PoseInFrame, RawImage};
use mcap::McapError;
use mcap::records::Record;
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
use nalgebra::{Quaternion, Translation3, UnitQuaternion};
use prost::Message;

use crate::*;

/// Largest record the reader accepts (a 4K RGB frame is 25 MB): bounds memory on corrupt input.
const RECORD_LIMIT: usize = 64 << 20;

/// Most bytes read from the source at once. mcap asks for a whole record's bytes; reading them
/// in steps grows its buffer as they arrive, so a corrupt length costs what the file holds, not
/// what the length claims (up to [`RECORD_LIMIT`]).
const READ_STEP: usize = 1 << 20;

/// Checks every length prefix inside a record the reader parses against the bytes the record
/// holds. mcap's parser (0.26) reserves a string's or a byte field's declared length before it
/// reads it, so one corrupt prefix in a record of a few bytes would allocate up to 4 GiB (found
/// by fuzzing, `crates/capsule-fuzz`), and its attachment parsing panics on a record too short
/// for its CRC. `Ok(false)`: a record the reader does not use (header,
/// footer, indexes, statistics), skipped unparsed.
fn check_lengths(opcode: u8, data: &[u8]) -> Result<bool, String> {
    use mcap::records::op;
    struct Fields<'a> {
        rest: &'a [u8],
        what: &'static str,
    }
    impl Fields<'_> {
        fn skip(&mut self, n: usize) -> Result<(), String> {
            if n > self.rest.len() {
                return Err(format!(
                    "a {} record declares a field of {n} bytes, but only {} bytes of it remain",
                    self.what,
                    self.rest.len()
                ));
            }
            self.rest = &self.rest[n..];
            Ok(())
        }
        fn prefixed(&mut self, width: usize) -> Result<(), String> {
            let Some(prefix) = self.rest.get(..width) else { return self.skip(width) };
            let mut le = [0u8; 8];
            le[..width].copy_from_slice(prefix);
            self.skip(width)?;
            self.skip(usize::try_from(u64::from_le_bytes(le)).unwrap_or(usize::MAX))
        }
        /// A string (u32 length, bytes).
        fn string(&mut self) -> Result<(), String> {
            self.prefixed(4)
        }
        /// A string-to-string map (u32 byte length, then key and value strings).
        fn map(&mut self) -> Result<(), String> {
            let Some(&[a, b, c, d]) = self.rest.get(..4) else { return self.skip(4) };
            self.skip(4)?;
            let len = usize::try_from(u32::from_le_bytes([a, b, c, d])).unwrap_or(usize::MAX);
            let whole = self.rest;
            self.skip(len)?;
            let mut entries = Fields { rest: &whole[..len], what: self.what };
            while !entries.rest.is_empty() {
                entries.string()?;
                entries.string()?;
            }
            Ok(())
        }
    }
    let what = match opcode {
        op::SCHEMA => "schema",
        op::CHANNEL => "channel",
        op::MESSAGE => return Ok(true),
        op::ATTACHMENT => "attachment",
        op::METADATA => "metadata",
        _ => return Ok(false),
    };
    let mut f = Fields { rest: data, what };
    match opcode {
        op::SCHEMA => {
            f.skip(2)?;
            f.string()?;
            f.string()?;
            f.prefixed(4)?;
        }
        op::CHANNEL => {
            f.skip(4)?;
            f.string()?;
            f.string()?;
            f.map()?;
        }
        op::ATTACHMENT => {
            f.skip(16)?;
            f.string()?;
            f.string()?;
            f.prefixed(8)?;
            // The CRC: mcap slices the data before it without checking it fits, and panics.
            f.skip(4)?;
        }
        _ => {
            f.string()?;
            f.map()?;
        }
    }
    Ok(true)
}

/// One message of a session, in file (= timestamp) order.
#[derive(Debug, Clone, PartialEq)]
pub enum SessionEvent {
    /// A camera frame, with the sequence number it was recorded with.
    Frame(v1::Frame),
    Hall(v1::HallSample),
    CameraTruth {
        timestamp_ns: u64,
        pose: Pose,
    },
    MagnetTruth {
        timestamp_ns: u64,
        pose: Pose,
    },
    Estimate(Box<v1::PoseEstimate>),
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Kind {
    Compressed,
    Raw,
    CameraTruth,
    MagnetTruth,
    Hall,
    Estimate,
    Ignored,
}

/// Streams a session file. Open with [`SessionReader::open`], which reads the header; then
/// iterate for events. After the first error the iterator ends.
pub struct SessionReader<R: Read> {
    source: R,
    reader: LinearReader,
    schemas: HashMap<u16, String>,
    channels: HashMap<u16, Kind>,
    header: SessionHeader,
    pending: Option<SessionEvent>,
    pending_error: Option<RecordError>,
    messages: u64,
    last_log_time: u64,
    done: bool,
    path: String,
}

impl<R: Read> std::fmt::Debug for SessionReader<R> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SessionReader").field("messages", &self.messages).finish_non_exhaustive()
    }
}

impl SessionReader<File> {
    pub fn open(path: &Path) -> Result<Self, RecordError> {
        let file = File::open(path).map_err(|source| RecordError::Io { path: path.display().to_string(), source })?;
        Self::with_name(file, path.display().to_string())
    }
}

fn decode_err(topic: &str, sequence: u32, e: impl std::fmt::Display) -> RecordError {
    RecordError::Decode { topic: topic.into(), sequence, detail: e.to_string() }
}

fn pose_of(msg: &PoseInFrame, topic: &str, sequence: u32, log_time: u64) -> Result<(u64, Pose), RecordError> {
    let ts = msg.timestamp.map(|t| t.total_nanos()).unwrap_or(log_time);
    let p = msg.pose.as_ref().ok_or_else(|| decode_err(topic, sequence, "pose missing"))?;
    let (t, q) = (p.position.unwrap_or_default(), p.orientation.unwrap_or_default());
    if ![t.x, t.y, t.z].iter().all(|v| v.is_finite()) {
        return Err(decode_err(topic, sequence, "position is not finite"));
    }
    let q = Quaternion::new(q.w, q.x, q.y, q.z);
    let n = q.norm();
    if !(n.is_finite() && n > 1e-9) {
        return Err(decode_err(topic, sequence, "orientation is not a rotation"));
    }
    Ok((ts, Pose::from_parts(Translation3::new(t.x, t.y, t.z), UnitQuaternion::new_unchecked(q / n))))
}

impl<R: Read> SessionReader<R> {
    /// Starts reading from `source` and reads the session header, which precedes every message.
    pub fn new(source: R) -> Result<Self, RecordError> {
        Self::with_name(source, "session".into())
    }

    /// As [`Self::new`]; `name` (a path) names the source in I/O errors.
    pub fn with_name(source: R, name: String) -> Result<Self, RecordError> {
        let options =
            LinearReaderOptions::default().with_validate_chunk_crcs(true).with_record_length_limit(RECORD_LIMIT);
        let mut me = Self {
            source,
            reader: LinearReader::new_with_options(options),
            schemas: HashMap::new(),
            channels: HashMap::new(),
            header: SessionHeader::default(),
            pending: None,
            pending_error: None,
            messages: 0,
            last_log_time: 0,
            done: false,
            path: name,
        };
        let mut seen = 0u8;
        // Read records until the first message: the header parts come before it. A file damaged
        // after its header still opens; the iterator then reports the damage.
        while me.pending.is_none() {
            match me.next_raw() {
                Ok(Some(Step::Header(part))) => seen |= part,
                Ok(Some(Step::Event(e))) => me.pending = Some(e),
                Ok(None) => break,
                Err(e) if seen & 0b1 != 0 => {
                    me.pending_error = Some(e);
                    break;
                }
                Err(e) => return Err(e),
            }
        }
        if seen & 0b1 == 0 {
            return Err(RecordError::NotASession(format!("no `{ATTACH_CAMERA}` attachment before the first message")));
        }
        Ok(me)
    }

    pub fn header(&self) -> &SessionHeader {
        &self.header
    }

    /// Session events read so far (messages on topics this reader does not know are skipped
    /// and not counted).
    pub fn messages_read(&self) -> u64 {
        self.messages
    }

    fn classify(&self, schema_id: u16, topic: &str) -> Kind {
        let schema = self.schemas.get(&schema_id).map(String::as_str).unwrap_or("");
        match (topic, schema) {
            (TOPIC_IMAGE, "foxglove.CompressedImage") => Kind::Compressed,
            (TOPIC_IMAGE_RAW, "foxglove.RawImage") => Kind::Raw,
            (TOPIC_CAMERA_TRUTH, "foxglove.PoseInFrame") => Kind::CameraTruth,
            (TOPIC_MAGNET_TRUTH, "foxglove.PoseInFrame") => Kind::MagnetTruth,
            (TOPIC_HALL, "capsule.v1.HallSample") => Kind::Hall,
            (TOPIC_ESTIMATE, "capsule.v1.PoseEstimate") => Kind::Estimate,
            _ => Kind::Ignored,
        }
    }

    fn mcap_error(&self, e: McapError) -> RecordError {
        match e {
            McapError::UnexpectedEof | McapError::UnexpectedEoc => RecordError::Truncated {
                messages: self.messages,
                detail: "the file ends inside a record; the rest of the session is missing".into(),
            },
            other => RecordError::Corrupt { messages: self.messages, detail: other.to_string() },
        }
    }

    fn next_raw(&mut self) -> Result<Option<Step>, RecordError> {
        loop {
            // mcap's reader can panic on some corrupt chunk lengths (0.26: an unchecked
            // subtraction in `LinearReader::next_event`, which overflows in builds with overflow
            // checks). The file came from outside the process: its damage is an error here, and
            // the reader is not used again after one (every error ends the iteration).
            let messages = self.messages;
            let reader = &mut self.reader;
            let event = std::panic::catch_unwind(std::panic::AssertUnwindSafe(move || {
                let moved = reader; // moved in: the closure is FnOnce and may return its borrow
                moved.next_event()
            }))
            .map_err(|_| RecordError::Corrupt {
                messages,
                detail: "a chunk's record lengths are inconsistent (the MCAP reader failed on them)".into(),
            })?;
            let event = match event {
                None => return Ok(None),
                Some(Err(e)) => return Err(self.mcap_error(e)),
                Some(Ok(ev)) => ev,
            };
            match event {
                LinearReadEvent::ReadRequest(need) => {
                    let buf = self.reader.insert(need.clamp(4096, READ_STEP));
                    let n =
                        self.source.read(buf).map_err(|source| RecordError::Io { path: self.path.clone(), source })?;
                    self.reader.notify_read(n);
                }
                LinearReadEvent::Record { opcode, data } => {
                    let used = check_lengths(opcode, data)
                        .map_err(|detail| RecordError::Corrupt { messages: self.messages, detail })?;
                    if !used {
                        continue;
                    }
                    let record = mcap::parse_record(opcode, data)
                        .map_err(|e| RecordError::Corrupt { messages: self.messages, detail: e.to_string() })?
                        .into_owned();
                    if let Some(step) = self.handle(record)? {
                        return Ok(Some(step));
                    }
                }
            }
        }
    }

    fn handle(&mut self, record: Record<'static>) -> Result<Option<Step>, RecordError> {
        match record {
            Record::Schema { header, .. } => {
                self.schemas.insert(header.id, header.name);
            }
            Record::Channel(c) => {
                let kind = self.classify(c.schema_id, &c.topic);
                self.channels.insert(c.id, kind);
            }
            Record::Attachment { header, data, .. } => {
                let bad = |e: prost::DecodeError| RecordError::NotASession(format!("attachment {}: {e}", header.name));
                let part = match header.name.as_str() {
                    ATTACH_CAMERA => {
                        self.header.camera = v1::CameraDescription::decode(&data[..]).map_err(bad)?;
                        0b1
                    }
                    ATTACH_SENSORS => {
                        self.header.sensor_layout = v1::SensorLayout::decode(&data[..]).map_err(bad)?;
                        0b10
                    }
                    ATTACH_COILS => {
                        self.header.coil_layout = v1::CoilLayout::decode(&data[..]).map_err(bad)?;
                        0b100
                    }
                    ATTACH_MAGNET => {
                        self.header.magnet = v1::MagnetDescription::decode(&data[..]).map_err(bad)?;
                        0b1000
                    }
                    _ => 0,
                };
                return Ok(Some(Step::Header(part)));
            }
            Record::Metadata(m) if m.name == METADATA_SESSION => {
                self.header.metadata = m.metadata;
                return Ok(Some(Step::Header(0)));
            }
            Record::Message { header, data } => {
                let kind = *self.channels.get(&header.channel_id).ok_or_else(|| RecordError::Corrupt {
                    messages: self.messages,
                    detail: format!("message {} on unknown channel {}", header.sequence, header.channel_id),
                })?;
                let seq = header.sequence;
                if header.log_time < self.last_log_time {
                    return Err(RecordError::OutOfOrder {
                        messages: self.messages,
                        log_time: header.log_time,
                        previous: self.last_log_time,
                    });
                }
                self.last_log_time = header.log_time;
                let event = match kind {
                    Kind::Compressed => {
                        let m = CompressedImage::decode(&data[..]).map_err(|e| decode_err(TOPIC_IMAGE, seq, e))?;
                        let encoding = match m.format.as_str() {
                            "jpeg" | "jpg" => v1::FrameEncoding::Jpeg,
                            "png" => v1::FrameEncoding::Png,
                            other => return Err(decode_err(TOPIC_IMAGE, seq, format!("unsupported format `{other}`"))),
                        };
                        Some(SessionEvent::Frame(v1::Frame {
                            sequence: u64::from(seq),
                            timestamp_ns: m.timestamp.map(|t| t.total_nanos()).unwrap_or(header.log_time),
                            encoding: encoding as i32,
                            width: self.header.camera.width,
                            height: self.header.camera.height,
                            data: m.data.to_vec(),
                        }))
                    }
                    Kind::Raw => {
                        let m = RawImage::decode(&data[..]).map_err(|e| decode_err(TOPIC_IMAGE_RAW, seq, e))?;
                        let encoding = match m.encoding.as_str() {
                            "rgb8" => v1::FrameEncoding::RawRgb8,
                            "mono8" => v1::FrameEncoding::RawGray8,
                            other => {
                                return Err(decode_err(TOPIC_IMAGE, seq, format!("unsupported encoding `{other}`")));
                            }
                        };
                        Some(SessionEvent::Frame(v1::Frame {
                            sequence: u64::from(seq),
                            timestamp_ns: m.timestamp.map(|t| t.total_nanos()).unwrap_or(header.log_time),
                            encoding: encoding as i32,
                            width: m.width,
                            height: m.height,
                            data: m.data.to_vec(),
                        }))
                    }
                    Kind::CameraTruth | Kind::MagnetTruth => {
                        let topic = if kind == Kind::CameraTruth { TOPIC_CAMERA_TRUTH } else { TOPIC_MAGNET_TRUTH };
                        let m = PoseInFrame::decode(&data[..]).map_err(|e| decode_err(topic, seq, e))?;
                        let (timestamp_ns, pose) = pose_of(&m, topic, seq, header.log_time)?;
                        Some(if kind == Kind::CameraTruth {
                            SessionEvent::CameraTruth { timestamp_ns, pose }
                        } else {
                            SessionEvent::MagnetTruth { timestamp_ns, pose }
                        })
                    }
                    Kind::Hall => Some(SessionEvent::Hall(
                        v1::HallSample::decode(&data[..]).map_err(|e| decode_err(TOPIC_HALL, seq, e))?,
                    )),
                    Kind::Estimate => Some(SessionEvent::Estimate(Box::new(
                        v1::PoseEstimate::decode(&data[..]).map_err(|e| decode_err(TOPIC_ESTIMATE, seq, e))?,
                    ))),
                    Kind::Ignored => None,
                };
                if event.is_some() {
                    self.messages += 1;
                }
                return Ok(event.map(Step::Event));
            }
            _ => {}
        }
        Ok(None)
    }
}

enum Step {
    Header(u8),
    Event(SessionEvent),
}

impl<R: Read> Iterator for SessionReader<R> {
    type Item = Result<SessionEvent, RecordError>;

    fn next(&mut self) -> Option<Self::Item> {
        if let Some(e) = self.pending.take() {
            return Some(Ok(e));
        }
        if let Some(e) = self.pending_error.take() {
            self.done = true;
            return Some(Err(e));
        }
        if self.done {
            return None;
        }
        loop {
            match self.next_raw() {
                Ok(Some(Step::Event(e))) => return Some(Ok(e)),
                Ok(Some(Step::Header(_))) => continue,
                Ok(None) => {
                    self.done = true;
                    return None;
                }
                Err(e) => {
                    self.done = true;
                    return Some(Err(e));
                }
            }
        }
    }
}
