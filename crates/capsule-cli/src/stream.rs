//! `capsule stream`: a remote client of a running cluster. Streams a recorded session (its
//! header becomes the `start` message) to `Fusion.Localize`, writes the returned trajectory as
//! TUM, and prints the end-to-end latency and every in-band error.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context as _, bail};
use capsule_cluster::client::{self, Pacing, StreamOptions};
use capsule_cluster::eval::{self, LatencyStats, ms};
use capsule_cluster::{Input, session};
use capsule_geometry::{Pose, StampedPose, Trajectory, write_tum};
use capsule_proto::v1;
use capsule_proto::v1::fusion_client::FusionClient;
use capsule_record::{SessionEvent, SessionReader};
use clap::Args;

#[derive(Debug, Args)]
pub struct StreamArgs {
    /// URL of the Fusion service (`capsule serve` prints it).
    #[arg(long, env = "CAPSULE_SERVER", default_value = "http://127.0.0.1:50051")]
    server: String,
    /// The session file (MCAP, from `capsule simulate` or a recording).
    session: PathBuf,
    /// Output TUM trajectory of the returned poses (camera -> world).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Send at the session's own pace (its timestamps) instead of as fast as the cluster takes
    /// inputs; the latency then measures the chain, not its queues.
    #[arg(long)]
    realtime: bool,
    /// Playback speed with --realtime (2: twice real time).
    #[arg(long, default_value_t = 1.0, requires = "realtime")]
    speed: f64,
    /// Model bundle version (default: the service's default model).
    #[arg(long, default_value = "")]
    model_version: String,
    /// Session id sent in `start` (default: the file's, else its name).
    #[arg(long)]
    session_id: Option<String>,
    /// Ask the service to record the session in its data directory.
    #[arg(long)]
    record: bool,
    /// The patient this session belongs to, as the hospital identifies them (stored with the
    /// session for `capsule sessions`, never logged).
    #[arg(long, env = "CAPSULE_PATIENT_ID")]
    patient_id: Option<String>,
    /// The procedure (examination) identifier.
    #[arg(long, env = "CAPSULE_PROCEDURE_ID")]
    procedure_id: Option<String>,
    /// Send the file's ground-truth pose at the first frame as the initial pose (else the
    /// service starts from the first magnetic fit).
    #[arg(long)]
    initial_pose_from_truth: bool,
    /// Give up when the service sends nothing for this long, seconds.
    #[arg(long, default_value_t = 30.0)]
    idle_timeout: f64,
    /// File holding the bearer token to present (its first line), for a service started with
    /// `--auth-tokens` (`capsule token new` issues one).
    #[arg(long, env = "CAPSULE_TOKEN_FILE")]
    token_file: Option<PathBuf>,
    /// CA certificate (PEM) the server's certificate chains to, for an `https://` server
    /// (`capsule certs` makes `ca.pem`).
    #[arg(long, env = "CAPSULE_CA")]
    ca: Option<PathBuf>,
    /// Client certificate and key (PEM) for a server requiring mutual TLS.
    #[arg(long, env = "CAPSULE_CLIENT_CERT", requires = "key")]
    cert: Option<PathBuf>,
    #[arg(long, env = "CAPSULE_CLIENT_KEY", requires = "cert")]
    key: Option<PathBuf>,
    /// In-band errors printed one by one (the rest are counted).
    #[arg(long, default_value_t = 20)]
    max_errors_shown: usize,
    /// Resume the session this token was given for (printed by an earlier `capsule stream`
    /// against a fusion service with `--resume-dir`), after its replica died: the file is
    /// streamed again and the service skips what it had already answered.
    #[arg(long, env = "CAPSULE_RESUME_TOKEN")]
    resume_token: Option<String>,
}

/// What reading the file alongside the stream collected.
#[derive(Debug, Default)]
struct Collected {
    truth: Vec<(u64, Pose)>,
    error: Option<String>,
}

/// The session file's frames and samples, read lazily (memory stays bounded for any file
/// size); ground truth and the first read error are kept aside.
struct LazyInputs {
    reader: SessionReader<std::fs::File>,
    collected: Arc<Mutex<Collected>>,
}

impl Iterator for LazyInputs {
    type Item = Input;

    fn next(&mut self) -> Option<Input> {
        loop {
            match self.reader.next()? {
                Ok(SessionEvent::Frame(f)) => return Some(Input::Frame(f)),
                Ok(SessionEvent::Hall(h)) => return Some(Input::Hall(h)),
                Ok(SessionEvent::CameraTruth { timestamp_ns, pose }) => {
                    if let Ok(mut c) = self.collected.lock() {
                        c.truth.push((timestamp_ns, pose));
                    }
                }
                Ok(_) => {}
                Err(e) => {
                    if let Ok(mut c) = self.collected.lock() {
                        c.error = Some(e.to_string());
                    }
                    return None;
                }
            }
        }
    }
}

/// The first ground-truth camera pose of a session file, if it has one before its second frame.
fn first_truth(path: &Path) -> anyhow::Result<Option<Pose>> {
    let reader = SessionReader::open(path)?;
    let mut frames = 0;
    for event in reader {
        match event? {
            SessionEvent::CameraTruth { pose, .. } => return Ok(Some(pose)),
            SessionEvent::Frame(_) => {
                frames += 1;
                if frames > 1 {
                    return Ok(None);
                }
            }
            _ => {}
        }
    }
    Ok(None)
}

pub fn source_name(source: i32) -> &'static str {
    match v1::PoseSource::try_from(source) {
        Ok(v1::PoseSource::Fused) => "fused",
        Ok(v1::PoseSource::VisionOnly) => "vision-only",
        Ok(v1::PoseSource::MagneticOnly) => "magnetic-only",
        Ok(v1::PoseSource::Initial) => "initial",
        _ => "unspecified",
    }
}

/// Writes `poses` (timestamp ns, camera -> world) as a TUM file.
pub fn write_poses_tum(path: &Path, poses: &[(u64, Pose)]) -> anyhow::Result<()> {
    let stamped = poses.iter().map(|(t, p)| StampedPose { timestamp_s: *t as f64 * 1e-9, pose: *p }).collect();
    let trajectory = Trajectory::new(stamped).context("the poses do not form a trajectory")?;
    write_tum(&trajectory, path).with_context(|| format!("cannot write {}", path.display()))
}

pub fn run(args: StreamArgs, runtime: &tokio::runtime::Runtime) -> anyhow::Result<()> {
    if !(args.speed.is_finite() && args.speed > 0.0) {
        bail!("--speed must be positive, got {}", args.speed);
    }
    if !(args.idle_timeout.is_finite() && args.idle_timeout > 0.0) {
        bail!("--idle-timeout must be positive seconds, got {}", args.idle_timeout);
    }
    let reader =
        SessionReader::open(&args.session).with_context(|| format!("cannot open {}", args.session.display()))?;
    let header = reader.header().clone();
    let fallback = args.session.file_stem().map_or_else(|| "session".into(), |s| s.to_string_lossy().into_owned());
    let session_id =
        args.session_id.clone().unwrap_or_else(|| header.metadata.get("session_id").cloned().unwrap_or(fallback));
    let initial = if args.initial_pose_from_truth {
        Some(first_truth(&args.session)?.context("--initial-pose-from-truth: the file has no ground truth")?)
    } else {
        None
    };
    let recorded = session::RecordedSession { header, ..Default::default() };
    let mut start = recorded.start_message(&session_id, &args.model_version, initial.as_ref(), args.record);
    start.patient_id = args.patient_id.clone().unwrap_or_default();
    start.procedure_id = args.procedure_id.clone().unwrap_or_default();
    if let Some(token) = &args.resume_token {
        // Everything else comes from the session's snapshot.
        start = v1::SessionStart { resume_token: token.trim().to_string(), ..Default::default() };
    }
    // The magnet's axis in the camera frame, to split the rotation error into what magnetic fits
    // observe and what they cannot.
    let magnet_axis = start
        .camera
        .as_ref()
        .and_then(|c| c.camera_from_magnet.as_ref())
        .and_then(capsule_record::pose_from_proto)
        .and_then(|hand_eye| nalgebra::Unit::try_new(hand_eye.rotation * nalgebra::Vector3::z(), 1e-9));
    let collected = Arc::new(Mutex::new(Collected::default()));
    let inputs = LazyInputs { reader, collected: collected.clone() };
    let options = StreamOptions {
        pacing: if args.realtime { Pacing::RealTime { speed: args.speed } } else { Pacing::AsFastAsPossible },
        idle_timeout: Duration::from_secs_f64(args.idle_timeout),
        token: args.token_file.as_deref().map(crate::token::read_token).transpose()?,
        ..StreamOptions::default()
    };
    eprintln!(
        "streaming {} to {} as session {session_id:?}{}",
        args.session.display(),
        args.server,
        if args.realtime { format!(" at {}x real time", args.speed) } else { String::new() }
    );
    let report = runtime.block_on(async {
        let tls = capsule_service::tls::ClientTls {
            ca: args.ca.clone(),
            cert: args.cert.clone(),
            key: args.key.clone(),
            domain: None,
        };
        let channel = client::connect_with(&args.server, &tls).await?;
        let mut fusion = FusionClient::new(channel)
            .max_decoding_message_size(capsule_service::DEFAULT_MAX_MESSAGE_BYTES)
            .max_encoding_message_size(capsule_service::DEFAULT_MAX_MESSAGE_BYTES);
        let mut shown = 0usize;
        let max_shown = args.max_errors_shown;
        let mut on_estimate = move |e: &client::ReceivedEstimate| {
            if let Some(err) = &e.estimate.error
                && shown < max_shown
            {
                shown += 1;
                eprintln!(
                    "  in-band error ({:?}): {}",
                    v1::ErrorCode::try_from(err.code).unwrap_or_default(),
                    err.message
                );
            }
        };
        anyhow::Ok(client::stream_session(&mut fusion, start, inputs, &options, &mut on_estimate).await)
    })?;
    let collected =
        collected.lock().map(|c| Collected { truth: c.truth.clone(), error: c.error.clone() }).unwrap_or_default();

    if let Some(token) = &report.resume_token {
        eprintln!("resume token: {token} (if the stream breaks: capsule stream --resume-token {token} ...)");
    }
    if let Some((frame, sample)) = report.resumed_after {
        eprintln!("resumed after frame {frame}{}", sample.map(|s| format!(" and Hall sample {s}")).unwrap_or_default());
    }
    let poses: Vec<_> = report.poses().collect();
    let mut by_source = std::collections::BTreeMap::<&str, usize>::new();
    for p in &poses {
        *by_source.entry(source_name(p.estimate.source)).or_default() += 1;
    }
    let errors = report.errors().count();
    println!(
        "sent {} frames and {} Hall samples in {:.1} s; received {} poses ({}) and {errors} in-band errors",
        report.frames_sent,
        report.samples_sent,
        report.elapsed.as_secs_f64(),
        poses.len(),
        by_source.iter().map(|(k, v)| format!("{v} {k}")).collect::<Vec<_>>().join(", "),
    );
    if let Some(version) = poses.first().map(|p| p.estimate.model_version.clone()) {
        println!("model version: {version}");
    }
    for (what, latencies) in [("every pose", report.latencies()), ("keyframes", report.keyframe_latencies())] {
        if let Some(l) = LatencyStats::of(&latencies) {
            println!(
                "end-to-end latency (client send -> pose received), {what}: p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms over {} poses",
                ms(l.p50),
                ms(l.p99),
                ms(l.max),
                l.count
            );
        }
    }
    if args.realtime && report.max_send_lag > Duration::from_millis(100) {
        println!(
            "the cluster did not keep real time: sends fell up to {:.0} ms behind the session's clock",
            ms(report.max_send_lag)
        );
    }
    let estimated = eval::poses_of(report.estimates.iter().map(|e| &e.estimate));
    let mut truth = collected.truth;
    truth.dedup_by_key(|(t, _)| *t);
    let truth_at = |t: u64| truth.binary_search_by_key(&t, |(ts, _)| *ts).ok().map(|i| truth[i].1);
    if let Some(a) = eval::ate(&estimated, truth_at) {
        println!(
            "ATE against the file's ground truth: {:.2} mm, {:.2} deg ({} poses)",
            a.translation_rmse_m * 1e3,
            a.rotation_rmse_deg,
            a.count
        );
        if let Some((tilt, roll)) = magnet_axis.and_then(|axis| eval::tilt_roll(&estimated, truth_at, &axis)) {
            println!(
                "  rotation split about the magnet's axis: tilt {tilt:.2} deg (the axis, which magnetic fits observe), \
                 roll {roll:.2} deg (the turn about it, which they cannot: {})",
                if initial.is_some() {
                    "carried from the initial pose by continuity and vision"
                } else {
                    "without an initial pose it is unknown, so a large roll error is expected; try --initial-pose-from-truth"
                }
            );
        }
    }
    if let Some(out) = &args.out {
        write_poses_tum(out, &estimated)?;
        println!("wrote {} ({} poses)", out.display(), estimated.len());
    }
    if let Some(e) = collected.error {
        bail!("reading {} stopped early: {e}", args.session.display());
    }
    if let Err(status) = report.status {
        bail!("the session ended with {:?}: {}", status.code(), status.message());
    }
    Ok(())
}
