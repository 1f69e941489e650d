//! Per-frame latency of the whole preprocessing path over loopback gRPC: one `Process` stream,
//! 640x480 JPEG frames rendered by `capsule-sim`, one frame in flight at a time (send, wait for
//! its `FrameFeatures`, send the next), so each figure is one frame's full path: gRPC encode,
//! loopback, decode, JPEG decoding, vessel enhancement, keyframe decision, flow and
//! quantization when a keyframe, and the answer back.
//!
//! `cargo run --release -p capsule-preprocess-service --example preprocess_bench [-- FRAMES]`
//!
//! Two runs: the service's defaults (tau 20 px: most frames of a 30 fps session are not
//! keyframes), and tau 0 (every frame a keyframe: full-resolution flow and quantization each
//! time, the worst case).

use std::time::{Duration, Instant};

use anyhow::Context as _;
use capsule_preprocess_service::Config;
use capsule_proto::v1;
use capsule_proto::v1::preprocess_client::PreprocessClient;
use capsule_service::metrics::Registry;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;

const DEFAULT_FRAMES: u64 = 200;
const WARM_UP: u64 = 5;

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

async fn run(
    client: &mut PreprocessClient<Channel>,
    frames: &[v1::Frame],
    settings: Option<v1::PreprocessConfig>,
    label: &str,
) -> anyhow::Result<()> {
    let registry = Registry::new("bench");
    let round_trip = registry.histogram("round_trip", "");
    let server_total = registry.histogram("server_total", "");
    let decode = registry.histogram("decode", "");
    let preprocess = registry.histogram("preprocess", "");
    let (tx, rx) = mpsc::channel(1);
    let mut answers = client.process(ReceiverStream::new(rx)).await?.into_inner();
    if let Some(c) = settings {
        tx.send(v1::PreprocessInput { input: Some(v1::preprocess_input::Input::Config(c)) }).await?;
    }
    let mut keyframes = 0;
    for (i, f) in frames.iter().enumerate() {
        let started = Instant::now();
        tx.send(v1::PreprocessInput { input: Some(v1::preprocess_input::Input::Frame(f.clone())) }).await?;
        let a = answers.message().await?.context("the stream ended early")?;
        let elapsed = started.elapsed();
        anyhow::ensure!(a.error.is_none(), "frame {i}: {:?}", a.error);
        keyframes += u64::from(a.is_keyframe);
        if i as u64 >= WARM_UP {
            round_trip.record(elapsed);
            let l = a.latency.unwrap_or_default();
            server_total.record(Duration::from_nanos(l.total_ns));
            decode.record(Duration::from_nanos(l.decode_ns));
            preprocess.record(Duration::from_nanos(l.preprocess_ns));
        }
    }
    drop(tx);
    anyhow::ensure!(answers.message().await?.is_none(), "an answer too many");
    let (rt, st, de, pp) = (round_trip.snapshot(), server_total.snapshot(), decode.snapshot(), preprocess.snapshot());
    println!("{label}: {} frames timed ({keyframes} keyframes of {})", rt.count, frames.len());
    println!("  round trip (client)   p50 {:6.2} ms  p99 {:6.2} ms  max {:6.2} ms", ms(rt.p50), ms(rt.p99), ms(rt.max));
    println!("  server total          p50 {:6.2} ms  p99 {:6.2} ms", ms(st.p50), ms(st.p99));
    println!("  decode (JPEG)         p50 {:6.2} ms  p99 {:6.2} ms", ms(de.p50), ms(de.p99));
    println!("  preprocess            p50 {:6.2} ms  p99 {:6.2} ms", ms(pp.p50), ms(pp.p99));
    Ok(())
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let count: u64 = match std::env::args().nth(1) {
        Some(a) => a.parse().context("the argument is the number of frames")?,
        None => DEFAULT_FRAMES,
    };
    let t = Instant::now();
    let spec = capsule_sim::SessionSpec { seconds: count as f64 / 30.0 + 1.0, ..Default::default() };
    let session = capsule_sim::Session::new(spec)?;
    let mut frames = Vec::new();
    for k in 0..count {
        let f = session.frame(k)?;
        frames.push(v1::Frame {
            sequence: k,
            timestamp_ns: f.timestamp_ns,
            encoding: v1::FrameEncoding::Jpeg as i32,
            width: 640,
            height: 480,
            data: f.jpeg,
        });
    }
    let mean_bytes = frames.iter().map(|f| f.data.len()).sum::<usize>() / frames.len().max(1);
    println!("rendered {count} 640x480 JPEG frames (mean {mean_bytes} bytes) in {:.1} s", t.elapsed().as_secs_f64());

    let handle = capsule_preprocess_service::serve(
        Config { server: capsule_service::ServerArgs::loopback_any_port(false), ..Config::default() },
        std::future::pending(),
    )
    .await?;
    let channel = Channel::from_shared(format!("http://{}", handle.local_addr()))?.connect().await?;
    let mut client = PreprocessClient::new(channel);
    run(&mut client, &frames, None, "defaults (tau 20 px, output 160x120, 1024 bins)").await?;
    let every = v1::PreprocessConfig { keyframe_threshold_px: Some(0.0), ..Default::default() };
    run(&mut client, &frames, Some(every), "every frame a keyframe (tau 0)").await?;
    handle.shutdown_and_wait().await?;
    Ok(())
}
