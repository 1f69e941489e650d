//! Filters against the raw magnetic fits on simulated sessions.
//!
//! `cargo run --release -p capsule-filter --example filter_eval [-- --tune] [--quick]
//! [--magnetics ideal|clinical] [--cylinder]`
//!
//! `--magnetics clinical` simulates the sessions in capsule-sim's clinical magnetic world
//! (calibration residuals, finite magnet, coil-table error, drift, interference bursts, clock
//! offset; the solver gets the nominal layout); `--cylinder` fits the magnet as the rig's finite
//! cylinder (`MagnetModel::Cylinder`) instead of a point dipole.
//!
//! For each session (capsule-sim, Hall samples only: no frame is rendered) every sample is
//! fitted by capsule-magnetics' `Tracker` configured as the magloc service's defaults (raw
//! residuals, known moment, 10 % relative-residual test, 300 evaluations, the default
//! workspace; background and coils as the fusion service sends them). Fits are cached in
//! `/tmp/capsule-filter-eval/` (delete it to refit). Then, from the true initial pose, with no
//! alignment (APE of capsule-geometry, `Alignment::None`), on the camera pose:
//!
//! - `raw`: the latest OK fit through the hand-eye calibration, roll by continuity (the
//!   "magnetic-only" baseline);
//! - `kalman`: `MagneticKalman` (flagged fits at 3x sigma);
//! - `ekf`: `VisualMagneticEkf` on the same fits, without vision;
//! - `ekf+vo`: with synthetic VO increments every ~0.15 s (truth + 3 % + 0.02 mm translation
//!   noise per axis, 0.5 deg rotation noise per axis, stated to the filter as such);
//! - `ekf+vo x1.2`: the same with every VO translation scaled by 1.2 (an unknown scale error;
//!   the stated covariance is unchanged).
//!
//! Errors at every Hall step (`@hall`) and at the 30 fps frame times (`@frame`: the raw fit is
//! the latest at or before the frame, the filters are predicted to it). `--tune` first grid-
//! searches the process noises on the tuning sessions (never the reported ones) and uses them.
#![allow(clippy::unwrap_used, clippy::print_stdout)]

use std::fmt::Write as _;
use std::path::PathBuf;
use std::sync::OnceLock;

use capsule_filter::{
    EkfConfig, FixQuality, KalmanConfig, MagneticFix, MagneticKalman, VisualMagneticEkf, VoIncrement,
    camera_pose_from_magnet,
};
use capsule_geometry::{Alignment, ErrorStats, Pose, PoseRelation, absolute_errors, exp_so3};
use capsule_magnetics::sim::SimRng;
use capsule_magnetics::{
    Background, Estimate, FitStatus, Localizer, LocalizerConfig, MagnetModel, MagneticSetup, MomentModel, Sample,
    SelfCalConfig, Tracker, Workspace,
};
use capsule_sim::{ClinicalParams, MagneticWorld, Session, SessionSpec};
use nalgebra::{Matrix5, Translation3, Unit, Vector3};

/// The magloc service's default LM evaluation cap (services/magloc/src/config.rs).
const MAGLOC_MAX_ITERATIONS: usize = 300;
/// The magnetic world and the solver's magnet model, from the command line.
#[derive(Clone, Copy)]
struct EvalOptions {
    world: MagneticWorld,
    cylinder: bool,
    /// The solver's relative-residual test (magloc's default: 0.1).
    max_relative_residual: f64,
    /// The tracker's online self-calibration (`--self-calibrate`).
    self_calibrate: bool,
}

static OPTIONS: OnceLock<EvalOptions> = OnceLock::new();

fn options() -> EvalOptions {
    OPTIONS.get().copied().unwrap_or(EvalOptions {
        world: MagneticWorld::Ideal,
        cylinder: false,
        max_relative_residual: 0.1,
        self_calibrate: false,
    })
}

/// Keyframe spacing of the synthetic VO, seconds.
const KEYFRAME_S: f64 = 0.15;
/// Frame rate of the evaluation at frame times.
const FPS: f64 = 30.0;

#[derive(Clone, Copy)]
struct Spec {
    stomach: u32,
    camera: u32,
    level: u32,
    seconds: f64,
    seed: u64,
}

impl Spec {
    fn name(&self) -> String {
        format!("s{}c{}l{}-{}s-seed{}", self.stomach, self.camera, self.level, self.seconds, self.seed)
    }
}

/// Reported sessions: like the test split (stomach 4 or camera 3), levels 1-6, 20-60 s.
const REPORT: [Spec; 6] = [
    Spec { stomach: 4, camera: 3, level: 6, seconds: 20.0, seed: 1001 },
    Spec { stomach: 2, camera: 3, level: 5, seconds: 20.0, seed: 1002 },
    Spec { stomach: 4, camera: 0, level: 3, seconds: 30.0, seed: 1003 },
    Spec { stomach: 0, camera: 3, level: 2, seconds: 30.0, seed: 1004 },
    Spec { stomach: 4, camera: 1, level: 4, seconds: 40.0, seed: 1005 },
    Spec { stomach: 4, camera: 3, level: 1, seconds: 60.0, seed: 1006 },
];

/// Tuning sessions: other stomachs, cameras and seeds.
const TUNE: [Spec; 6] = [
    Spec { stomach: 0, camera: 0, level: 1, seconds: 20.0, seed: 7001 },
    Spec { stomach: 1, camera: 1, level: 2, seconds: 20.0, seed: 7002 },
    Spec { stomach: 2, camera: 2, level: 3, seconds: 20.0, seed: 7003 },
    Spec { stomach: 3, camera: 0, level: 4, seconds: 20.0, seed: 7004 },
    Spec { stomach: 1, camera: 2, level: 5, seconds: 20.0, seed: 7005 },
    Spec { stomach: 3, camera: 1, level: 6, seconds: 20.0, seed: 7006 },
];

/// One Hall sample: time, truth, the fit.
struct Step {
    t: f64,
    truth: Pose,
    status: FitStatus,
    position: Vector3<f64>,
    axis: Vector3<f64>,
    tangent: [Vector3<f64>; 2],
    cov: Matrix5<f64>,
}

struct Data {
    name: String,
    camera_from_magnet: Pose,
    initial: Pose,
    steps: Vec<Step>,
    /// Frame times and truth there.
    frames: Vec<(f64, Pose)>,
}

fn status_code(s: FitStatus) -> u8 {
    match s {
        FitStatus::Ok => 0,
        FitStatus::NoSignal => 1,
        FitStatus::Diverged => 2,
        FitStatus::OutOfWorkspace => 3,
        FitStatus::IllConditioned => 4,
        FitStatus::ResidualTooHigh => 5,
        FitStatus::Ambiguous => 6,
    }
}

fn status_of(c: u8) -> FitStatus {
    match c {
        0 => FitStatus::Ok,
        1 => FitStatus::NoSignal,
        2 => FitStatus::Diverged,
        3 => FitStatus::OutOfWorkspace,
        4 => FitStatus::IllConditioned,
        5 => FitStatus::ResidualTooHigh,
        _ => FitStatus::Ambiguous,
    }
}

fn cache_path(spec: &Spec) -> PathBuf {
    // The ideal world's dipole fits keep their old file names.
    let o = options();
    let gate = if (o.max_relative_residual - 0.1).abs() > 1e-12 {
        format!("-rel{}", o.max_relative_residual)
    } else {
        String::new()
    };
    let gate = if o.self_calibrate { format!("{gate}-selfcal") } else { gate };
    let suffix = match (o.world, o.cylinder) {
        (MagneticWorld::Ideal, false) => String::new(),
        (MagneticWorld::Ideal, true) => "-ideal-cylinder".to_string(),
        (MagneticWorld::Clinical(p), cyl) => {
            // The parameters' fingerprint, so a changed world is refitted.
            let text = format!("{p:?}");
            let h =
                text.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3));
            format!("-clinical-{:08x}{}", h >> 32, if cyl { "-cylinder" } else { "" })
        }
    };
    PathBuf::from("/tmp/capsule-filter-eval").join(format!("{}{suffix}{gate}.txt", spec.name()))
}

/// Fits every Hall sample of a session (or reads the cache).
fn load(spec: &Spec) -> Data {
    let session = Session::with_magnetics(
        SessionSpec {
            stomach: spec.stomach,
            camera: spec.camera,
            trajectory: spec.level,
            seconds: spec.seconds,
            seed: spec.seed,
            frame_rate_hz: Some(FPS),
            hall_rate_hz: 100.0,
        },
        options().world,
    )
    .unwrap();
    let rig = session.rig().clone();
    let path = cache_path(spec);
    let fits: Vec<(FitStatus, [f64; 37])> = match std::fs::read_to_string(&path) {
        Ok(text) => text
            .lines()
            .map(|l| {
                let mut it = l.split_whitespace();
                let s = status_of(it.next().unwrap().parse().unwrap());
                let mut v = [0.0; 37];
                for x in v.iter_mut() {
                    *x = it.next().unwrap().parse().unwrap();
                }
                (s, v)
            })
            .collect(),
        Err(_) => {
            let setup =
                MagneticSetup::new(rig.array.clone(), Background::Uniform(rig.background_t), &rig.coils).unwrap();
            let mut config =
                LocalizerConfig::new(Workspace::default_above_grid(), MomentModel::Known(rig.magnet.moment_am2()));
            config.patience = MAGLOC_MAX_ITERATIONS.div_ceil(6);
            config.max_relative_residual = options().max_relative_residual;
            if options().cylinder {
                config.magnet =
                    MagnetModel::Cylinder { radius: 0.5 * rig.magnet.diameter_m, length: rig.magnet.length_m };
            }
            let localizer = Localizer::new(config).unwrap();
            let mut tracker = if options().self_calibrate {
                Tracker::with_self_calibration(localizer, SelfCalConfig::default(), &setup).unwrap()
            } else {
                Tracker::new(localizer)
            };
            let mut out = Vec::new();
            let mut text = String::new();
            for j in 0..session.hall_count() {
                let h = session.hall(j);
                let sample = Sample::with_currents(&h.reading.values, &h.reading.currents_a);
                let e: Estimate = tracker.update_at(&setup, &sample, h.timestamp_ns as f64 * 1e-9).unwrap();
                let mut v = [0.0; 37];
                v[0..3].copy_from_slice(e.pose.position.as_slice());
                v[3..6].copy_from_slice(e.pose.axis.as_slice());
                v[6..9].copy_from_slice(e.tangent_basis[0].as_slice());
                v[9..12].copy_from_slice(e.tangent_basis[1].as_slice());
                for r in 0..5 {
                    for c in 0..5 {
                        v[12 + r * 5 + c] = e.covariance.get((r, c)).copied().unwrap_or(f64::INFINITY);
                    }
                }
                write!(text, "{}", status_code(e.status)).unwrap();
                for x in v {
                    write!(text, " {x:e}").unwrap();
                }
                text.push('\n');
                out.push((e.status, v));
            }
            std::fs::create_dir_all(path.parent().unwrap()).unwrap();
            std::fs::write(&path, text).unwrap();
            out
        }
    };
    let steps = fits
        .iter()
        .enumerate()
        .map(|(j, (status, v))| {
            let t_ns = session.hall_time_ns(j as u64);
            let v3 = |i: usize| Vector3::new(v[i], v[i + 1], v[i + 2]);
            Step {
                t: t_ns as f64 * 1e-9,
                truth: session.camera_pose_at(t_ns),
                status: *status,
                position: v3(0),
                axis: v3(3),
                tangent: [v3(6), v3(9)],
                cov: Matrix5::from_fn(|r, c| v[12 + r * 5 + c]),
            }
        })
        .collect();
    let n_frames = (spec.seconds * FPS + 1e-6).floor() as u64;
    let frames = (0..n_frames)
        .map(|k| {
            let t_ns = (k as f64 * 1e9 / FPS).round() as u64;
            (t_ns as f64 * 1e-9, session.camera_pose_at(t_ns))
        })
        .collect();
    Data {
        name: spec.name(),
        camera_from_magnet: rig.camera_from_magnet,
        initial: session.camera_pose_at(0),
        steps,
        frames,
    }
}

fn fix_of(s: &Step) -> Option<MagneticFix> {
    let quality = match s.status {
        FitStatus::Ok => FixQuality::Ok,
        FitStatus::ResidualTooHigh => FixQuality::Flagged(capsule_filter::FlagReason::HighResidual),
        FitStatus::Ambiguous => FixQuality::Flagged(capsule_filter::FlagReason::Ambiguous),
        FitStatus::IllConditioned => FixQuality::Flagged(capsule_filter::FlagReason::IllConditioned),
        FitStatus::OutOfWorkspace => FixQuality::Flagged(capsule_filter::FlagReason::OutOfWorkspace),
        FitStatus::Diverged | FitStatus::NoSignal => return None,
    };
    MagneticFix::new(s.t, s.position, s.axis, s.tangent, s.cov, quality).ok()
}

#[derive(Clone, Copy, Default)]
struct Score {
    trans_mm: f64,
    rot_deg: f64,
    axis_deg: f64,
}

/// ATE (RMSE, no alignment) of a camera track against the truth: translation mm, rotation
/// deg, and the error of the magnet axis alone (deg; what a 5-DoF fit can observe).
fn score(truth: &[Pose], est: &[Pose], m_c: &Vector3<f64>) -> Score {
    let t = absolute_errors(truth, est, PoseRelation::TranslationPart, Alignment::None).unwrap();
    let r = absolute_errors(truth, est, PoseRelation::RotationAngleDeg, Alignment::None).unwrap();
    let a: Vec<f64> = truth
        .iter()
        .zip(est)
        .map(|(a, b)| Unit::new_normalize(a.rotation * m_c).angle(&(b.rotation * m_c)).to_degrees())
        .collect();
    let rmse = |v: &[f64]| ErrorStats::from_errors(v).unwrap().rmse;
    Score { trans_mm: 1e3 * rmse(&t), rot_deg: rmse(&r), axis_deg: rmse(&a) }
}

#[derive(Clone, Copy)]
enum Method {
    Raw,
    Kalman(KalmanConfig),
    Ekf(EkfConfig, Option<f64>),
}

/// Runs a method over a session: (poses at every Hall step, poses at the frame times).
fn run(d: &Data, method: Method, vo_seed: u64) -> (Vec<Pose>, Vec<Pose>) {
    let mut hall = Vec::with_capacity(d.steps.len());
    let mut at_frames = Vec::with_capacity(d.frames.len());
    let mut next_frame = 0;
    let cfm = d.camera_from_magnet;
    let mut raw = d.initial;
    let mut kal = match method {
        Method::Kalman(c) => Some(MagneticKalman::with_initial_pose(c, cfm, 0.0, &d.initial).unwrap()),
        _ => None,
    };
    let (mut ekf, vo_scale) = match method {
        Method::Ekf(c, s) => (Some(VisualMagneticEkf::new(c, cfm, 0.0, &d.initial).unwrap()), s),
        _ => (None, None),
    };
    let mut rng = SimRng::new(vo_seed);
    let mut key = (0.0, d.initial);
    let mut next_key = KEYFRAME_S;
    // Frame times first on a tie (as the simulator orders its events).
    let mut emit_frames = |upto: f64,
                           raw: &Pose,
                           kal: &Option<MagneticKalman>,
                           ekf: &mut Option<VisualMagneticEkf>,
                           key: &mut (f64, Pose),
                           next_key: &mut f64,
                           rng: &mut SimRng,
                           at_frames: &mut Vec<Pose>| {
        while next_frame < d.frames.len() && d.frames[next_frame].0 <= upto {
            let (tf, truth) = d.frames[next_frame];
            next_frame += 1;
            if let (Some(e), Some(scale)) = (ekf.as_mut(), vo_scale)
                && tf >= *next_key - 1e-9
            {
                *next_key += KEYFRAME_S;
                let rel = key.1.inverse() * truth;
                let dp = rel.translation.vector;
                let sigma_t = 0.03 * dp.norm() + 2e-5;
                let sigma_r = 0.5f64.to_radians();
                let nt = Vector3::from_fn(|_, _| rng.normal() * sigma_t);
                let nr = Vector3::from_fn(|_, _| rng.normal() * sigma_r);
                let meas = Pose::from_parts(Translation3::from(dp * scale + nt), rel.rotation * exp_so3(&nr));
                let inc = VoIncrement::with_sigmas(key.0, tf, meas, Vector3::repeat(sigma_t), Vector3::repeat(sigma_r))
                    .unwrap();
                match e.update_vo(&inc) {
                    Ok(_) => {}
                    // The filter restarted since the last keyframe: start a new one here.
                    Err(capsule_filter::FilterError::KeyframeMismatch { .. }) => e.set_keyframe(tf).unwrap(),
                    Err(err) => panic!("{err}"),
                }
                *key = (tf, truth);
            }
            let pose = if let Some(k) = kal {
                let mut k = k.clone();
                k.predict(tf).unwrap();
                k.camera_pose().unwrap()
            } else if let Some(e) = ekf {
                let mut e = e.clone();
                e.predict(tf).unwrap();
                e.camera_pose()
            } else {
                *raw
            };
            at_frames.push(pose);
        }
    };
    for s in &d.steps {
        emit_frames(s.t, &raw, &kal, &mut ekf, &mut key, &mut next_key, &mut rng, &mut at_frames);
        let fix = fix_of(s);
        let pose = match method {
            Method::Raw => {
                if s.status == FitStatus::Ok
                    && let Some(f) = &fix
                {
                    raw = camera_pose_from_magnet(&f.position(), &f.axis(), &cfm, &raw.rotation);
                }
                raw
            }
            Method::Kalman(_) => {
                let k = kal.as_mut().unwrap();
                match &fix {
                    Some(f) => {
                        k.update(f).unwrap();
                    }
                    None => k.predict(s.t).unwrap(),
                }
                k.camera_pose().unwrap()
            }
            Method::Ekf(..) => {
                let e = ekf.as_mut().unwrap();
                match &fix {
                    Some(f) => {
                        e.update_fix(f).unwrap();
                    }
                    None => e.predict(s.t).unwrap(),
                }
                e.camera_pose()
            }
        };
        hall.push(pose);
    }
    emit_frames(f64::INFINITY, &raw, &kal, &mut ekf, &mut key, &mut next_key, &mut rng, &mut at_frames);
    (hall, at_frames)
}

fn evaluate(d: &Data, method: Method, seed: u64) -> (Score, Score) {
    let m_c = d.camera_from_magnet.rotation * Vector3::z();
    let (hall, frames) = run(d, method, seed);
    let truth_h: Vec<Pose> = d.steps.iter().map(|s| s.truth).collect();
    let truth_f: Vec<Pose> = d.frames.iter().map(|f| f.1).collect();
    (score(&truth_h, &hall, &m_c), score(&truth_f, &frames, &m_c))
}

/// Statuses, and whether the fits' covariance matches their error: the normalized estimation
/// error squared of the position (mean 3 if calibrated) per status.
fn describe_fits(d: &Data) {
    let mut by: std::collections::BTreeMap<&str, (usize, f64, f64)> = Default::default();
    for s in &d.steps {
        let name = match s.status {
            FitStatus::Ok => "ok",
            FitStatus::ResidualTooHigh => "high_residual",
            FitStatus::Diverged => "diverged",
            FitStatus::NoSignal => "no_signal",
            FitStatus::OutOfWorkspace => "out_of_ws",
            FitStatus::IllConditioned => "ill_cond",
            FitStatus::Ambiguous => "ambiguous",
        };
        let magnet = s.truth * d.camera_from_magnet;
        let e = s.position - magnet.translation.vector;
        let c = s.cov.fixed_view::<3, 3>(0, 0).into_owned();
        let nees = c.cholesky().map(|ch| e.dot(&ch.solve(&e))).unwrap_or(f64::NAN);
        let entry = by.entry(name).or_default();
        entry.0 += 1;
        entry.1 += e.norm_squared();
        if nees.is_finite() {
            entry.2 += nees;
        }
    }
    let refused = d.steps.iter().filter(|s| fix_of(s).is_none()).count();
    let mut line = format!("  fits {} ({refused} not usable as fixes):", d.name);
    for (k, (n, se, nees)) in by {
        write!(line, " {k} {n} ({:.2} mm rms, nees {:.1})", 1e3 * (se / n as f64).sqrt(), nees / n as f64).unwrap();
    }
    println!("{line}");
    // What the default Kalman filter's gate does with them.
    let mut k =
        MagneticKalman::with_initial_pose(KalmanConfig::default(), d.camera_from_magnet, 0.0, &d.initial).unwrap();
    let mut e = VisualMagneticEkf::new(EkfConfig::default(), d.camera_from_magnet, 0.0, &d.initial).unwrap();
    let (mut rejected_ok, mut rejected_flagged, mut restarts) = (0, 0, 0);
    // Consistency of the filters' position covariance after 1 s (mean 3 if calibrated).
    let (mut nees_k, mut nees_e, mut n) = (0.0, 0.0, 0usize);
    for s in &d.steps {
        if let Some(f) = fix_of(s) {
            e.update_fix(&f).unwrap();
            let outcome = k.update(&f).unwrap();
            if s.t > 1.0 {
                let ks = k.state().unwrap();
                let err = ks.position - (s.truth * d.camera_from_magnet).translation.vector;
                let c = ks.covariance.fixed_view::<3, 3>(0, 0).into_owned();
                nees_k += c.cholesky().map_or(f64::NAN, |ch| err.dot(&ch.solve(&err)));
                let es = e.state();
                let err = es.pose.translation.vector - s.truth.translation.vector;
                let c = es.pose_covariance.fixed_view::<3, 3>(0, 0).into_owned();
                nees_e += c.cholesky().map_or(f64::NAN, |ch| err.dot(&ch.solve(&err)));
                n += 1;
            }
            match outcome {
                capsule_filter::UpdateOutcome::Rejected { .. } if s.status == FitStatus::Ok => rejected_ok += 1,
                capsule_filter::UpdateOutcome::Rejected { .. } => rejected_flagged += 1,
                capsule_filter::UpdateOutcome::Restarted => restarts += 1,
                _ => {}
            }
        }
    }
    println!(
        "    kalman gate: {rejected_ok} OK and {rejected_flagged} flagged fits rejected, {restarts} restarts; \
         position NEES (3 if consistent): kalman {:.2}, ekf without vision {:.2}",
        nees_k / n as f64,
        nees_e / n as f64
    );
}

fn mean_score(ds: &[Data], method: Method) -> Score {
    let mut m = Score::default();
    for (i, d) in ds.iter().enumerate() {
        let (h, _) = evaluate(d, method, 0xBEEF ^ i as u64);
        m.trans_mm += h.trans_mm / ds.len() as f64;
        m.rot_deg += h.rot_deg / ds.len() as f64;
        m.axis_deg += h.axis_deg / ds.len() as f64;
    }
    m
}

/// Log-spaced grid.
fn grid(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    (0..n).map(|i| lo * (hi / lo).powf(i as f64 / (n - 1) as f64)).collect()
}

fn tune(ds: &[Data]) -> (KalmanConfig, EkfConfig) {
    println!("tuning on {} sessions: {}", ds.len(), ds.iter().map(|d| d.name.as_str()).collect::<Vec<_>>().join(", "));
    let accel = grid(1e-7, 1e-2, 11);
    let angular = grid(1e-3, 1e2, 11);
    // Kalman: position and axis are nearly decoupled: accel by translation, axis by the axis.
    let mut k = KalmanConfig::default();
    for _ in 0..2 {
        let best = accel
            .iter()
            .map(|&a| (a, mean_score(ds, Method::Kalman(KalmanConfig { accel_psd: a, ..k })).trans_mm))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap();
        k.accel_psd = best.0;
        let best = angular
            .iter()
            .map(|&a| (a, mean_score(ds, Method::Kalman(KalmanConfig { axis_accel_psd: a, ..k })).axis_deg))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap();
        k.axis_accel_psd = best.0;
        println!(
            "  kalman accel_psd {:.3e} m^2/s^3, axis_accel_psd {:.3e} rad^2/s^3 -> axis {:.3} deg",
            k.accel_psd, k.axis_accel_psd, best.1
        );
    }
    // EKF with the nominal VO: accel by translation, angular by rotation.
    let mut e = EkfConfig::default();
    for _ in 0..2 {
        let best = accel
            .iter()
            .map(|&a| (a, mean_score(ds, Method::Ekf(EkfConfig { accel_psd: a, ..e }, Some(1.0))).trans_mm))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap();
        e.accel_psd = best.0;
        let best = angular
            .iter()
            .map(|&a| (a, mean_score(ds, Method::Ekf(EkfConfig { angular_accel_psd: a, ..e }, Some(1.0))).rot_deg))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap();
        e.angular_accel_psd = best.0;
        let mut sigmas = grid(1e-3, 10.0, 9);
        sigmas.push(f64::INFINITY);
        let best = sigmas
            .iter()
            .map(|&a| {
                let c = EkfConfig { roll_rate_sigma_with_vision: a, ..e };
                (a, mean_score(ds, Method::Ekf(c, Some(1.0))).rot_deg)
            })
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap();
        e.roll_rate_sigma_with_vision = best.0;
        println!(
            "  ekf accel_psd {:.3e} m^2/s^3, angular_accel_psd {:.3e} rad^2/s^3, roll_rate_sigma_with_vision {:.3e} rad/s -> rot {:.3} deg",
            e.accel_psd, e.angular_accel_psd, e.roll_rate_sigma_with_vision, best.1
        );
    }
    // Without vision: the roll-rate pseudo-measurement's sigma, by rotation.
    let best = grid(1e-4, 1.0, 9)
        .iter()
        .map(|&a| (a, mean_score(ds, Method::Ekf(EkfConfig { roll_rate_sigma: a, ..e }, None)).rot_deg))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap();
    e.roll_rate_sigma = best.0;
    println!("  ekf without vision: roll_rate_sigma {:.3e} rad/s -> rot {:.3} deg", e.roll_rate_sigma, best.1);
    // Flagged fits: how much to inflate them (reported, not tuned: the default stays 3x).
    for scale in [1.0, 2.0, 3.0, 5.0, 1e3] {
        let m = mean_score(ds, Method::Kalman(KalmanConfig { flagged_sigma_scale: scale, ..k }));
        println!("  kalman with flagged fits at {scale}x sigma: {:.3} mm / axis {:.3} deg", m.trans_mm, m.axis_deg);
    }
    (k, e)
}

fn load_all(specs: &[Spec]) -> Vec<Data> {
    // Two threads: fitting dominates.
    let mut out: Vec<Option<Data>> = (0..specs.len()).map(|_| None).collect();
    std::thread::scope(|scope| {
        let chunks: Vec<_> =
            out.chunks_mut(specs.len().div_ceil(2)).zip(specs.chunks(specs.len().div_ceil(2))).collect();
        for (slots, sp) in chunks {
            scope.spawn(move || {
                for (slot, s) in slots.iter_mut().zip(sp) {
                    *slot = Some(load(s));
                }
            });
        }
    });
    out.into_iter().map(|d| d.unwrap()).collect()
}

/// The clinical world `p` with only `effect` left on.
fn only(p: &ClinicalParams, effect: &str) -> ClinicalParams {
    let mut q = ClinicalParams {
        gain_sigma: 0.0,
        offset_sigma_t: 0.0,
        misalignment_sigma_rad: 0.0,
        finite_magnet: false,
        coil_scale_sigma: 0.0,
        coil_channel_sigma: 0.0,
        background_drift_t: 0.0,
        offset_drift_t: 0.0,
        burst_interval_s: 0.0,
        clock_offset_s: 0.0,
        clock_jitter_s: 0.0,
        ..*p
    };
    match effect {
        "gain" => q.gain_sigma = p.gain_sigma,
        "offset" => q.offset_sigma_t = p.offset_sigma_t,
        "misalignment" => q.misalignment_sigma_rad = p.misalignment_sigma_rad,
        "magnet" => q.finite_magnet = p.finite_magnet,
        "coils" => (q.coil_scale_sigma, q.coil_channel_sigma) = (p.coil_scale_sigma, p.coil_channel_sigma),
        "coil-scale" => q.coil_scale_sigma = p.coil_scale_sigma,
        "coil-channel" => q.coil_channel_sigma = p.coil_channel_sigma,
        "drift" => (q.background_drift_t, q.offset_drift_t) = (p.background_drift_t, p.offset_drift_t),
        "bursts" => q.burst_interval_s = p.burst_interval_s,
        "clock" => (q.clock_offset_s, q.clock_jitter_s) = (p.clock_offset_s, p.clock_jitter_s),
        other => panic!("--clinical-only: unknown effect {other:?}"),
    }
    q
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let quick = args.iter().any(|a| a == "--quick");
    let world = match args.iter().position(|a| a == "--magnetics").map(|i| args.get(i + 1)) {
        None => MagneticWorld::Ideal,
        Some(name) => MagneticWorld::from_name(name.map_or("", String::as_str)).unwrap(),
    };
    let cylinder = args.iter().any(|a| a == "--cylinder");
    // `--clinical-scale K`: every calibration / coil / drift error of the clinical world times K.
    let world = match (world, args.iter().position(|a| a == "--clinical-scale")) {
        (MagneticWorld::Clinical(p), Some(i)) => {
            let k: f64 = args.get(i + 1).and_then(|v| v.parse().ok()).unwrap_or(1.0);
            MagneticWorld::Clinical(p.scaled(k))
        }
        (w, _) => w,
    };
    // `--clinical-only EFFECT`: keep one effect of the clinical world, every other one off
    // (gain, offset, misalignment, magnet, coils, drift, bursts, clock): the error budget.
    let world = match (world, args.iter().position(|a| a == "--clinical-only").and_then(|i| args.get(i + 1))) {
        (MagneticWorld::Clinical(p), Some(effect)) => MagneticWorld::Clinical(only(&p, effect)),
        (w, _) => w,
    };
    // `--max-relative-residual R`: the solver's quality test (default magloc's 0.1).
    let max_relative_residual = args
        .iter()
        .position(|a| a == "--max-relative-residual")
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(0.1);
    let self_calibrate = args.iter().any(|a| a == "--self-calibrate");
    let _ = OPTIONS.set(EvalOptions { world, cylinder, max_relative_residual, self_calibrate });
    println!(
        "magnetic world {} {:?}, solver magnet model {}, max relative residual {max_relative_residual}",
        world.name(),
        match world {
            MagneticWorld::Clinical(p) => Some(p),
            MagneticWorld::Ideal => None,
        },
        if cylinder { "cylinder" } else { "point dipole" }
    );
    // `--raw-only`: fit the tuning sessions and print the raw OK fits' errors (tuning the world).
    if args.iter().any(|a| a == "--raw-only") {
        let ds = load_all(if quick { &TUNE[..2] } else { &TUNE[..] });
        let mut mean = Score::default();
        for (i, d) in ds.iter().enumerate() {
            describe_fits(d);
            let (h, _) = evaluate(d, Method::Raw, 0xBEEF ^ (i as u64) << 4);
            println!("tuning {} raw: {:.3} mm / {:.2} deg / {:.2} deg axis", d.name, h.trans_mm, h.rot_deg, h.axis_deg);
            mean.trans_mm += h.trans_mm / ds.len() as f64;
            mean.axis_deg += h.axis_deg / ds.len() as f64;
        }
        println!("tuning mean raw: {:.3} mm / {:.2} deg axis", mean.trans_mm, mean.axis_deg);
        return;
    }
    let (report, tune_on): (Vec<Spec>, Vec<Spec>) =
        if quick { (REPORT[..2].to_vec(), TUNE[..2].to_vec()) } else { (REPORT.to_vec(), TUNE.to_vec()) };
    let started = std::time::Instant::now();
    let (kcfg, ecfg) = if args.iter().any(|a| a == "--tune") {
        let ds = load_all(&tune_on);
        tune(&ds)
    } else {
        (KalmanConfig::default(), EkfConfig::default())
    };
    println!(
        "kalman: accel_psd {:.3e} axis_accel_psd {:.3e}; ekf: accel_psd {:.3e} angular_accel_psd {:.3e} \
         roll_rate_sigma {:.3e} roll_rate_sigma_with_vision {:.3e}; flagged x{}",
        kcfg.accel_psd,
        kcfg.axis_accel_psd,
        ecfg.accel_psd,
        ecfg.angular_accel_psd,
        ecfg.roll_rate_sigma,
        ecfg.roll_rate_sigma_with_vision,
        kcfg.flagged_sigma_scale
    );
    let ds = load_all(&report);
    for d in &ds {
        describe_fits(d);
    }
    let methods: [(&str, Method); 5] = [
        ("raw (latest OK fit)", Method::Raw),
        ("kalman", Method::Kalman(kcfg)),
        ("ekf (no vision)", Method::Ekf(ecfg, None)),
        ("ekf + vo", Method::Ekf(ecfg, Some(1.0))),
        ("ekf + vo x1.2 scale", Method::Ekf(ecfg, Some(1.2))),
    ];
    println!("\nATE RMSE, no alignment, from the true initial pose: translation mm / rotation deg / axis deg");
    let mut header = format!("{:<24}", "session");
    for (name, _) in &methods {
        write!(header, " | {name:^28}").unwrap();
    }
    println!("{header}");
    let mut sums = vec![(Score::default(), Score::default()); methods.len()];
    for (i, d) in ds.iter().enumerate() {
        for (at, pick) in [("@hall", 0usize), ("@frame", 1)] {
            let mut line = format!("{:<24}", format!("{} {at}", d.name));
            for (m, (_, method)) in methods.iter().enumerate() {
                let (h, f) = evaluate(d, *method, 0xBEEF ^ (i as u64) << 4);
                let s = if pick == 0 { h } else { f };
                let acc = if pick == 0 { &mut sums[m].0 } else { &mut sums[m].1 };
                acc.trans_mm += s.trans_mm / ds.len() as f64;
                acc.rot_deg += s.rot_deg / ds.len() as f64;
                acc.axis_deg += s.axis_deg / ds.len() as f64;
                write!(line, " | {:7.3} / {:6.2} / {:5.2}     ", s.trans_mm, s.rot_deg, s.axis_deg).unwrap();
            }
            println!("{line}");
        }
    }
    for (at, pick) in [("mean @hall", 0usize), ("mean @frame", 1)] {
        let mut line = format!("{at:<24}");
        for (s, f) in &sums {
            let s = if pick == 0 { s } else { f };
            write!(line, " | {:7.3} / {:6.2} / {:5.2}     ", s.trans_mm, s.rot_deg, s.axis_deg).unwrap();
        }
        println!("{line}");
    }
    // Cost per Hall step (single thread, frames' predictions included).
    let d = &ds[0];
    for (name, method) in &methods[1..4] {
        let t = std::time::Instant::now();
        let reps = 5;
        for _ in 0..reps {
            std::hint::black_box(run(d, *method, 1));
        }
        let per = t.elapsed().as_secs_f64() / (reps * d.steps.len()) as f64;
        println!("cost {name}: {:.1} us per Hall step", per * 1e6);
    }
    println!("elapsed {:.1} s", started.elapsed().as_secs_f64());
}
