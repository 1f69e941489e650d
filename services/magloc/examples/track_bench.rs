//! Throughput and latency of `Track` over loopback gRPC, server and client in one process.
//!
//! `cargo run -p capsule-magloc-service --example track_bench [-- SAMPLES [STREAMS]]`
//!
//! Samples come from `capsule_sim::MagneticRig` (default 8x8 Hall array, 4 coils, noise), the
//! magnet on a smooth path. Three runs: one stream pipelined (the client sends as fast as flow
//! control lets it; throughput), one stream lock-step (send one sample, wait for its pose;
//! round-trip latency), and STREAMS streams pipelined at once (aggregate throughput).
#![allow(clippy::unwrap_used)]

use std::time::{Duration, Instant};

use capsule_geometry::Pose;
use capsule_magloc_service::{Config, convert};
use capsule_proto::v1;
use capsule_proto::v1::magnetic_localizer_client::MagneticLocalizerClient;
use capsule_service::metrics::Registry;
use capsule_sim::MagneticRig;
use nalgebra::{Translation3, UnitQuaternion, Vector3};
use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};
use tonic::transport::Channel;

fn start(rig: &MagneticRig) -> v1::TrackInput {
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

fn samples(rig: &MagneticRig, n: u64) -> Vec<v1::TrackInput> {
    (0..n)
        .map(|k| {
            let t = k as f64 / 200.0;
            let p = Vector3::new(0.025 * (0.7 * t).cos(), 0.02 * (0.5 * t).sin(), 0.06 + 0.01 * (0.3 * t).sin());
            let r = UnitQuaternion::from_euler_angles(0.6 * (0.4 * t).sin(), 0.5 + 0.3 * t.cos(), 0.8 * t);
            let camera = Pose::from_parts(Translation3::from(p), r) * rig.camera_from_magnet.inverse();
            let reading = rig.sample(t, &camera, k);
            v1::TrackInput {
                input: Some(v1::track_input::Input::Sample(v1::HallSample {
                    sequence: k,
                    timestamp_ns: (t * 1e9) as u64,
                    values_t: reading.values,
                    coil_currents_a: reading.currents_a,
                    layout: None,
                })),
            }
        })
        .collect()
}

async fn pipelined(mut client: MagneticLocalizerClient<Channel>, messages: Vec<v1::TrackInput>) -> (u64, u64) {
    let mut stream = client.track(tokio_stream::iter(messages)).await.unwrap().into_inner();
    let (mut n, mut ok) = (0, 0);
    while let Some(pose) = stream.message().await.unwrap() {
        n += 1;
        ok += u64::from(pose.status == v1::FitStatus::Ok as i32);
    }
    (n, ok)
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let mut args = std::env::args().skip(1);
    let n: u64 = args.next().and_then(|a| a.parse().ok()).unwrap_or(4000);
    let streams: usize = args.next().and_then(|a| a.parse().ok()).unwrap_or(2);
    let handle = capsule_magloc_service::serve(Config::for_tests(), std::future::pending()).await.unwrap();
    let channel = Channel::from_shared(format!("http://{}", handle.local_addr())).unwrap().connect().await.unwrap();
    let client = MagneticLocalizerClient::new(channel.clone());
    let rig = MagneticRig::default_with_seed(7);
    let mut messages = vec![start(&rig)];
    messages.extend(samples(&rig, n));

    // Warm-up (first global initialization, connection, allocator).
    pipelined(client.clone(), messages[..50.min(messages.len())].to_vec()).await;

    let t0 = Instant::now();
    let (got, ok) = pipelined(client.clone(), messages.clone()).await;
    let dt = t0.elapsed().as_secs_f64();
    println!("1 stream pipelined: {got} samples ({ok} OK) in {dt:.3} s = {:.0} samples/s", got as f64 / dt);

    let registry = Registry::new("bench");
    let rtt = registry.histogram("rtt", "round trip");
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    let mut c = client.clone();
    tx.send(messages[0].clone()).await.unwrap();
    let mut stream = c.track(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
    let t0 = Instant::now();
    for m in &messages[1..] {
        let sent = Instant::now();
        tx.send(m.clone()).await.unwrap();
        stream.message().await.unwrap().unwrap();
        rtt.record(sent.elapsed());
    }
    drop(tx);
    let dt = t0.elapsed().as_secs_f64();
    let s = rtt.snapshot();
    let us = |d: Duration| d.as_secs_f64() * 1e6;
    println!(
        "1 stream lock-step: {n} samples in {dt:.3} s = {:.0} samples/s; round trip p50 {:.0} us, p99 {:.0} us, max {:.0} us",
        n as f64 / dt,
        us(s.p50),
        us(s.p99),
        us(s.max)
    );

    let t0 = Instant::now();
    let jobs: Vec<_> = (0..streams).map(|_| tokio::spawn(pipelined(client.clone(), messages.clone()))).collect();
    let mut total = 0;
    for j in jobs {
        total += j.await.unwrap().0;
    }
    let dt = t0.elapsed().as_secs_f64();
    println!("{streams} streams pipelined: {total} samples in {dt:.3} s = {:.0} samples/s", total as f64 / dt);

    // The server's own view: fit time on the CPU pool and time queued for a CPU permit.
    let mut tcp = tokio::net::TcpStream::connect(handle.metrics_addr().unwrap()).await.unwrap();
    tcp.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").await.unwrap();
    let mut text = String::new();
    tcp.read_to_string(&mut text).await.unwrap();
    for line in text.lines().filter(|l| l.starts_with("magloc_fit_latency") || l.starts_with("magloc_cpu_wait")) {
        println!("server: {line}");
    }
    handle.shutdown_and_wait().await.unwrap();
}
