//! `capsule simulate`, `capsule dataset`, `capsule contact-sheet`: synthetic capsule sessions.

use std::path::{Path, PathBuf};

use anyhow::{Context as _, bail};
use capsule_proto::v1;
use capsule_record::SessionWriter;
use capsule_sim::{CAMERAS, MagneticWorld, STOMACHS, Session, SessionSpec, SimEvent};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

#[derive(Debug, Args)]
pub struct SimulateArgs {
    /// Stomach model, 0-4 (see `capsule contact-sheet` for what each looks like).
    #[arg(long, default_value_t = 0)]
    stomach: u32,
    /// Camera model, 0-3: 0 wide-barrel, 1 standard, 2 fisheye-noisy, 3 narrow-clean.
    #[arg(long, default_value_t = 0)]
    camera: u32,
    /// Trajectory complexity, 1 (slow, straight) to 6 (fast combined rotation and translation).
    #[arg(long, default_value_t = 1)]
    trajectory: u32,
    /// Session length, seconds.
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// Seed for every random choice; the same seed gives a byte-identical file.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Camera frame rate, frames per second (default: the camera's own, 30).
    #[arg(long)]
    fps: Option<f64>,
    /// Hall-array sample rate, hertz.
    #[arg(long, default_value_t = 100.0)]
    hall_rate: f64,
    /// Magnetic world: `ideal` (point-dipole magnet, exact calibration, white noise) or
    /// `clinical` (calibration residuals, finite magnet, coil-table error, drift, interference,
    /// clock offset; see capsule-sim's README). Recorded in the session metadata.
    #[arg(long, default_value = "ideal", value_parser = ["ideal", "clinical"])]
    magnetics: String,
    /// Rendering threads (default: every core).
    #[arg(long)]
    threads: Option<usize>,
    /// Output session file (MCAP).
    #[arg(long)]
    out: PathBuf,
}

#[derive(Debug, Args)]
pub struct DatasetArgs {
    /// Output directory (created); holds one MCAP per session and manifest.json.
    #[arg(long)]
    out: PathBuf,
    /// Seconds per session (the paper: 3000 frames = 100 s at 30 fps). Use e.g. 2 for a small set.
    #[arg(long, default_value_t = 100.0)]
    seconds: f64,
    /// How many stomachs to use (ids 0 to N-1, at most 5).
    #[arg(long, default_value_t = 5)]
    stomachs: u32,
    /// How many cameras to use (ids 0 to N-1, at most 4).
    #[arg(long, default_value_t = 4)]
    cameras: u32,
    /// Sessions of these stomachs are the test split (comma-separated ids).
    #[arg(long, value_delimiter = ',', default_value = "4")]
    test_stomachs: Vec<u32>,
    /// Sessions of these cameras are the test split too (comma-separated ids).
    #[arg(long, value_delimiter = ',', default_value = "3")]
    test_cameras: Vec<u32>,
    /// Of the rest, sessions of these stomachs are the validation split (early stopping).
    #[arg(long, value_delimiter = ',', default_value = "3")]
    validation_stomachs: Vec<u32>,
    /// Base seed; each session's seed derives from it and its stomach and camera.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Hall-array sample rate, hertz.
    #[arg(long, default_value_t = 100.0)]
    hall_rate: f64,
    /// Magnetic world: `ideal` (point-dipole magnet, exact calibration, white noise) or
    /// `clinical` (calibration residuals, finite magnet, coil-table error, drift, interference,
    /// clock offset; see capsule-sim's README). Recorded in each session's metadata and the manifest.
    #[arg(long, default_value = "ideal", value_parser = ["ideal", "clinical"])]
    magnetics: String,
    /// Rendering threads (default: every core).
    #[arg(long)]
    threads: Option<usize>,
}

#[derive(Debug, Args)]
pub struct ContactSheetArgs {
    /// Output PNG: one frame of every stomach (rows) x camera (columns).
    #[arg(long)]
    out: PathBuf,
    /// Trajectory level of the sessions shown, 1-6.
    #[arg(long, default_value_t = 3)]
    trajectory: u32,
    /// Seed of the sessions shown.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Which frame of each session to show.
    #[arg(long, default_value_t = 15)]
    frame: u64,
    /// Scale the sheet to this width in pixels (default: full size, 320 per camera).
    #[arg(long)]
    width: Option<u32>,
    /// Rendering threads (default: every core).
    #[arg(long)]
    threads: Option<usize>,
}

fn threads(requested: Option<usize>) -> usize {
    requested.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)).max(1)
}

fn progress(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    if let Ok(style) = ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} frames, {per_sec}, eta {eta}") {
        bar.set_style(style.progress_chars("=> "));
    }
    bar.set_message(what.to_string());
    bar
}

/// Simulates `spec` into `out`; returns the number of frames written.
fn write_session(
    spec: SessionSpec,
    world: MagneticWorld,
    out: &Path,
    threads: usize,
    bar: &ProgressBar,
) -> anyhow::Result<u64> {
    let session = Session::with_magnetics(spec, world)?;
    let id = out.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "session".into());
    let header = capsule_cluster::session::session_header(&session, &id)?;
    let mut writer = SessionWriter::create(out, &header).with_context(|| format!("cannot create {}", out.display()))?;
    let rig = session.rig();
    let mut frames = 0;
    for event in session.events(threads) {
        match event? {
            SimEvent::Frame(f) => {
                writer.write_frame(&v1::Frame {
                    sequence: f.index,
                    timestamp_ns: f.timestamp_ns,
                    encoding: v1::FrameEncoding::Jpeg as i32,
                    width: session.camera().width,
                    height: session.camera().height,
                    data: f.jpeg,
                })?;
                writer.write_camera_truth(f.timestamp_ns, &f.camera_pose)?;
                frames += 1;
                bar.inc(1);
            }
            SimEvent::Hall(h) => {
                writer.write_hall(&v1::HallSample {
                    sequence: h.index,
                    timestamp_ns: h.timestamp_ns,
                    values_t: h.reading.values,
                    coil_currents_a: h.reading.currents_a,
                    layout: None,
                })?;
                writer.write_camera_truth(h.timestamp_ns, &h.camera_pose)?;
                writer.write_magnet_truth(h.timestamp_ns, &rig.magnet_pose(&h.camera_pose))?;
            }
        }
    }
    writer.finish()?;
    Ok(frames)
}

pub fn simulate(args: SimulateArgs) -> anyhow::Result<()> {
    let spec = SessionSpec {
        stomach: args.stomach,
        camera: args.camera,
        trajectory: args.trajectory,
        seconds: args.seconds,
        seed: args.seed,
        frame_rate_hz: args.fps,
        hall_rate_hz: args.hall_rate,
    };
    let world = MagneticWorld::from_name(&args.magnetics)?;
    // Validate before creating the file, so a bad option leaves nothing behind.
    let frames_expected = spec.frame_count()?;
    let bar = progress(frames_expected, "simulating");
    let started = std::time::Instant::now();
    let frames = write_session(spec, world, &args.out, threads(args.threads), &bar)?;
    bar.finish_and_clear();
    eprintln!(
        "wrote {} ({frames} frames, {:.1} frames/s)",
        args.out.display(),
        frames as f64 / started.elapsed().as_secs_f64()
    );
    Ok(())
}

#[derive(Debug, Serialize)]
struct ManifestSession {
    file: String,
    split: &'static str,
    stomach: u32,
    camera: u32,
    trajectory: u32,
    seconds: f64,
    seed: u64,
    frames: u64,
}

#[derive(Debug, Serialize)]
struct Manifest {
    generator: String,
    /// The magnetic world every session was simulated in (`ideal` or `clinical`).
    magnetics: String,
    split_rule: String,
    sessions: Vec<ManifestSession>,
}

pub fn dataset(args: DatasetArgs) -> anyhow::Result<()> {
    if args.stomachs == 0 || args.stomachs as usize > STOMACHS.len() {
        bail!("--stomachs must be 1-{}, got {}", STOMACHS.len(), args.stomachs);
    }
    if args.cameras == 0 || args.cameras as usize > CAMERAS.len() {
        bail!("--cameras must be 1-{}, got {}", CAMERAS.len(), args.cameras);
    }
    for (option, ids, limit) in [
        ("--test-stomachs", &args.test_stomachs, args.stomachs),
        ("--validation-stomachs", &args.validation_stomachs, args.stomachs),
        ("--test-cameras", &args.test_cameras, args.cameras),
    ] {
        if let Some(bad) = ids.iter().find(|&&id| id >= limit) {
            bail!("{option}: {bad} is not among the {limit} used (ids 0-{})", limit - 1);
        }
    }
    let world = MagneticWorld::from_name(&args.magnetics)?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    let mut plan = Vec::new();
    for stomach in 0..args.stomachs {
        for camera in 0..args.cameras {
            // Every level appears across the set; neighbours differ.
            let trajectory = 1 + (stomach * args.cameras + camera) % 6;
            let split = if args.test_stomachs.contains(&stomach) || args.test_cameras.contains(&camera) {
                "test"
            } else if args.validation_stomachs.contains(&stomach) {
                "validation"
            } else {
                "train"
            };
            let seed = args.seed.wrapping_mul(1000).wrapping_add(u64::from(stomach * 10 + camera));
            let spec = SessionSpec {
                stomach,
                camera,
                trajectory,
                seconds: args.seconds,
                seed,
                frame_rate_hz: None,
                hall_rate_hz: args.hall_rate,
            };
            let frames = spec.frame_count()?;
            plan.push((spec, split, frames));
        }
    }
    let total: u64 = plan.iter().map(|p| p.2).sum();
    let bar = progress(total, "dataset");
    let threads = threads(args.threads);
    let mut sessions = Vec::new();
    for (spec, split, _) in plan {
        let file = format!("s{}_c{}_t{}.mcap", spec.stomach, spec.camera, spec.trajectory);
        let frames = write_session(spec.clone(), world, &args.out.join(&file), threads, &bar)?;
        sessions.push(ManifestSession {
            file,
            split,
            stomach: spec.stomach,
            camera: spec.camera,
            trajectory: spec.trajectory,
            seconds: spec.seconds,
            seed: spec.seed,
            frames,
        });
    }
    bar.finish_and_clear();
    let manifest = Manifest {
        generator: format!("capsule dataset {}", env!("CARGO_PKG_VERSION")),
        magnetics: world.name().to_string(),
        split_rule: format!(
            "test: stomach in {:?} or camera in {:?}; validation: other sessions with stomach in {:?}; train: the rest (never split by frame)",
            args.test_stomachs, args.test_cameras, args.validation_stomachs
        ),
        sessions,
    };
    let path = args.out.join("manifest.json");
    std::fs::write(&path, serde_json::to_string_pretty(&manifest)?)
        .with_context(|| format!("cannot write {}", path.display()))?;
    let frames: u64 = manifest.sessions.iter().map(|s| s.frames).sum();
    eprintln!("wrote {} sessions ({frames} frames) and {}", manifest.sessions.len(), path.display());
    Ok(())
}

pub fn contact_sheet(args: ContactSheetArgs) -> anyhow::Result<()> {
    let bar = ProgressBar::new((STOMACHS.len() * CAMERAS.len()) as u64);
    if let Ok(style) = ProgressStyle::with_template("contact sheet [{bar:30}] {pos}/{len} tiles, eta {eta}") {
        bar.set_style(style.progress_chars("=> "));
    }
    let mut sheet =
        capsule_sim::contact_sheet(args.trajectory, args.seed, args.frame, threads(args.threads), &|| bar.inc(1))?;
    bar.finish_and_clear();
    if let Some(width) = args.width {
        if width == 0 || width > sheet.width() {
            bail!("--width must be 1-{}, got {width}", sheet.width());
        }
        let height = (u64::from(sheet.height()) * u64::from(width) / u64::from(sheet.width())).max(1) as u32;
        sheet = image::imageops::resize(&sheet, width, height, image::imageops::FilterType::Triangle);
    }
    sheet.save(&args.out).with_context(|| format!("cannot write {}", args.out.display()))?;
    eprintln!("wrote {}", args.out.display());
    Ok(())
}
