//! The synchronous core of one preprocessing stream, in domain types: frames in (as they
//! arrive, checked before anything decodes them), one [`FrameAnswer`] per frame out. The
//! preprocessing service runs it per `Process` stream (the wire mapping is `capsule-wire`'s)
//! and the trainer runs it on recorded sessions, so both compute the same features.

use std::time::{Duration, Instant};

use crate::error::VisionError;
use crate::image::{FrameBytes, Plane, RawFormat, encoded_dimensions};
use crate::pipeline::{FrameOutcome, Pipeline, PipelineConfig, StageTimings};
use crate::quantize::QuantizedFlow;

const JPEG_SIGNATURE: &[u8] = &[0xFF, 0xD8, 0xFF];
const PNG_SIGNATURE: &[u8] = &[0x89, b'P', b'N', b'G', 0x0D, 0x0A, 0x1A, 0x0A];

/// How a frame's bytes are encoded, as declared by its sender.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameEncoding {
    /// Not declared.
    Unspecified,
    Jpeg,
    Png,
    RawRgb8,
    RawGray8,
    /// A value outside the known ones (kept so the frame is refused in order, with the value).
    Unknown(i32),
}

impl FrameEncoding {
    fn name(self) -> &'static str {
        match self {
            Self::Jpeg => "JPEG",
            Self::Png => "PNG",
            Self::RawRgb8 => "raw RGB8",
            Self::RawGray8 => "raw gray8",
            Self::Unspecified | Self::Unknown(_) => "unspecified",
        }
    }
}

/// One camera frame as it arrives: declared encoding and size, and its bytes (not yet checked).
#[derive(Debug, Clone, Copy)]
pub struct Frame<'a> {
    pub sequence: u64,
    pub timestamp_ns: u64,
    pub encoding: FrameEncoding,
    pub width: u32,
    pub height: u32,
    pub data: &'a [u8],
}

/// The kind of a per-frame rejection (mapped to the wire's in-band codes at the edge).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RejectKind {
    /// The frame itself is malformed.
    InvalidArgument,
    /// The frame does not fit what came before (order, size).
    FailedPrecondition,
    /// The frame exceeds a limit.
    ResourceExhausted,
    /// A bug.
    Internal,
}

/// Why one frame was rejected: the stream goes on with the next frame and the reference
/// keyframe is unchanged.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FrameRejection {
    pub kind: RejectKind,
    /// A short metric label (`decode`, `byte_count`, ...).
    pub reason: &'static str,
    /// What is wrong, without the sequence number (see [`FrameRejection::message`]).
    pub detail: String,
}

impl FrameRejection {
    pub fn invalid(reason: &'static str, detail: impl Into<String>) -> Self {
        Self { kind: RejectKind::InvalidArgument, reason, detail: detail.into() }
    }

    pub fn precondition(reason: &'static str, detail: impl Into<String>) -> Self {
        Self { kind: RejectKind::FailedPrecondition, reason, detail: detail.into() }
    }

    pub fn limit(reason: &'static str, detail: impl Into<String>) -> Self {
        Self { kind: RejectKind::ResourceExhausted, reason, detail: detail.into() }
    }

    pub fn internal(detail: impl Into<String>) -> Self {
        Self { kind: RejectKind::Internal, reason: "internal", detail: detail.into() }
    }

    /// The message naming the frame: "frame 41: declared 640x480 raw RGB8 needs 921600 bytes,
    /// got 1024".
    pub fn message(&self, sequence: u64) -> String {
        format!("frame {sequence}: {}", self.detail)
    }
}

fn sniff(bytes: &[u8]) -> &'static str {
    if bytes.starts_with(JPEG_SIGNATURE) {
        " (they look like JPEG)"
    } else if bytes.starts_with(PNG_SIGNATURE) {
        " (they look like PNG)"
    } else {
        ""
    }
}

/// The frame's bytes as the pipeline takes them, after every check that needs no decoding
/// (encoding, size, byte count, signature and header size of JPEG/PNG, the pixel limit).
pub fn frame_bytes<'a>(frame: &Frame<'a>, max_pixels: u64) -> Result<FrameBytes<'a>, FrameRejection> {
    let encoding = frame.encoding;
    if let FrameEncoding::Unknown(n) = encoding {
        return Err(FrameRejection::invalid(
            "encoding",
            format!("encoding {n} is not a FrameEncoding (JPEG 1, PNG 2, RAW_RGB8 3, RAW_GRAY8 4)"),
        ));
    }
    let (w, h) = (frame.width, frame.height);
    if encoding == FrameEncoding::Unspecified {
        return Err(FrameRejection::invalid(
            "encoding",
            "encoding is FRAME_ENCODING_UNSPECIFIED; set JPEG, PNG, RAW_RGB8 or RAW_GRAY8",
        ));
    }
    let name = encoding.name();
    if w == 0 || h == 0 {
        return Err(FrameRejection::invalid("empty", format!("declared size {w}x{h} is empty")));
    }
    let pixels = u64::from(w) * u64::from(h);
    if pixels > max_pixels {
        return Err(FrameRejection::limit(
            "too_large",
            format!("{w}x{h} is {pixels} pixels, more than the configured maximum of {max_pixels}"),
        ));
    }
    let (width, height) = (w as usize, h as usize);
    let data = frame.data;
    let raw = |format: RawFormat, channels: u64| {
        let expected = pixels * channels;
        if data.len() as u64 != expected {
            return Err(FrameRejection::invalid(
                "byte_count",
                format!("declared {w}x{h} {name} needs {expected} bytes, got {}", data.len()),
            ));
        }
        Ok(FrameBytes::Raw { bytes: data, width, height, format })
    };
    match encoding {
        FrameEncoding::RawRgb8 => raw(RawFormat::Rgb8, 3),
        FrameEncoding::RawGray8 => raw(RawFormat::Gray8, 1),
        FrameEncoding::Jpeg | FrameEncoding::Png => {
            let signature = if encoding == FrameEncoding::Jpeg { JPEG_SIGNATURE } else { PNG_SIGNATURE };
            if data.is_empty() {
                return Err(FrameRejection::invalid(
                    "signature",
                    format!("declared {name} but the frame has no bytes"),
                ));
            }
            if !data.starts_with(signature) {
                return Err(FrameRejection::invalid(
                    "signature",
                    format!("declared {name} but the bytes do not start with a {name} signature{}", sniff(data)),
                ));
            }
            let (hw, hh) = encoded_dimensions(data)
                .map_err(|e| FrameRejection::invalid("decode", format!("cannot read the {name} header: {e}")))?;
            if (hw, hh) != (width, height) {
                return Err(FrameRejection::invalid(
                    "header_size",
                    format!("declared {w}x{h} but the {name} header says {hw}x{hh}"),
                ));
            }
            Ok(FrameBytes::Encoded(data))
        }
        FrameEncoding::Unspecified | FrameEncoding::Unknown(_) => {
            Err(FrameRejection::internal("unspecified encoding passed the check"))
        }
    }
}

/// What the pipeline refused in a frame that passed [`frame_bytes`], as a rejection.
pub fn rejection(e: &VisionError) -> FrameRejection {
    match e {
        VisionError::Decode(m) => FrameRejection::invalid("decode", format!("cannot decode the image: {m}")),
        VisionError::DimensionMismatch { a_width, a_height, b_width, b_height, .. } => FrameRejection::precondition(
            "frame_size",
            format!(
                "{a_width}x{a_height} differs from this stream's {b_width}x{b_height} frames \
                 (a stream keeps one frame size; open a new stream for another camera)"
            ),
        ),
        VisionError::SizeMismatch { .. } | VisionError::EmptyImage { .. } => {
            FrameRejection::invalid("byte_count", e.to_string())
        }
        VisionError::TooLarge { .. } => FrameRejection::limit("too_large", e.to_string()),
        VisionError::InvalidParameter { name: "frame", reason } => FrameRejection::limit("too_large", reason.clone()),
        VisionError::Cancelled => FrameRejection::limit("cancelled", "the stream was cancelled"),
        VisionError::DeadlineExceeded { limit_ms } => FrameRejection::limit(
            "cpu_deadline",
            format!(
                "the frame's work exceeded the per-frame CPU deadline of {limit_ms} ms and was stopped (the stream \
                 and its reference keyframe are unchanged): lower the flow's levels, iterations or window, or the \
                 frame size"
            ),
        ),
        other => FrameRejection::internal(format!("processing failed: {other}")),
    }
}

/// What one processed frame gave, for metrics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Outcome {
    /// Rejected, with its metric label; the reference keyframe is unchanged.
    Rejected(&'static str),
    /// The stream's first keyframe.
    First(StageTimings),
    /// Not a keyframe.
    Skip(StageTimings),
    /// A new keyframe after the first.
    Keyframe(StageTimings),
}

/// The answer to one frame.
#[derive(Debug, Clone)]
pub struct FrameAnswer {
    pub sequence: u64,
    pub timestamp_ns: u64,
    pub is_keyframe: bool,
    /// Set on keyframes (0 for the first).
    pub keyframe_index: u64,
    /// Sequence of the reference keyframe (the frame's own when it is one).
    pub reference_sequence: u64,
    /// Mean flow magnitude to the reference keyframe, full-resolution pixels.
    pub mean_flow_magnitude_px: f64,
    /// The quantized flow from the previous keyframe (keyframes after the first).
    pub flow: Option<QuantizedFlow>,
    /// Why the frame was rejected.
    pub error: Option<FrameRejection>,
    /// Decoding time (zero when rejected).
    pub decode: Duration,
    /// Enhancement, decision, flow and quantization time (zero when rejected).
    pub preprocess: Duration,
    /// From the frame's arrival up to the answer.
    pub total: Duration,
}

/// One stream's state: the pipeline (holding the reference keyframe) and the ordering of what
/// came before.
#[derive(Debug)]
pub struct PreprocessSession {
    pipeline: Pipeline,
    max_pixels: u64,
    /// Sequence and timestamp of the last accepted frame (a rejected frame never moves it).
    last: Option<(u64, u64)>,
    /// Sequence of the reference keyframe.
    reference: Option<u64>,
    /// Keyframes so far (the next keyframe's index).
    keyframes: u64,
}

impl PreprocessSession {
    /// A stream processing frames with `config` (built by
    /// [`crate::PreprocessSettings::pipeline_config`]).
    pub fn new(config: PipelineConfig) -> Result<Self, String> {
        let max_pixels = u64::try_from(config.max_pixels).unwrap_or(u64::MAX);
        let pipeline = Pipeline::new(config).map_err(|e| e.to_string())?;
        Ok(Self { pipeline, max_pixels, last: None, reference: None, keyframes: 0 })
    }

    /// Answers one frame: its features, or a rejection. Never fails. `received` is when the
    /// frame arrived; `total` is measured from it up to the return. A rejected frame changes no
    /// state: neither the order reference (sequence, timestamp) nor the reference keyframe.
    pub fn process(&mut self, frame: &Frame<'_>, received: Instant) -> (FrameAnswer, Outcome) {
        self.process_visit(frame, received, &mut |_| {})
    }

    /// [`Self::process`], calling `visit` with the decoded grey frame of an accepted frame
    /// (before the answer's `total` is taken, so its time counts).
    pub fn process_visit(
        &mut self,
        frame: &Frame<'_>,
        received: Instant,
        visit: &mut dyn FnMut(&Plane),
    ) -> (FrameAnswer, Outcome) {
        let (seq, ts) = (frame.sequence, frame.timestamp_ns);
        let mut answer = FrameAnswer {
            sequence: seq,
            timestamp_ns: ts,
            is_keyframe: false,
            keyframe_index: 0,
            reference_sequence: self.reference.unwrap_or(0),
            mean_flow_magnitude_px: 0.0,
            flow: None,
            error: None,
            decode: Duration::ZERO,
            preprocess: Duration::ZERO,
            total: Duration::ZERO,
        };
        let reject = |mut answer: FrameAnswer, e: FrameRejection| {
            let outcome = Outcome::Rejected(e.reason);
            answer.error = Some(e);
            answer.total = received.elapsed();
            (answer, outcome)
        };
        if let Some((last_seq, last_ts)) = self.last {
            if seq <= last_seq {
                return reject(
                    answer,
                    FrameRejection::precondition(
                        "sequence",
                        format!("sequence number does not increase (the previous frame was {last_seq})"),
                    ),
                );
            }
            if ts < last_ts {
                return reject(
                    answer,
                    FrameRejection::precondition(
                        "timestamp",
                        format!("timestamp {ts} ns goes backwards (the previous frame {last_seq} was at {last_ts} ns)"),
                    ),
                );
            }
        }
        // The order reference moves only with an accepted frame (below): a frame rejected for
        // its content (a corrupt sequence number with it) changes nothing.
        let bytes = match frame_bytes(frame, self.max_pixels) {
            Ok(b) => b,
            Err(e) => return reject(answer, e),
        };
        let result = match self.pipeline.process_visit(bytes, visit) {
            Ok(r) => r,
            Err(e) => return reject(answer, rejection(&e)),
        };
        self.last = Some((seq, ts));
        let t = result.timings;
        answer.decode = t.decode;
        answer.preprocess = t.enhance + t.decide + t.flow + t.quantize;
        let outcome = match result.outcome {
            FrameOutcome::First => {
                answer.is_keyframe = true;
                answer.keyframe_index = self.keyframes;
                answer.reference_sequence = seq;
                Outcome::First(t)
            }
            FrameOutcome::Skip { mean_magnitude } => {
                answer.mean_flow_magnitude_px = mean_magnitude;
                Outcome::Skip(t)
            }
            FrameOutcome::Keyframe { mean_magnitude, quantized, .. } => {
                answer.is_keyframe = true;
                answer.mean_flow_magnitude_px = mean_magnitude;
                answer.keyframe_index = self.keyframes;
                answer.flow = Some(quantized);
                Outcome::Keyframe(t)
            }
        };
        if answer.is_keyframe {
            self.keyframes += 1;
            self.reference = Some(seq);
        }
        answer.total = received.elapsed();
        (answer, outcome)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::settings::{DEFAULT_MAX_FRAME_PIXELS, PreprocessSettings};

    fn texture(w: u32, h: u32, dx: f32) -> Vec<u8> {
        (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32 - dx, (i / w) as f32);
                (128.0 + 60.0 * (x * 0.21).sin() * (y * 0.17).cos() + 30.0 * (x * 0.07 + y * 0.05).sin()) as u8
            })
            .collect()
    }

    fn gray(seq: u64, ts: u64, w: u32, h: u32, data: &[u8]) -> Frame<'_> {
        Frame { sequence: seq, timestamp_ns: ts, encoding: FrameEncoding::RawGray8, width: w, height: h, data }
    }

    fn frame(encoding: FrameEncoding, w: u32, h: u32, data: &[u8]) -> Frame<'_> {
        Frame { sequence: 1, timestamp_ns: 0, encoding, width: w, height: h, data }
    }

    #[test]
    fn frames_are_checked_before_decoding() {
        let data = vec![0; 1024];
        let e = frame_bytes(&frame(FrameEncoding::RawRgb8, 640, 480, &data), 1 << 30).unwrap_err();
        assert_eq!(e.message(41), "frame 41: declared 640x480 raw RGB8 needs 921600 bytes, got 1024");
        assert_eq!(e.kind, RejectKind::InvalidArgument);
        let data = vec![0; 10_000];
        let e = frame_bytes(&frame(FrameEncoding::RawGray8, 100, 100, &data), 9_999).unwrap_err();
        assert_eq!(e.kind, RejectKind::ResourceExhausted);
        let e = frame_bytes(&frame(FrameEncoding::Png, 2, 2, JPEG_SIGNATURE), 100).unwrap_err();
        assert!(e.detail.contains("look like JPEG"), "{}", e.detail);
        assert_eq!(frame_bytes(&frame(FrameEncoding::Unknown(17), 2, 2, &[]), 100).unwrap_err().reason, "encoding");
        assert!(frame_bytes(&frame(FrameEncoding::RawGray8, 2, 2, &[0; 4]), 100).is_ok());
    }

    #[test]
    fn keyframes_references_and_rejections() {
        let settings = PreprocessSettings { keyframe_threshold_px: 2.5, vessel_gain: 0.0, ..Default::default() };
        let config = settings.pipeline_config(DEFAULT_MAX_FRAME_PIXELS).unwrap();
        let mut s = PreprocessSession::new(config).unwrap();
        let (w, h) = (160, 120);
        let now = Instant::now;
        let (t0, t1, t4, t45) = (texture(w, h, 0.0), texture(w, h, 1.0), texture(w, h, 4.0), texture(w, h, 4.5));
        let (f, o) = s.process(&gray(10, 100, w, h, &t0), now());
        assert!(f.is_keyframe && f.reference_sequence == 10 && f.flow.is_none(), "{f:?}");
        assert!(matches!(o, Outcome::First(_)));
        let (f, _) = s.process(&gray(11, 100, w, h, &t1), now());
        assert!(!f.is_keyframe && f.reference_sequence == 10 && f.error.is_none());
        let (f, o) = s.process(&gray(11, 200, w, h, &t1), now());
        assert_eq!(o, Outcome::Rejected("sequence"));
        assert!(f.error.unwrap().message(f.sequence).starts_with("frame 11: sequence number"));
        let (_, o) = s.process(&gray(12, 50, w, h, &t1), now());
        assert_eq!(o, Outcome::Rejected("timestamp"));
        let small = texture(80, 60, 1.0);
        let (_, o) = s.process(&gray(13, 300, 80, 60, &small), now());
        assert_eq!(o, Outcome::Rejected("frame_size"));
        let (f, o) = s.process(&gray(14, 400, w, h, &t4), now());
        assert!(matches!(o, Outcome::Keyframe(_)), "{o:?}");
        assert_eq!((f.keyframe_index, f.reference_sequence), (1, 10));
        let q = f.flow.unwrap();
        assert_eq!((q.width(), q.height(), q.bins(), q.as_slice().len()), (160, 120, 1024, 160 * 120 * 2));
        let (f, _) = s.process(&gray(15, 500, w, h, &t45), now());
        assert_eq!(f.reference_sequence, 14);
    }

    #[test]
    fn a_frame_past_its_cpu_deadline_or_cancelled_is_stopped_and_changes_no_state() {
        use std::sync::Arc;
        use std::sync::atomic::AtomicBool;

        use crate::budget::{Budget, within};
        let settings = PreprocessSettings { keyframe_threshold_px: 2.5, vessel_gain: 0.0, ..Default::default() };
        let config = settings.pipeline_config(DEFAULT_MAX_FRAME_PIXELS).unwrap();
        let mut s = PreprocessSession::new(config).unwrap();
        let (w, h) = (160, 120);
        let now = Instant::now;
        let (t0, t4) = (texture(w, h, 0.0), texture(w, h, 4.0));
        let (f, _) = s.process(&gray(10, 100, w, h, &t0), now());
        assert!(f.is_keyframe);
        // A deadline of zero: the flow stops at its first check.
        let zero = Budget::new(Some(std::time::Duration::ZERO), Arc::new(AtomicBool::new(false)));
        let (f, o) = within(zero, || s.process(&gray(11, 200, w, h, &t4), now()));
        assert_eq!(o, Outcome::Rejected("cpu_deadline"));
        let e = f.error.unwrap();
        assert_eq!(e.kind, RejectKind::ResourceExhausted);
        assert!(e.detail.contains("CPU deadline of 0 ms"), "{}", e.detail);
        let gone = Budget::new(None, Arc::new(AtomicBool::new(true)));
        let (_, o) = within(gone, || s.process(&gray(11, 200, w, h, &t4), now()));
        assert_eq!(o, Outcome::Rejected("cancelled"));
        // The same frame, sequence number and all, without a budget: a keyframe against frame 10.
        let (f, o) = s.process(&gray(11, 200, w, h, &t4), now());
        assert!(matches!(o, Outcome::Keyframe(_)), "{o:?}");
        assert_eq!((f.keyframe_index, f.reference_sequence), (1, 10));
    }

    #[test]
    fn a_rejected_frame_changes_no_state() {
        let settings = PreprocessSettings { keyframe_threshold_px: 2.5, vessel_gain: 0.0, ..Default::default() };
        let config = settings.pipeline_config(DEFAULT_MAX_FRAME_PIXELS).unwrap();
        let mut s = PreprocessSession::new(config).unwrap();
        let (w, h) = (160, 120);
        let now = Instant::now;
        let (t0, t1) = (texture(w, h, 0.0), texture(w, h, 1.0));
        let (f, _) = s.process(&gray(10, 100, w, h, &t0), now());
        assert!(f.is_keyframe && f.error.is_none());
        // Corrupt sequence numbers and timestamps on frames rejected for their content: bytes
        // missing, an undecodable JPEG, the wrong size for the stream.
        let short = &t1[..100];
        let (_, o) = s.process(&gray(u64::MAX, u64::MAX, w, h, short), now());
        assert_eq!(o, Outcome::Rejected("byte_count"));
        let jpeg = [0xFF, 0xD8, 0xFF, 0x00, 0x01];
        let bad = Frame { encoding: FrameEncoding::Jpeg, ..gray(u64::MAX - 1, u64::MAX, w, h, &jpeg) };
        assert_eq!(s.process(&bad, now()).1, Outcome::Rejected("decode"));
        let small = texture(80, 60, 1.0);
        let (_, o) = s.process(&gray(1_000_000, 1_000_000_000, 80, 60, &small), now());
        assert_eq!(o, Outcome::Rejected("frame_size"));
        // The stream goes on from frame 10 as if they had not come.
        let (f, o) = s.process(&gray(11, 200, w, h, &t1), now());
        assert!(f.error.is_none() && matches!(o, Outcome::Skip(_)), "{:?}", f.error);
        assert_eq!(f.reference_sequence, 10);
        // An out-of-order frame does not move the reference either.
        assert_eq!(s.process(&gray(5, 300, w, h, &t1), now()).1, Outcome::Rejected("sequence"));
        assert!(s.process(&gray(12, 250, w, h, &t1), now()).0.error.is_none());
    }
}
