//! `capsule demo`: the whole system on one machine, nothing to set up.
//!
//! 1. Finds the default model bundles (fusion and DVO) in `models/`.
//! 2. Simulates a held-out session (a stomach of the data set's test split).
//! 3. Starts preprocess, magloc and fusion in this process on loopback ports.
//! 4. Streams the session through `Fusion.Localize` at 30 fps as a remote client would (the
//!    fusion model), then again naming no model (the service's default, the magnetic Kalman
//!    filter) and with the DVO model, and the Hall samples through `MagneticLocalizer.Track` for
//!    the magnetic-only baseline.
//! 5. Prints the ATE of each against the ground truth and the fused session's end-to-end
//!    latency; writes the session file (inputs, ground truth, fused estimates), TUM files and a
//!    plot into the output directory.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context as _, bail};
use capsule_cluster::client::{self, Pacing, ReceivedEstimate, StreamOptions, StreamReport};
use capsule_cluster::eval::{self, Ate, LatencyStats, ms};
use capsule_cluster::models::{self, Bundles};
use capsule_cluster::{Cluster, ClusterConfig, RecordedSession, magnetic};
use capsule_geometry::Pose;
use capsule_proto::v1;
use capsule_proto::v1::fusion_client::FusionClient;
use capsule_proto::v1::magnetic_localizer_client::MagneticLocalizerClient;
use capsule_record::pose_from_proto;
use capsule_sim::SessionSpec;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use crate::plot::{Series, write_plot};
use crate::stream::{source_name, write_poses_tum};

/// What to run when `models/` has no bundles.
const TRAIN_HINT: &str = "the trained default bundles are committed under models/ in the repository; if your copy \
lacks them, train them: `capsule dataset --out data/sim && capsule train --data data/sim --out models --variant fusion \
&& capsule train --data data/sim --out models --variant dvo` (the README has the exact command of the defaults), or \
run `capsule demo --random-weights` to see the whole chain work with untrained networks (its errors are then \
meaningless)";

#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Output directory (created): session file, TUM trajectories, plot, summary.
    #[arg(long, default_value = "demo-out")]
    out: PathBuf,
    /// Model registry directory with the fusion and DVO bundles (default: `models/` here, else
    /// the repository's).
    #[arg(long, env = "CAPSULE_MODELS_DIR")]
    models: Option<PathBuf>,
    /// Use freshly generated random-weights bundles instead of the trained ones: checks the
    /// plumbing; the estimates are meaningless.
    #[arg(long, conflicts_with = "models")]
    random_weights: bool,
    /// Length of the simulated session, seconds.
    #[arg(long, default_value_t = 15.0)]
    seconds: f64,
    /// Stomach of the simulated session (the data set's test split holds stomach 4).
    #[arg(long, default_value_t = 4)]
    stomach: u32,
    /// Camera of the simulated session (0-3).
    #[arg(long, default_value_t = 1)]
    camera: u32,
    /// Trajectory level, 1 (slow) to 6 (fast, combined motion).
    #[arg(long, default_value_t = 4)]
    trajectory: u32,
    /// Seed of the simulated session (the data set's sessions use seeds below 1000).
    #[arg(long, default_value_t = 4242)]
    seed: u64,
    /// Stream as fast as the cluster accepts instead of at the camera's 30 fps (the latency
    /// then includes queueing).
    #[arg(long)]
    fast: bool,
    /// Rendering threads (default: every core).
    #[arg(long)]
    threads: Option<usize>,
}

fn bar(len: u64, template: &str, message: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    if let Ok(style) = ProgressStyle::with_template(template) {
        bar.set_style(style.progress_chars("=> "));
    }
    bar.set_message(message.to_string());
    bar
}

/// The repository's `models/` (for `cargo run` from anywhere in a checkout), else `./models`.
fn default_models_dir() -> PathBuf {
    let here = PathBuf::from("models");
    if here.is_dir() {
        return here;
    }
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models");
    if repo.is_dir() { repo } else { here }
}

/// The newest valid fusion and DVO bundle versions in `dir`.
fn find_bundles(dir: &Path) -> anyhow::Result<Bundles> {
    let (bundles, invalid) = models::find(dir)?;
    for bad in invalid {
        eprintln!("warning: skipping an invalid bundle: {bad}");
    }
    bundles.with_context(|| format!("{} has no fusion and DVO bundles: {TRAIN_HINT}", dir.display()))
}

/// One row of the results table.
#[derive(Debug, Serialize)]
struct Row {
    estimate: String,
    model_version: Option<String>,
    ate_translation_mm: Option<f64>,
    ate_rotation_deg: Option<f64>,
    /// The rotation error split about the magnet's axis.
    ate_tilt_deg: Option<f64>,
    ate_roll_deg: Option<f64>,
    poses: usize,
}

#[derive(Debug, Serialize)]
struct Summary {
    session: String,
    frames: usize,
    hall_samples: usize,
    keyframe_poses: usize,
    results: Vec<Row>,
    latency_p50_ms: Option<f64>,
    latency_p99_ms: Option<f64>,
    latency_max_ms: Option<f64>,
    keyframe_latency_p50_ms: Option<f64>,
    keyframe_latency_p99_ms: Option<f64>,
    realtime: bool,
    max_send_lag_ms: f64,
    in_band_errors: usize,
}

fn row(name: &str, version: Option<&str>, ate: Option<Ate>, split: Option<(f64, f64)>, poses: usize) -> Row {
    Row {
        estimate: name.into(),
        model_version: version.map(str::to_string),
        ate_translation_mm: ate.map(|a| a.translation_rmse_m * 1e3),
        ate_rotation_deg: ate.map(|a| a.rotation_rmse_deg),
        ate_tilt_deg: split.map(|s| s.0),
        ate_roll_deg: split.map(|s| s.1),
        poses,
    }
}

/// The table's name of a served model version.
fn estimate_name(version: &str) -> String {
    if version == "magnetic-kalman" {
        "magnetic Kalman filter".into()
    } else if version == "ekf-vo" {
        "classical VO + magnetic EKF".into()
    } else if version.ends_with("+ekf") {
        "EKF: fits + fused network's motion".into()
    } else if version.starts_with("dvo-") {
        "DVO (vision only)".into()
    } else {
        format!("model {version}")
    }
}

fn ensure_ok(what: &str, report: &StreamReport) -> anyhow::Result<()> {
    if let Err(status) = &report.status {
        bail!("the {what} session ended with {:?}: {}", status.code(), status.message());
    }
    Ok(())
}

pub fn run(args: DemoArgs, runtime: &tokio::runtime::Runtime) -> anyhow::Result<()> {
    let started = Instant::now();
    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    let (models_dir, bundles) = if args.random_weights {
        let dir = args.out.join("random-models");
        let bundles = models::write_random(&dir, 1)?;
        eprintln!(
            "[1/5] random-weights bundles in {} (plumbing check: the errors below are meaningless)",
            dir.display()
        );
        (dir, bundles)
    } else {
        let dir = args.models.clone().unwrap_or_else(default_models_dir);
        let bundles = find_bundles(&dir)?;
        eprintln!("[1/5] models from {}: {} and {}", dir.display(), bundles.fusion, bundles.dvo);
        (dir, bundles)
    };
    let (fusion_version, dvo_version) = (bundles.fusion, bundles.dvo);

    let spec = SessionSpec {
        stomach: args.stomach,
        camera: args.camera,
        trajectory: args.trajectory,
        seconds: args.seconds,
        seed: args.seed,
        frame_rate_hz: None,
        hall_rate_hz: 100.0,
    };
    let frames = spec.frame_count()?;
    let session_id = format!("demo-s{}-c{}-t{}-{}", spec.stomach, spec.camera, spec.trajectory, spec.seed);
    eprintln!(
        "[2/5] simulating a held-out session: stomach {}, camera {}, trajectory level {}, {} s ({frames} frames)",
        spec.stomach, spec.camera, spec.trajectory, spec.seconds
    );
    let threads = args.threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())).max(1);
    let progress = bar(frames, "      [{bar:30}] {pos}/{len} frames, {per_sec}, eta {eta}", "");
    let session = RecordedSession::simulate(spec, &session_id, threads, &mut || progress.inc(1))?;
    progress.finish_and_clear();
    let first_frame = session.frames().next().context("the simulated session has no frames")?;
    let initial = session.truth_at(first_frame.timestamp_ns).context("no ground truth at the first frame")?;
    let frame_count = session.frames().count();
    let hall_count = session.hall_samples().count();

    let result = runtime.block_on(async {
        // Every frame answered: the latency is measured per frame, as a client sees it.
        let config = ClusterConfig {
            estimate_every_frame: true,
            ..ClusterConfig::loopback(models_dir.clone(), args.out.join("recordings"))
        };
        let cluster = Cluster::start(&config).await?;
        eprintln!(
            "[3/5] cluster in this process: fusion {}, preprocess {}, magloc {}",
            cluster.fusion_url(),
            cluster.preprocess_url(),
            cluster.magloc_url()
        );
        let outcome = run_sessions(&args, &cluster, &session, &initial, &fusion_version, &dvo_version).await;
        cluster.shutdown_and_wait().await?;
        outcome
    })?;
    let Outcome { fused, default, dvo, filters, fits: magnetic_fits } = result;
    ensure_ok("fused", &fused)?;
    ensure_ok("default-model", &default)?;
    ensure_ok("DVO", &dvo)?;
    for (version, report) in &filters {
        ensure_ok(version, report)?;
    }
    // What a session naming no model got (`capsule serve --default-model`).
    let default_version = default
        .poses()
        .map(|p| p.estimate.model_version.clone())
        .next()
        .context("the default-model session returned no pose")?;

    // The figures.
    let truth_at = |t: u64| session.truth_at(t);
    let fused_poses = eval::poses_of(fused.estimates.iter().map(|e| &e.estimate));
    let dvo_poses = eval::poses_of(dvo.estimates.iter().map(|e| &e.estimate));
    let default_poses = eval::poses_of(default.estimates.iter().map(|e| &e.estimate));
    let camera_from_magnet = session
        .header
        .camera
        .camera_from_magnet
        .as_ref()
        .and_then(pose_from_proto)
        .context("the session has no hand-eye calibration")?;
    let magnetic_track = magnetic::camera_track(&magnetic_fits, &camera_from_magnet, Some(&initial));
    // The magnetic-only estimate at each keyframe the fused session answered: the latest fit.
    let keyframe_times: Vec<u64> = fused_poses.iter().map(|(t, _)| *t).collect();
    let magnetic_poses = magnetic::latest_at(&magnetic_track, &keyframe_times);
    let fused_ate = eval::ate(&fused_poses, truth_at);
    let magnetic_ate = eval::ate(&magnetic_poses, truth_at);
    let dvo_ate = eval::ate(&dvo_poses, truth_at);
    let default_ate = eval::ate(&default_poses, truth_at);
    // The rotation error split about the magnet's axis: tilt (observed by every fit) and roll
    // (unobservable magnetically; carried from the initial pose).
    let magnet_axis = nalgebra::Unit::new_normalize(camera_from_magnet.rotation * nalgebra::Vector3::z());
    let split = |poses: &[(u64, Pose)]| eval::tilt_roll(poses, truth_at, &magnet_axis);
    let latency = LatencyStats::of(&fused.latencies());
    let keyframe_latency = LatencyStats::of(&fused.keyframe_latencies());
    let errors: Vec<&v1::InBandError> = fused.errors().collect();

    // The files.
    eprintln!("[5/5] writing {}", args.out.display());
    let mcap = args.out.join("session.mcap");
    let fused_estimates: Vec<v1::PoseEstimate> = fused.estimates.iter().map(|e| e.estimate.clone()).collect();
    session.write(&mcap, &fused_estimates)?;
    let truth_poses: Vec<(u64, Pose)> =
        session.frames().filter_map(|f| Some((f.timestamp_ns, session.truth_at(f.timestamp_ns)?))).collect();
    for (name, poses) in [
        ("groundtruth.tum", &truth_poses),
        ("fused.tum", &fused_poses),
        ("magnetic.tum", &magnetic_poses),
        ("dvo.tum", &dvo_poses),
        ("default.tum", &default_poses),
    ] {
        if !poses.is_empty() {
            write_poses_tum(&args.out.join(name), poses)?;
        }
    }
    let positions = |poses: &[(u64, Pose)]| -> Vec<[f64; 3]> {
        poses.iter().map(|(_, p)| [p.translation.x, p.translation.y, p.translation.z]).collect()
    };
    let label = |name: &str, ate: Option<Ate>| match ate {
        Some(a) => format!("{name} {:.1} mm", a.translation_rmse_m * 1e3),
        None => name.to_string(),
    };
    let plot = args.out.join("trajectories.png");
    write_plot(
        &plot,
        &format!("{session_id}: camera positions, ATE in the legend"),
        &[
            Series { label: "ground truth".into(), color: [20, 20, 20], points: positions(&truth_poses) },
            Series {
                label: label(&format!("{default_version} (default)"), default_ate),
                color: [30, 150, 60],
                points: positions(&default_poses),
            },
            Series { label: label("fused network", fused_ate), color: [0, 100, 220], points: positions(&fused_poses) },
            Series {
                label: label("magnetic only", magnetic_ate),
                color: [230, 120, 0],
                points: positions(&magnetic_poses),
            },
            Series { label: label("DVO", dvo_ate), color: [200, 30, 40], points: positions(&dvo_poses) },
        ],
    )?;
    let default_name = if default_version == fusion_version {
        "served default: fused network".to_string()
    } else {
        format!("served default: {}", estimate_name(&default_version))
    };
    let mut rows =
        vec![row(&default_name, Some(&default_version), default_ate, split(&default_poses), default_poses.len())];
    if default_version != fusion_version {
        rows.push(row("fused network", Some(&fusion_version), fused_ate, split(&fused_poses), fused_poses.len()));
    }
    // The other filters the service serves (the default's row is above).
    for (version, report) in filters.iter().filter(|(v, _)| *v != default_version) {
        let poses = eval::poses_of(report.estimates.iter().map(|e| &e.estimate));
        let ate = eval::ate(&poses, truth_at);
        rows.push(row(&estimate_name(version), Some(version), ate, split(&poses), poses.len()));
    }
    rows.push(row("magnetic only (latest fit)", None, magnetic_ate, split(&magnetic_poses), magnetic_poses.len()));
    rows.push(row("DVO (vision only)", Some(&dvo_version), dvo_ate, split(&dvo_poses), dvo_poses.len()));
    let summary = Summary {
        session: session_id.clone(),
        frames: frame_count,
        hall_samples: hall_count,
        keyframe_poses: fused_poses.len(),
        latency_p50_ms: latency.map(|l| ms(l.p50)),
        latency_p99_ms: latency.map(|l| ms(l.p99)),
        latency_max_ms: latency.map(|l| ms(l.max)),
        keyframe_latency_p50_ms: keyframe_latency.map(|l| ms(l.p50)),
        keyframe_latency_p99_ms: keyframe_latency.map(|l| ms(l.p99)),
        realtime: !args.fast,
        max_send_lag_ms: ms(fused.max_send_lag),
        in_band_errors: errors.len(),
        results: rows,
    };
    let summary_path = args.out.join("summary.json");
    std::fs::write(&summary_path, serde_json::to_string_pretty(&summary)?)
        .with_context(|| format!("cannot write {}", summary_path.display()))?;

    // The table.
    println!();
    println!(
        "capsule demo: {session_id}, {frame_count} frames, {hall_count} Hall samples, {} keyframe poses",
        fused_poses.len()
    );
    if args.random_weights {
        println!("(random-weights models: the fused and DVO errors are meaningless; the plumbing is what ran)");
    }
    println!();
    println!("| estimate | model | ATE translation (mm) | ATE rotation (deg) | tilt (deg) | roll (deg) | poses |");
    println!("| --- | --- | --- | --- | --- | --- | --- |");
    for r in &summary.results {
        let f = |v: Option<f64>, d: usize| v.map_or_else(|| "-".into(), |v| format!("{v:.d$}"));
        println!(
            "| {} | {} | {} | {} | {} | {} | {} |",
            r.estimate,
            r.model_version.as_deref().unwrap_or("-"),
            f(r.ate_translation_mm, 2),
            f(r.ate_rotation_deg, 2),
            f(r.ate_tilt_deg, 2),
            f(r.ate_roll_deg, 2),
            r.poses
        );
    }
    println!(
        "tilt: the magnet axis' direction, which every 5-DoF magnetic fit observes; roll: the turn about it, which \
         magnetics cannot observe (here carried from the initial pose by continuity, and by vision in ekf-vo and the networks)."
    );
    println!(
        "The service serves {default_version} by default: the most accurate method measured on the held-out \
         sessions (models/README.md; ekf-vo: the classical VO's rotation and direction weighed with the fits); the \
         fusion network does not beat it yet. Ask for a model by name with `model_version`, or change the default \
         with `capsule serve --default-model`."
    );
    println!();
    println!(
        "end-to-end latency, client send -> pose received ({}):",
        if args.fast { "as fast as possible: includes queueing" } else { "one session at 30 fps" }
    );
    for (what, l) in [("every frame", latency), ("keyframes", keyframe_latency)] {
        match l {
            Some(l) => println!(
                "  {what:<12} p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms over {} poses",
                ms(l.p50),
                ms(l.p99),
                ms(l.max),
                l.count
            ),
            None => println!("  {what:<12} no poses came back"),
        }
    }
    if !args.fast && fused.max_send_lag > Duration::from_millis(100) {
        println!(
            "note: the chain did not keep up with 30 fps on this machine (sends fell up to {:.0} ms behind)",
            ms(fused.max_send_lag)
        );
    }
    let mut sources = std::collections::BTreeMap::<&str, usize>::new();
    for p in fused.poses().filter(|p| p.estimate.keyframe) {
        *sources.entry(source_name(p.estimate.source)).or_default() += 1;
    }
    println!(
        "fused session keyframe estimates by source: {}; in-band errors: {}",
        sources.iter().map(|(k, v)| format!("{v} {k}")).collect::<Vec<_>>().join(", "),
        errors.len()
    );
    for e in errors.iter().take(5) {
        println!("  {}", e.message);
    }
    println!(
        "wrote {} (Foxglove / mcap CLI), {}, groundtruth/default/fused/magnetic/dvo .tum, {} in {:.0} s",
        mcap.display(),
        plot.display(),
        summary_path.display(),
        started.elapsed().as_secs_f64()
    );
    println!("compare yourself: capsule traj ape {0}/groundtruth.tum {0}/fused.tum", args.out.display());
    println!(
        "the demo's sessions are in the session store: capsule sessions --db {} list",
        capsule_store::Store::default_url(&args.out.join("recordings"))
    );
    Ok(())
}

/// The demo's streams: the fusion network at 30 fps, the service's default (a session naming no
/// model), DVO, and the magnetic fits straight from `MagneticLocalizer.Track`.
struct Outcome {
    fused: StreamReport,
    default: StreamReport,
    dvo: StreamReport,
    /// `magnetic-kalman` and the EKF over the fusion bundle, by version.
    filters: Vec<(String, StreamReport)>,
    fits: Vec<v1::MagneticPose>,
}

async fn run_sessions(
    args: &DemoArgs,
    cluster: &Cluster,
    session: &RecordedSession,
    initial: &Pose,
    fusion_version: &str,
    dvo_version: &str,
) -> anyhow::Result<Outcome> {
    let channel = client::connect(&cluster.fusion_url()).await?;
    let mut fusion = FusionClient::new(channel)
        .max_decoding_message_size(capsule_service::DEFAULT_MAX_MESSAGE_BYTES)
        .max_encoding_message_size(capsule_service::DEFAULT_MAX_MESSAGE_BYTES);
    let last_frame = session.frames().last().map_or(0, |f| f.sequence);
    let template = "      [{bar:30}] frame {pos}/{len} {msg}";

    let pacing = if args.fast { Pacing::AsFastAsPossible } else { Pacing::RealTime { speed: 1.0 } };
    eprintln!(
        "[4/5] streaming through Fusion.Localize with {fusion_version}{}",
        if args.fast { ", as fast as possible" } else { ", at 30 fps" }
    );
    let fused = stream_one(&mut fusion, session, initial, fusion_version, pacing, last_frame, template).await;

    eprintln!(
        "      again with the service's default model, {dvo_version}, magnetic-kalman and {fusion_version}+ekf (as \
         fast as possible), and the Hall samples through MagneticLocalizer.Track"
    );
    let magloc = client::connect(&cluster.magloc_url()).await?;
    let mut magloc = MagneticLocalizerClient::new(magloc);
    let (mut fusion2, mut fusion3, mut fusion4) = (fusion.clone(), fusion.clone(), fusion.clone());
    let ekf = format!("{fusion_version}+ekf");
    let fast = Pacing::AsFastAsPossible;
    let (default, dvo, kalman, odometry, fits) = tokio::join!(
        stream_one(&mut fusion2, session, initial, "", fast, last_frame, template),
        stream_one(&mut fusion, session, initial, dvo_version, fast, last_frame, template),
        stream_one(&mut fusion3, session, initial, "magnetic-kalman", fast, last_frame, template),
        stream_one(&mut fusion4, session, initial, &ekf, fast, last_frame, template),
        client::track_magnetic(&mut magloc, session.track_start(), session.hall_samples().cloned().collect()),
    );
    let filters = vec![("magnetic-kalman".to_string(), kalman), (ekf, odometry)];
    Ok(Outcome { fused, default, dvo, filters, fits: fits? })
}

async fn stream_one(
    fusion: &mut FusionClient<tonic::transport::Channel>,
    session: &RecordedSession,
    initial: &Pose,
    version: &str,
    pacing: Pacing,
    last_frame: u64,
    template: &str,
) -> StreamReport {
    // Session ids take [A-Za-z0-9._-]: `<bundle>+ekf` becomes `<bundle>-ekf`.
    let model = if version.is_empty() { "default".to_string() } else { version.replace('+', "-") };
    let id = format!("{}-{model}", session.session_id("demo"));
    let start = session.start_message(&id, version, Some(initial), false);
    let options = StreamOptions { pacing, ..StreamOptions::default() };
    let progress = bar(last_frame + 1, template, "");
    let mut poses = 0u64;
    let mut on_estimate = |e: &ReceivedEstimate| {
        if !e.is_error() {
            poses += 1;
            progress.set_position(e.estimate.sequence + 1);
            progress.set_message(format!("{poses} poses"));
        }
    };
    let report = client::stream_session(fusion, start, session.inputs.clone(), &options, &mut on_estimate).await;
    progress.finish_and_clear();
    report
}
