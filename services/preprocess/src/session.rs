//! The synchronous core of a `Process` stream is the vision crate's
//! [`capsule_vision::PreprocessSession`] (domain frames in, domain answers out; the trainer runs
//! the same one); [`answer`] is this service's wire side of it. Runs on the CPU pool.

use std::time::Instant;

use capsule_proto::v1;
pub use capsule_vision::PreprocessSession;
pub use capsule_vision::session::Outcome;

/// Answers one wire frame: its features, or an in-band error. Never fails. `received` is when
/// the frame arrived; `latency.total_ns` is measured from it up to the return (the caller may
/// refresh it just before sending).
pub fn answer(session: &mut PreprocessSession, frame: &v1::Frame, received: Instant) -> (v1::FrameFeatures, Outcome) {
    let (answer, outcome) = session.process(&capsule_wire::vision::frame(frame), received);
    (capsule_wire::vision::features_to_proto(&answer), outcome)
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

    #[test]
    fn keyframes_references_and_rejections() {
        let defaults = PipelineDefaults { keyframe_threshold_px: 2.5, vessel_gain: 0.0, ..PipelineDefaults::default() };
        let config = convert::pipeline_config(&defaults, None).unwrap();
        let mut s = PreprocessSession::new(config).unwrap();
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
