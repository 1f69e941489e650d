//! The synchronous core of a `Process` stream: a validated pipeline configuration in, one
//! `FrameFeatures` per frame out. Runs on the CPU pool; usable without gRPC.

use std::time::{Duration, Instant};

use capsule_proto::v1;
use capsule_service::stream::InputOrder;
use capsule_vision::{FrameOutcome, Pipeline, PipelineConfig, StageTimings};

use crate::convert;
use crate::error::FrameError;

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

fn nanos(d: Duration) -> u64 {
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}

/// One `Process` stream's state: the pipeline (holding the reference keyframe) and the
/// ordering of what came before.
#[derive(Debug)]
pub struct PreprocessSession {
    pipeline: Pipeline,
    max_pixels: u64,
    /// The last frame that passed the ordering checks.
    order: InputOrder,
    /// Sequence of the reference keyframe.
    reference: Option<u64>,
    /// Keyframes so far (the next keyframe's index).
    keyframes: u64,
}

impl PreprocessSession {
    /// A stream processing frames with `config` (already validated by
    /// [`convert::pipeline_config`]).
    pub fn new(config: PipelineConfig) -> Result<Self, String> {
        let max_pixels = u64::try_from(config.max_pixels).unwrap_or(u64::MAX);
        let pipeline = Pipeline::new(config).map_err(|e| e.to_string())?;
        Ok(Self { pipeline, max_pixels, order: InputOrder::default(), reference: None, keyframes: 0 })
    }

    /// Answers one frame: its features, or an in-band error. Never fails. `received` is when
    /// the frame arrived; `latency.total_ns` is measured from it up to the return (the caller
    /// may refresh it just before sending).
    pub fn process(&mut self, frame: &v1::Frame, received: Instant) -> (v1::FrameFeatures, Outcome) {
        let (seq, ts) = (frame.sequence, frame.timestamp_ns);
        let mut features = v1::FrameFeatures {
            sequence: seq,
            timestamp_ns: ts,
            reference_sequence: self.reference.unwrap_or(0),
            ..v1::FrameFeatures::default()
        };
        let reject = |mut features: v1::FrameFeatures, e: FrameError| {
            features.error = Some(e.in_band(seq));
            features.latency = Some(v1::StageLatency { total_ns: nanos(received.elapsed()), ..Default::default() });
            (features, Outcome::Rejected(e.reason))
        };
        if let Err(e) = self.order.check(seq, ts) {
            return reject(features, e);
        }
        let bytes = match convert::frame_bytes(frame, self.max_pixels) {
            Ok(b) => b,
            Err(e) => return reject(features, e),
        };
        let result = match self.pipeline.process(bytes) {
            Ok(r) => r,
            Err(e) => return reject(features, convert::vision_error(&e)),
        };
        let t = result.timings;
        features.latency = Some(v1::StageLatency {
            decode_ns: nanos(t.decode),
            preprocess_ns: nanos(t.enhance + t.decide + t.flow + t.quantize),
            total_ns: nanos(received.elapsed()),
            ..Default::default()
        });
        let outcome = match result.outcome {
            FrameOutcome::First => {
                features.is_keyframe = true;
                features.keyframe_index = self.keyframes;
                features.reference_sequence = seq;
                Outcome::First(t)
            }
            FrameOutcome::Skip { mean_magnitude } => {
                features.mean_flow_magnitude_px = mean_magnitude;
                Outcome::Skip(t)
            }
            FrameOutcome::Keyframe { mean_magnitude, quantized, .. } => {
                features.is_keyframe = true;
                features.mean_flow_magnitude_px = mean_magnitude;
                features.keyframe_index = self.keyframes;
                features.flow = Some(convert::quantized_to_proto(&quantized));
                Outcome::Keyframe(t)
            }
        };
        if features.is_keyframe {
            self.keyframes += 1;
            self.reference = Some(seq);
        }
        (features, outcome)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::config::PipelineDefaults;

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

    #[test]
    fn keyframes_references_and_rejections() {
        let defaults = PipelineDefaults { keyframe_threshold_px: 2.5, vessel_gain: 0.0, ..PipelineDefaults::default() };
        let config = convert::pipeline_config(&defaults, None).unwrap();
        let mut s = PreprocessSession::new(config).unwrap();
        let (w, h) = (160, 120);
        let now = Instant::now;
        let (f, o) = s.process(&gray(10, 100, w, h, texture(w, h, 0.0)), now());
        assert!(f.is_keyframe && f.reference_sequence == 10 && f.flow.is_none(), "{f:?}");
        assert!(matches!(o, Outcome::First(_)));
        let (f, _) = s.process(&gray(11, 100, w, h, texture(w, h, 1.0)), now());
        assert!(!f.is_keyframe && f.reference_sequence == 10 && f.error.is_none());
        let (f, o) = s.process(&gray(11, 200, w, h, texture(w, h, 1.0)), now());
        assert_eq!(o, Outcome::Rejected("sequence"));
        assert!(f.error.unwrap().message.starts_with("frame 11: sequence number"));
        let (_, o) = s.process(&gray(12, 50, w, h, texture(w, h, 1.0)), now());
        assert_eq!(o, Outcome::Rejected("timestamp"));
        let (_, o) = s.process(&gray(13, 300, 80, 60, texture(80, 60, 1.0)), now());
        assert_eq!(o, Outcome::Rejected("frame_size"));
        let (f, o) = s.process(&gray(14, 400, w, h, texture(w, h, 4.0)), now());
        assert!(matches!(o, Outcome::Keyframe(_)), "{o:?}");
        assert_eq!((f.keyframe_index, f.reference_sequence), (1, 10));
        let q = f.flow.unwrap();
        assert_eq!((q.width, q.height, q.bins, q.values.len()), (160, 120, 1024, 160 * 120 * 2));
        let (f, _) = s.process(&gray(15, 500, w, h, texture(w, h, 4.5)), now());
        assert_eq!(f.reference_sequence, 14);
    }
}
