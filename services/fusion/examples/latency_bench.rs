//! End-to-end latency of the fusion chain: preprocess, magloc and fusion in this process on
//! loopback, fed by simulated 30 fps 640x480 sessions streamed at real-time pace (frames and
//! Hall samples sent at their timestamps) as a remote client would.
//!
//! ```sh
//! cargo run --release -p capsule-fusion-service --example latency_bench -- [--seconds 20] [--sessions 1] [--max-batch 8] [--models DIR] [--csv FILE] [--store] [--watchers N]
//! ```
//!
//! `--store` turns the session store on (SQLite in a scratch directory; off by default, as
//! before the store existed); `--watchers N` (implies `--store`) subscribes N
//! `Sessions.WatchSession` streams to the first session once it is in the store, one of them
//! over a 1 KiB HTTP/2 window that never reads; it reports what each watcher got.
//!
//! Latency is client send to estimate received: per keyframe (the frame that completes a
//! keyframe estimate) and per frame (the service runs with `estimate_every_frame`, so every
//! frame gets an estimate). Service defaults otherwise (keyframe threshold 20 px, vessel
//! enhancement, class-default Farneback). Without `--models`, a random-weights bundle of the
//! default sizes is written to a scratch directory (the network's cost does not depend on its
//! weights). Frames are rendered before streaming starts, so the simulator does not compete for
//! the cores.
#![allow(clippy::unwrap_used)]

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use capsule_model::{BundleMeta, NetConfig, Normalization, Variant, Weights};
use capsule_proto::v1;
use capsule_proto::v1::fusion_client::FusionClient;
use capsule_sim::{Session, SessionSpec, SimEvent};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;

struct Args {
    seconds: f64,
    sessions: usize,
    max_batch: usize,
    models: Option<PathBuf>,
    csv: Option<PathBuf>,
    store: bool,
    watchers: usize,
}

fn args() -> Args {
    let mut a = Args {
        seconds: 20.0,
        sessions: 1,
        max_batch: capsule_fusion_service::config::DEFAULT_MAX_BATCH,
        models: None,
        csv: None,
        store: false,
        watchers: 0,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        if flag == "--store" {
            a.store = true;
            continue;
        }
        let value = it.next().unwrap_or_else(|| panic!("{flag} needs a value"));
        match flag.as_str() {
            "--seconds" => a.seconds = value.parse().unwrap(),
            "--sessions" => a.sessions = value.parse().unwrap(),
            "--max-batch" => a.max_batch = value.parse().unwrap(),
            "--models" => a.models = Some(PathBuf::from(value)),
            "--csv" => a.csv = Some(PathBuf::from(value)),
            "--watchers" => {
                a.watchers = value.parse().unwrap();
                a.store |= a.watchers > 0;
            }
            other => panic!("unknown flag {other}"),
        }
    }
    a
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() as f64 - 1.0) * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn summary(name: &str, mut ms: Vec<f64>) {
    ms.sort_by(|a, b| a.total_cmp(b));
    println!(
        "{name:<34} n={:<6} p50 {:>7.2} ms  p99 {:>7.2} ms  max {:>7.2} ms",
        ms.len(),
        percentile(&ms, 0.5),
        percentile(&ms, 0.99),
        ms.last().copied().unwrap_or(f64::NAN)
    );
}

/// CPU time the hypervisor gave to others while this guest wanted to run (`steal` of
/// /proc/stat, all CPUs), milliseconds; `None` off Linux.
fn steal_ms() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let cpu = stat.lines().next()?;
    let steal: f64 = cpu.split_whitespace().nth(8)?.parse().ok()?;
    // USER_HZ is 100 on every Linux this runs on.
    Some(steal * 10.0)
}

fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_default()
}

async fn healthy(addr: std::net::SocketAddr, service: &str) -> Channel {
    let channel = Channel::from_shared(format!("http://{addr}")).unwrap().connect().await.unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
    let request = tonic_health::pb::HealthCheckRequest { service: service.into() };
    let status = health.check(request).await.unwrap().into_inner().status;
    assert_eq!(status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);
    channel
}

/// One result: send-to-receive latency and the service's stage latencies.
struct Sample {
    session: usize,
    sequence: u64,
    keyframe: bool,
    ms: f64,
    stages: v1::StageLatency,
}

/// One keyframe's model work (one magnetic step, one core step) for `n` sessions: as one
/// batched call and as `n` calls, median of 50 rounds each.
fn batching(models: &std::path::Path) {
    use capsule_fusion_service::Models;
    use capsule_fusion_service::engine::run_batch;
    use capsule_fusion_service::session::Step;
    let models = Models::load(models, 8).unwrap();
    let model = models.network(models.default_version()).expect("a network bundle").clone();
    let c = model.config().clone();
    let steps = |n: usize| -> Vec<Step> {
        (0..n)
            .map(|i| Step {
                model: model.clone(),
                state: model.new_state([0.0, 0.0, 0.08, 1.0, 0.0, 0.0, 0.0]).unwrap(),
                magnetic: vec![capsule_model::MagneticInput {
                    position_m: [0.01, 0.0, 0.06],
                    axis: [0.0, 0.0, 1.0],
                    valid: true,
                    dt_s: 0.01,
                    camera_position_m: Some([0.01, 0.0, 0.072]),
                }],
                flow: Some(vec![(500 + i % 20) as f32; c.flow_len()]),
            })
            .collect()
    };
    let median = |mut v: Vec<f64>| {
        v.sort_by(|a, b| a.total_cmp(b));
        v[v.len() / 2]
    };
    println!("model work per keyframe (1 magnetic + 1 core step), {} model, median of 50:", model.version());
    for n in [1usize, 2, 4, 8] {
        let batched = median(
            (0..50)
                .map(|_| {
                    let s = steps(n);
                    let t = Instant::now();
                    run_batch(s);
                    t.elapsed().as_secs_f64() * 1e3
                })
                .collect(),
        );
        let singles = median(
            (0..50)
                .map(|_| {
                    let s = steps(n);
                    let t = Instant::now();
                    for step in s {
                        run_batch(vec![step]);
                    }
                    t.elapsed().as_secs_f64() * 1e3
                })
                .collect(),
        );
        println!("  {n} sessions: one batched call {batched:.3} ms, {n} calls {singles:.3} ms");
    }
}

/// Subscribes `n` watchers to the first running session (the first never reads until the
/// session is over); each task returns how many estimates it got and how its stream ended.
async fn watch(addr: std::net::SocketAddr, n: usize) -> Vec<tokio::task::JoinHandle<(usize, String)>> {
    use capsule_proto::v1::sessions_client::SessionsClient;
    let url = format!("http://{addr}");
    let mut client = SessionsClient::new(Channel::from_shared(url.clone()).unwrap().connect().await.unwrap());
    let running = v1::ListSessionsRequest { status: v1::SessionStatus::Running as i32, ..Default::default() };
    let uid = loop {
        if let Some(s) = client.list_sessions(running.clone()).await.unwrap().into_inner().sessions.pop() {
            break s.uid;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    let mut out = Vec::new();
    for i in 0..n {
        let mut endpoint = Channel::from_shared(url.clone()).unwrap();
        if i == 0 {
            endpoint = endpoint.initial_stream_window_size(Some(1024)).initial_connection_window_size(Some(1024));
        }
        let mut c = SessionsClient::new(endpoint.connect().await.unwrap());
        let mut stream = c.watch_session(v1::WatchSessionRequest { uid: uid.clone() }).await.unwrap().into_inner();
        let running = running.clone();
        out.push(tokio::spawn(async move {
            if i == 0 {
                // Never reads while the session runs.
                while c.list_sessions(running.clone()).await.is_ok_and(|r| !r.into_inner().sessions.is_empty()) {
                    tokio::time::sleep(Duration::from_millis(200)).await;
                }
            }
            let mut got = 0;
            loop {
                match stream.message().await {
                    Ok(Some(_)) => got += 1,
                    Ok(None) => return (got, "the end".to_string()),
                    Err(s) => return (got, format!("{:?}", s.code())),
                }
            }
        }));
    }
    out
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let a = args();
    let models = match &a.models {
        Some(dir) => dir.clone(),
        None => {
            let dir = std::env::temp_dir().join(format!("fusion-bench-models-{}", std::process::id()));
            let weights =
                Weights::random(NetConfig::default_for(Variant::Fusion), Normalization::default(), 1).unwrap();
            capsule_model::write_bundle(&dir, &weights, BundleMeta::default()).unwrap();
            dir
        }
    };
    batching(&models);
    if std::env::var_os("FUSION_BENCH_BATCH_ONLY").is_some() {
        return;
    }
    // Render the session first.
    let spec = SessionSpec { stomach: 2, camera: 1, trajectory: 3, seconds: a.seconds, seed: 9, ..Default::default() };
    let session = Session::new(spec).unwrap();
    let c = session.camera().clone();
    let rig = session.rig().clone();
    let started = Instant::now();
    let mut inputs: Vec<(u64, v1::SessionInput)> = Vec::new();
    let mut frame_count = 0;
    for event in session.events(2) {
        match event.unwrap() {
            SimEvent::Frame(f) => {
                frame_count += 1;
                let frame = v1::Frame {
                    sequence: f.index,
                    timestamp_ns: f.timestamp_ns,
                    encoding: v1::FrameEncoding::Jpeg as i32,
                    width: c.width,
                    height: c.height,
                    data: f.jpeg,
                };
                inputs.push((f.timestamp_ns, v1::SessionInput { input: Some(v1::session_input::Input::Frame(frame)) }));
            }
            SimEvent::Hall(h) => {
                let sample = v1::HallSample {
                    sequence: h.index,
                    timestamp_ns: h.timestamp_ns,
                    values_t: h.reading.values,
                    coil_currents_a: h.reading.currents_a,
                    layout: None,
                };
                inputs.push((
                    h.timestamp_ns,
                    v1::SessionInput { input: Some(v1::session_input::Input::HallSample(sample)) },
                ));
            }
        }
    }
    println!("rendered {frame_count} frames of 640x480 in {:.1} s", started.elapsed().as_secs_f64());
    let start = |id: String| v1::SessionStart {
        session_id: id,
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
        ..Default::default()
    };

    // The chain, service defaults.
    let pre =
        capsule_preprocess_service::serve(capsule_preprocess_service::Config::for_tests(), std::future::pending())
            .await
            .unwrap();
    let mag = capsule_magloc_service::serve(capsule_magloc_service::Config::for_tests(), std::future::pending())
        .await
        .unwrap();
    healthy(pre.local_addr(), "capsule.v1.Preprocess").await;
    healthy(mag.local_addr(), "capsule.v1.MagneticLocalizer").await;
    let mut config = capsule_fusion_service::Config::for_tests(
        format!("http://{}", pre.local_addr()),
        format!("http://{}", mag.local_addr()),
        models,
    );
    config.estimate_every_frame = true;
    config.max_batch = a.max_batch;
    config.max_sessions = a.sessions.max(1);
    if a.store {
        config.data_dir = std::env::temp_dir().join(format!("fusion-bench-store-{}", std::process::id()));
        config.store_url = String::new();
    }
    let fusion = capsule_fusion_service::serve(config, std::future::pending()).await.unwrap();
    let channel = healthy(fusion.local_addr(), "capsule.v1.Fusion").await;
    let client = FusionClient::new(channel).max_encoding_message_size(64 << 20);

    let inputs = Arc::new(inputs);
    let load_before = load_average();
    let steal_before = steal_ms();
    let mut tasks = Vec::new();
    for s in 0..a.sessions {
        let mut client = client.clone();
        let inputs = inputs.clone();
        let first = start(format!("bench-{s}"));
        tasks.push(tokio::spawn(async move {
            let sent: Arc<Mutex<HashMap<u64, Instant>>> = Arc::default();
            let (tx, rx) = mpsc::channel(16);
            tx.send(v1::SessionInput { input: Some(v1::session_input::Input::Start(first)) }).await.unwrap();
            let mut stream = client.localize(ReceiverStream::new(rx)).await.unwrap().into_inner();
            let sender = {
                let sent = sent.clone();
                tokio::spawn(async move {
                    let t0 = tokio::time::Instant::now();
                    for (ts, input) in inputs.iter() {
                        tokio::time::sleep_until(t0 + Duration::from_nanos(*ts)).await;
                        if let Some(v1::session_input::Input::Frame(f)) = &input.input {
                            sent.lock().unwrap().insert(f.sequence, Instant::now());
                        }
                        tx.send(input.clone()).await.unwrap();
                    }
                    tx.send(v1::SessionInput { input: Some(v1::session_input::Input::End(v1::SessionEnd {})) })
                        .await
                        .unwrap();
                })
            };
            let mut samples = Vec::new();
            let mut sources: HashMap<i32, usize> = HashMap::new();
            while let Some(e) = stream.message().await.unwrap() {
                let now = Instant::now();
                if e.error.is_some() {
                    println!("in-band error: {:?}", e.error);
                    continue;
                }
                let Some(t) = sent.lock().unwrap().remove(&e.sequence) else { continue };
                if e.keyframe {
                    *sources.entry(e.source).or_default() += 1;
                }
                samples.push(Sample {
                    session: s,
                    sequence: e.sequence,
                    keyframe: e.keyframe,
                    ms: (now - t).as_secs_f64() * 1e3,
                    stages: e.latency.unwrap_or_default(),
                });
            }
            sender.await.unwrap();
            (samples, sources)
        }));
    }
    let watchers = if a.watchers > 0 { watch(fusion.local_addr(), a.watchers).await } else { Vec::new() };
    let mut all = Vec::new();
    let mut sources: HashMap<i32, usize> = HashMap::new();
    for t in tasks {
        let (s, src) = t.await.unwrap();
        all.extend(s);
        for (k, v) in src {
            *sources.entry(k).or_default() += v;
        }
    }
    for (i, w) in watchers.into_iter().enumerate() {
        let (got, end) = w.await.unwrap();
        println!(
            "watcher {i}{}: {got} estimates, then {end}",
            if i == 0 { " (never reads, 1 KiB window)" } else { "" }
        );
    }
    let load_after = load_average();
    let steal = steal_ms().zip(steal_before).map(|(a, b)| a - b);
    println!(
        "{} session(s) x {frame_count} frames at {:.0} fps, max_batch {}; load average before {load_before}, after {load_after}",
        a.sessions,
        session.frame_rate_hz(),
        a.max_batch
    );
    if let Some(steal) = steal {
        println!("CPU steal (hypervisor) during the run: {steal:.0} ms");
    }
    println!("keyframe estimates by source: {:?}", {
        let mut v: Vec<_> = sources
            .iter()
            .map(|(k, n)| (v1::PoseSource::try_from(*k).map(|s| s.as_str_name()).unwrap_or("?"), *n))
            .collect();
        v.sort();
        v
    });
    let ms = |ns: u64| ns as f64 / 1e6;
    if let Some(path) = &a.csv {
        let mut out = String::from(
            "session,sequence,keyframe,e2e_ms,decode_ms,preprocess_ms,magnetic_ms,inference_ms,total_ms\n",
        );
        for s in &all {
            let l = &s.stages;
            out += &format!(
                "{},{},{},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3}\n",
                s.session,
                s.sequence,
                u8::from(s.keyframe),
                s.ms,
                ms(l.decode_ns),
                ms(l.preprocess_ns),
                ms(l.magnetic_ns),
                ms(l.inference_ns),
                ms(l.total_ns)
            );
        }
        std::fs::write(path, out).unwrap();
    }
    summary("end to end, per frame", all.iter().map(|s| s.ms).collect());
    summary("end to end, per keyframe", all.iter().filter(|s| s.keyframe).map(|s| s.ms).collect());
    summary("end to end, frames between keyframes", all.iter().filter(|s| !s.keyframe).map(|s| s.ms).collect());
    let key: Vec<&Sample> = all.iter().filter(|s| s.keyframe).collect();
    summary("keyframe: decode (server)", key.iter().map(|s| ms(s.stages.decode_ns)).collect());
    summary("keyframe: preprocess (server)", key.iter().map(|s| ms(s.stages.preprocess_ns)).collect());
    summary(
        "keyframe: magnetic fit (server)",
        key.iter().map(|s| ms(s.stages.magnetic_ns)).filter(|v| *v > 0.0).collect(),
    );
    summary(
        "keyframe: inference (server)",
        key.iter().map(|s| ms(s.stages.inference_ns)).filter(|v| *v > 0.0).collect(),
    );
    summary("keyframe: total in fusion (server)", key.iter().map(|s| ms(s.stages.total_ns)).collect());
    summary("frame: total in fusion (server)", all.iter().map(|s| ms(s.stages.total_ns)).collect());
    fusion.shutdown_and_wait().await.unwrap();
    pre.shutdown_and_wait().await.unwrap();
    mag.shutdown_and_wait().await.unwrap();
}
