//! The service end to end on loopback: started in-process on port 0, health-checked before use
//! (never a sleep), frames streamed over gRPC.
#![allow(clippy::unwrap_used)]

use std::time::Duration;

use capsule_preprocess_service::Config;
use capsule_proto::v1;
use capsule_proto::v1::preprocess_client::PreprocessClient;
use capsule_service::ServerHandle;
use image::ImageEncoder as _;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;
use tonic::{Code, Status};
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

struct Server {
    handle: ServerHandle,
    client: PreprocessClient<Channel>,
}

async fn start(config: Config) -> Server {
    let handle = capsule_preprocess_service::serve(config, std::future::pending()).await.unwrap();
    let channel = Channel::from_shared(format!("http://{}", handle.local_addr())).unwrap().connect().await.unwrap();
    // The listener is bound before `serve` returns, so the first check is answered: no sleeping.
    let mut health = HealthClient::new(channel.clone());
    let service = "capsule.v1.Preprocess".to_string();
    let status = health.check(HealthCheckRequest { service }).await.unwrap().into_inner().status;
    assert_eq!(status, ServingStatus::Serving as i32);
    Server { handle, client: PreprocessClient::new(channel) }
}

/// Smooth, non-periodic value noise, sampled at (x - dx, y): a textured scene moved by `dx`.
fn texture(w: u32, h: u32, dx: i64) -> Vec<u8> {
    fn lattice(ix: i64, iy: i64, salt: u64) -> f32 {
        let mut z =
            (ix as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (iy as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F) ^ salt;
        z = (z ^ (z >> 31)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z ^= z >> 29;
        (z >> 40) as f32 / (1u64 << 24) as f32
    }
    fn noise(x: f32, y: f32, cell: f32, salt: u64) -> f32 {
        let (fx, fy) = (x / cell, y / cell);
        let (ix, iy) = (fx.floor() as i64, fy.floor() as i64);
        let (tx, ty) = (fx - fx.floor(), fy - fy.floor());
        let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
        let a = lattice(ix, iy, salt) * (1.0 - sx) + lattice(ix + 1, iy, salt) * sx;
        let b = lattice(ix, iy + 1, salt) * (1.0 - sx) + lattice(ix + 1, iy + 1, salt) * sx;
        a * (1.0 - sy) + b * sy
    }
    let mut out = Vec::with_capacity((w * h) as usize);
    for y in 0..h {
        for x in 0..w {
            let (sx, sy) = ((i64::from(x) - dx) as f32, y as f32);
            let v = 40.0 + 120.0 * noise(sx, sy, 7.0, 1) + 80.0 * noise(sx, sy, 19.0, 2);
            out.push(v.clamp(0.0, 255.0) as u8);
        }
    }
    out
}

fn frame(seq: u64, encoding: v1::FrameEncoding, w: u32, h: u32, data: Vec<u8>) -> v1::PreprocessInput {
    let f = v1::Frame {
        sequence: seq,
        timestamp_ns: seq * 33_000_000,
        encoding: encoding as i32,
        width: w,
        height: h,
        data,
    };
    v1::PreprocessInput { input: Some(v1::preprocess_input::Input::Frame(f)) }
}

fn gray(seq: u64, w: u32, h: u32, dx: i64) -> v1::PreprocessInput {
    frame(seq, v1::FrameEncoding::RawGray8, w, h, texture(w, h, dx))
}

fn config(c: v1::PreprocessConfig) -> v1::PreprocessInput {
    v1::PreprocessInput { input: Some(v1::preprocess_input::Input::Config(c)) }
}

fn png(w: u32, h: u32, data: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out).write_image(data, w, h, image::ExtendedColorType::L8).unwrap();
    out
}

fn jpeg(w: u32, h: u32, data: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90)
        .write_image(data, w, h, image::ExtendedColorType::L8)
        .unwrap();
    out
}

/// Streams `inputs` and collects every answer, and the status that ended the stream, if any.
async fn run(
    client: &mut PreprocessClient<Channel>,
    inputs: Vec<v1::PreprocessInput>,
) -> (Vec<v1::FrameFeatures>, Option<Status>) {
    let mut answers = Vec::new();
    let mut stream = match client.process(tokio_stream::iter(inputs)).await {
        Ok(r) => r.into_inner(),
        Err(status) => return (answers, Some(status)),
    };
    loop {
        match stream.message().await {
            Ok(Some(a)) => answers.push(a),
            Ok(None) => return (answers, None),
            Err(status) => return (answers, Some(status)),
        }
    }
}

/// The mean displacement (x, y) of a quantized flow, by the mapping `common.proto` documents.
fn mean_displacement(q: &v1::QuantizedFlow) -> (f64, f64) {
    let centre = |v: u32| (f64::from(v) + 0.5) / f64::from(q.bins) * 2.0 * q.range_px - q.range_px;
    let n = (q.values.len() / 2) as f64;
    let sx: f64 = q.values.iter().step_by(2).map(|&v| centre(v)).sum();
    let sy: f64 = q.values.iter().skip(1).step_by(2).map(|&v| centre(v)).sum();
    (sx / n, sy / n)
}

const W: u32 = 320;
const H: u32 = 240;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn keyframes_follow_the_threshold() {
    let mut server = start(Config::for_tests()).await;
    let settings = v1::PreprocessConfig {
        keyframe_threshold_px: Some(8.0),
        output_width: Some(80),
        output_height: Some(60),
        ..Default::default()
    };
    // Scene shifts (px, against the first frame): 3 < tau; 12 >= tau; 14 is 2 from the new
    // reference; 24 is 12 from it. (Larger steps at this size are underestimated by the
    // full-resolution flow: its pyramid stops at 3 levels above 320x240.)
    let shifts = [0, 3, 12, 14, 24];
    let mut inputs = vec![config(settings)];
    inputs.extend(shifts.iter().zip(0u64..).map(|(&dx, seq)| gray(seq, W, H, dx)));
    let (answers, status) = run(&mut server.client, inputs).await;
    assert!(status.is_none(), "{status:?}");
    assert_eq!(answers.len(), shifts.len());
    for (a, seq) in answers.iter().zip(0u64..) {
        assert_eq!(a.sequence, seq);
        assert!(a.error.is_none(), "{a:?}");
        let l = a.latency.unwrap();
        assert!(l.decode_ns > 0 && l.preprocess_ns > 0 && l.total_ns >= l.decode_ns + l.preprocess_ns, "{l:?}");
    }
    let kf: Vec<bool> = answers.iter().map(|a| a.is_keyframe).collect();
    assert_eq!(kf, [true, false, true, false, true]);
    let refs: Vec<u64> = answers.iter().map(|a| a.reference_sequence).collect();
    assert_eq!(refs, [0, 0, 0, 2, 2]);
    let idx: Vec<u64> = answers.iter().map(|a| a.keyframe_index).collect();
    assert_eq!(idx, [0, 0, 1, 0, 2]);
    assert!(answers[0].flow.is_none() && answers[1].flow.is_none() && answers[3].flow.is_none());
    let mags: Vec<f64> = answers.iter().map(|a| a.mean_flow_magnitude_px).collect();
    println!("mean flow magnitudes {mags:?}");
    assert!((1.5..5.0).contains(&mags[1]), "{mags:?}");
    assert!(mags[2] >= 8.0 && mags[4] >= 8.0, "{mags:?}");
    assert!((0.5..4.0).contains(&mags[3]), "{mags:?}");
    for (i, shift) in [(2, 12.0), (4, 12.0)] {
        let q = answers[i].flow.as_ref().unwrap();
        assert_eq!((q.width, q.height, q.bins), (80, 60, 1024));
        assert_eq!(q.values.len(), 2 * 80 * 60);
        assert_eq!(q.range_px, f64::from(W).hypot(f64::from(H)));
        assert!(q.values.iter().all(|&v| v < 1024));
        let (mx, my) = mean_displacement(q);
        assert!((mx - shift).abs() < 2.5 && my.abs() < 1.5, "keyframe {i}: mean ({mx}, {my}) for a shift of {shift}");
    }
    server.handle.shutdown_and_wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn default_threshold_is_20_px() {
    let mut server = start(Config::for_tests()).await;
    let (w, h) = (640, 480);
    let inputs = vec![gray(0, w, h, 0), gray(1, w, h, 10), gray(2, w, h, 28)];
    let (answers, status) = run(&mut server.client, inputs).await;
    assert!(status.is_none(), "{status:?}");
    let kf: Vec<bool> = answers.iter().map(|a| a.is_keyframe).collect();
    assert_eq!(kf, [true, false, true], "{:?}", answers.iter().map(|a| a.mean_flow_magnitude_px).collect::<Vec<_>>());
    let q = answers[2].flow.as_ref().unwrap();
    assert_eq!((q.width, q.height, q.bins, q.range_px), (160, 120, 1024, 800.0));
    server.handle.shutdown_and_wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn simulated_jpeg_frames_get_one_answer_each() {
    let mut server = start(Config::for_tests()).await;
    let session = capsule_sim::Session::new(capsule_sim::SessionSpec { seconds: 1.0, ..Default::default() }).unwrap();
    let mut inputs = Vec::new();
    for k in 0..6 {
        let f = session.frame(k).unwrap();
        let input = v1::Frame {
            sequence: 100 + k,
            timestamp_ns: f.timestamp_ns,
            encoding: v1::FrameEncoding::Jpeg as i32,
            width: 640,
            height: 480,
            data: f.jpeg,
        };
        inputs.push(v1::PreprocessInput { input: Some(v1::preprocess_input::Input::Frame(input)) });
    }
    let (answers, status) = run(&mut server.client, inputs).await;
    assert!(status.is_none(), "{status:?}");
    assert_eq!(answers.len(), 6);
    assert!(answers[0].is_keyframe && answers[0].keyframe_index == 0 && answers[0].reference_sequence == 100);
    for (a, seq) in answers.iter().zip(100u64..) {
        assert_eq!(a.sequence, seq);
        assert!(a.error.is_none(), "{a:?}");
        assert!(a.mean_flow_magnitude_px.is_finite());
        assert!(a.latency.unwrap().decode_ns > 0);
    }

    // Metrics count the frames and the per-stage latencies.
    let addr = server.handle.metrics_addr().unwrap();
    let mut tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    tcp.write_all(b"GET /metrics HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n").await.unwrap();
    let mut text = String::new();
    tcp.read_to_string(&mut text).await.unwrap();
    assert!(text.contains("preprocess_frames_total 6"), "{text}");
    assert!(text.contains("preprocess_keyframes_total"), "{text}");
    assert!(text.contains("preprocess_decode_seconds_count 6"), "{text}");
    assert!(text.contains("preprocess_enhance_seconds_count 6"), "{text}");
    assert!(text.contains("preprocess_frame_seconds_bucket{le=\"+Inf\"}"), "{text}");

    // Reflection lists the service, so grpcurl and other clients can discover it.
    use tonic_reflection::pb::v1::ServerReflectionRequest;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    let channel =
        Channel::from_shared(format!("http://{}", server.handle.local_addr())).unwrap().connect().await.unwrap();
    let request = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut replies = ServerReflectionClient::new(channel)
        .server_reflection_info(tokio_stream::iter([request]))
        .await
        .unwrap()
        .into_inner();
    let Some(MessageResponse::ListServicesResponse(list)) = replies.message().await.unwrap().unwrap().message_response
    else {
        panic!("no service list");
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(names.iter().any(|n| n == "capsule.v1.Preprocess"), "{names:?}");
    server.handle.shutdown_and_wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_frames_are_answered_in_band_and_the_stream_goes_on() {
    let mut server_config = Config::for_tests();
    server_config.pipeline.max_frame_pixels = u64::from(W * H);
    let mut server = start(server_config).await;
    let good = texture(W, H, 0);
    let mut not_jpeg = vec![0xFF, 0xD8, 0xFF];
    not_jpeg.extend((0..500u32).map(|i| (i * 37 % 251) as u8));
    // Frame 0 (the last accepted before frame 8: rejected frames do not move the order
    // reference) is at 2 ns, frame 8 at 1 ns.
    let mut first = frame(0, v1::FrameEncoding::Png, W, H, png(W, H, &good));
    if let Some(v1::preprocess_input::Input::Frame(f)) = &mut first.input {
        f.timestamp_ns = 2;
    }
    let mut backwards = gray(8, W, H, 0);
    if let Some(v1::preprocess_input::Input::Frame(f)) = &mut backwards.input {
        f.timestamp_ns = 1;
    }
    let settings = v1::PreprocessConfig { keyframe_threshold_px: Some(8.0), ..Default::default() };
    let inputs = vec![
        config(settings),
        first,
        frame(1, v1::FrameEncoding::Jpeg, W, H, not_jpeg),
        frame(2, v1::FrameEncoding::RawRgb8, W, H, good.clone()),
        frame(3, v1::FrameEncoding::Png, 300, 200, png(W, H, &good)),
        frame(4, v1::FrameEncoding::RawGray8, 0, H, Vec::new()),
        frame(5, v1::FrameEncoding::RawGray8, 400, 300, vec![7; 400 * 300]),
        frame(6, v1::FrameEncoding::Unspecified, W, H, good.clone()),
        frame(7, v1::FrameEncoding::Jpeg, W, H, png(W, H, &good)),
        backwards,
        gray(9, 160, 120, 0),
        frame(10, v1::FrameEncoding::Jpeg, W, H, jpeg(W, H, &texture(W, H, 3))),
        gray(11, W, H, 12),
    ];
    let n = inputs.len() - 1;
    let (answers, status) = run(&mut server.client, inputs).await;
    assert!(status.is_none(), "{status:?}");
    assert_eq!(answers.len(), n);
    let expected: [(u64, v1::ErrorCode, &str); 9] = [
        (1, v1::ErrorCode::InvalidArgument, "cannot read the JPEG header"),
        (2, v1::ErrorCode::InvalidArgument, "declared 320x240 raw RGB8 needs 230400 bytes, got 76800"),
        (3, v1::ErrorCode::InvalidArgument, "declared 300x200 but the PNG header says 320x240"),
        (4, v1::ErrorCode::InvalidArgument, "declared size 0x240 is empty"),
        (5, v1::ErrorCode::ResourceExhausted, "400x300 is 120000 pixels, more than the configured maximum of 76800"),
        (6, v1::ErrorCode::InvalidArgument, "FRAME_ENCODING_UNSPECIFIED"),
        (
            7,
            v1::ErrorCode::InvalidArgument,
            "declared JPEG but the bytes do not start with a JPEG signature (they look like PNG)",
        ),
        (8, v1::ErrorCode::FailedPrecondition, "timestamp 1 ns goes backwards"),
        (9, v1::ErrorCode::FailedPrecondition, "160x120 differs from this stream's 320x240 frames"),
    ];
    assert!(answers[0].is_keyframe && answers[0].error.is_none(), "{:?}", answers[0]);
    for (seq, code, text) in expected {
        let a = &answers[seq as usize];
        assert_eq!(a.sequence, seq);
        assert!(!a.is_keyframe && a.flow.is_none());
        let e = a.error.as_ref().unwrap_or_else(|| panic!("frame {seq} was accepted: {a:?}"));
        assert_eq!((e.code, e.sequence), (code as i32, seq), "{e:?}");
        assert!(e.message.starts_with(&format!("frame {seq}: ")), "{}", e.message);
        assert!(e.message.contains(text), "frame {seq}: {:?} lacks {text:?}", e.message);
        assert_eq!(a.reference_sequence, 0);
    }
    // The reference keyframe is still frame 0: a JPEG shifted 3 px is no keyframe, a frame
    // shifted 12 px is, with its flow measured from frame 0.
    assert!(answers[10].error.is_none() && !answers[10].is_keyframe, "{:?}", answers[10]);
    assert_eq!(answers[10].reference_sequence, 0);
    assert!(answers[11].error.is_none() && answers[11].is_keyframe, "{:?}", answers[11]);
    assert_eq!((answers[11].reference_sequence, answers[11].keyframe_index), (0, 1));
    server.handle.shutdown_and_wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rejected_frame_does_not_move_the_sequence() {
    let mut server = start(Config::for_tests()).await;
    // Frames rejected for their content, with corrupt sequence numbers and timestamps.
    let mut short = gray(5, W, H, 0);
    if let Some(v1::preprocess_input::Input::Frame(f)) = &mut short.input {
        f.data.truncate(100);
        (f.sequence, f.timestamp_ns) = (u64::MAX, u64::MAX);
    }
    let garbage = frame(1_000_000, v1::FrameEncoding::Jpeg, W, H, vec![0xFF, 0xD8, 0xFF, 1, 2, 3]);
    let inputs = vec![gray(0, W, H, 0), short, garbage, gray(1, W, H, 1), gray(2, W, H, 2)];
    let (answers, status) = run(&mut server.client, inputs).await;
    assert!(status.is_none(), "{status:?}");
    assert_eq!(answers.len(), 5);
    assert!(answers[1].error.is_some() && answers[2].error.is_some());
    for a in [&answers[0], &answers[3], &answers[4]] {
        assert!(a.error.is_none(), "frame {} was rejected: {:?}", a.sequence, a.error);
        assert_eq!(a.reference_sequence, 0);
    }
    server.handle.shutdown_and_wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_truncated_jpeg_is_answered_in_band() {
    let mut server = start(Config::for_tests()).await;
    let whole = |seq: u64, dx: i64| frame(seq, v1::FrameEncoding::Jpeg, W, H, jpeg(W, H, &texture(W, H, dx)));
    let mut cut = jpeg(W, H, &texture(W, H, 1));
    cut.truncate(cut.len() / 3);
    let inputs = vec![whole(0, 0), frame(1, v1::FrameEncoding::Jpeg, W, H, cut), whole(2, 2)];
    let (answers, status) = run(&mut server.client, inputs).await;
    assert!(status.is_none(), "{status:?}");
    assert_eq!(answers.len(), 3);
    let e = answers[1].error.as_ref().expect("the truncated JPEG was accepted");
    assert_eq!(e.code, v1::ErrorCode::InvalidArgument as i32, "{e:?}");
    assert!(e.message.starts_with("frame 1: cannot decode the image: the JPEG ends after"), "{}", e.message);
    assert!(e.message.contains("truncated"), "{}", e.message);
    // The session goes on.
    assert!(answers[0].error.is_none() && answers[2].error.is_none(), "{answers:?}");
    assert_eq!(answers[2].reference_sequence, 0);
    server.handle.shutdown_and_wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn protocol_violations_end_the_stream() {
    let mut server = start(Config::for_tests()).await;
    let c = || config(v1::PreprocessConfig::default());

    // A config after a frame: the frame is answered, then FAILED_PRECONDITION.
    let (answers, status) = run(&mut server.client, vec![c(), gray(0, W, H, 0), c(), gray(1, W, H, 0)]).await;
    assert_eq!(answers.len(), 1);
    let status = status.unwrap();
    assert_eq!(status.code(), Code::FailedPrecondition, "{status:?}");
    assert!(status.message().contains("message 3 is a config after 1 frame(s)"), "{}", status.message());

    let (answers, status) = run(&mut server.client, vec![gray(0, W, H, 0), c()]).await;
    assert_eq!((answers.len(), status.unwrap().code()), (1, Code::FailedPrecondition));
    let (answers, status) = run(&mut server.client, vec![c(), c()]).await;
    assert_eq!((answers.len(), status.unwrap().code()), (0, Code::FailedPrecondition));

    // Invalid config values: INVALID_ARGUMENT naming the field.
    let invalid = [
        (v1::PreprocessConfig { bins: Some(1), ..Default::default() }, "bins"),
        (v1::PreprocessConfig { keyframe_threshold_px: Some(-1.0), ..Default::default() }, "keyframe_threshold_px"),
        (v1::PreprocessConfig { output_height: Some(0), ..Default::default() }, "output_height"),
        (v1::PreprocessConfig { vessel_sigmas_px: vec![0.0], ..Default::default() }, "vessel_sigmas_px"),
        (
            v1::PreprocessConfig { vessel_sigmas_px: vec![1.0; 100_000], ..Default::default() },
            "vessel_sigmas_px lists 100000 scales; the limit is 64",
        ),
        (
            v1::PreprocessConfig {
                farneback: Some(v1::FarnebackParams {
                    pyr_scale: 0.5,
                    levels: 3,
                    winsize: 15,
                    iterations: 3,
                    poly_n: 6,
                    poly_sigma: 1.2,
                    gaussian_window: false,
                }),
                ..Default::default()
            },
            "farneback.poly_n",
        ),
        (
            // Each parameter in its range; together hours a frame.
            v1::PreprocessConfig {
                farneback: Some(v1::FarnebackParams {
                    pyr_scale: 0.99,
                    levels: 32,
                    winsize: 13,
                    iterations: 1000,
                    poly_n: 5,
                    poly_sigma: 1.1,
                    gaussian_window: false,
                }),
                ..Default::default()
            },
            "farneback parameters pyr_scale 0.99, levels 32, iterations 1000",
        ),
    ];
    for (settings, field) in invalid {
        let (answers, status) = run(&mut server.client, vec![config(settings), gray(0, W, H, 0)]).await;
        let status = status.unwrap();
        assert_eq!((answers.len(), status.code()), (0, Code::InvalidArgument), "{status:?}");
        assert!(status.message().starts_with(&format!("invalid config: {field}")), "{}", status.message());
    }

    // An empty message.
    let empty = v1::PreprocessInput { input: None };
    let (answers, status) = run(&mut server.client, vec![gray(0, W, H, 0), empty]).await;
    let status = status.unwrap();
    assert_eq!((answers.len(), status.code()), (1, Code::InvalidArgument));
    assert!(status.message().contains("message 2 is empty"), "{}", status.message());
    server.handle.shutdown_and_wait().await.unwrap();
}

async fn scrape(server: &Server) -> String {
    let addr = server.handle.metrics_addr().unwrap();
    let mut tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    tcp.write_all(b"GET /metrics HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n").await.unwrap();
    let mut text = String::new();
    tcp.read_to_string(&mut text).await.unwrap();
    text
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cancelled_stream_stops_its_frame_s_cpu_work() {
    // A costly but admissible configuration (full-resolution flow, 100 iterations on 1080p: about
    // 2.8e8 of the 4e8 pixel-iteration budget, a second or more of CPU) and no per-frame
    // deadline: only the client's going away can stop the frame.
    let mut server = start(Config { cpu_jobs: 1, frame_cpu_deadline_ms: 0, ..Config::for_tests() }).await;
    let (w, h) = (1920, 1080);
    let heavy = v1::PreprocessConfig {
        vessel_gain: Some(0.0),
        decision_reduction: Some(1),
        flow_reduction: Some(1),
        keyframe_threshold_px: Some(0.5),
        farneback: Some(v1::FarnebackParams {
            pyr_scale: 0.5,
            levels: 3,
            winsize: 15,
            iterations: 100,
            poly_n: 5,
            poly_sigma: 1.1,
            gaussian_window: false,
        }),
        ..Default::default()
    };
    let (tx, rx) = mpsc::channel(4);
    let mut open = server.client.process(ReceiverStream::new(rx)).await.unwrap().into_inner();
    tx.send(config(heavy)).await.unwrap();
    tx.send(gray(0, w, h, 0)).await.unwrap();
    let first = open.message().await.unwrap().unwrap();
    assert!(first.is_keyframe && first.error.is_none(), "{first:?}");
    tx.send(gray(1, w, h, 3)).await.unwrap();
    // The frame's flow is running on the only CPU job; the client goes away.
    tokio::time::sleep(Duration::from_millis(300)).await;
    drop((open, tx));
    let mut text = String::new();
    for _ in 0..600 {
        text = scrape(&server).await;
        if text.contains("preprocess_frames_cancelled_total 1") {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(text.contains("preprocess_frames_cancelled_total 1"), "the frame's work was not stopped: {text}");
    // The CPU job is free: a new stream is answered.
    let (answers, status) = run(&mut server.client, vec![gray(0, W, H, 0)]).await;
    assert!(status.is_none() && answers.len() == 1, "{status:?}");
    server.handle.shutdown_and_wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_idle_stream_ends_with_deadline_exceeded_and_frees_its_slot() {
    let config = Config { max_streams: 1, idle_timeout_ms: 200, ..Config::for_tests() };
    let mut server = start(config).await;
    let (tx, rx) = mpsc::channel(1);
    let mut open = server.client.process(ReceiverStream::new(rx)).await.unwrap().into_inner();
    tx.send(gray(0, W, H, 0)).await.unwrap();
    assert!(open.message().await.unwrap().unwrap().is_keyframe);
    // Then nothing, the client's side still open: the server ends the stream.
    let ended = tokio::time::timeout(Duration::from_secs(10), open.message()).await;
    let status = ended.expect("the idle stream was not ended").unwrap_err();
    assert_eq!(status.code(), Code::DeadlineExceeded, "{status:?}");
    assert!(status.message().contains("no message from the client for 200 ms"), "{}", status.message());
    // Its slot is free.
    let (answers, status) = run(&mut server.client, vec![gray(0, W, H, 0)]).await;
    assert!(status.is_none() && answers.len() == 1, "{status:?}");
    // A stream that never sends anything is ended too.
    let (silent, rx) = mpsc::channel::<v1::PreprocessInput>(1);
    let status = match server.client.process(ReceiverStream::new(rx)).await {
        Err(status) => status,
        Ok(r) => {
            let mut stream = r.into_inner();
            tokio::time::timeout(Duration::from_secs(10), stream.message()).await.unwrap().unwrap_err()
        }
    };
    assert_eq!(status.code(), Code::DeadlineExceeded, "{status:?}");
    drop((tx, silent));
    server.handle.shutdown_and_wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn streams_beyond_the_cap_are_refused_and_shutdown_ends_streams() {
    let config = Config { max_streams: 1, ..Config::for_tests() };
    let mut server = start(config).await;
    let (tx, rx) = mpsc::channel(1);
    let mut open = server.client.process(ReceiverStream::new(rx)).await.unwrap().into_inner();
    tx.send(gray(0, W, H, 0)).await.unwrap();
    assert!(open.message().await.unwrap().unwrap().is_keyframe);

    let (_, status) = run(&mut server.client, vec![gray(0, W, H, 0)]).await;
    let status = status.unwrap();
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    assert!(status.message().contains("limit 1"), "{}", status.message());

    // Closing the open stream frees its place.
    drop(tx);
    assert!(open.message().await.unwrap().is_none());
    let (answers, status) = run(&mut server.client, vec![gray(0, W, H, 0)]).await;
    assert!(status.is_none() && answers.len() == 1, "{status:?}");

    // Shutdown ends an open stream with UNAVAILABLE.
    let (tx, rx) = mpsc::channel(1);
    let mut open = server.client.process(ReceiverStream::new(rx)).await.unwrap().into_inner();
    tx.send(gray(0, W, H, 0)).await.unwrap();
    assert!(open.message().await.unwrap().is_some());
    server.handle.shutdown();
    let status = open.message().await.unwrap_err();
    assert_eq!(status.code(), Code::Unavailable, "{status:?}");
    server.handle.wait().await.unwrap();
}
