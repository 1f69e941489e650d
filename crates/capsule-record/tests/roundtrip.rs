//! Session files: round trip, truncation at every point, corruption without panics.
#![allow(clippy::unwrap_used)]

use std::io::Cursor;

use capsule_geometry::Pose;
use capsule_proto::v1;
use capsule_record::{RecordError, SessionEvent, SessionHeader, SessionReader, SessionWriter, pose_to_proto};
use nalgebra::{Translation3, UnitQuaternion};

fn header() -> SessionHeader {
    SessionHeader {
        camera: v1::CameraDescription { name: "test".into(), width: 4, height: 2, fx_px: 3.0, ..Default::default() },
        sensor_layout: v1::SensorLayout { name: "grid".into(), saturation_t: 0.01, ..Default::default() },
        coil_layout: v1::CoilLayout::default(),
        magnet: v1::MagnetDescription { moment_am2: 0.178, fit_moment: false },
        metadata: [("session_id".to_string(), "abc".to_string())].into_iter().collect(),
    }
}

/// A session of 40 frames and 130 Hall samples with ground truth and some estimates; returns
/// the file and the events in order.
fn session(flush_every: usize) -> (Vec<u8>, Vec<SessionEvent>) {
    let mut w = SessionWriter::new(Cursor::new(Vec::new()), &header()).unwrap();
    let mut events = Vec::new();
    let mut frames = 0u64;
    for k in 0..170u64 {
        let t = k * 7_000_000;
        let pose = Pose::from_parts(
            Translation3::new(k as f64 * 1e-3, 0.5, -0.25),
            UnitQuaternion::from_euler_angles(0.1, k as f64 * 0.01, 0.0),
        );
        if k % 4 == 0 {
            let encoding = if k % 8 == 0 { v1::FrameEncoding::Jpeg } else { v1::FrameEncoding::RawRgb8 };
            let data: Vec<u8> =
                (0..if encoding == v1::FrameEncoding::Jpeg { 3000 } else { 24 }).map(|i| (i * 7 + k) as u8).collect();
            let frame =
                v1::Frame { sequence: frames, timestamp_ns: t, encoding: encoding as i32, width: 4, height: 2, data };
            w.write_frame(&frame).unwrap();
            events.push(SessionEvent::Frame(frame));
            frames += 1;
            w.write_camera_truth(t, &pose).unwrap();
            events.push(SessionEvent::CameraTruth { timestamp_ns: t, pose });
        } else {
            let sample = v1::HallSample {
                sequence: k,
                timestamp_ns: t,
                values_t: vec![k as f64 * 1e-6; 64],
                coil_currents_a: vec![0.5, -0.5],
                layout: None,
            };
            w.write_hall(&sample).unwrap();
            events.push(SessionEvent::Hall(sample));
        }
        if k % 10 == 9 {
            let estimate = v1::PoseEstimate {
                sequence: k,
                timestamp_ns: t,
                pose: Some(pose_to_proto(t, &pose)),
                model_version: "m1".into(),
                ..Default::default()
            };
            w.write_estimate(&estimate, t).unwrap();
            events.push(SessionEvent::Estimate(Box::new(estimate)));
        }
        if flush_every > 0 && k as usize % flush_every == flush_every - 1 {
            w.flush().unwrap();
        }
    }
    (w.finish().unwrap().into_inner(), events)
}

fn same(a: &SessionEvent, b: &SessionEvent) -> bool {
    match (a, b) {
        (
            SessionEvent::CameraTruth { timestamp_ns: t, pose: p },
            SessionEvent::CameraTruth { timestamp_ns: u, pose: q },
        ) => {
            t == u
                && (p.translation.vector - q.translation.vector).norm() < 1e-12
                && p.rotation.angle_to(&q.rotation) < 1e-9
        }
        _ => a == b,
    }
}

#[test]
fn round_trip_keeps_header_and_every_event_in_order() {
    let (bytes, want) = session(25);
    let reader = SessionReader::new(Cursor::new(bytes)).unwrap();
    assert_eq!(reader.header(), &header());
    let got: Vec<SessionEvent> = reader.map(|e| e.unwrap()).collect();
    assert_eq!(got.len(), want.len());
    for (g, w) in got.iter().zip(&want) {
        assert!(same(g, w), "{g:?} != {w:?}");
    }
}

/// Hall samples only, each with a unique payload, so the test can find where each message's
/// record ends in the file and know exactly which messages a cut leaves complete.
fn hall_session() -> (Vec<u8>, Vec<Vec<u8>>) {
    use prost::Message as _;
    let mut w = SessionWriter::new(Cursor::new(Vec::new()), &header()).unwrap();
    let mut payloads = Vec::new();
    for k in 0..300u64 {
        let sample = v1::HallSample {
            sequence: k,
            timestamp_ns: k * 10_000_000,
            values_t: (0..16).map(|c| (k * 16 + c) as f64 * 1e-9).collect(),
            coil_currents_a: vec![k as f64],
            layout: None,
        };
        w.write_hall(&sample).unwrap();
        payloads.push(sample.encode_to_vec());
    }
    (w.finish().unwrap().into_inner(), payloads)
}

#[test]
fn a_cut_anywhere_yields_exactly_the_complete_messages_then_names_the_truncation() {
    let (bytes, payloads) = hall_session();
    // A message record ends with its payload: find each payload's end in the file.
    let mut ends = Vec::new();
    let mut from = 0;
    for p in &payloads {
        let at = bytes[from..].windows(p.len()).position(|w| w == &p[..]).unwrap() + from;
        ends.push(at + p.len());
        from = at + p.len();
    }
    let mut cuts = 0;
    for cut in (ends[0] - 40..*ends.last().unwrap()).step_by(29) {
        let reader = SessionReader::new(Cursor::new(bytes[..cut].to_vec())).unwrap();
        let mut got = 0usize;
        let mut error = None;
        for e in reader {
            match e {
                Ok(SessionEvent::Hall(h)) => {
                    assert_eq!(h.sequence as usize, got);
                    got += 1;
                }
                Ok(other) => panic!("unexpected {other:?}"),
                Err(err) => error = Some(err),
            }
        }
        let complete = ends.iter().filter(|&&e| e <= cut).count();
        assert_eq!(got, complete, "cut at byte {cut}");
        assert!(
            matches!(error, Some(RecordError::Truncated { messages, .. }) if messages as usize == got),
            "cut {cut}: {error:?}"
        );
        cuts += 1;
    }
    assert!(cuts > 300);
}

/// A file stand-in whose bytes the test can copy while the writer still holds it.
#[derive(Clone, Default)]
struct SharedFile(std::sync::Arc<std::sync::Mutex<Cursor<Vec<u8>>>>);

impl std::io::Write for SharedFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().write(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl std::io::Seek for SharedFile {
    fn seek(&mut self, pos: std::io::SeekFrom) -> std::io::Result<u64> {
        self.0.lock().unwrap().seek(pos)
    }
}

#[test]
fn a_crashed_recorder_loses_only_what_followed_its_last_flush() {
    let file = SharedFile::default();
    let mut w = SessionWriter::new(file.clone(), &header()).unwrap();
    for k in 0..50u64 {
        let sample = v1::HallSample { sequence: k, timestamp_ns: k, values_t: vec![1e-6; 8], ..Default::default() };
        w.write_hall(&sample).unwrap();
        if k == 29 {
            w.flush().unwrap();
        }
    }
    // The process dies here: no finish(), the open chunk never gets its length. The test copies
    // the file as it is, then forgets the writer so that nothing more reaches it.
    let bytes = file.0.lock().unwrap().get_ref().clone();
    std::mem::forget(w);
    let reader = SessionReader::new(Cursor::new(bytes)).unwrap();
    let results: Vec<_> = reader.collect();
    let ok = results.iter().filter(|r| r.is_ok()).count();
    assert_eq!(ok, 30, "everything up to the flush survives");
    assert!(matches!(results.last(), Some(Err(RecordError::Truncated { messages: 30, .. }))), "{:?}", results.last());
}

#[test]
fn corruption_is_an_error_not_a_panic() {
    let (bytes, _) = session(30);
    let mut errors = 0;
    for k in 0..300usize {
        let mut b = bytes.clone();
        let at = (k * 7919 + 13) % b.len();
        b[at] ^= 0x5A;
        b[(at * 31 + 7) % bytes.len()] ^= 0xFF;
        match SessionReader::new(Cursor::new(b)) {
            Err(_) => errors += 1,
            Ok(reader) => {
                for e in reader {
                    if e.is_err() {
                        errors += 1;
                    }
                }
            }
        }
    }
    assert!(errors > 50, "only {errors} of 300 corruptions were noticed");
    let err = SessionReader::new(Cursor::new(b"not an mcap file at all".to_vec())).unwrap_err();
    assert!(err.to_string().contains("corrupt") || err.to_string().contains("truncated"), "{err}");
}

/// A record inside an (uncompressed) chunk claiming more bytes than the chunk holds: mcap 0.26
/// subtracts without a check there (a panic with overflow checks); the reader reports a
/// corrupt file instead.
#[test]
fn a_chunk_record_longer_than_its_chunk_is_an_error() {
    let (mut bytes, _) = session(30);
    // Walk the top-level records (after the 8-byte magic) to the first chunk (opcode 0x06).
    let mut at = 8usize;
    while bytes[at] != 0x06 {
        let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
        at += 9 + len;
    }
    // Chunk body: start, end (8 + 8), uncompressed size (8), crc (4), compression "" (4),
    // records length (8), then the records.
    let body = at + 9;
    assert_eq!(&bytes[body + 28..body + 32], &[0, 0, 0, 0], "the writer's chunks are uncompressed");
    let records_len = u64::from_le_bytes(bytes[body + 32..body + 40].try_into().unwrap());
    let first = body + 40;
    bytes[first + 1..first + 9].copy_from_slice(&records_len.to_le_bytes());
    let outcome = std::panic::catch_unwind(|| match SessionReader::new(Cursor::new(bytes)) {
        Err(e) => Some(e.to_string()),
        Ok(reader) => reader.filter_map(Result::err).map(|e| e.to_string()).next(),
    });
    let error = outcome.expect("the reader panicked").expect("the damage went unnoticed");
    assert!(error.contains("corrupt") || error.contains("truncated"), "{error}");
}

#[test]
fn writing_back_in_time_is_refused() {
    let mut w = SessionWriter::new(Cursor::new(Vec::new()), &header()).unwrap();
    w.write_camera_truth(10, &Pose::identity()).unwrap();
    let err = w.write_camera_truth(5, &Pose::identity()).unwrap_err();
    assert!(err.to_string().contains("time order"), "{err}");
}
