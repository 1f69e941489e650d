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

#[test]
fn a_cut_anywhere_yields_a_prefix_then_names_the_truncation() {
    let (bytes, want) = session(0);
    let mut last = 0usize;
    let mut cuts = 0;
    // Every cut position past the header, in steps small enough to land inside every record.
    let start = bytes.len() / 20;
    for cut in (start..bytes.len() - 1).step_by(53) {
        let Ok(reader) = SessionReader::new(Cursor::new(bytes[..cut].to_vec())) else { continue };
        let mut got = Vec::new();
        let mut error = None;
        for e in reader {
            match e {
                Ok(ev) => got.push(ev),
                Err(err) => error = Some(err),
            }
        }
        assert!(got.iter().zip(&want).all(|(g, w)| same(g, w)), "cut {cut}: not a prefix");
        assert!(got.len() >= last, "cut {cut}: fewer messages ({}) than a shorter cut ({last})", got.len());
        // Messages are at most ~3.1 kB, so a cut loses at most the message it lands in.
        let lost = want.len() - got.len();
        if cut + 3200 < bytes.len() / 2 {
            assert!(lost > 0);
        }
        match error {
            Some(RecordError::Truncated { messages, .. }) => assert_eq!(messages as usize, got.len()),
            other => panic!("cut {cut}: expected a truncation error, got {other:?}"),
        }
        last = got.len();
        cuts += 1;
    }
    assert!(cuts > 100);
    // Even without a single flush (one open chunk when the cut comes), most messages survive
    // a cut at 90%: the reader recovers them from the partial chunk.
    let reader = SessionReader::new(Cursor::new(bytes[..bytes.len() * 9 / 10].to_vec())).unwrap();
    let recovered = reader.filter(|e| e.is_ok()).count();
    assert!(recovered * 10 > want.len() * 8, "{recovered} of {}", want.len());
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

#[test]
fn writing_back_in_time_is_refused() {
    let mut w = SessionWriter::new(Cursor::new(Vec::new()), &header()).unwrap();
    w.write_camera_truth(10, &Pose::identity()).unwrap();
    let err = w.write_camera_truth(5, &Pose::identity()).unwrap_err();
    assert!(err.to_string().contains("time order"), "{err}");
}
