//! The fusion service end to end: preprocess, magloc and fusion in-process on loopback (port 0,
//! health-checked, never sleeping), random-weights model bundles made by the test.
#![allow(clippy::unwrap_used)]

mod common;

use std::time::{Duration, Instant};

use capsule_proto::v1;
use capsule_record::{SessionEvent, SessionReader};
use capsule_sim::{Session, SessionSpec, SimEvent};
use common::*;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Code;

const SOURCE_INITIAL: i32 = v1::PoseSource::Initial as i32;
const SOURCE_FUSED: i32 = v1::PoseSource::Fused as i32;
const SOURCE_VISION: i32 = v1::PoseSource::VisionOnly as i32;

/// The keyframes the preprocessing service will pick, computed here with the same code and
/// configuration (the chain's threshold, the model's input size and bins).
fn expected_keyframes(frames: &[v1::Frame]) -> Vec<u64> {
    let defaults =
        capsule_preprocess_service::config::PipelineDefaults { keyframe_threshold_px: 8.0, ..Default::default() };
    let config = v1::PreprocessConfig {
        output_width: Some(80),
        output_height: Some(60),
        bins: Some(1024),
        ..Default::default()
    };
    let pipeline = capsule_preprocess_service::convert::pipeline_config(&defaults, Some(&config)).unwrap();
    let session = capsule_preprocess_service::PreprocessSession::new(pipeline).unwrap();
    let mut session = capsule_preprocess_service::session::StreamCore::new(session, Some(&config)).unwrap();
    frames
        .iter()
        .filter_map(|f| {
            let (features, _) = capsule_preprocess_service::session::answer(&mut session, f, Instant::now());
            assert!(features.error.is_none(), "{features:?}");
            features.is_keyframe.then_some(f.sequence)
        })
        .collect()
}

fn simulated_session(seconds: f64) -> Session {
    Session::new(SessionSpec { stomach: 1, camera: 0, trajectory: 3, seconds, seed: 4, ..Default::default() }).unwrap()
}

fn simulated_inputs(seconds: f64) -> (v1::SessionStart, Vec<v1::SessionInput>, Vec<v1::Frame>) {
    let session = simulated_session(seconds);
    let c = session.camera();
    let rig = session.rig();
    let start = v1::SessionStart {
        session_id: "sim-1".into(),
        camera: Some(v1::CameraDescription {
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
            camera_from_magnet: Some(capsule_record::pose_to_proto(0, &rig.camera_from_magnet)),
        }),
        sensor_layout: Some(capsule_magloc_service::convert::layout_to_proto(
            &rig.array,
            "hall-8x8",
            Some(rig.background_t),
        )),
        coil_layout: Some(capsule_magloc_service::convert::coils_to_proto(&rig.coils)),
        magnet: Some(v1::MagnetDescription { moment_am2: rig.magnet.moment_am2(), fit_moment: false }),
        model_version: String::new(),
        initial_pose: None,
        record: true,
        ..Default::default()
    };
    let mut inputs = Vec::new();
    let mut frames = Vec::new();
    for event in session.events(2) {
        match event.unwrap() {
            SimEvent::Frame(f) => {
                let frame = v1::Frame {
                    sequence: f.index,
                    timestamp_ns: f.timestamp_ns,
                    encoding: v1::FrameEncoding::Jpeg as i32,
                    width: c.width,
                    height: c.height,
                    data: f.jpeg,
                };
                frames.push(frame.clone());
                inputs.push(frame_input(frame));
            }
            SimEvent::Hall(h) => inputs.push(sample_input(v1::HallSample {
                sequence: h.index,
                timestamp_ns: h.timestamp_ns,
                values_t: h.reading.values,
                coil_currents_a: h.reading.currents_a,
                layout: None,
            })),
        }
    }
    inputs.push(end_input());
    (start, inputs, frames)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_simulated_session_gets_one_fused_estimate_per_keyframe_and_is_recorded() {
    let mut chain = start_chain(|_| {}).await;
    let (start, inputs, frames) = simulated_inputs(2.0);
    let keyframes = expected_keyframes(&frames);
    assert!(keyframes.len() >= 3, "the simulated session has too few keyframes: {keyframes:?}");
    let (_, fusion_version, _) = registry();

    let mut messages = vec![start_input(start.clone())];
    messages.extend(inputs);
    let mut stream = chain.client.localize(tokio_stream::iter(messages)).await.unwrap().into_inner();
    let estimates = collect(&mut stream).await.unwrap();

    let sequences: Vec<u64> = estimates.iter().map(|e| e.sequence).collect();
    assert_eq!(sequences, keyframes, "one estimate per keyframe, in order");
    for (i, e) in estimates.iter().enumerate() {
        assert!(e.error.is_none(), "{e:?}");
        assert!(e.keyframe);
        assert_eq!(&e.model_version, fusion_version);
        let pose = e.pose.as_ref().unwrap();
        let q = pose.orientation.unwrap();
        assert!(((q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z).sqrt() - 1.0).abs() < 1e-5);
        let l = e.latency.unwrap();
        assert!(l.decode_ns > 0 && l.preprocess_ns > 0, "{l:?}");
        assert!(l.total_ns >= l.decode_ns + l.preprocess_ns, "{l:?}");
        let magnetic = e.magnetic.as_ref().expect("the magnetic pose used");
        assert_eq!(magnetic.status, v1::FitStatus::Ok as i32);
        if i == 0 {
            // The session starts at the first valid fit (just after the first frame).
            assert_eq!(e.source, SOURCE_INITIAL);
            assert_eq!(magnetic.sequence, 0);
        } else {
            assert!(magnetic.timestamp_ns <= e.timestamp_ns, "a magnetic pose after the keyframe was used");
            assert!(e.timestamp_ns - magnetic.timestamp_ns <= 20_000_000, "the latest fit is at most 2 samples old");
            assert_eq!(e.source, SOURCE_FUSED, "{e:?}");
            assert!(l.inference_ns > 0 && l.magnetic_ns > 0, "{l:?}");
        }
    }
    // The initial pose is the first fit through the hand-eye calibration: the camera 12 mm in
    // front of the magnet along the magnet's axis.
    let first = &estimates[0];
    let (m, p) = (first.magnetic.as_ref().unwrap(), first.pose.as_ref().unwrap().position_m.unwrap());
    let (mp, axis) = (m.position_m.unwrap(), m.axis.unwrap());
    let expected = [mp.x + 0.012 * axis.x, mp.y + 0.012 * axis.y, mp.z + 0.012 * axis.z];
    assert!((p.x - expected[0]).abs() < 1e-9 && (p.y - expected[1]).abs() < 1e-9 && (p.z - expected[2]).abs() < 1e-9);

    // GetInfo and metrics.
    let info = chain.client.get_info(v1::GetInfoRequest {}).await.unwrap().into_inner();
    assert_eq!(&info.default_model_version, fusion_version);
    // Two bundles, the EKF over each, the Kalman filter, the classical VO's EKF.
    assert_eq!(info.model_versions.len(), 6, "{:?}", info.model_versions);
    assert!(info.model_versions.iter().any(|v| v == "magnetic-kalman"), "{:?}", info.model_versions);
    assert!(info.model_versions.iter().any(|v| v == "ekf-vo"), "{:?}", info.model_versions);
    assert!(info.model_versions.contains(&format!("{fusion_version}+ekf")), "{:?}", info.model_versions);
    assert_eq!(info.max_sessions, capsule_fusion_service::config::DEFAULT_MAX_SESSIONS as u32);
    let text = metrics_text(&chain.fusion).await;
    assert_eq!(metric(&text, "fusion_estimates_total{source=\"fused\"}"), (keyframes.len() - 1) as f64);
    assert_eq!(metric(&text, "fusion_estimates_total{source=\"initial\"}"), 1.0);
    assert_eq!(metric(&text, "fusion_frames_total"), frames.len() as f64);
    assert_eq!(metric(&text, "fusion_frames_in_flight"), 0.0);
    assert_eq!(metric(&text, "fusion_sessions_ended_total{outcome=\"ok\"}"), 1.0);
    assert!(metric(&text, "fusion_inference_seconds_count") >= (keyframes.len() - 1) as f64);

    // The recording holds the inputs and the estimates.
    let path = chain.data_dir.join("sim-1.mcap");
    let reader = SessionReader::open(&path).unwrap();
    assert_eq!(reader.header().camera, start.camera.clone().unwrap());
    assert_eq!(reader.header().metadata.get("model_version"), Some(fusion_version));
    let (mut n_frames, mut n_hall, mut recorded) = (0, 0, Vec::new());
    for event in reader {
        match event.unwrap() {
            SessionEvent::Frame(_) => n_frames += 1,
            SessionEvent::Hall(_) => n_hall += 1,
            SessionEvent::Estimate(e) => recorded.push(*e),
            _ => {}
        }
    }
    assert_eq!(n_frames, frames.len());
    assert!(n_hall >= 190, "{n_hall} samples recorded");
    assert_eq!(recorded, estimates);
    chain.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn protocol_violations_end_the_stream_with_their_status() {
    let mut chain = start_chain(|_| {}).await;
    let s = Synthetic::default();
    let good = s.start("p1");
    let with = |f: &dyn Fn(&mut v1::SessionStart)| {
        let mut st = good.clone();
        f(&mut st);
        vec![start_input(st)]
    };
    let cases: Vec<(Vec<v1::SessionInput>, Code, &str)> = vec![
        (vec![frame_input(s.frame(0))], Code::FailedPrecondition, "frame 0 came before `start`"),
        (vec![sample_input(s.sample(0))], Code::FailedPrecondition, "hall sample 0 came before `start`"),
        (vec![end_input()], Code::FailedPrecondition, "`end` came before `start`"),
        (vec![], Code::FailedPrecondition, "ended before its start"),
        (vec![v1::SessionInput { input: None }], Code::InvalidArgument, "first message is empty"),
        (
            with(&|st| st.model_version = "fusion-19990101-deadbeef".into()),
            Code::InvalidArgument,
            "unknown model version",
        ),
        (with(&|st| st.session_id = "a/b".into()), Code::InvalidArgument, "session_id \"a/b\" contains '/'"),
        (with(&|st| st.session_id.clear()), Code::InvalidArgument, "session_id must have 1-128 characters"),
        (with(&|st| st.camera = None), Code::InvalidArgument, "no camera description"),
        (
            with(&|st| st.camera.as_mut().unwrap().fx_px = 0.0),
            Code::InvalidArgument,
            "fx_px and fy_px must be positive",
        ),
        (
            with(&|st| st.camera.as_mut().unwrap().camera_from_magnet = None),
            Code::InvalidArgument,
            "camera_from_magnet is missing",
        ),
        (with(&|st| st.sensor_layout = None), Code::InvalidArgument, "needs an initial_pose"),
        (with(&|st| st.magnet = None), Code::InvalidArgument, "no magnet description"),
        (
            with(&|st| st.sensor_layout.as_mut().unwrap().sensors[2].position_m = None),
            Code::InvalidArgument,
            "the magnetic localizer at http://127.0.0.1",
        ),
        (
            with(&|st| {
                let layout = st.sensor_layout.as_mut().unwrap();
                layout.sensors = vec![layout.sensors[0].clone(); 100_000];
            }),
            Code::InvalidArgument,
            "layout.sensors lists 100000 sensors; the limit is 1024",
        ),
        (
            with(&|st| st.model_version = "m".repeat(100_000)),
            Code::InvalidArgument,
            "model_version is 100000 bytes long; the limit is 128",
        ),
    ];
    for (messages, code, wanted) in cases {
        let status = localize_error(&mut chain.client, messages).await;
        assert_eq!(status.code(), code, "{status:?}");
        assert!(status.message().contains(wanted), "{:?} lacks {wanted:?}", status.message());
        println!("{:?}: {}", status.code(), status.message());
    }
    // A second start, or an empty message, mid-session.
    for (extra, code, wanted) in [
        (start_input(good.clone()), Code::FailedPrecondition, "message 4 is a second `start`"),
        (v1::SessionInput { input: None }, Code::InvalidArgument, "message 4 is empty"),
    ] {
        let messages = vec![start_input(good.clone()), sample_input(s.sample(0)), frame_input(s.frame(0)), extra];
        let status = localize_error(&mut chain.client, messages).await;
        assert_eq!(status.code(), code, "{status:?}");
        assert!(status.message().contains(wanted), "{:?} lacks {wanted:?}", status.message());
    }
    let text = metrics_text(&chain.fusion).await;
    assert_eq!(metric(&text, "fusion_sessions_active"), 0.0);
    chain.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_inputs_are_answered_in_band_and_the_session_goes_on() {
    let mut chain = start_chain(|_| {}).await;
    let s = Synthetic::default();
    let mut messages = vec![start_input(s.start("inband"))];
    let good = s.inputs(12);
    messages.extend(good);
    // Bad inputs after frame 11 (t = 366.7 ms); the samples so far are 0..=36.
    let mut nan = s.sample(37);
    nan.values_t[5] = f64::NAN;
    messages.push(sample_input(nan));
    let mut back = s.sample(38);
    back.timestamp_ns = 1_000;
    messages.push(sample_input(back));
    let mut garbage = s.frame(12);
    garbage.encoding = v1::FrameEncoding::Jpeg as i32;
    garbage.data = vec![0xFF, 0xD8, 0xFF, 1, 2, 3];
    messages.push(frame_input(garbage));
    let mut short = s.frame(13);
    short.data.truncate(100);
    messages.push(frame_input(short));
    let mut small = s.frame(14);
    small.width = 80;
    small.height = 60;
    small.data = texture(80, 60, 0.0);
    messages.push(frame_input(small));
    let mut early = s.frame(15);
    early.timestamp_ns = s.frame_time_ns(3);
    messages.push(frame_input(early));
    // Inputs rejected for their content with corrupt sequence numbers: nothing after them is
    // out of order.
    let mut corrupt = s.frame(13);
    corrupt.sequence = 1_000_000;
    corrupt.data.truncate(100);
    messages.push(frame_input(corrupt));
    let mut corrupt = s.sample(38);
    corrupt.sequence = 1_000_000;
    corrupt.values_t.truncate(10);
    messages.push(sample_input(corrupt));
    // Then good input again: later frames still get estimates.
    let rest: Vec<v1::SessionInput> = s
        .inputs(40)
        .into_iter()
        .filter(|m| match &m.input {
            Some(v1::session_input::Input::Frame(f)) => f.sequence >= 16,
            Some(v1::session_input::Input::HallSample(h)) => h.sequence >= 39,
            _ => false,
        })
        .collect();
    messages.extend(rest);
    messages.push(end_input());
    let mut stream = chain.client.localize(tokio_stream::iter(messages)).await.unwrap().into_inner();
    let estimates = collect(&mut stream).await.unwrap();
    let errors: Vec<&v1::InBandError> = estimates.iter().filter_map(|e| e.error.as_ref()).collect();
    for e in &errors {
        println!("{}", e.message);
    }
    let wanted: [(u64, v1::ErrorCode, &str); 8] = [
        (37, v1::ErrorCode::InvalidArgument, "sample 37: value 5"),
        (38, v1::ErrorCode::FailedPrecondition, "sample 38: timestamp 1000 ns goes backwards"),
        (12, v1::ErrorCode::InvalidArgument, "frame 12:"),
        (13, v1::ErrorCode::InvalidArgument, "frame 13:"),
        (14, v1::ErrorCode::InvalidArgument, "frame 14: 80x60 does not match the session's camera (160x120)"),
        (15, v1::ErrorCode::FailedPrecondition, "frame 15: timestamp"),
        (1_000_000, v1::ErrorCode::InvalidArgument, "frame 1000000:"),
        (1_000_000, v1::ErrorCode::InvalidArgument, "sample 1000000:"),
    ];
    assert_eq!(errors.len(), wanted.len(), "{errors:?}");
    for (seq, code, text) in wanted {
        let e = errors.iter().find(|e| e.sequence == seq && e.message.contains(text));
        let e = e.unwrap_or_else(|| panic!("no in-band error {text:?} in {errors:?}"));
        assert_eq!(e.code, code as i32, "{e:?}");
    }
    // Estimates with poses before and after the bad inputs, each for a keyframe.
    let posed: Vec<&v1::PoseEstimate> = estimates.iter().filter(|e| e.error.is_none()).collect();
    assert!(posed.iter().all(|e| e.pose.is_some() && e.keyframe));
    assert!(posed.iter().any(|e| e.sequence < 12));
    let after: Vec<u64> = posed.iter().filter(|e| e.sequence >= 16).map(|e| e.sequence).collect();
    assert!(after.len() >= 3, "estimates after the bad inputs: {after:?}");
    assert!(posed.iter().skip(1).all(|e| e.source == SOURCE_FUSED), "{posed:?}");
    let text = metrics_text(&chain.fusion).await;
    assert_eq!(metric(&text, "fusion_in_band_errors_total{reason=\"sample\"}"), 3.0);
    assert_eq!(metric(&text, "fusion_in_band_errors_total{reason=\"frame\"}"), 4.0);
    assert_eq!(metric(&text, "fusion_in_band_errors_total{reason=\"frame_size\"}"), 1.0);
    chain.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn model_versions_vision_only_sessions_and_the_dvo_model() {
    let mut chain = start_chain(|_| {}).await;
    let (_, fusion_version, dvo_version) = registry();
    let s = Synthetic::default();

    // The DVO model, by version: vision only after the first keyframe.
    let mut start = s.start("dvo");
    start.model_version = dvo_version.clone();
    let mut messages = vec![start_input(start)];
    messages.extend(s.inputs(20));
    let mut stream = chain.client.localize(tokio_stream::iter(messages)).await.unwrap().into_inner();
    let estimates = collect(&mut stream).await.unwrap();
    assert!(estimates.len() >= 3);
    assert!(estimates.iter().all(|e| &e.model_version == dvo_version && e.error.is_none()));
    assert_eq!(estimates[0].source, SOURCE_INITIAL);
    assert!(estimates[1..].iter().all(|e| e.source == SOURCE_VISION && e.magnetic.is_none()), "{estimates:?}");

    // No sensor layout: starts at the given initial pose, vision only; samples are refused in-band.
    let mut start = s.start("vision");
    start.sensor_layout = None;
    let initial = s.camera_pose(0.0);
    start.initial_pose = Some(capsule_record::pose_to_proto(0, &initial));
    let mut messages = vec![start_input(start)];
    messages.extend(s.inputs(20));
    let samples = messages.iter().filter(|m| matches!(m.input, Some(v1::session_input::Input::HallSample(_)))).count();
    let mut stream = chain.client.localize(tokio_stream::iter(messages)).await.unwrap().into_inner();
    let estimates = collect(&mut stream).await.unwrap();
    let (errors, posed): (Vec<_>, Vec<_>) = estimates.iter().partition(|e| e.error.is_some());
    assert!(errors.iter().all(|e| e.error.as_ref().unwrap().message.contains("has no sensor layout")));
    assert_eq!(errors.len(), samples, "one in-band error per sample");
    assert_eq!(posed[0].source, SOURCE_INITIAL);
    let p = posed[0].pose.as_ref().unwrap().position_m.unwrap();
    assert!((p.x - initial.translation.x).abs() < 1e-6 && (p.z - initial.translation.z).abs() < 1e-6);
    assert!(posed[1..].iter().all(|e| e.source == SOURCE_VISION && &e.model_version == fusion_version));
    chain.stop().await;
}

/// A session streamed through a channel, for tests that interleave sends and receives.
struct Live {
    tx: mpsc::Sender<v1::SessionInput>,
    stream: tonic::Streaming<v1::PoseEstimate>,
}

async fn open_live(chain: &mut Chain, start: v1::SessionStart, capacity: usize) -> Result<Live, tonic::Status> {
    let (tx, rx) = mpsc::channel(capacity);
    tx.send(start_input(start)).await.unwrap();
    let stream = chain.client.localize(ReceiverStream::new(rx)).await?.into_inner();
    Ok(Live { tx, stream })
}

impl Live {
    /// Sends frames `from..to` with their samples and waits for the first estimate with a pose.
    async fn send_until_estimate(&mut self, s: &Synthetic, from: u64, to: u64) -> v1::PoseEstimate {
        for m in s.inputs(to).into_iter().skip_while(|m| match &m.input {
            Some(v1::session_input::Input::Frame(f)) => f.sequence < from,
            Some(v1::session_input::Input::HallSample(h)) => {
                h.timestamp_ns < s.frame_time_ns(from.saturating_sub(1)) + 1
            }
            _ => true,
        }) {
            self.tx.send(m).await.unwrap();
        }
        loop {
            let e = self.stream.message().await.unwrap().unwrap();
            if e.error.is_none() && e.sequence >= from {
                return e;
            }
        }
    }
}

async fn open_as(chain: &mut Chain, token: &str, start: v1::SessionStart) -> Result<Live, tonic::Status> {
    let (tx, rx) = mpsc::channel(8);
    tx.send(start_input(start)).await.unwrap();
    let mut request = tonic::Request::new(ReceiverStream::new(rx));
    request.metadata_mut().insert("authorization", format!("Bearer {token}").parse().unwrap());
    let stream = chain.client.localize(request).await?.into_inner();
    Ok(Live { tx, stream })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_identity_cannot_take_every_session() {
    use capsule_service::auth::token_hash_line;
    let tokens = scratch("identity-quota").join("tokens");
    let lines = format!("ward-1 stream {}\nward-2 stream {}\n", token_hash_line("one"), token_hash_line("two"));
    std::fs::write(&tokens, lines).unwrap();
    let mut chain = start_chain(|c| {
        c.fusion.max_sessions = 3;
        c.fusion.max_sessions_per_identity = 2;
        c.fusion.server.auth_tokens = Some(tokens.clone());
    })
    .await;
    let s = Synthetic::default();
    let mut a = open_as(&mut chain, "one", s.start("a")).await.unwrap();
    let mut b = open_as(&mut chain, "one", s.start("b")).await.unwrap();
    assert_eq!(a.send_until_estimate(&s, 0, 10).await.source, SOURCE_INITIAL);
    assert_eq!(b.send_until_estimate(&s, 0, 10).await.source, SOURCE_INITIAL);
    // A third session of ward-1 is refused although a slot is free; ward-2 gets it.
    let status = match open_as(&mut chain, "one", s.start("c")).await {
        Err(status) => status,
        Ok(mut third) => collect(&mut third.stream).await.unwrap_err().0,
    };
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    assert!(status.message().contains("identity \"ward-1\" already has 2 Localize sessions open"), "{status:?}");
    let mut other = open_as(&mut chain, "two", s.start("d")).await.unwrap();
    assert_eq!(other.send_until_estimate(&s, 0, 10).await.source, SOURCE_INITIAL);
    // When one of ward-1's sessions ends, ward-1 may open another.
    b.tx.send(end_input()).await.unwrap();
    collect(&mut b.stream).await.unwrap();
    let mut again = open_as(&mut chain, "one", s.start("e")).await.unwrap();
    assert_eq!(again.send_until_estimate(&s, 0, 10).await.source, SOURCE_INITIAL);
    let e = a.send_until_estimate(&s, 10, 30).await;
    assert_eq!(e.source, SOURCE_FUSED, "the others go on");
    drop((a, other, again));
    chain.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_beyond_the_cap_are_refused_and_the_others_go_on() {
    let mut chain = start_chain(|c| c.fusion.max_sessions = 2).await;
    let s = Synthetic::default();
    let mut a = open_live(&mut chain, s.start("a"), 8).await.unwrap();
    let mut b = open_live(&mut chain, s.start("b"), 8).await.unwrap();
    assert_eq!(a.send_until_estimate(&s, 0, 10).await.source, SOURCE_INITIAL);
    assert_eq!(b.send_until_estimate(&s, 0, 10).await.source, SOURCE_INITIAL);
    let info = chain.client.get_info(v1::GetInfoRequest {}).await.unwrap().into_inner();
    assert_eq!((info.active_sessions, info.max_sessions), (2, 2));
    let status = localize_error(&mut chain.client, vec![start_input(s.start("c"))]).await;
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    assert!(status.message().contains("limit 2"), "{status:?}");
    // Session b fails with a protocol violation; a goes on undisturbed.
    b.tx.send(start_input(s.start("b"))).await.unwrap();
    let (status, _) = collect(&mut b.stream).await.unwrap_err();
    assert_eq!(status.code(), Code::FailedPrecondition);
    let e = a.send_until_estimate(&s, 10, 30).await;
    assert_eq!(e.source, SOURCE_FUSED);
    assert!(e.sequence >= 10);
    a.tx.send(end_input()).await.unwrap();
    let rest = collect(&mut a.stream).await.unwrap();
    assert!(rest.iter().all(|e| e.error.is_none() && e.source == SOURCE_FUSED));
    // Both slots are free again (released before the streams' ends reach the clients).
    let info = chain.client.get_info(v1::GetInfoRequest {}).await.unwrap().into_inner();
    assert_eq!(info.active_sessions, 0);
    let mut c = open_live(&mut chain, s.start("c"), 8).await.unwrap();
    assert_eq!(c.send_until_estimate(&s, 0, 10).await.source, SOURCE_INITIAL);
    let text = metrics_text(&chain.fusion).await;
    assert_eq!(metric(&text, "fusion_sessions_refused_total"), 1.0);
    drop(c);
    chain.stop().await;
}

/// Receives until the stream fails; the time it took and the status.
async fn until_error(stream: &mut tonic::Streaming<v1::PoseEstimate>) -> tonic::Status {
    loop {
        match stream.message().await {
            Ok(Some(_)) => continue,
            Ok(None) => panic!("the stream ended without an error"),
            Err(status) => return status,
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_idle_session_ends_with_deadline_exceeded_and_frees_its_streams() {
    let mut chain = start_chain(|c| {
        c.fusion.max_sessions = 1;
        c.fusion.idle_timeout_ms = 300;
    })
    .await;
    let s = Synthetic::default();
    let mut a = open_live(&mut chain, s.start("idle"), 8).await.unwrap();
    assert_eq!(a.send_until_estimate(&s, 0, 10).await.source, SOURCE_INITIAL);
    // Then nothing, the client's side still open: the service ends the session.
    let ended = tokio::time::timeout(Duration::from_secs(10), until_error(&mut a.stream)).await;
    let status = ended.expect("the idle session was not ended");
    assert_eq!(status.code(), Code::DeadlineExceeded, "{status:?}");
    assert!(status.message().contains("no message from the client for 300 ms"), "{}", status.message());
    let info = chain.client.get_info(v1::GetInfoRequest {}).await.unwrap().into_inner();
    assert_eq!(info.active_sessions, 0);
    // Its downstream streams close (the downstream services see their input end).
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let pre = metric(&metrics_text(chain.preprocess.as_ref().unwrap()).await, "preprocess_process_streams_active");
        let mag = metric(&metrics_text(chain.magloc.as_ref().unwrap()).await, "magloc_track_streams_active");
        if pre == 0.0 && mag == 0.0 {
            break;
        }
        assert!(Instant::now() < deadline, "downstream streams still open: {pre} Process, {mag} Track");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // The slot is free for the next session.
    let mut b = open_live(&mut chain, s.start("next"), 8).await.unwrap();
    assert_eq!(b.send_until_estimate(&s, 0, 10).await.source, SOURCE_INITIAL);
    let text = metrics_text(&chain.fusion).await;
    assert_eq!(metric(&text, "fusion_sessions_ended_total{outcome=\"deadline_exceeded\"}"), 1.0);
    drop((a, b));
    chain.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_downstream_service_going_away_gives_unavailable_within_a_second() {
    for victim in ["magnetic localizer", "preprocessing service"] {
        let mut chain = start_chain(|c| c.fusion.downstream_health_ms = 100).await;
        let s = Synthetic::default();
        let mut live = open_live(&mut chain, s.start("victim"), 8).await.unwrap();
        live.send_until_estimate(&s, 0, 10).await;
        // Keep the session busy while the service stops: frames and samples keep coming.
        let feeder = {
            let tx = live.tx.clone();
            let inputs = s.inputs(300);
            tokio::spawn(async move {
                for m in inputs.into_iter().skip(40) {
                    if tx.send(m).await.is_err() {
                        break;
                    }
                }
            })
        };
        let stopped = Instant::now();
        let handle = if victim == "magnetic localizer" { chain.magloc.take() } else { chain.preprocess.take() };
        let handle = handle.unwrap();
        handle.shutdown();
        let status = tokio::time::timeout(Duration::from_secs(1), until_error(&mut live.stream))
            .await
            .unwrap_or_else(|_| panic!("no status within a second of stopping the {victim}"));
        let took = stopped.elapsed();
        println!("{victim} stopped: {:?} after {took:?}: {}", status.code(), status.message());
        assert_eq!(status.code(), Code::Unavailable, "{status:?}");
        assert!(status.message().contains(victim), "{status:?}");
        feeder.abort();
        handle.wait().await.unwrap();
        // A new session now fails promptly too, naming the service.
        let status = tokio::time::timeout(
            Duration::from_secs(5),
            localize_error(&mut chain.client, vec![start_input(s.start("after"))]),
        )
        .await
        .unwrap();
        assert_eq!(status.code(), Code::Unavailable, "{status:?}");
        assert!(status.message().contains(victim), "{status:?}");
        // And the fusion service's own health follows: NOT_SERVING, so that a balancer stops
        // sending it sessions.
        let channel = tonic::transport::Channel::from_shared(url(&chain.fusion)).unwrap().connect().await.unwrap();
        let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
        let mut watch = health
            .watch(tonic_health::pb::HealthCheckRequest { service: "capsule.v1.Fusion".into() })
            .await
            .unwrap()
            .into_inner();
        let not_serving = tonic_health::pb::health_check_response::ServingStatus::NotServing as i32;
        tokio::time::timeout(Duration::from_secs(5), async {
            while let Some(update) = watch.message().await.unwrap() {
                if update.status == not_serving {
                    return;
                }
            }
            panic!("the health watch ended");
        })
        .await
        .unwrap_or_else(|_| panic!("fusion still SERVING 5 s after the {victim} stopped"));
        chain.stop().await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_sending_faster_than_the_chain_is_slowed_down() {
    const FRAME_QUEUE: usize = 2;
    let mut chain = start_chain(|c| {
        c.fusion.frame_queue = FRAME_QUEUE;
        c.fusion.response_queue = 2;
        c.preprocess.queue_depth = 1;
    })
    .await;
    let s = Synthetic::default();
    let mut start = s.start("fast");
    start.sensor_layout = None;
    start.initial_pose = Some(capsule_record::pose_to_proto(0, &s.camera_pose(0.0)));
    let mut live = open_live(&mut chain, start, 1).await.unwrap();
    // Send as fast as the client can, without reading estimates: each send completes only when
    // the chain has room, so the client goes at the chain's pace and what is in flight stays
    // bounded. Counted every 20 frames from the service's metrics.
    const N: u64 = 600;
    let (mut peak_in_flight, mut peak_unread): (f64, f64) = (0.0, 0.0);
    for k in 0..N {
        live.tx.send(frame_input(s.frame(k))).await.unwrap();
        if k % 20 == 19 {
            let text = metrics_text(&chain.fusion).await;
            let received = metric(&text, "fusion_frames_total");
            peak_in_flight = peak_in_flight.max(metric(&text, "fusion_frames_in_flight"));
            // Sent by the client, not read by the service yet: in the client's queue and the
            // HTTP/2 windows.
            peak_unread = peak_unread.max((k + 1) as f64 - received);
        }
    }
    println!("{N} frames sent; peak in flight in the chain {peak_in_flight}, peak sent but unread {peak_unread}");
    // Frames forwarded and not answered are bounded by the reader's records of frames
    // (frame_queue + 4 in its channel, as many in the joiner's queue, one being answered).
    let bound = (2 * (FRAME_QUEUE + 4) + 1) as f64;
    assert!(peak_in_flight <= bound, "{peak_in_flight} frames in flight, bound {bound}");
    // HTTP/2 flow control holds the rest: about a window's worth of 19 kB frames, far below N.
    assert!(peak_unread <= 150.0, "{peak_unread} frames sent but unread");
    // Every frame was processed; the keyframes got their estimates, in order.
    drop(live.tx);
    let estimates = collect(&mut live.stream).await.unwrap();
    assert!(estimates.len() >= 10 && estimates.iter().all(|e| e.error.is_none() && e.keyframe));
    assert!(estimates.windows(2).all(|w| w[0].sequence < w[1].sequence));
    let text = metrics_text(&chain.fusion).await;
    assert_eq!(metric(&text, "fusion_frames_total"), N as f64);
    assert_eq!(metric(&text, "fusion_frames_in_flight"), 0.0);
    chain.stop().await;
}

/// Frames and estimates in a (possibly unfinished) recording, and whether it ended cleanly.
fn read_recording(path: &std::path::Path) -> (usize, usize, bool) {
    let Ok(reader) = SessionReader::open(path) else { return (0, 0, false) };
    let (mut frames, mut estimates) = (0, 0);
    for event in reader {
        match event {
            Ok(SessionEvent::Frame(_)) => frames += 1,
            Ok(SessionEvent::Estimate(_)) => estimates += 1,
            Ok(_) => {}
            Err(_) => return (frames, estimates, false),
        }
    }
    (frames, estimates, true)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recording_is_readable_while_its_session_runs() {
    let mut chain = start_chain(|c| c.fusion.record_flush_ms = 100).await;
    let s = Synthetic::default();
    let mut start = s.start("live-rec");
    start.record = true;
    let mut live = open_live(&mut chain, start, 8).await.unwrap();
    live.send_until_estimate(&s, 0, 15).await;
    // The session is still open: its file has no summary yet, but what was written more than a
    // flush interval ago is readable (what an abrupt stop would leave). Re-read until it holds
    // the 15 frames sent and the first estimate.
    let path = chain.data_dir.join("live-rec.mcap");
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let (frames, estimates, finished) = read_recording(&path);
        if frames >= 15 && estimates >= 1 {
            assert!(!finished, "an open session's recording has no footer yet");
            break;
        }
        assert!(
            Instant::now() < deadline,
            "after 10 s the open recording holds {frames} frames, {estimates} estimates"
        );
        tokio::task::yield_now().await;
    }
    // A second session with the same id records to another file.
    let mut start = s.start("live-rec");
    start.record = true;
    let mut other = open_live(&mut chain, start, 8).await.unwrap();
    other.send_until_estimate(&s, 0, 5).await;
    drop(other);
    live.tx.send(end_input()).await.unwrap();
    collect(&mut live.stream).await.unwrap();
    let (frames, _, finished) = read_recording(&path);
    assert!(finished && frames == 15);
    assert!(chain.data_dir.join("live-rec-1.mcap").exists());
    chain.stop().await;
}

/// A bundle that records its preprocessing is served with all of it (the vessel resolution
/// and sigmas of the old default pair, which the preprocessing service's defaults refuse); a
/// bundle that records none gets only its input size, bins and keyframe threshold.
#[test]
fn a_bundle_is_served_with_the_preprocessing_it_records() {
    use capsule_preprocess_service::config::{PipelineDefaults, VesselResolution};
    let trained = PipelineDefaults {
        vessel_resolution: VesselResolution::Full,
        vessel_sigmas_px: vec![1.0, 2.0, 3.0, 4.0],
        keyframe_threshold_px: 8.0,
        output_width: 80,
        output_height: 60,
        ..Default::default()
    };
    let explicit = capsule_preprocess_service::convert::explicit_config(&trained);
    let record: capsule_model::PreprocessRecord = capsule_wire::vision::settings_from_proto(&explicit).unwrap();
    let dir = scratch("recorded-preprocess");
    let weights = capsule_model::Weights::random(
        capsule_model::NetConfig::default_for(capsule_model::Variant::Fusion),
        capsule_model::Normalization::default(),
        21,
    )
    .unwrap();
    let meta = capsule_model::BundleMeta {
        training: capsule_model::TrainingInfo { preprocess: Some(record), ..Default::default() },
        ..Default::default()
    };
    capsule_model::write_bundle(&dir, &weights, meta).unwrap();
    let loaded = capsule_fusion_service::Models::load(&dir, 1).unwrap();
    let model = loaded.network(loaded.default_version()).unwrap();
    let sent = capsule_fusion_service::service::preprocess_config_for(model);
    assert_eq!(sent, explicit);
    // The service's defaults refuse these sigmas; the stream's config is what applies.
    let service_defaults = PipelineDefaults::default();
    assert!(
        capsule_preprocess_service::convert::pipeline_config(
            &service_defaults,
            Some(&v1::PreprocessConfig { vessel_sigmas_px: vec![1.0, 2.0, 3.0, 4.0], ..Default::default() })
        )
        .is_err()
    );
    assert_eq!(
        capsule_preprocess_service::convert::pipeline_config(&service_defaults, Some(&sent)).unwrap(),
        capsule_preprocess_service::convert::pipeline_config(&trained, None).unwrap()
    );

    let old = models();
    let sent = capsule_fusion_service::service::preprocess_config_for(old.network(old.default_version()).unwrap());
    assert_eq!((sent.output_width, sent.output_height, sent.bins), (Some(80), Some(60), Some(1024)));
    assert_eq!(sent.vessel_resolution, 0, "unrecorded: the service's default");
    assert!(sent.vessel_sigmas_px.is_empty() && sent.farneback.is_none());
}

/// Mean translation error (m) of the estimates after the first against the simulated truth,
/// and of the raw latest fit each used (through the hand-eye calibration) on the same keyframes.
fn translation_errors(session: &Session, estimates: &[v1::PoseEstimate]) -> (f64, f64) {
    let hand_eye = session.rig().camera_from_magnet;
    let (mut filtered, mut raw, mut n) = (0.0, 0.0, 0usize);
    for e in estimates.iter().skip(1) {
        let truth = session.camera_pose_at(e.timestamp_ns).translation.vector;
        let pose = capsule_record::pose_from_proto(e.pose.as_ref().unwrap()).unwrap();
        let fit = e.magnetic.as_ref().expect("the latest valid fit");
        let fit_pose = capsule_wire::magnetics::camera_from_magnetic(fit, &hand_eye, None).unwrap();
        filtered += (pose.translation.vector - truth).norm();
        raw += (fit_pose.translation.vector - truth).norm();
        n += 1;
    }
    assert!(n >= 3, "{n} estimates after the first");
    (filtered / n as f64, raw / n as f64)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_magnetic_kalman_filter_is_served_and_beats_the_raw_fits() {
    let mut chain = start_chain(|_| {}).await;
    let (mut start, inputs, frames) = simulated_inputs(3.0);
    start.model_version = "magnetic-kalman".into();
    start.record = false;
    let keyframes = expected_keyframes(&frames);
    let mut messages = vec![start_input(start)];
    messages.extend(inputs);
    let mut stream = chain.client.localize(tokio_stream::iter(messages)).await.unwrap().into_inner();
    let estimates = collect(&mut stream).await.unwrap();
    // The filter's sessions get the newest network's preprocessing: the same keyframes.
    assert_eq!(estimates.iter().map(|e| e.sequence).collect::<Vec<_>>(), keyframes, "one estimate per keyframe");
    for (i, e) in estimates.iter().enumerate() {
        assert!(e.error.is_none(), "{e:?}");
        assert!(e.keyframe);
        assert_eq!(e.model_version, "magnetic-kalman");
        let expected = if i == 0 { SOURCE_INITIAL } else { v1::PoseSource::MagneticOnly as i32 };
        assert_eq!(e.source, expected, "{e:?}");
        let l = e.latency.unwrap();
        assert!(l.decode_ns > 0 && l.total_ns > 0, "{l:?}");
        assert_eq!(l.inference_ns, 0, "no model step");
        if i > 0 {
            let m = e.magnetic.as_ref().unwrap();
            assert!(m.timestamp_ns <= e.timestamp_ns, "a fit after the keyframe was used");
        }
    }
    let (filtered, raw) = translation_errors(&simulated_session(3.0), &estimates);
    assert!(filtered < raw, "magnetic-kalman {:.3} mm vs raw fits {:.3} mm", filtered * 1e3, raw * 1e3);
    chain.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_ekf_over_a_bundle_is_served_under_its_own_name() {
    let mut chain = start_chain(|_| {}).await;
    let (_, fusion_version, _) = registry();
    let version = format!("{fusion_version}+ekf");
    let (mut start, inputs, frames) = simulated_inputs(3.0);
    start.model_version = version.clone();
    start.record = false;
    let keyframes = expected_keyframes(&frames);
    let mut messages = vec![start_input(start)];
    messages.extend(inputs);
    let mut stream = chain.client.localize(tokio_stream::iter(messages)).await.unwrap().into_inner();
    let estimates = collect(&mut stream).await.unwrap();
    // The bundle's own preprocessing and steps: its keyframes, a model step on each.
    assert_eq!(estimates.iter().map(|e| e.sequence).collect::<Vec<_>>(), keyframes, "one estimate per keyframe");
    for (i, e) in estimates.iter().enumerate() {
        assert!(e.error.is_none(), "{e:?}");
        assert_eq!(e.model_version, version);
        let expected = if i == 0 { SOURCE_INITIAL } else { v1::PoseSource::Fused as i32 };
        assert_eq!(e.source, expected, "{e:?}");
        if i > 0 {
            assert!(e.latency.unwrap().inference_ns > 0, "the network stepped");
            let m = e.magnetic.as_ref().unwrap();
            assert!(m.timestamp_ns <= e.timestamp_ns, "a fit after the keyframe was used");
        }
    }
    // The network here has random weights: its increments are noise, which the EKF's gates
    // and the fits keep in bounds (the trained bundle's accuracy is tests/chain's).
    let (filtered, raw) = translation_errors(&simulated_session(3.0), &estimates);
    assert!(filtered < 3.0 * raw + 1e-3, "ekf {:.3} mm vs raw fits {:.3} mm", filtered * 1e3, raw * 1e3);
    // Without a magnetic stream there is nothing to weigh: refused at the start.
    let (mut start, _, _) = simulated_inputs(0.2);
    start.model_version = version.clone();
    start.sensor_layout = None;
    start.initial_pose = Some(capsule_record::pose_to_proto(0, &simulated_session(0.2).camera_pose_at(0)));
    let status = localize_error(&mut chain.client, vec![start_input(start), end_input()]).await;
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(status.message().contains("weighs magnetic fits"), "{status:?}");
    chain.stop().await;

    // --default-model newest+ekf: the EKF over the newest network bundle; a session without
    // magnetics then gets that bundle alone.
    let (dir, _, _) = registry();
    let models = capsule_fusion_service::Models::load(dir, 1).unwrap().with_default("newest+ekf").unwrap();
    assert_eq!(models.default_version(), version);
    assert_eq!(models.default_for(true).unwrap().version(), version);
    assert_eq!(models.default_for(false).unwrap().version(), fusion_version.as_str());
    let empty = capsule_fusion_service::Models::from_models(Vec::new()).unwrap().with_default("newest+ekf").unwrap();
    assert_eq!(empty.default_version(), "magnetic-kalman");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_service_without_a_loadable_bundle_serves_the_built_in_filters() {
    let empty = scratch("no-models");
    let mut chain = start_chain_loading(|c| c.fusion.models_dir = empty.clone(), true).await;
    let info = chain.client.get_info(v1::GetInfoRequest {}).await.unwrap().into_inner();
    assert_eq!(info.model_versions, vec!["ekf-vo".to_string(), "magnetic-kalman".to_string()]);
    // The test chain asks for `newest`: with no bundle, the Kalman filter.
    assert_eq!(info.default_model_version, "magnetic-kalman");
    let (mut start, inputs, _) = simulated_inputs(1.0);
    start.record = false;
    let mut messages = vec![start_input(start)];
    messages.extend(inputs);
    let mut stream = chain.client.localize(tokio_stream::iter(messages)).await.unwrap().into_inner();
    let estimates = collect(&mut stream).await.unwrap();
    assert!(estimates.len() >= 2, "{estimates:?}");
    assert!(estimates.iter().all(|e| e.error.is_none() && e.model_version == "magnetic-kalman"), "{estimates:?}");
    // A network version this replica does not have is refused at the start.
    let (mut start, _, _) = simulated_inputs(0.2);
    start.model_version = "no-such-model".into();
    let status = localize_error(&mut chain.client, vec![start_input(start), end_input()]).await;
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    chain.stop().await;

    // --default-model: a named bundle or the filter; an unknown name is refused.
    let (dir, fusion_version, _) = registry();
    let models = capsule_fusion_service::Models::load(dir, 1).unwrap();
    assert_eq!(models.default_version(), fusion_version);
    assert_eq!(models.clone().with_default("newest").unwrap().default_version(), fusion_version.as_str());
    assert_eq!(models.clone().with_default(fusion_version).unwrap().default_version(), fusion_version.as_str());
    assert!(models.clone().with_default("nope").unwrap_err().contains("not served"));
    assert_eq!(models.clone().with_default("magnetic-kalman").unwrap().default_version(), "magnetic-kalman");
    // The shipped default: the classical VO + magnetic EKF, whatever bundles are loaded.
    let default = capsule_fusion_service::Config::default().default_model;
    assert_eq!(default, "ekf-vo");
    let models = models.with_default(&default).unwrap();
    assert_eq!(models.default_version(), "ekf-vo");
    // A session naming no model gets it when it streams Hall samples, and the newest network
    // (vision then carries it) when it has no magnetic stream to filter.
    assert_eq!(models.default_for(true).unwrap().version(), "ekf-vo");
    assert_eq!(models.default_for(false).unwrap().version(), fusion_version.as_str());
}
