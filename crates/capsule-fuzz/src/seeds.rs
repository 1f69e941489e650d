//! Valid inputs for every target, small (a few KB): what the tests mutate and what the
//! committed corpus starts from (`tests/data/fuzz/<target>/seed-*`, written by the ignored
//! test `write_seed_corpus`).

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::io::Cursor;

use capsule_geometry::Pose;
use capsule_magnetics::SensorArray;
use capsule_proto::v1;
use capsule_record::{SessionHeader, SessionWriter};
use capsule_vision::PreprocessSettings;
use capsule_wire::{geometry, magnetics, vision};
use nalgebra::{Translation3, UnitQuaternion};
use prost::Message;

use crate::targets::{FUZZ_TOKEN, WIRE_KINDS};

fn texture(w: u32, h: u32, channels: u32) -> Vec<u8> {
    (0..w * h * channels)
        .map(|i| ((i % (w * channels)) as f32 * 0.7).sin().mul_add(60.0, 128.0 + (i / w) as f32) as u8)
        .collect()
}

fn encode(img: image::DynamicImage, format: image::ImageFormat) -> Vec<u8> {
    let mut buf = Vec::new();
    match img.write_to(&mut Cursor::new(&mut buf), format) {
        Ok(()) => buf,
        Err(e) => panic!("encoding a seed image: {e}"),
    }
}

fn image_of(w: u32, h: u32, rgb: bool) -> image::DynamicImage {
    let made = if rgb {
        image::RgbImage::from_raw(w, h, texture(w, h, 3)).map(image::DynamicImage::ImageRgb8)
    } else {
        image::GrayImage::from_raw(w, h, texture(w, h, 1)).map(image::DynamicImage::ImageLuma8)
    };
    made.unwrap_or_else(|| panic!("a {w}x{h} seed image"))
}

/// A textured JPEG (grey or colour).
pub fn jpeg(w: u32, h: u32, rgb: bool) -> Vec<u8> {
    encode(image_of(w, h, rgb), image::ImageFormat::Jpeg)
}

/// A textured PNG (grey or colour).
pub fn png(w: u32, h: u32, rgb: bool) -> Vec<u8> {
    encode(image_of(w, h, rgb), image::ImageFormat::Png)
}

/// A 16-bit grey PNG with alpha (the decoder's other branch).
pub fn png16(w: u32, h: u32) -> Vec<u8> {
    let data: Vec<u16> = (0..w * h * 2).map(|i| (i * 997) as u16).collect();
    let img = image::ImageBuffer::<image::LumaA<u16>, _>::from_raw(w, h, data)
        .map(image::DynamicImage::ImageLumaA16)
        .unwrap_or_else(|| panic!("a {w}x{h} seed image"));
    encode(img, image::ImageFormat::Png)
}

/// The `frame` target's input for a frame.
pub fn frame_input(encoding: v1::FrameEncoding, w: u16, h: u16, data: &[u8]) -> Vec<u8> {
    let mut out = vec![encoding as u8];
    out.extend(w.to_le_bytes());
    out.extend(h.to_le_bytes());
    out.extend_from_slice(data);
    out
}

/// Frame seeds: JPEG and PNG (grey, colour, 16-bit), raw RGB8 and gray8.
pub fn frames() -> Vec<(&'static str, Vec<u8>)> {
    use v1::FrameEncoding as E;
    vec![
        ("jpeg-gray-32x24", frame_input(E::Jpeg, 32, 24, &jpeg(32, 24, false))),
        ("jpeg-rgb-24x16", frame_input(E::Jpeg, 24, 16, &jpeg(24, 16, true))),
        ("jpeg-header-size", frame_input(E::Jpeg, 0, 0, &jpeg(17, 9, true))),
        ("png-gray-16x12", frame_input(E::Png, 16, 12, &png(16, 12, false))),
        ("png-rgb-12x8", frame_input(E::Png, 12, 8, &png(12, 8, true))),
        ("png16-alpha-8x8", frame_input(E::Png, 0, 0, &png16(8, 8))),
        ("raw-rgb8-6x4", frame_input(E::RawRgb8, 6, 4, &texture(6, 4, 3))),
        ("raw-gray8-8x8", frame_input(E::RawGray8, 8, 8, &texture(8, 8, 1))),
    ]
}

fn wire_input(kind: &str, message: &impl Message) -> Vec<u8> {
    let selector = WIRE_KINDS.iter().position(|k| *k == kind).unwrap_or_else(|| panic!("wire kind {kind}"));
    let mut out = vec![selector as u8];
    out.extend(message.encode_to_vec());
    out
}

fn layout() -> v1::SensorLayout {
    magnetics::layout_to_proto(&SensorArray::default_hall_8x8(), "hall-8x8", None)
}

fn magnet() -> v1::MagnetDescription {
    v1::MagnetDescription { moment_am2: 0.178, fit_moment: false }
}

fn hall(sequence: u64) -> v1::HallSample {
    v1::HallSample {
        sequence,
        timestamp_ns: sequence * 10_000_000,
        values_t: (0..64).map(|i| 2e-5 * (f64::from(i) * 0.37).sin() + 4e-5).collect(),
        coil_currents_a: vec![],
        layout: None,
    }
}

fn pose() -> Pose {
    Pose::from_parts(Translation3::new(0.01, -0.02, 0.06), UnitQuaternion::from_euler_angles(0.3, -0.4, 1.2))
}

/// Wire seeds: one valid message of each kind (two for frames).
pub fn wire() -> Vec<(&'static str, Vec<u8>)> {
    let options = v1::SolverOptions { max_iterations: Some(10), ..Default::default() };
    let start =
        v1::TrackStart { layout: Some(layout()), magnet: Some(magnet()), options: Some(options), ..Default::default() };
    let coils = magnetics::coils_to_proto(&[]);
    let locate = v1::LocateRequest {
        sample: Some(hall(1)),
        layout: Some(layout()),
        coils: Some(coils),
        magnet: Some(magnet()),
        options: Some(options),
        initial_guess: Some(v1::MagneticPose {
            position_m: Some(v1::Vector3 { x: 0.0, y: 0.0, z: 0.06 }),
            axis: Some(v1::Vector3 { x: 0.0, y: 0.3, z: 1.0 }),
            moment_am2: 0.178,
            ..Default::default()
        }),
    };
    let jpeg_frame = v1::Frame {
        sequence: 3,
        timestamp_ns: 30,
        encoding: v1::FrameEncoding::Jpeg as i32,
        width: 24,
        height: 16,
        data: jpeg(24, 16, false),
    };
    let raw_frame = v1::Frame {
        sequence: 4,
        timestamp_ns: 40,
        encoding: v1::FrameEncoding::RawGray8 as i32,
        width: 8,
        height: 4,
        data: texture(8, 4, 1),
    };
    let mut covariance = vec![0.0; 25];
    for (i, v) in [1e-8, 1e-8, 2e-8, 1e-4, 3e-4].into_iter().enumerate() {
        covariance[i * 6] = v;
    }
    let magnetic = v1::MagneticPose {
        sequence: 9,
        timestamp_ns: 2_000_000_000,
        status: v1::FitStatus::Ok as i32,
        position_m: Some(v1::Vector3 { x: 0.0, y: 0.01, z: 0.07 }),
        axis: Some(v1::Vector3 { x: 0.6, y: 0.0, z: 0.8 }),
        orientation: Some(v1::Quaternion { w: 1.0, x: 0.0, y: 0.0, z: 0.0 }),
        moment_am2: 0.178,
        covariance,
        ..Default::default()
    };
    let flow =
        v1::QuantizedFlow { width: 4, height: 3, bins: 16, values: (0..24).map(|i| i % 16).collect(), range_px: 8.0 };
    // The same start resuming from a checkpoint of a stream that started with it.
    let resumed = match capsule_magnetics::TrackSession::from_start(
        &magnetics::track_start(&start),
        &capsule_magnetics::SolverSettings::default(),
    ) {
        Ok(session) => v1::TrackStart { resume_state: session.checkpoint(), ..start.clone() },
        Err(e) => panic!("the seed's own start is refused: {e}"),
    };
    vec![
        ("track-start-8x8", wire_input("TrackStart", &start)),
        ("track-start-resume-8x8", wire_input("TrackStart", &resumed)),
        ("locate-8x8", wire_input("LocateRequest", &locate)),
        ("hall-sample-64", wire_input("HallSample", &hall(2))),
        ("frame-jpeg", wire_input("Frame", &jpeg_frame)),
        ("frame-raw-gray8", wire_input("Frame", &raw_frame)),
        (
            "preprocess-config",
            wire_input("PreprocessConfig", &vision::settings_to_proto(&PreprocessSettings::default())),
        ),
        ("magnetic-pose", wire_input("MagneticPose", &magnetic)),
        ("quantized-flow", wire_input("QuantizedFlow", &flow)),
        ("pose", wire_input("Pose", &geometry::pose_to_proto(5, &pose()))),
    ]
}

fn header(width: u32, height: u32) -> SessionHeader {
    SessionHeader {
        camera: v1::CameraDescription { name: "fuzz".into(), width, height, fx_px: 20.0, ..Default::default() },
        sensor_layout: v1::SensorLayout { name: "none".into(), saturation_t: 0.01, ..Default::default() },
        coil_layout: v1::CoilLayout::default(),
        magnet: magnet(),
        metadata: [("session_id".to_string(), "fuzz".to_string())].into_iter().collect(),
    }
}

/// A session as `capsule-record` writes it: JPEG and raw frames, Hall samples, both truths, an
/// estimate; two chunks.
pub fn session() -> Vec<u8> {
    let (w, h) = (16u32, 12u32);
    let run = || -> Result<Vec<u8>, capsule_record::RecordError> {
        let mut writer = SessionWriter::new(Cursor::new(Vec::new()), &header(w, h))?;
        for k in 0..4u64 {
            let t = k * 33_000_000;
            let (encoding, data) = if k % 2 == 0 {
                (v1::FrameEncoding::Jpeg, jpeg(w, h, false))
            } else {
                (v1::FrameEncoding::RawGray8, texture(w, h, 1))
            };
            writer.write_frame(&v1::Frame {
                sequence: k,
                timestamp_ns: t,
                encoding: encoding as i32,
                width: w,
                height: h,
                data,
            })?;
            writer.write_camera_truth(t, &pose())?;
            let mut sample = hall(k);
            sample.timestamp_ns = t + 1;
            sample.values_t.truncate(8);
            writer.write_hall(&sample)?;
            if k == 1 {
                writer.write_magnet_truth(t + 2, &pose())?;
                writer.flush()?;
            }
        }
        let estimate = v1::PoseEstimate {
            sequence: 3,
            timestamp_ns: 99_000_000,
            pose: Some(geometry::pose_to_proto(99_000_000, &pose())),
            model_version: "m1".into(),
            ..Default::default()
        };
        writer.write_estimate(&estimate, 99_000_001)?;
        Ok(writer.finish()?.into_inner())
    };
    run().unwrap_or_else(|e| panic!("writing the seed session: {e}"))
}

fn foxglove_time(ns: u64) -> foxglove::messages::Timestamp {
    foxglove::messages::Timestamp::new((ns / 1_000_000_000) as u32, (ns % 1_000_000_000) as u32)
}

fn foxglove_pose(ns: u64) -> foxglove::messages::PoseInFrame {
    let p = pose();
    let (t, q) = (p.translation.vector, p.rotation);
    foxglove::messages::PoseInFrame {
        timestamp: Some(foxglove_time(ns)),
        frame_id: "world".into(),
        pose: Some(foxglove::messages::Pose {
            position: Some(foxglove::messages::Vector3 { x: t.x, y: t.y, z: t.z }),
            orientation: Some(foxglove::messages::Quaternion { x: q.i, y: q.j, z: q.k, w: q.w }),
        }),
    }
}

/// A compact session written directly with `mcap`: the recorder's topics, schema names and
/// header attachments, but schemas without their descriptor sets (the reader matches schemas
/// by name; the recorder's own files are 160 KB of descriptors before the first message), in
/// chunks of 1 KB, uncompressed or compressed (the recorder writes uncompressed chunks; a file
/// from elsewhere may not).
pub fn compact_session(compression: Option<mcap::Compression>) -> Vec<u8> {
    let run = || -> Result<Vec<u8>, mcap::McapError> {
        let options = mcap::WriteOptions::new().compression(compression).chunk_size(Some(1024));
        let mut writer = options.create(Cursor::new(Vec::new()))?;
        let (w, h) = (8u32, 6u32);
        let head = header(w, h);
        for (name, data) in [
            ("camera.pb", head.camera.encode_to_vec()),
            ("sensor_layout.pb", head.sensor_layout.encode_to_vec()),
            ("magnet.pb", head.magnet.encode_to_vec()),
        ] {
            writer.attach(&mcap::Attachment {
                log_time: 0,
                create_time: 0,
                name: name.into(),
                media_type: "application/x-protobuf".into(),
                data: Cow::Owned(data),
            })?;
        }
        writer.write_metadata(&mcap::records::Metadata { name: "session".into(), metadata: head.metadata.clone() })?;
        let mut channel = |schema: &str, topic: &str| -> Result<u16, mcap::McapError> {
            let id = writer.add_schema(schema, "protobuf", b"")?;
            writer.add_channel(id, topic, "protobuf", &BTreeMap::new())
        };
        let compressed = channel("foxglove.CompressedImage", capsule_record::TOPIC_IMAGE)?;
        let raw = channel("foxglove.RawImage", capsule_record::TOPIC_IMAGE_RAW)?;
        let camera = channel("foxglove.PoseInFrame", capsule_record::TOPIC_CAMERA_TRUTH)?;
        let magnet = channel("foxglove.PoseInFrame", capsule_record::TOPIC_MAGNET_TRUTH)?;
        let hall_channel = channel("capsule.v1.HallSample", capsule_record::TOPIC_HALL)?;
        let estimate = channel("capsule.v1.PoseEstimate", capsule_record::TOPIC_ESTIMATE)?;
        let mut put = |channel_id: u16, sequence: u32, t: u64, data: Vec<u8>| {
            let header = mcap::records::MessageHeader { channel_id, sequence, log_time: t, publish_time: t };
            writer.write_to_known_channel(&header, &data)
        };
        for k in 0..3u64 {
            let t = k * 33_000_000;
            let frame = if k == 1 {
                let m = foxglove::messages::RawImage {
                    timestamp: Some(foxglove_time(t)),
                    frame_id: "camera".into(),
                    width: w,
                    height: h,
                    encoding: "mono8".into(),
                    step: w,
                    data: texture(w, h, 1).into(),
                };
                (raw, m.encode_to_vec())
            } else {
                let m = foxglove::messages::CompressedImage {
                    timestamp: Some(foxglove_time(t)),
                    frame_id: "camera".into(),
                    data: jpeg(w, h, false).into(),
                    format: "jpeg".into(),
                };
                (compressed, m.encode_to_vec())
            };
            put(frame.0, k as u32, t, frame.1)?;
            put(camera, 0, t, foxglove_pose(t).encode_to_vec())?;
            let mut sample = hall(k);
            sample.timestamp_ns = t + 1;
            sample.values_t.truncate(4);
            put(hall_channel, 0, t + 1, sample.encode_to_vec())?;
        }
        put(magnet, 0, 70_000_000, foxglove_pose(70_000_000).encode_to_vec())?;
        let e = v1::PoseEstimate {
            sequence: 2,
            timestamp_ns: 70_000_001,
            pose: Some(geometry::pose_to_proto(70_000_001, &pose())),
            model_version: "m1".into(),
            ..Default::default()
        };
        put(estimate, 0, 70_000_001, e.encode_to_vec())?;
        writer.finish()?;
        Ok(writer.into_inner().into_inner())
    };
    run().unwrap_or_else(|e| panic!("writing the compact seed session: {e}"))
}

/// Session seeds: the recorder's own file (not in the committed corpus: 160 KB) and compact
/// ones, uncompressed, zstd and lz4.
pub fn sessions() -> Vec<(&'static str, Vec<u8>)> {
    vec![
        ("session", session()),
        ("compact", compact_session(None)),
        ("compact-zstd", compact_session(Some(mcap::Compression::Zstd))),
        ("compact-lz4", compact_session(Some(mcap::Compression::Lz4))),
    ]
}

/// A TUM file of 12 poses, with a comment and comma-separated line.
pub fn tum() -> Vec<u8> {
    let mut text = String::from("# timestamp tx ty tz qx qy qz qw\n");
    for k in 0..12 {
        let q = UnitQuaternion::from_euler_angles(0.1 * f64::from(k), -0.05, 0.2);
        let [qx, qy, qz, qw] = capsule_geometry::quat_to_tum(&q);
        let sep = if k == 5 { "," } else { " " };
        text.push_str(&format!(
            "{:.9}{sep}{:.6} {:.6} {:.6} {qx:.9} {qy:.9} {qz:.9} {qw:.9}\n",
            1.7e9 + 0.05 * f64::from(k),
            0.01 * f64::from(k),
            -0.002 * f64::from(k),
            0.06
        ));
    }
    text.into_bytes()
}

/// A `tokens` input: the header line with the harness's token, then a token file.
pub fn tokens() -> Vec<u8> {
    let hash = capsule_service::auth::token_hash_line;
    format!(
        "Bearer {FUZZ_TOKEN}\n# capsule token file\nclinic-a stream,read {}\ntrainer train,read {}  # nightly\n\nops admin {}\n",
        hash("a"),
        hash("b"),
        hash("c")
    )
    .into_bytes()
}

/// Every seed: (target, name, bytes).
pub fn all() -> Vec<(&'static str, &'static str, Vec<u8>)> {
    let mut out = Vec::new();
    out.extend(wire().into_iter().map(|(n, b)| ("wire", n, b)));
    out.extend(frames().into_iter().map(|(n, b)| ("frame", n, b)));
    out.extend(sessions().into_iter().map(|(n, b)| ("mcap", n, b)));
    out.push(("tum", "trajectory", tum()));
    out.push(("tokens", "file", tokens()));
    out
}
