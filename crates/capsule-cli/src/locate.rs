//! `capsule locate`: runs the magnetic localizer over a recording, offline, with the very code
//! the magloc service runs per stream (`capsule_magnetics::TrackSession` through the service's
//! wire side, `capsule_magloc_service::session`), and writes the
//! magnet's trajectory (TUM) and a CSV of fit diagnostics.
//!
//! Inputs:
//! - a session file (`.mcap`, from `capsule simulate` or the fusion service): the layout, coils
//!   and magnet come from its header, samples from `/hall`, ground truth from
//!   `/magnet/groundtruth` (matched by timestamp);
//! - a `magnetic-real` table (`*_table.csv`, see `tests/data/magnetic-real/README.md`): 16 rows
//!   (one per sensor) per time step; each step's layout comes from its own sensor columns (the
//!   patch is flexible), the per-sensor background from the matching `*_background.csv`, the
//!   time from the step's first row, ground truth from its `m_*` columns. The magnet's strength
//!   is not given, so it is fitted unless `--moment-am2` is.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context as _, bail};
use capsule_geometry::{Pose, StampedPose, Trajectory, write_tum};
use capsule_magloc_service::config::SolverDefaults;
use capsule_magloc_service::session;
use capsule_proto::v1;
use capsule_record::{SessionEvent, SessionReader};
use clap::Args;
use nalgebra::{Quaternion, Translation3, UnitQuaternion, Vector3};

/// Rows per time step in a magnetic-real table (one per magnetometer).
const CSV_SENSORS: usize = 16;

#[derive(Debug, Args)]
pub struct LocateArgs {
    /// The recording: a session file (`.mcap`) or a magnetic-real table (`*_table.csv`).
    input: PathBuf,
    /// Output TUM trajectory of the magnet (magnet -> world; roll: shortest rotation from +z).
    #[arg(long)]
    out: PathBuf,
    /// Output CSV with one row of fit diagnostics per time step.
    #[arg(long)]
    diagnostics: Option<PathBuf>,
    /// Output TUM of the ground truth, when the recording has it.
    #[arg(long)]
    truth_out: Option<PathBuf>,
    /// Background table for a CSV recording (default: `*_background.csv` beside the table).
    #[arg(long)]
    background: Option<PathBuf>,
    /// Workspace lower corner, metres, `x,y,z` (default: the service's default box over the
    /// default 8x8 array; for a CSV recording, 5-90 mm from the patch on the side where the
    /// first sample fits best).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    workspace_min: Option<Vec<f64>>,
    /// Workspace upper corner, metres, `x,y,z`.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    workspace_max: Option<Vec<f64>>,
    /// Use second-order directional differentiation (planar grids only).
    #[arg(long)]
    differentiate: bool,
    /// Known magnet strength, A*m^2 (overrides the session's; for CSV the default is to fit it).
    #[arg(long)]
    moment_am2: Option<f64>,
    /// Fit the magnet's strength even if the session gives it.
    #[arg(long)]
    fit_moment: bool,
    /// Residual RMS above which a fit is HIGH_RESIDUAL, tesla.
    #[arg(long)]
    max_residual_rms_t: Option<f64>,
    /// Also write fits flagged HIGH_RESIDUAL, DIVERGED, ... to the trajectory (default: OK only).
    #[arg(long)]
    keep_flagged: bool,
}

/// A recording turned into the service's messages.
struct Recording {
    start: v1::TrackStart,
    samples: Vec<v1::HallSample>,
    /// Ground truth by sample timestamp: magnet position (m) and axis.
    truth: HashMap<u64, (Vector3<f64>, Vector3<f64>)>,
}

fn v3(v: &Vector3<f64>) -> v1::Vector3 {
    v1::Vector3 { x: v.x, y: v.y, z: v.z }
}

fn read_session(path: &Path) -> anyhow::Result<Recording> {
    let reader = SessionReader::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let header = reader.header().clone();
    let mut samples = Vec::new();
    let mut truth = HashMap::new();
    for event in reader {
        match event.with_context(|| format!("reading {}", path.display()))? {
            SessionEvent::Hall(s) => samples.push(s),
            SessionEvent::MagnetTruth { timestamp_ns, pose } => {
                truth.insert(timestamp_ns, (pose.translation.vector, pose.rotation * Vector3::z()));
            }
            _ => {}
        }
    }
    if samples.is_empty() {
        bail!("{} has no Hall-array samples (topic /hall)", path.display());
    }
    let start = v1::TrackStart {
        layout: Some(header.sensor_layout),
        coils: Some(header.coil_layout),
        magnet: Some(header.magnet),
        options: None,
        resume_state: Vec::new(),
    };
    Ok(Recording { start, samples, truth })
}

fn parse_rows(text: &str, path: &Path) -> anyhow::Result<Vec<Vec<f64>>> {
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            l.split(',')
                .map(|v| v.trim().parse::<f64>())
                .collect::<Result<Vec<f64>, _>>()
                .with_context(|| format!("{}:{}: not a row of numbers", path.display(), i + 1))
        })
        .collect()
}

fn default_background(table: &Path) -> anyhow::Result<PathBuf> {
    let name = table.file_name().and_then(|n| n.to_str()).unwrap_or_default();
    match name.strip_suffix("_table.csv") {
        Some(stem) => Ok(table.with_file_name(format!("{stem}_background.csv"))),
        None => {
            bail!("{}: cannot guess the background file (expected *_table.csv); pass --background", table.display())
        }
    }
}

fn read_csv(path: &Path, background: Option<&Path>) -> anyhow::Result<Recording> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let bg_path = match background {
        Some(p) => p.to_owned(),
        None => default_background(path)?,
    };
    let bg_text = std::fs::read_to_string(&bg_path).with_context(|| format!("cannot read {}", bg_path.display()))?;
    // 3 rows (x, y, z) x 16 columns (sensors), microtesla, sensor frame.
    let bg = parse_rows(&bg_text, &bg_path)?;
    if bg.len() != 3 || bg.iter().any(|r| r.len() != CSV_SENSORS) {
        bail!("{}: expected 3 rows of {CSV_SENSORS} values (x, y, z per sensor)", bg_path.display());
    }
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').map(str::trim).collect();
    let col = |name: &str| {
        header.iter().position(|h| *h == name).with_context(|| format!("{}: no column `{name}`", path.display()))
    };
    let (id, b, s, o, m, mo, t) =
        (col("id")?, col("Bx")?, col("sensor_x")?, col("sensor_ox")?, col("m_x")?, col("m_ox")?, col("timestamp")?);
    let rows = parse_rows(&lines.collect::<Vec<_>>().join("\n"), path)?;
    let width = header.len();
    if let Some(i) = rows.iter().position(|r| r.len() != width) {
        bail!("{}: data row {} has {} values, the header {width}", path.display(), i + 1, rows[i].len());
    }
    if rows.is_empty() || rows.len() % CSV_SENSORS != 0 {
        bail!("{}: {} rows is not a whole number of {CSV_SENSORS}-sensor time steps", path.display(), rows.len());
    }
    let at = |r: &[f64], i: usize| Vector3::new(r[i], r[i + 1], r[i + 2]);
    let mut samples = Vec::new();
    let mut truth = HashMap::new();
    for (step, group) in rows.chunks(CSV_SENSORS).enumerate() {
        let mut sensors = Vec::with_capacity(CSV_SENSORS);
        let mut values = Vec::with_capacity(3 * CSV_SENSORS);
        let mut background = Vec::with_capacity(3 * CSV_SENSORS);
        for r in group {
            let sensor = r[id] as usize;
            if !(1..=CSV_SENSORS).contains(&sensor) {
                bail!("{}: time step {step}: sensor id {} is not 1..={CSV_SENSORS}", path.display(), r[id]);
            }
            let q = UnitQuaternion::from_scaled_axis(at(r, o));
            sensors.push(v1::Sensor {
                id: format!("sensor{sensor}"),
                position_m: Some(v3(&(at(r, s) * 1e-3))),
                orientation: Some(v1::Quaternion { w: q.w, x: q.i, y: q.j, z: q.k }),
                axes: vec![v1::SensorAxis::X as i32, v1::SensorAxis::Y as i32, v1::SensorAxis::Z as i32],
                gain: Vec::new(),
                offset_t: Vec::new(),
            });
            values.extend((0..3).map(|k| r[b + k] * 1e-6));
            background.extend((0..3).map(|k| bg[k][sensor - 1] * 1e-6));
        }
        let first = &group[0];
        let timestamp_ns = (first[t] * 1e9).round() as u64;
        truth.insert(
            timestamp_ns,
            (at(first, m) * 1e-3, UnitQuaternion::from_scaled_axis(at(first, mo)) * Vector3::z()),
        );
        samples.push(v1::HallSample {
            sequence: step as u64,
            timestamp_ns,
            values_t: values,
            coil_currents_a: Vec::new(),
            layout: Some(v1::SensorLayout {
                name: format!("patch step {step}"),
                sensors,
                background_field_t: None,
                background_per_value_t: background,
                saturation_t: 0.0,
            }),
        });
    }
    let layout = samples.first().and_then(|s| s.layout.clone());
    let start = v1::TrackStart {
        layout,
        coils: None,
        magnet: Some(v1::MagnetDescription { moment_am2: 0.0, fit_moment: true }),
        options: None,
        resume_state: Vec::new(),
    };
    Ok(Recording { start, samples, truth })
}

/// The two candidate workspaces of a CSV recording: 5-90 mm from the patch along its thinnest
/// extent (its normal, an axis of the world frame in these recordings), within 50 mm of it
/// laterally, on either side. [`choose_side`] keeps the one whose first fit is best.
fn csv_workspaces(layout: &v1::SensorLayout) -> [([f64; 3], [f64; 3]); 2] {
    let mut lo = Vector3::repeat(f64::INFINITY);
    let mut hi = Vector3::repeat(f64::NEG_INFINITY);
    for s in &layout.sensors {
        if let Some(p) = &s.position_m {
            let p = Vector3::new(p.x, p.y, p.z);
            lo = lo.inf(&p);
            hi = hi.sup(&p);
        }
    }
    let axis = (hi - lo).imin();
    let lateral_min = [lo.x - 0.05, lo.y - 0.05, lo.z - 0.05];
    let lateral_max = [hi.x + 0.05, hi.y + 0.05, hi.z + 0.05];
    let (mut above_min, mut above_max) = (lateral_min, lateral_max);
    above_min[axis] = hi[axis] + 0.005;
    above_max[axis] = hi[axis] + 0.09;
    let (mut below_min, mut below_max) = (lateral_min, lateral_max);
    below_min[axis] = lo[axis] - 0.09;
    below_max[axis] = lo[axis] - 0.005;
    [(above_min, above_max), (below_min, below_max)]
}

fn with_workspace(start: &v1::TrackStart, (lo, hi): ([f64; 3], [f64; 3])) -> v1::TrackStart {
    let mut start = start.clone();
    let options = start.options.get_or_insert_with(Default::default);
    options.workspace_min_m = Some(v1::Vector3 { x: lo[0], y: lo[1], z: lo[2] });
    options.workspace_max_m = Some(v1::Vector3 { x: hi[0], y: hi[1], z: hi[2] });
    start
}

/// Of the candidate workspaces, the one where the first sample's global fit is OK with the
/// lowest residual (a dipole on the wrong side of a three-axis patch does not fit well).
fn choose_side(rec: &Recording, candidates: [([f64; 3], [f64; 3]); 2]) -> anyhow::Result<v1::TrackStart> {
    let Some(first) = rec.samples.first() else { bail!("the recording has no samples") };
    let mut best: Option<(bool, f64, v1::TrackStart)> = None;
    for ws in candidates {
        let start = with_workspace(&rec.start, ws);
        let mut tracker = session::start(&start, &SolverDefaults::default())?;
        let (pose, _) = session::answer(&mut tracker, first);
        let key = (pose.status == v1::FitStatus::Ok as i32, pose.residual_rms_t);
        let better = match &best {
            None => true,
            Some((ok, rms, _)) => (key.0 && !ok) || (key.0 == *ok && key.1 < *rms),
        };
        if better {
            best = Some((key.0, key.1, start));
        }
    }
    best.map(|(_, _, s)| s).context("no candidate workspace")
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

fn status_name(status: i32) -> &'static str {
    match v1::FitStatus::try_from(status) {
        Ok(v1::FitStatus::Ok) => "OK",
        Ok(v1::FitStatus::HighResidual) => "HIGH_RESIDUAL",
        Ok(v1::FitStatus::Diverged) => "DIVERGED",
        Ok(v1::FitStatus::OutOfWorkspace) => "OUT_OF_WORKSPACE",
        Ok(v1::FitStatus::Ambiguous) => "AMBIGUOUS",
        Ok(v1::FitStatus::Rejected) => "REJECTED",
        _ => "UNSPECIFIED",
    }
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) { format!("\"{}\"", s.replace('"', "\"\"")) } else { s.to_owned() }
}

pub fn run(args: LocateArgs) -> anyhow::Result<()> {
    let is_csv = args.input.extension().is_some_and(|e| e.eq_ignore_ascii_case("csv"));
    let mut rec = if is_csv { read_csv(&args.input, args.background.as_deref())? } else { read_session(&args.input)? };

    let mut options = v1::SolverOptions {
        differentiate: Some(args.differentiate),
        max_residual_rms_t: args.max_residual_rms_t,
        ..Default::default()
    };
    match (&args.workspace_min, &args.workspace_max) {
        (Some(lo), Some(hi)) if lo.len() != 3 || hi.len() != 3 => {
            bail!("--workspace-min and --workspace-max take three numbers each, x,y,z in metres")
        }
        (Some(lo), Some(hi)) => {
            options.workspace_min_m = Some(v1::Vector3 { x: lo[0], y: lo[1], z: lo[2] });
            options.workspace_max_m = Some(v1::Vector3 { x: hi[0], y: hi[1], z: hi[2] });
        }
        (None, None) => {}
        _ => bail!("give both --workspace-min and --workspace-max, or neither"),
    }
    let choose = is_csv && args.workspace_min.is_none();
    rec.start.options = Some(options);
    if let Some(m) = args.moment_am2 {
        rec.start.magnet = Some(v1::MagnetDescription { moment_am2: m, fit_moment: false });
    }
    if args.fit_moment {
        let moment_am2 = rec.start.magnet.as_ref().map_or(0.0, |m| m.moment_am2);
        rec.start.magnet = Some(v1::MagnetDescription { moment_am2, fit_moment: true });
    }

    if choose && let Some(layout) = rec.start.layout.clone() {
        rec.start = choose_side(&rec, csv_workspaces(&layout))?;
    }
    let mut tracker = session::start(&rec.start, &SolverDefaults::default())?;
    let mut poses = Vec::new();
    let mut diag = String::from(
        "sequence,timestamp_s,status,x_m,y_m,z_m,axis_x,axis_y,axis_z,moment_am2,residual_rms_t,iterations,\
         fit_latency_us,sigma_x_m,sigma_y_m,sigma_z_m,position_error_m,axis_error_deg,message\n",
    );
    let (mut pos_err, mut axis_err) = (Vec::new(), Vec::new());
    let mut truth_poses = Vec::new();
    let (mut ok, mut flagged, mut rejected) = (0usize, 0usize, 0usize);
    let mut latency_ns = 0u64;
    let mut last_time = f64::NEG_INFINITY;
    for sample in &rec.samples {
        let (pose, _) = session::answer(&mut tracker, sample);
        let t = sample.timestamp_ns as f64 * 1e-9;
        let status = pose.status;
        let message = pose.error.as_ref().map(|e| e.message.clone()).unwrap_or_default();
        let cov = |i: usize| pose.covariance.get(i * pose.covariance.len().isqrt() + i).map_or(f64::NAN, |v| v.sqrt());
        let mut row = format!("{},{t:.9},{}", pose.sequence, status_name(status));
        let truth = rec.truth.get(&sample.timestamp_ns);
        if status == v1::FitStatus::Rejected as i32 {
            rejected += 1;
            let _ = write!(row, ",,,,,,,,,,,,,,,,");
        } else {
            latency_ns += pose.fit_latency_ns;
            let p = pose.position_m.unwrap_or_default();
            let a = pose.axis.unwrap_or_default();
            let (p, a) = (Vector3::new(p.x, p.y, p.z), Vector3::new(a.x, a.y, a.z));
            let (pe, ae) = match truth {
                Some((tp, ta)) => {
                    let pe = (p - tp).norm();
                    let ae = a.dot(ta).clamp(-1.0, 1.0).acos().to_degrees();
                    pos_err.push(pe);
                    axis_err.push(ae);
                    (format!("{pe:.9}"), format!("{ae:.6}"))
                }
                None => (String::new(), String::new()),
            };
            let _ = write!(
                row,
                ",{:.9},{:.9},{:.9},{:.9},{:.9},{:.9},{:.6e},{:.6e},{},{:.3},{:.3e},{:.3e},{:.3e},{pe},{ae}",
                p.x,
                p.y,
                p.z,
                a.x,
                a.y,
                a.z,
                pose.moment_am2,
                pose.residual_rms_t,
                pose.iterations,
                pose.fit_latency_ns as f64 * 1e-3,
                cov(0),
                cov(1),
                cov(2),
            );
            let is_ok = status == v1::FitStatus::Ok as i32;
            if is_ok {
                ok += 1
            } else {
                flagged += 1
            }
            if (is_ok || args.keep_flagged) && t > last_time {
                let q = pose.orientation.unwrap_or_default();
                let rotation = UnitQuaternion::from_quaternion(Quaternion::new(q.w, q.x, q.y, q.z));
                poses.push(StampedPose { timestamp_s: t, pose: Pose::from_parts(Translation3::from(p), rotation) });
                last_time = t;
            }
        }
        if let Some((tp, ta)) = truth {
            let rotation = capsule_magnetics::quaternion_from_axis(&nalgebra::Unit::new_normalize(*ta));
            truth_poses.push(StampedPose { timestamp_s: t, pose: Pose::from_parts(Translation3::from(*tp), rotation) });
        }
        let _ = writeln!(row, ",{}", csv_field(&message));
        diag.push_str(&row);
    }
    let trajectory = Trajectory::new(poses).context("the estimated trajectory is not valid")?;
    write_tum(&trajectory, &args.out).with_context(|| format!("cannot write {}", args.out.display()))?;
    if let Some(path) = &args.diagnostics {
        std::fs::write(path, diag).with_context(|| format!("cannot write {}", path.display()))?;
    }
    if let Some(path) = &args.truth_out {
        if truth_poses.is_empty() {
            bail!("{} has no ground truth to write to {}", args.input.display(), path.display());
        }
        truth_poses.dedup_by(|b, a| b.timestamp_s <= a.timestamp_s);
        let truth = Trajectory::new(truth_poses).context("the ground truth is not a valid trajectory")?;
        write_tum(&truth, path).with_context(|| format!("cannot write {}", path.display()))?;
    }
    let fitted = ok + flagged;
    eprintln!(
        "{} steps: {ok} OK, {flagged} flagged, {rejected} rejected; mean fit {:.1} us; wrote {} poses to {}",
        rec.samples.len(),
        if fitted > 0 { latency_ns as f64 / fitted as f64 * 1e-3 } else { 0.0 },
        trajectory.len(),
        args.out.display()
    );
    if !pos_err.is_empty() {
        let max = pos_err.iter().copied().fold(0.0, f64::max);
        eprintln!(
            "against ground truth ({} fits): median position error {:.3} mm, max {:.3} mm, median axis error {:.3} deg",
            pos_err.len(),
            median(&mut pos_err) * 1e3,
            max * 1e3,
            median(&mut axis_err)
        );
    }
    Ok(())
}
