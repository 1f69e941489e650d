//! The service end to end on loopback: started in-process on port 0, health-checked before use.
#![allow(clippy::unwrap_used)]

use std::time::Duration;

use capsule_geometry::Pose;
use capsule_magloc_service::{Config, convert};
use capsule_proto::v1;
use capsule_proto::v1::magnetic_localizer_client::MagneticLocalizerClient;
use capsule_service::ServerHandle;
use capsule_sim::MagneticRig;
use nalgebra::{Translation3, UnitQuaternion, Vector3};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tonic::Code;
use tonic::transport::Channel;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

struct Server {
    handle: ServerHandle,
    client: MagneticLocalizerClient<Channel>,
}

async fn start(config: Config) -> Server {
    let handle = capsule_magloc_service::serve(config, std::future::pending()).await.unwrap();
    let channel = Channel::from_shared(format!("http://{}", handle.local_addr())).unwrap().connect().await.unwrap();
    // The listener is bound before `serve` returns, so the first check is answered: no sleeping.
    let mut health = HealthClient::new(channel.clone());
    let service = "capsule.v1.MagneticLocalizer".to_string();
    let status = health.check(HealthCheckRequest { service }).await.unwrap().into_inner().status;
    assert_eq!(status, ServingStatus::Serving as i32);
    Server { handle, client: MagneticLocalizerClient::new(channel) }
}

fn rig() -> MagneticRig {
    MagneticRig::default_with_seed(7)
}

fn start_message(rig: &MagneticRig) -> v1::TrackInput {
    v1::TrackInput {
        input: Some(v1::track_input::Input::Start(v1::TrackStart {
            layout: Some(convert::layout_to_proto(&rig.array, "hall-8x8", Some(rig.background_t))),
            coils: Some(convert::coils_to_proto(&rig.coils)),
            magnet: Some(v1::MagnetDescription { moment_am2: rig.magnet.moment_am2(), fit_moment: false }),
            options: None,
            resume_state: Vec::new(),
        })),
    }
}

/// A simulated reading at step `k` of a slow loop over the array, with its true position/axis.
fn simulated(rig: &MagneticRig, k: u64) -> (v1::HallSample, Vector3<f64>, Vector3<f64>) {
    let t = k as f64 / rig.rate_hz;
    let position = Vector3::new(0.025 * (0.7 * t).cos(), 0.02 * (0.5 * t).sin(), 0.06 + 0.01 * (0.3 * t).sin());
    let rotation = UnitQuaternion::from_euler_angles(0.6 * (0.4 * t).sin(), 0.5 + 0.3 * t.cos(), 0.8 * t);
    let magnet = Pose::from_parts(Translation3::from(position), rotation);
    let camera = magnet * rig.camera_from_magnet.inverse();
    let reading = rig.sample(t, &camera, k);
    let sample = v1::HallSample {
        sequence: k,
        timestamp_ns: (t * 1e9) as u64,
        values_t: reading.values,
        coil_currents_a: reading.currents_a,
        layout: None,
    };
    (sample, reading.magnet_position_m, reading.magnet_axis)
}

fn sample_message(s: v1::HallSample) -> v1::TrackInput {
    v1::TrackInput { input: Some(v1::track_input::Input::Sample(s)) }
}

fn v(p: &Option<v1::Vector3>) -> Vector3<f64> {
    let p = p.as_ref().unwrap();
    Vector3::new(p.x, p.y, p.z)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn simulated_track_is_accurate() {
    let mut server = start(Config::for_tests()).await;
    let rig = rig();
    const N: u64 = 200;
    let mut messages = vec![start_message(&rig)];
    let mut truth = Vec::new();
    for k in 0..N {
        let (s, p, a) = simulated(&rig, k);
        messages.push(sample_message(s));
        truth.push((p, a));
    }
    let mut responses = server.client.track(tokio_stream::iter(messages)).await.unwrap().into_inner();
    let mut worst_mm: f64 = 0.0;
    let mut worst_deg: f64 = 0.0;
    let mut k = 0;
    while let Some(pose) = responses.message().await.unwrap() {
        assert_eq!(pose.sequence, k, "poses come in order, one per sample");
        assert_eq!(pose.status, v1::FitStatus::Ok as i32, "{pose:?}");
        let (p, a) = truth[k as usize];
        let err_mm = (v(&pose.position_m) - p).norm() * 1e3;
        let axis = v(&pose.axis);
        let err_deg = axis.dot(&a).clamp(-1.0, 1.0).acos().to_degrees();
        worst_mm = worst_mm.max(err_mm);
        worst_deg = worst_deg.max(err_deg);
        // The orientation's +z is the axis (roll rule: shortest rotation from +z).
        let q = pose.orientation.unwrap();
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z));
        assert!((q * Vector3::z() - axis).norm() < 1e-9);
        assert_eq!(pose.covariance.len(), 25);
        assert!(pose.covariance.iter().all(|c| c.is_finite()));
        assert!(pose.iterations > 0 && pose.fit_latency_ns > 0 && pose.residual_rms_t > 0.0);
        k += 1;
    }
    assert_eq!(k, N);
    println!("simulated track: worst position error {worst_mm:.3} mm, worst axis error {worst_deg:.3} deg");
    assert!(worst_mm < 2.0, "worst position error {worst_mm} mm");
    assert!(worst_deg < 5.0, "worst axis error {worst_deg} deg");

    // Metrics over HTTP.
    let addr = server.handle.metrics_addr().unwrap();
    let mut tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    tcp.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").await.unwrap();
    let mut text = String::new();
    tcp.read_to_string(&mut text).await.unwrap();
    assert!(text.contains(&format!("magloc_samples_total {N}")), "{text}");
    assert!(text.contains(&format!("magloc_fits_total{{status=\"ok\"}} {N}")), "{text}");
    assert!(text.contains("magloc_fit_latency_seconds_bucket{le=\"+Inf\"}"), "{text}");
    server.handle.shutdown_and_wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_samples_are_answered_in_band_and_the_stream_goes_on() {
    let mut server = start(Config::for_tests()).await;
    let rig = rig();
    let good = |k: u64| simulated(&rig, k).0;
    let mut bad: Vec<(v1::HallSample, &str)> = Vec::new();
    let mut s = good(3);
    s.values_t[5] = f64::NAN;
    bad.push((s, "value 5 (s5 axis z) is not finite"));
    let mut s = good(4);
    s.values_t[9] = f64::INFINITY;
    bad.push((s, "not finite"));
    let mut s = good(5);
    s.values_t.pop();
    bad.push((s, "has 63 values but its layout has 64"));
    let mut s = good(6);
    s.coil_currents_a.pop();
    bad.push((s, "has 3 coil currents but the stream has 4 coils"));
    let mut s = good(7);
    s.values_t[12] = 0.02;
    bad.push((s, "saturated"));
    let mut s = good(8);
    s.timestamp_ns = 0;
    bad.push((s, "goes backwards"));
    let mut s = good(9);
    s.layout = Some(v1::SensorLayout::default());
    bad.push((s, "its layout is invalid: layout has no sensors"));
    let mut messages = vec![start_message(&rig)];
    for k in 0..3 {
        messages.push(sample_message(good(k)));
    }
    for (s, _) in &bad {
        messages.push(sample_message(s.clone()));
    }
    // A repeated sequence number, then good samples again: the stream goes on.
    messages.push(sample_message(good(10)));
    let mut dup = good(10);
    dup.timestamp_ns += 1;
    messages.push(sample_message(dup));
    // A flexible-array sample carrying its own (here: the same) layout is fitted.
    let mut own = good(11);
    own.layout = Some(convert::layout_to_proto(&rig.array, "hall-8x8", Some(rig.background_t)));
    messages.push(sample_message(own));
    messages.push(sample_message(good(12)));

    let mut responses = server.client.track(tokio_stream::iter(messages)).await.unwrap().into_inner();
    let mut poses = Vec::new();
    while let Some(pose) = responses.message().await.unwrap() {
        poses.push(pose);
    }
    assert_eq!(poses.len(), 3 + bad.len() + 4);
    for pose in &poses[..3] {
        assert_eq!(pose.status, v1::FitStatus::Ok as i32);
    }
    for (pose, (sample, wanted)) in poses[3..].iter().zip(&bad) {
        assert_eq!(pose.sequence, sample.sequence);
        assert_eq!(pose.status, v1::FitStatus::Rejected as i32, "{pose:?}");
        let err = pose.error.as_ref().unwrap();
        assert_eq!(err.sequence, sample.sequence);
        assert!(err.message.starts_with(&format!("sample {}: ", sample.sequence)), "{}", err.message);
        assert!(err.message.contains(wanted), "{:?} lacks {wanted:?}", err.message);
        println!("{}", err.message);
    }
    let tail = &poses[3 + bad.len()..];
    assert_eq!(tail[0].status, v1::FitStatus::Ok as i32, "{:?}", tail[0]);
    assert_eq!(tail[1].status, v1::FitStatus::Rejected as i32);
    assert!(tail[1].error.as_ref().unwrap().message.contains("sequence number does not increase"));
    assert_eq!(tail[2].status, v1::FitStatus::Ok as i32, "{:?}", tail[2]);
    assert_eq!(tail[3].status, v1::FitStatus::Ok as i32);
    server.handle.shutdown_and_wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rejected_sample_does_not_move_the_sequence() {
    let mut server = start(Config::for_tests()).await;
    let rig = rig();
    let good = |k: u64| simulated(&rig, k).0;
    // Samples rejected for their content, with corrupt sequence numbers and timestamps.
    let mut nan = good(3);
    (nan.sequence, nan.timestamp_ns) = (u64::MAX, u64::MAX);
    nan.values_t[0] = f64::NAN;
    let mut short = good(3);
    short.sequence = 1_000_000;
    short.values_t.truncate(10);
    let mut bad_layout = good(3);
    bad_layout.sequence = 2_000_000;
    bad_layout.layout = Some(v1::SensorLayout::default());
    let mut messages = vec![start_message(&rig)];
    messages.extend((0..3).map(|k| sample_message(good(k))));
    messages.extend([nan, short, bad_layout].into_iter().map(sample_message));
    messages.extend((3..6).map(|k| sample_message(good(k))));
    let mut responses = server.client.track(tokio_stream::iter(messages)).await.unwrap().into_inner();
    let mut poses = Vec::new();
    while let Some(pose) = responses.message().await.unwrap() {
        poses.push(pose);
    }
    let statuses: Vec<i32> = poses.iter().map(|p| p.status).collect();
    let (ok, rejected) = (v1::FitStatus::Ok as i32, v1::FitStatus::Rejected as i32);
    assert_eq!(statuses, [ok, ok, ok, rejected, rejected, rejected, ok, ok, ok], "{poses:?}");
    server.handle.shutdown_and_wait().await.unwrap();
}

async fn track_error(client: &mut MagneticLocalizerClient<Channel>, messages: Vec<v1::TrackInput>) -> tonic::Status {
    match client.track(tokio_stream::iter(messages)).await {
        Err(status) => status,
        Ok(response) => {
            let mut stream = response.into_inner();
            loop {
                match stream.message().await {
                    Err(status) => break status,
                    Ok(Some(_)) => continue,
                    Ok(None) => panic!("the stream ended without an error"),
                }
            }
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn missing_or_invalid_start_ends_the_stream() {
    let mut server = start(Config::for_tests()).await;
    let rig = rig();
    let cases: Vec<(Vec<v1::TrackInput>, &str)> = vec![
        (vec![v1::TrackInput { input: None }], "empty"),
        (
            vec![v1::TrackInput { input: Some(v1::track_input::Input::Start(v1::TrackStart::default())) }],
            "no sensor layout",
        ),
        (
            {
                let mut start = start_message(&rig);
                if let Some(v1::track_input::Input::Start(s)) = &mut start.input {
                    s.layout.as_mut().unwrap().sensors[3].position_m = None;
                }
                vec![start]
            },
            "sensor 3 (s3): position_m is missing",
        ),
        (
            {
                let mut start = start_message(&rig);
                if let Some(v1::track_input::Input::Start(s)) = &mut start.input {
                    s.layout.as_mut().unwrap().sensors[0].axes.clear();
                }
                vec![start]
            },
            "lists no measured axes",
        ),
        (
            {
                let mut start = start_message(&rig);
                if let Some(v1::track_input::Input::Start(s)) = &mut start.input {
                    s.magnet = Some(v1::MagnetDescription { moment_am2: 0.0, fit_moment: false });
                }
                vec![start]
            },
            "moment_am2 must be a positive",
        ),
        (
            {
                let mut start = start_message(&rig);
                if let Some(v1::track_input::Input::Start(s)) = &mut start.input {
                    s.options = Some(v1::SolverOptions {
                        workspace_min_m: Some(v1::Vector3 { x: 0.0, y: 0.0, z: 0.0 }),
                        ..Default::default()
                    });
                }
                vec![start]
            },
            "workspace_min_m and workspace_max_m",
        ),
        (
            {
                // 100,000 sensors: refused by the limit, naming the field, the value and the limit.
                let mut start = start_message(&rig);
                if let Some(v1::track_input::Input::Start(s)) = &mut start.input {
                    let layout = s.layout.as_mut().unwrap();
                    let one = layout.sensors[0].clone();
                    layout.sensors = vec![one; 100_000];
                }
                vec![start]
            },
            "layout.sensors lists 100000 sensors; the limit is 1024",
        ),
        (
            {
                let mut start = start_message(&rig);
                if let Some(v1::track_input::Input::Start(s)) = &mut start.input {
                    let coils = s.coils.as_mut().unwrap();
                    let one = coils.coils[0].clone();
                    coils.coils = vec![one; 1000];
                }
                vec![start]
            },
            "coils lists 1000 coils; the limit is 64",
        ),
        (
            {
                let mut start = start_message(&rig);
                if let Some(v1::track_input::Input::Start(s)) = &mut start.input {
                    s.layout.as_mut().unwrap().sensors[7].id = "x".repeat(10_000);
                }
                vec![start]
            },
            "layout.sensors[7].id is 10000 bytes long; the limit is 128",
        ),
    ];
    for (messages, wanted) in cases {
        let status = track_error(&mut server.client, messages).await;
        assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
        assert!(status.message().contains(wanted), "{:?} lacks {wanted:?}", status.message());
    }
    // No start, or something else first, breaks the protocol's order (the same code in every
    // service: ARCHITECTURE.md's status table).
    let order_cases: Vec<(Vec<v1::TrackInput>, &str)> = vec![
        (vec![], "ended before its start"),
        (vec![sample_message(simulated(&rig, 0).0)], "must be `start` (with the sensor layout); got sample 0"),
    ];
    for (messages, wanted) in order_cases {
        let status = track_error(&mut server.client, messages).await;
        assert_eq!(status.code(), Code::FailedPrecondition, "{status:?}");
        assert!(status.message().contains(wanted), "{:?} lacks {wanted:?}", status.message());
    }
    // A second start later in the stream is a protocol violation.
    let messages = vec![start_message(&rig), sample_message(simulated(&rig, 0).0), start_message(&rig)];
    let status = track_error(&mut server.client, messages).await;
    assert_eq!(status.code(), Code::FailedPrecondition, "{status:?}");
    server.handle.shutdown_and_wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_start_that_does_not_come_in_time_is_failed_precondition() {
    let mut server = start(Config { start_timeout_ms: 200, ..Config::for_tests() }).await;
    // The client keeps its side open and sends nothing.
    let (tx, rx) = tokio::sync::mpsc::channel::<v1::TrackInput>(1);
    let status = match server.client.track(tokio_stream::wrappers::ReceiverStream::new(rx)).await {
        Err(status) => status,
        Ok(response) => response.into_inner().message().await.unwrap_err(),
    };
    assert_eq!(status.code(), Code::FailedPrecondition, "{status:?}");
    assert!(status.message().contains("no start message within 200 ms"), "{}", status.message());
    drop(tx);
    server.handle.shutdown_and_wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_idle_stream_ends_with_deadline_exceeded_and_frees_its_slot() {
    let mut server = start(Config { max_streams: 1, idle_timeout_ms: 200, ..Config::for_tests() }).await;
    let rig = rig();
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tx.send(start_message(&rig)).await.unwrap();
    tx.send(sample_message(simulated(&rig, 0).0)).await.unwrap();
    let mut open = server.client.track(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
    assert_eq!(open.message().await.unwrap().unwrap().sequence, 0);
    // Then nothing, the client's side still open: the server ends the stream.
    let ended = tokio::time::timeout(Duration::from_secs(10), open.message()).await;
    let status = ended.expect("the idle stream was not ended").unwrap_err();
    assert_eq!(status.code(), Code::DeadlineExceeded, "{status:?}");
    assert!(status.message().contains("no message from the client for 200 ms"), "{}", status.message());
    // Its slot is free.
    let messages = vec![start_message(&rig), sample_message(simulated(&rig, 0).0)];
    let mut responses = server.client.track(tokio_stream::iter(messages)).await.unwrap().into_inner();
    assert_eq!(responses.message().await.unwrap().unwrap().status, v1::FitStatus::Ok as i32);
    assert!(responses.message().await.unwrap().is_none());
    drop(tx);
    server.handle.shutdown_and_wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn streams_beyond_the_cap_are_refused() {
    let mut server = start(Config { max_streams: 1, ..Config::for_tests() }).await;
    let rig = rig();
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tx.send(start_message(&rig)).await.unwrap();
    tx.send(sample_message(simulated(&rig, 0).0)).await.unwrap();
    let mut first = server.client.track(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
    // The first pose proves the first stream holds its permit.
    assert_eq!(first.message().await.unwrap().unwrap().sequence, 0);
    let status = track_error(&mut server.client, vec![start_message(&rig)]).await;
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    // Ending the first stream frees its permit.
    drop(tx);
    assert!(first.message().await.unwrap().is_none());
    drop(first);
    // The slot is released before the stream closes: the next stream is accepted at once.
    server.client.track(tokio_stream::iter(vec![start_message(&rig)])).await.expect("the slot was not released");
    server.handle.shutdown_and_wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn locate_answers_and_rejects_bad_requests() {
    let mut server = start(Config::for_tests()).await;
    let rig = rig();
    let (sample, truth, _) = simulated(&rig, 42);
    let request = v1::LocateRequest {
        layout: Some(convert::layout_to_proto(&rig.array, "hall-8x8", Some(rig.background_t))),
        coils: Some(convert::coils_to_proto(&rig.coils)),
        magnet: Some(v1::MagnetDescription { moment_am2: rig.magnet.moment_am2(), fit_moment: false }),
        options: None,
        sample: Some(sample.clone()),
        initial_guess: None,
    };
    let pose = server.client.locate(request.clone()).await.unwrap().into_inner();
    assert_eq!(pose.status, v1::FitStatus::Ok as i32, "{pose:?}");
    assert!((v(&pose.position_m) - truth).norm() < 2e-3);
    // From an initial guess.
    let guess = v1::MagneticPose {
        position_m: Some(v1::Vector3 { x: truth.x + 0.005, y: truth.y, z: truth.z }),
        axis: Some(v1::Vector3 { x: 0.0, y: 0.0, z: 1.0 }),
        ..Default::default()
    };
    let pose = server.client.locate(v1::LocateRequest { initial_guess: Some(guess), ..request.clone() }).await.unwrap();
    assert!((v(&pose.get_ref().position_m) - truth).norm() < 2e-3);

    let mut bad: Vec<(v1::LocateRequest, &str)> = Vec::new();
    bad.push((v1::LocateRequest { sample: None, ..request.clone() }, "no sample"));
    bad.push((v1::LocateRequest { layout: None, ..request.clone() }, "no sensor layout"));
    let mut r = request.clone();
    r.sample.as_mut().unwrap().values_t[0] = f64::NAN;
    bad.push((r, "sample 42: value 0 (s0 axis z) is not finite"));
    let mut r = request.clone();
    r.sample.as_mut().unwrap().values_t.truncate(10);
    bad.push((r, "has 10 values"));
    let mut r = request.clone();
    r.initial_guess = Some(v1::MagneticPose::default());
    bad.push((r, "initial_guess.position_m is missing"));
    let mut r = request.clone();
    r.options = Some(v1::SolverOptions { differentiate: Some(true), max_iterations: Some(0), ..Default::default() });
    bad.push((r, "max_iterations"));
    let mut r = request.clone();
    r.options = Some(v1::SolverOptions { max_iterations: Some(u32::MAX), ..Default::default() });
    bad.push((r, "options: max_iterations must be 1..=10000, got 4294967295"));
    for (r, wanted) in bad {
        let status = server.client.locate(r).await.unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
        assert!(status.message().contains(wanted), "{:?} lacks {wanted:?}", status.message());
    }
    // Differentiation on the planar grid is accepted (detected from the sensor list).
    let r = v1::LocateRequest {
        options: Some(v1::SolverOptions { differentiate: Some(true), ..Default::default() }),
        ..request.clone()
    };
    let pose = server.client.locate(r).await.unwrap().into_inner();
    assert_eq!(pose.status, v1::FitStatus::Ok as i32, "{pose:?}");
    assert!((v(&pose.position_m) - truth).norm() < 3e-3);
    server.handle.shutdown_and_wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn locate_calls_beyond_the_cap_are_refused_at_once() {
    // One fit at a time on one CPU job, one call at a time: a burst of 40 calls sent together
    // overlaps, and all but the running one are refused instead of queueing.
    let server = start(Config { max_concurrent_locate: 1, cpu_jobs: 1, ..Config::for_tests() }).await;
    let rig = rig();
    let (sample, _, _) = simulated(&rig, 42);
    let request = v1::LocateRequest {
        layout: Some(convert::layout_to_proto(&rig.array, "hall-8x8", Some(rig.background_t))),
        coils: Some(convert::coils_to_proto(&rig.coils)),
        magnet: Some(v1::MagnetDescription { moment_am2: rig.magnet.moment_am2(), fit_moment: false }),
        options: None,
        sample: Some(sample),
        initial_guess: None,
    };
    let calls: Vec<_> = (0..40)
        .map(|_| {
            let mut client = server.client.clone();
            let r = request.clone();
            tokio::spawn(async move { client.locate(r).await })
        })
        .collect();
    let (mut answered, mut refused) = (0, 0);
    for c in calls {
        match c.await.unwrap() {
            Ok(_) => answered += 1,
            Err(s) => {
                assert_eq!(s.code(), Code::ResourceExhausted, "{s:?}");
                assert!(s.message().contains("--max-concurrent-locate"), "{}", s.message());
                refused += 1;
            }
        }
    }
    assert!(answered >= 1 && refused >= 1, "answered {answered}, refused {refused}");
    // Every place came back: a call now is answered.
    let mut client = server.client.clone();
    assert!(client.locate(request).await.is_ok());
    server.handle.shutdown_and_wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_ends_open_streams() {
    let mut server = start(Config::for_tests()).await;
    let rig = rig();
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tx.send(start_message(&rig)).await.unwrap();
    let mut stream = server.client.track(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
    let done = tokio::time::timeout(Duration::from_secs(10), server.handle.shutdown_and_wait()).await;
    assert!(done.is_ok(), "shutdown waited for the open stream");
    let status = stream.message().await.unwrap_err();
    assert!(matches!(status.code(), Code::Unavailable | Code::Cancelled | Code::Unknown), "{status:?}");
    drop(tx);
}

async fn metric(handle: &ServerHandle, name: &str) -> u64 {
    let mut tcp = tokio::net::TcpStream::connect(handle.metrics_addr().unwrap()).await.unwrap();
    tcp.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").await.unwrap();
    let mut text = String::new();
    tcp.read_to_string(&mut text).await.unwrap();
    let line = text.lines().find(|l| l.split(' ').next() == Some(name)).unwrap();
    line.rsplit(' ').next().unwrap().parse().unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_that_does_not_read_is_slowed_down() {
    let mut server = start(Config { response_buffer: 2, ..Config::for_tests() }).await;
    let rig = rig();
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    tx.send(start_message(&rig)).await.unwrap();
    let mut responses =
        server.client.track(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
    // Send without reading: once the response queue and the HTTP/2 windows of both directions
    // are full (here about 8,000 samples, a few MB with tonic's default windows), the server
    // stops reading and a send stops completing. The timeout only detects that it blocks.
    const N: u64 = 20_000;
    let mut sent = 0;
    for k in 0..N {
        let message = sample_message(simulated(&rig, k).0);
        match tokio::time::timeout(Duration::from_millis(500), tx.send(message)).await {
            Ok(r) => {
                r.unwrap();
                sent += 1;
            }
            Err(_) => break,
        }
    }
    assert!(sent < N, "all {N} samples were accepted without a single pose read");
    let processed = metric(&server.handle, "magloc_samples_total").await;
    println!("blocked after {sent} samples; server read {processed}");
    assert!(processed <= sent);
    // Reading resumes the stream: every accepted sample gets its pose, in order.
    drop(tx);
    let mut k = 0;
    while let Some(pose) = responses.message().await.unwrap() {
        assert_eq!(pose.sequence, k);
        k += 1;
    }
    assert!(k >= sent, "{k} poses for {sent} samples");
    server.handle.shutdown_and_wait().await.unwrap();
}

fn checkpoint_message(id: u64) -> v1::TrackInput {
    v1::TrackInput { input: Some(v1::track_input::Input::Checkpoint(v1::Checkpoint { id })) }
}

fn resuming(rig: &MagneticRig, state: &[u8]) -> v1::TrackInput {
    let mut start = start_message(rig);
    if let Some(v1::track_input::Input::Start(s)) = &mut start.input {
        s.resume_state = state.to_vec();
    }
    start
}

async fn answers(
    client: &mut MagneticLocalizerClient<Channel>,
    messages: Vec<v1::TrackInput>,
) -> Vec<v1::MagneticPose> {
    let mut stream = client.track(tokio_stream::iter(messages)).await.unwrap().into_inner();
    let mut out = Vec::new();
    while let Some(pose) = stream.message().await.unwrap() {
        out.push(pose);
    }
    out
}

/// What a fit says, without its wall time (which differs from run to run).
fn fitted(poses: &[v1::MagneticPose]) -> Vec<v1::MagneticPose> {
    poses.iter().map(|p| v1::MagneticPose { fit_latency_ns: 0, ..p.clone() }).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_checkpoint_resumes_a_new_stream_exactly_and_a_damaged_one_is_refused() {
    let mut server = start(Config::for_tests()).await;
    let rig = rig();
    const N: u64 = 240;
    const AT: usize = 120;
    let samples: Vec<v1::HallSample> = (0..N).map(|k| simulated(&rig, k).0).collect();
    // One stream, with a checkpoint request after AT samples.
    let mut messages = vec![start_message(&rig)];
    for (k, s) in samples.iter().enumerate() {
        if k == AT {
            messages.push(checkpoint_message(7));
        }
        messages.push(sample_message(s.clone()));
    }
    let all = answers(&mut server.client, messages).await;
    assert_eq!(all.len(), N as usize + 1, "one answer per sample, one per checkpoint");
    let reply = &all[AT];
    let checkpoint = reply.checkpoint.clone().expect("the checkpoint's reply comes in order, after its samples");
    assert_eq!(checkpoint.id, 7);
    assert_eq!((reply.sequence, reply.status), (AT as u64 - 1, v1::FitStatus::Unspecified as i32));
    assert!(reply.position_m.is_none() && reply.covariance.is_empty());
    assert!(all.iter().enumerate().all(|(i, p)| p.checkpoint.is_some() == (i == AT)));
    assert_eq!(checkpoint.track_state.len(), capsule_magnetics::checkpoint::STATE_LEN);
    let after: Vec<_> = all[AT + 1..].to_vec();

    // A new stream from the state, given the samples after the checkpoint: the same fits.
    let mut messages = vec![resuming(&rig, &checkpoint.track_state)];
    messages.extend(samples[AT..].iter().cloned().map(sample_message));
    let resumed = answers(&mut server.client, messages).await;
    assert_eq!(fitted(&resumed), fitted(&after), "the resumed stream continues exactly");
    // Without the state, the stream starts again (the self-calibration with it): it differs.
    let mut messages = vec![start_message(&rig)];
    messages.extend(samples[AT..].iter().cloned().map(sample_message));
    let fresh = answers(&mut server.client, messages).await;
    let moved = fresh.iter().zip(&after).map(|(a, b)| (v(&a.position_m) - v(&b.position_m)).norm()).fold(0.0, f64::max);
    println!("a fresh stream from the checkpoint's sample differs by up to {moved:.3e} m");
    assert!(moved > 0.0);
    // A checkpoint of a fresh stream: no sample yet.
    let first = answers(&mut server.client, vec![start_message(&rig), checkpoint_message(1)]).await;
    assert_eq!(first.len(), 1);
    assert_eq!(first[0].sequence, 0);
    let fresh_state = first[0].checkpoint.clone().unwrap().track_state;

    // Damaged, foreign or junk states: INVALID_ARGUMENT, saying what to do.
    let mut damaged = checkpoint.track_state.clone();
    damaged[600] ^= 0x04;
    let mut uncalibrated = resuming(&rig, &fresh_state);
    if let Some(v1::track_input::Input::Start(s)) = &mut uncalibrated.input {
        s.options = Some(v1::SolverOptions { self_calibrate: Some(false), ..Default::default() });
    }
    let cases = [
        (vec![resuming(&rig, &damaged)], "checksum does not match"),
        (vec![resuming(&rig, &checkpoint.track_state[..100])], "truncated"),
        (vec![resuming(&rig, b"not a state")], "not a checkpoint of this localizer"),
        (vec![resuming(&rig, &vec![0u8; 100_000])], "over the limit"),
        (vec![uncalibrated], "self-calibration on and this start has it off"),
    ];
    let refused = cases.len() as u64;
    for (messages, expected) in cases {
        let status = track_error(&mut server.client, messages).await;
        assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
        assert!(status.message().contains(expected), "{expected}: {status:?}");
        assert!(status.message().contains("leave resume_state empty to start the stream fresh"), "{status:?}");
    }
    // A checkpoint before the start is out of order.
    let status = track_error(&mut server.client, vec![checkpoint_message(1)]).await;
    assert_eq!(status.code(), Code::FailedPrecondition, "{status:?}");

    assert_eq!(metric(&server.handle, "magloc_track_checkpoints_total").await, 2);
    assert_eq!(metric(&server.handle, "magloc_track_streams_resumed_total").await, 1);
    assert_eq!(metric(&server.handle, "magloc_track_resume_refused_total").await, refused);
    server.handle.shutdown_and_wait().await.unwrap();
}
