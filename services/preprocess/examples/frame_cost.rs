//! Where a frame's CPU goes on the served default path, stage by stage, without gRPC: the
//! preprocessing service's per-stream core (`StreamCore`: JPEG decoding, vessel enhancement,
//! keyframe decision, keyframe flow and quantization, and for `ekf-vo` streams the classical VO
//! on the same decoded frame) on one thread, over the frames of a simulated session (the load
//! test's clip by default: stomach 4, camera 1, trajectory 4, seed 7), every frame one after the
//! other as fast as it goes.
//!
//! `cargo run --release -p capsule-preprocess-service --example frame_cost -- [--frames N]
//! [--stomach S --camera C --trajectory T --seed X] [--passes P] [--vo-only] [--dump DIR]`
//!
//! `--dump DIR` writes the frames as `DIR/NNNNN.jpg` for the OpenCV anchor of the same run
//! (`services/preprocess/bench/opencv_anchor.py`).
//!
//! Prints, for the network's stream (no VO) and the `ekf-vo` stream (the VO on), the mean and
//! p50/p99 wall time of each stage and of the whole frame, and the thread's CPU time per frame
//! (from `/proc/thread-self/schedstat`, so a busy machine shows as wall > CPU; on kernels that
//! account it per scheduler tick, as this project's 2-core host does, single frames read as
//! multiples of 4 ms and only the mean is meaningful). The stream
//! configuration is the served one: the service's defaults under the default bundles'
//! `keyframe_threshold_px` of 8.

use std::time::{Duration, Instant};

use anyhow::{Context as _, bail};
use capsule_preprocess_service::config::PipelineDefaults;
use capsule_preprocess_service::convert::pipeline_config;
use capsule_preprocess_service::session::{Outcome, PreprocessSession, StreamCore};
use capsule_proto::v1;

struct Args {
    frames: u64,
    spec: capsule_sim::SessionSpec,
    passes: usize,
    vo_only: bool,
    dump: Option<std::path::PathBuf>,
}

fn parse() -> anyhow::Result<Args> {
    let mut a = Args {
        frames: 300,
        spec: capsule_sim::SessionSpec {
            stomach: 4,
            camera: 1,
            trajectory: 4,
            seed: 7,
            seconds: 1.0,
            frame_rate_hz: None,
            hall_rate_hz: 100.0,
        },
        passes: 2,
        vo_only: false,
        dump: None,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        if flag == "--vo-only" {
            a.vo_only = true;
            continue;
        }
        let value = it.next().with_context(|| format!("{flag} needs a value"))?;
        if flag == "--dump" {
            a.dump = Some(value.into());
            continue;
        }
        let n: u64 = value.parse().with_context(|| format!("{flag} {value} is not a whole number"))?;
        match flag.as_str() {
            "--frames" => a.frames = n.max(2),
            "--stomach" => a.spec.stomach = n as u32,
            "--camera" => a.spec.camera = n as u32,
            "--trajectory" => a.spec.trajectory = n as u32,
            "--seed" => a.spec.seed = n,
            "--passes" => a.passes = n.max(1) as usize,
            other => {
                bail!(
                    "unknown flag {other} (--frames --stomach --camera --trajectory --seed --passes --vo-only --dump)"
                )
            }
        }
    }
    Ok(a)
}

/// The calling thread's CPU time so far.
fn thread_cpu() -> Duration {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next().and_then(|v| v.parse::<u64>().ok()))
        .map_or(Duration::ZERO, Duration::from_nanos)
}

#[derive(Default)]
struct Series(Vec<f64>);

impl Series {
    fn push(&mut self, d: Duration) {
        self.0.push(d.as_secs_f64() * 1e3);
    }
    fn summary(&self) -> String {
        let mut v = self.0.clone();
        if v.is_empty() {
            return "-".into();
        }
        v.sort_by(f64::total_cmp);
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
        format!("mean {mean:6.2}  p50 {:6.2}  p99 {:6.2}", q(0.5), q(0.99))
    }
    fn mean(&self) -> f64 {
        if self.0.is_empty() { 0.0 } else { self.0.iter().sum::<f64>() / self.0.len() as f64 }
    }
}

fn run(frames: &[v1::Frame], camera: &v1::CameraDescription, vo: bool, label: &str) -> anyhow::Result<()> {
    let defaults = PipelineDefaults::default();
    let wire = v1::PreprocessConfig {
        keyframe_threshold_px: Some(8.0),
        classical_vo: vo,
        camera: vo.then(|| camera.clone()),
        ..Default::default()
    };
    let config = pipeline_config(&defaults, Some(&wire)).map_err(anyhow::Error::msg)?;
    let session = PreprocessSession::new(config).map_err(anyhow::Error::msg)?;
    let vo_config = defaults.vo_config().map_err(anyhow::Error::msg)?;
    let mut core = StreamCore::with_vo_config(session, Some(&wire), vo_config).map_err(anyhow::Error::msg)?;
    let names =
        ["decode", "enhance", "decide", "keyframe flow", "quantize", "classical VO", "frame (wall)", "frame (CPU)"];
    let mut series: Vec<Series> = names.iter().map(|_| Series::default()).collect();
    let mut keyframes = 0;
    for (i, frame) in frames.iter().enumerate() {
        let cpu0 = thread_cpu();
        let started = Instant::now();
        let ts = frame.timestamp_ns;
        let mut vo_time = Duration::ZERO;
        let StreamCore { session, vo } = &mut core;
        let mut visit = |plane: &capsule_vision::Plane| {
            if let Some(vo) = vo.as_mut() {
                let t = Instant::now();
                vo.push(ts, plane);
                vo_time = t.elapsed();
            }
        };
        let (answer, outcome) = session.process_visit(&capsule_wire::vision::frame(frame), started, &mut visit);
        let wall = started.elapsed();
        let cpu = thread_cpu().saturating_sub(cpu0);
        if let Some(e) = answer.error {
            bail!("frame {i}: {}", e.message(frame.sequence));
        }
        if answer.is_keyframe
            && let Some(vo) = core.vo.as_mut()
        {
            vo.take();
        }
        let t = match outcome {
            Outcome::First(t) | Outcome::Skip(t) | Outcome::Keyframe(t) => t,
            Outcome::Rejected(r) => bail!("frame {i} rejected: {r}"),
        };
        keyframes += usize::from(matches!(outcome, Outcome::Keyframe(_)));
        if i == 0 {
            continue;
        }
        for (s, d) in series.iter_mut().zip([t.decode, t.enhance, t.decide, t.flow, t.quantize, vo_time, wall, cpu]) {
            s.push(d);
        }
    }
    println!("{label}: {} frames timed, {keyframes} keyframes", frames.len() - 1);
    for (name, s) in names.iter().zip(&series) {
        if *name == "classical VO" && !vo {
            continue;
        }
        println!("  {name:<14} {} ms", s.summary());
    }
    let parts: f64 = series[..6].iter().map(Series::mean).sum();
    println!("  stages sum to {parts:.2} ms of the {:.2} ms mean frame", series[6].mean());
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let args = parse()?;
    let mut spec = args.spec;
    // `validate` gives the frame rate the session will use (the camera's own).
    spec.seconds = args.frames as f64 / spec.validate()? + 0.5;
    let session = capsule_sim::Session::new(spec.clone())?;
    let t = Instant::now();
    let c = session.camera();
    let camera = v1::CameraDescription {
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
        camera_from_magnet: None,
    };
    let mut frames = Vec::new();
    for k in 0..args.frames.min(session.frame_count()) {
        let f = session.frame(k)?;
        frames.push(v1::Frame {
            sequence: k,
            timestamp_ns: f.timestamp_ns,
            encoding: v1::FrameEncoding::Jpeg as i32,
            width: c.width,
            height: c.height,
            data: f.jpeg,
        });
    }
    let bytes = frames.iter().map(|f| f.data.len()).sum::<usize>() / frames.len().max(1);
    println!(
        "stomach {} camera {} trajectory {} seed {}: {} {}x{} JPEG frames (mean {bytes} bytes), rendered in {:.1} s",
        spec.stomach,
        spec.camera,
        spec.trajectory,
        spec.seed,
        frames.len(),
        c.width,
        c.height,
        t.elapsed().as_secs_f64()
    );
    if let Some(dir) = &args.dump {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        for f in &frames {
            let path = dir.join(format!("{:05}.jpg", f.sequence));
            std::fs::write(&path, &f.data).with_context(|| format!("writing {}", path.display()))?;
        }
        println!("wrote {} frames to {}", frames.len(), dir.display());
    }
    for pass in 1..=args.passes {
        println!("pass {pass}");
        if !args.vo_only {
            run(&frames, &camera, false, "network stream (no VO)")?;
        }
        run(&frames, &camera, true, "ekf-vo stream (classical VO on)")?;
    }
    Ok(())
}
