//! Evaluation of bundles on a dataset split, against magnetic-only localisation.
//!
//! Each bundle runs through `capsule_model`'s tract runtime exactly as the fusion service
//! steps it (magnetic poses at or before a keyframe, then the core step), every session from
//! its start. Magnetic-only is the latest valid magnetic fit at each keyframe's time through
//! the hand-eye calibration (roll as the localizer reports it), with no alignment. All errors
//! are absolute (no alignment) over the keyframes after the first:
//!
//! - ATE: RMSE of the translation error (metres) and of the rotation error (degrees);
//! - against path length (the paper's Figs. 8-9): for every keyframe `i` and each length `L`,
//!   the first keyframe `j` at least `L` further along the ground-truth path; the relative
//!   pose error `(G_i^-1 G_j)^-1 (E_i^-1 E_j)`, its translation norm and rotation angle,
//!   averaged over all such pairs;
//! - rotation split about the magnet's axis (`camera_from_magnet * e_z` in the camera frame,
//!   [`capsule_geometry::tilt_roll_errors_deg`]): the tilt (the axis itself, which a 5-DoF fit
//!   observes) and the roll about it (which magnetics cannot observe: only the initial pose,
//!   continuity or vision carry it).
//!
//! Baselines beside the bundles, all causal, on the same features, every session run whole
//! from the `--initial-pose` policy's pose (magnetic by default):
//!
//! - `magnetic-only`: the latest OK fit (roll by continuity from the initial pose with `truth`);
//! - `magnetic-kalman`: [`capsule_filter::MagneticKalman`] at the Hall rate over every usable
//!   fit (flagged ones with their covariance), predicted to each keyframe's time;
//! - `ekf-dvo`: [`capsule_filter::VisualMagneticEkf`] over the same fits and the DVO bundle's
//!   own per-keyframe increments `E_{k-1}^-1 E_k` (the bundle run alone, as [`run_bundle`]
//!   runs it) with the VO noise model [`VoNoise`] (tuned on the validation split,
//!   [`tune_vo_noise`]);
//! - `ekf-fusion`: the same with the fusion bundle's increments, which are **not independent**
//!   of the magnetic input (the network saw the fits);
//! - `vo (geometric)` and `ekf-vo`: the classical VO of capsule-vo over the recorded frames
//!   (the paper's EVO), scaled by the magnetic Kalman filter, alone and as the EKF's visual
//!   input ([`crate::vo`]), when [`EvalConfig::classical_vo`] is set.

use std::path::{Path, PathBuf};

use capsule_filter::{EkfConfig, KalmanConfig, MagneticKalman, OdometryEkf};
use capsule_geometry::{
    Alignment, ErrorStats, Pose, PoseRelation, absolute_errors, rotation_angle, tilt_roll_errors_deg,
};
use capsule_model::Variant;
use capsule_model::runtime::{Flow, MagneticInput, Model};
use nalgebra::{Unit, Vector3};
use serde::Serialize;

use crate::TrainError;
use crate::dataset::{Dataset, Split};
use crate::features::{
    FeatureConfig, SessionFeatures, filter_fix, load_sessions, pose_from_array, pose_to_array, seconds_since,
};
use crate::train::{InitialPose, Prepared};

/// Path lengths of the relative errors by default, metres.
pub const DEFAULT_PATH_LENGTHS_M: [f64; 5] = [0.005, 0.01, 0.02, 0.04, 0.08];

/// The VO noise model the EKF is told (capsule-filter's, one definition for the evaluation and
/// the fusion service).
pub use capsule_filter::{DEFAULT_VO_NOISE, VoNoise};

fn validate_vo_noise(noise: &VoNoise) -> Result<(), TrainError> {
    noise.validate().map_err(|e| TrainError::Config { field: "vo_noise".into(), reason: e.to_string() })
}

/// Method names of the baselines.
pub const MAGNETIC_ONLY: &str = "magnetic-only";
pub const MAGNETIC_KALMAN: &str = "magnetic-kalman";
pub const EKF_DVO: &str = "ekf-dvo";
pub const EKF_FUSION: &str = "ekf-fusion (not independent)";
pub const VO_GEOMETRIC: &str = "vo (geometric, magnetic scale)";
pub const EKF_VO: &str = "ekf-vo";

/// What to evaluate.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalConfig {
    pub bundles: Vec<PathBuf>,
    pub dataset: PathBuf,
    pub split: Split,
    /// Where each bundle's sessions start; `None`: [`InitialPose::default_for`] its variant.
    pub initial_pose: Option<InitialPose>,
    pub path_lengths_m: Vec<f64>,
    pub feature_threads: usize,
    pub cache_dir: Option<PathBuf>,
    pub use_cache: bool,
    /// Preprocessing keyframe threshold and session length, as the bundles were trained with.
    pub keyframe_threshold_px: f64,
    pub session_seconds: Option<f64>,
    /// The VO noise model of the EKF baselines.
    pub vo_noise: VoNoise,
    /// Sigma scale of flagged fits in both filters (`None`: the filters' default).
    pub flagged_sigma_scale: Option<f64>,
    /// The classical VO's configuration (`None`: its two methods are skipped; they decode
    /// every frame, about 20 ms a frame).
    pub classical_vo: Option<capsule_vo::VoConfig>,
    /// The noise `ekf-vo` tells the EKF for the classical VO's increments.
    pub classical_vo_noise: VoNoise,
    /// `ekf-vo`'s roll-rate prior while vision is present, rad/s
    /// ([`capsule_filter::DEFAULT_CLASSICAL_VO_ROLL_RATE_SIGMA`]; infinity: none).
    pub classical_vo_roll_rate_sigma: f64,
    /// More data sets whose train and validation sessions the classical VO's tuning also uses
    /// (for example the clinical world beside the ideal one), so one setting serves both.
    pub tuning_datasets: Vec<PathBuf>,
}

/// Errors of one method on one session.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SessionScore {
    pub session: String,
    pub method: String,
    pub keyframes: usize,
    pub ate_translation_m: f64,
    pub ate_rotation_deg: f64,
    /// RMSE of the magnet axis' direction error (observable by 5-DoF fits).
    pub ate_tilt_deg: f64,
    /// RMSE of the turn about the magnet axis (unobservable by magnetics).
    pub ate_roll_deg: f64,
}

/// Relative error at one path length.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LengthError {
    pub length_m: f64,
    pub translation_m: f64,
    pub rotation_deg: f64,
    pub pairs: usize,
}

/// One method over the whole split.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MethodScore {
    pub method: String,
    /// RMSE over every keyframe of every session.
    pub ate_translation_m: f64,
    pub ate_rotation_deg: f64,
    pub ate_tilt_deg: f64,
    pub ate_roll_deg: f64,
    pub keyframes: usize,
    pub by_length: Vec<LengthError>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalReport {
    pub split: Split,
    pub sessions: Vec<SessionScore>,
    pub methods: Vec<MethodScore>,
    /// The VO noise the EKF baselines were told.
    pub vo_noise: VoNoise,
    /// The noise `ekf-vo` was told for the classical VO (when it ran).
    pub classical_vo_noise: Option<VoNoise>,
    /// Remarks (a baseline skipped and why, what the tilt and roll mean).
    pub notes: Vec<String>,
}

/// Why the rotation is split (printed and in the JSON).
pub const TILT_ROLL_NOTE: &str = "tilt = error of the magnet axis' direction, which every 5-DoF magnetic fit observes; \
roll = turn about that axis, which magnetics cannot observe (only the initial pose, continuity or vision carry it)";

fn filter_err(session: &str) -> impl Fn(capsule_filter::FilterError) -> TrainError + '_ {
    move |e| TrainError::Internal(format!("{session}: filter: {e}"))
}

/// Filter settings of the baselines.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilterSettings {
    pub kalman: KalmanConfig,
    /// The EKF over a network's increments (`ekf-dvo`, `ekf-fusion`).
    pub ekf: EkfConfig,
    /// The EKF of `ekf-vo` ([`capsule_filter::classical_vo_ekf_config`] by default).
    pub classical_ekf: EkfConfig,
}

impl FilterSettings {
    fn new(config: &EvalConfig) -> Self {
        let mut kalman = KalmanConfig::default();
        let mut ekf = EkfConfig::default();
        let mut classical_ekf = capsule_filter::classical_vo_ekf_config();
        classical_ekf.roll_rate_sigma_with_vision = config.classical_vo_roll_rate_sigma;
        if let Some(scale) = config.flagged_sigma_scale {
            kalman.flagged_sigma_scale = scale;
            ekf.flagged_sigma_scale = scale;
            classical_ekf.flagged_sigma_scale = scale;
        }
        Self { kalman, ekf, classical_ekf }
    }
}

/// `magnetic-kalman` poses at each keyframe after the first: [`MagneticKalman`] started at
/// `initial` (keyframe 0's time), updated with every usable fit after it at the Hall rate, and
/// predicted to each keyframe's time; the camera pose through the hand-eye, roll by continuity.
pub fn magnetic_kalman(s: &Prepared, initial: &Pose, config: KalmanConfig) -> Result<Vec<Pose>, TrainError> {
    let f = &s.features;
    let err = filter_err(&f.name);
    let t0 = f.keyframes[0].timestamp_ns;
    let mut kalman = MagneticKalman::with_initial_pose(config, f.camera_from_magnet, 0.0, initial).map_err(&err)?;
    let mut next = f.magnetic.partition_point(|m| m.timestamp_ns <= t0);
    let mut last = *initial;
    let mut out = Vec::with_capacity(s.keyframes());
    for k in 1..s.keyframes() {
        let tk = f.keyframes[k].timestamp_ns;
        while next < f.magnetic.len() && f.magnetic[next].timestamp_ns <= tk {
            let m = &f.magnetic[next];
            next += 1;
            if let Some(fix) = filter_fix(m, seconds_since(m.timestamp_ns, t0)) {
                // A refused update leaves the state as it was: go on with the next fit.
                let _ = kalman.update(&fix);
            }
        }
        kalman.predict(seconds_since(tk, t0)).map_err(&err)?;
        if let Some(p) = kalman.camera_pose() {
            last = p;
        }
        out.push(last);
    }
    Ok(out)
}

/// EKF poses at each keyframe after the first: [`OdometryEkf`] started at `initial`, the usable
/// fits at the Hall rate, and at each keyframe `k` the increment `E_{k-1}^-1 E_k` of
/// `vo` (a bundle's poses at keyframes `1..`, `vo_start` its pose at keyframe 0) with `noise`.
/// Without `vo`, the EKF runs on the fits alone.
pub fn ekf_track(
    s: &Prepared,
    initial: &Pose,
    config: EkfConfig,
    vo: Option<(&Pose, &[Pose])>,
    noise: &VoNoise,
) -> Result<Vec<Pose>, TrainError> {
    let f = &s.features;
    let err = filter_err(&f.name);
    let t0 = f.keyframes[0].timestamp_ns;
    let mut ekf = OdometryEkf::new(config, *noise, f.camera_from_magnet, 0.0, initial, vo.map(|(start, _)| start))
        .map_err(&err)?;
    let mut next = f.magnetic.partition_point(|m| m.timestamp_ns <= t0);
    let mut out = Vec::with_capacity(s.keyframes());
    for k in 1..s.keyframes() {
        let tk = f.keyframes[k].timestamp_ns;
        while next < f.magnetic.len() && f.magnetic[next].timestamp_ns <= tk {
            let m = &f.magnetic[next];
            next += 1;
            if let Some(fix) = filter_fix(m, seconds_since(m.timestamp_ns, t0)) {
                let _ = ekf.update_fix(&fix);
            }
        }
        let odometry = vo.and_then(|(_, poses)| poses.get(k - 1));
        out.push(ekf.keyframe(seconds_since(tk, t0), odometry).map_err(&err)?);
    }
    Ok(out)
}

/// The grid [`tune_vo_noise`] searches (every combination).
pub const VO_TUNING_GRID: ([f64; 4], [f64; 4], [f64; 4], [f64; 3]) =
    ([1e-4, 3e-4, 1e-3, 3e-3], [0.0, 0.1, 0.3, 1.0], [0.3, 1.0, 3.0, 10.0], [0.0, 0.3, 1.0]);

/// One point of the VO tuning grid and its score on the split.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct VoTrial {
    pub noise: VoNoise,
    /// The EKF's roll-rate prior while vision is present (rad/s; infinity: none).
    pub roll_rate_sigma: f64,
    pub ate_translation_m: f64,
    pub ate_rotation_deg: f64,
    /// `translation (mm) + rotation (deg) / 10`: what is minimised.
    pub score: f64,
}

/// Grid search of the EKF's VO noise for one bundle's increments over `sessions` (the
/// validation split: `capsule eval --tune-vo` refuses any other), minimising translation ATE (mm)
/// plus rotation ATE (deg) / 10 over every keyframe; trials sorted best first.
pub fn tune_vo_noise(
    sessions: &[Prepared],
    initials: &[Pose],
    vo: &[(Pose, Vec<Pose>)],
    config: EkfConfig,
) -> Result<Vec<VoTrial>, TrainError> {
    let (ta, tr, ra, rr) = VO_TUNING_GRID;
    let grid: Vec<(VoNoise, f64)> =
        grid_of(&ta, &tr, &ra, &rr).into_iter().map(|n| (n, config.roll_rate_sigma_with_vision)).collect();
    search(&grid, |(noise, roll)| {
        let mut estimates = Vec::with_capacity(sessions.len());
        for ((s, initial), (start, poses)) in sessions.iter().zip(initials).zip(vo) {
            estimates.push(ekf_track(s, initial, config, Some((start, poses)), noise)?);
        }
        trial_of(noise, *roll, sessions, &estimates)
    })
}

/// The same search for `ekf-vo`'s classical-VO noise over the grid
/// [`crate::vo::CLASSICAL_VO_TUNING_GRID`], each point with every roll-rate prior of
/// [`crate::vo::CLASSICAL_VO_ROLL_PRIOR_GRID`].
pub fn tune_classical_vo_noise(
    sessions: &[Prepared],
    initials: &[Pose],
    runs: &[crate::vo::SessionVo],
    filters: FilterSettings,
) -> Result<Vec<VoTrial>, TrainError> {
    let (ta, tr, ra, rr) = crate::vo::CLASSICAL_VO_TUNING_GRID;
    let grid: Vec<(VoNoise, f64)> = grid_of(&ta, &tr, &ra, &rr)
        .into_iter()
        .flat_map(|n| {
            crate::vo::CLASSICAL_VO_LATERAL_GRID.map(|lateral_rotation_factor| VoNoise { lateral_rotation_factor, ..n })
        })
        .flat_map(|n| crate::vo::CLASSICAL_VO_ROLL_PRIOR_GRID.map(|roll| (n, roll)))
        .collect();
    search(&grid, |(noise, roll)| {
        let ekf = EkfConfig { roll_rate_sigma_with_vision: *roll, ..filters.classical_ekf };
        let mut estimates = Vec::with_capacity(sessions.len());
        for ((s, initial), run) in sessions.iter().zip(initials).zip(runs) {
            estimates.push(crate::vo::vo_estimates(s, run, initial, filters.kalman, ekf, noise)?.1);
        }
        trial_of(noise, *roll, sessions, &estimates)
    })
}

fn grid_of(ta: &[f64], tr: &[f64], ra: &[f64], rr: &[f64]) -> Vec<VoNoise> {
    let mut grid = Vec::new();
    for &translation_m in ta {
        for &translation_rel in tr {
            for &rotation_deg in ra {
                for &rotation_rel in rr {
                    grid.push(VoNoise {
                        translation_m,
                        translation_rel,
                        rotation_deg,
                        rotation_rel,
                        lateral_rotation_factor: 1.0,
                    });
                }
            }
        }
    }
    grid
}

/// One trial's score: every session's estimate at its keyframes after the first.
fn trial_of(
    noise: &VoNoise,
    roll_rate_sigma: f64,
    sessions: &[Prepared],
    estimates: &[Vec<Pose>],
) -> Result<VoTrial, TrainError> {
    let (mut t_all, mut r_all) = (Vec::new(), Vec::new());
    for (s, estimate) in sessions.iter().zip(estimates) {
        let truth: Vec<Pose> = s.features.keyframes[1..].iter().map(|k| k.truth).collect();
        t_all.extend(
            absolute_errors(&truth, estimate, PoseRelation::TranslationPart, Alignment::None)
                .map_err(|e| TrainError::Internal(e.to_string()))?,
        );
        r_all.extend(
            absolute_errors(&truth, estimate, PoseRelation::RotationAngleDeg, Alignment::None)
                .map_err(|e| TrainError::Internal(e.to_string()))?,
        );
    }
    let t = rmse(&t_all);
    let r = rmse(&r_all);
    Ok(VoTrial { noise: *noise, roll_rate_sigma, ate_translation_m: t, ate_rotation_deg: r, score: t * 1e3 + r / 10.0 })
}

/// Runs `trial` over `grid` on two threads; trials sorted best first.
fn search<P: Sync>(
    grid: &[P],
    trial: impl Fn(&P) -> Result<VoTrial, TrainError> + Sync,
) -> Result<Vec<VoTrial>, TrainError> {
    let trial = &trial;
    let results: Vec<Result<VoTrial, TrainError>> = std::thread::scope(|scope| {
        let half = grid.len().div_ceil(2);
        let handles: Vec<_> = grid
            .chunks(half.max(1))
            .map(|chunk| scope.spawn(move || chunk.iter().map(trial).collect::<Vec<_>>()))
            .collect();
        handles
            .into_iter()
            .flat_map(|h| {
                h.join().unwrap_or_else(|_| vec![Err(TrainError::Internal("a tuning thread panicked".into()))])
            })
            .collect()
    });
    let mut trials: Vec<VoTrial> = results.into_iter().collect::<Result<_, _>>()?;
    trials.sort_by(|a, b| a.score.total_cmp(&b.score));
    Ok(trials)
}

/// The classical VO over every session file, on up to `threads` threads (a session each).
pub fn run_classical_vo(
    paths: &[PathBuf],
    vo: &capsule_vo::VoConfig,
    session_seconds: Option<f64>,
    threads: usize,
    on_done: &(dyn Fn(&Path, &crate::vo::SessionVo) + Sync),
) -> Result<Vec<crate::vo::SessionVo>, TrainError> {
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results: std::sync::Mutex<Vec<Option<Result<crate::vo::SessionVo, TrainError>>>> =
        std::sync::Mutex::new((0..paths.len()).map(|_| None).collect());
    std::thread::scope(|scope| {
        for _ in 0..threads.clamp(1, paths.len().max(1)) {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                    let Some(path) = paths.get(i) else { break };
                    let r = crate::vo::run_vo(path, vo, session_seconds);
                    if let Ok(run) = &r {
                        on_done(path, run);
                    }
                    if let Ok(mut all) = results.lock() {
                        all[i] = Some(r);
                    }
                }
            });
        }
    });
    let all = results.into_inner().map_err(|_| TrainError::Internal("a VO thread panicked".into()))?;
    all.into_iter().map(|r| r.unwrap_or_else(|| Err(TrainError::Internal("a VO thread stopped".into())))).collect()
}

fn rmse(v: &[f64]) -> f64 {
    ErrorStats::from_errors(v).map(|s| s.rmse).unwrap_or(f64::NAN)
}

/// The magnet axis in the camera frame (the hand-eye's rotation of +z).
fn magnet_axis(f: &SessionFeatures) -> Unit<Vector3<f64>> {
    Unit::new_normalize(f.camera_from_magnet.rotation * Vector3::z())
}

/// Poses of a bundle on a session, one per keyframe after the first.
pub fn run_bundle(model: &Model, s: &Prepared, policy: InitialPose) -> Result<Vec<Pose>, TrainError> {
    let err = |e: capsule_model::ModelError| TrainError::Export(format!("{}: {e}", s.features.name));
    let init = pose_to_array(&policy.pose(&s.features, 0)).map(|v| v as f32);
    let mut state = model.new_state(init).map_err(err)?;
    let fusion = model.variant() == Variant::Fusion;
    let mut out = Vec::with_capacity(s.keyframes());
    for k in 1..s.keyframes() {
        if fusion {
            let (lo, hi) = s.mag_range[k];
            for (v, camera) in s.magnetic[lo..hi].iter().zip(&s.camera[lo..hi]) {
                let input = MagneticInput {
                    position_m: [v[0], v[1], v[2]],
                    axis: [v[3], v[4], v[5]],
                    valid: v[6] > 0.5,
                    dt_s: v[7],
                    camera_position_m: *camera,
                };
                model.step_magnetic(&mut [(&mut state, input)]).map_err(err)?;
            }
        }
        let flow = &s.features.keyframes[k].flow;
        model.step_core(&mut [(&mut state, Flow::PlanarU16(flow))]).map_err(err)?;
        let p: Vec<f64> = state.pose.iter().map(|&v| f64::from(v)).collect();
        out.push(pose_from_array(&p).ok_or_else(|| TrainError::Diverged(format!("{}: pose {k}", s.features.name)))?);
    }
    Ok(out)
}

/// Magnetic-only poses at each keyframe after the first: the latest valid fit through the
/// hand-eye calibration. The roll about the magnet's axis is unobservable: without `initial`
/// it is the fit's own convention; with it, it is tracked by continuity from `initial` (of the
/// orientations consistent with each fit, the one closest to the previous estimate,
/// [`capsule_geometry::closest_roll`]), as the demo's and the integration tests' magnetic-only
/// baseline (`capsule_cluster::magnetic::camera_track`) does.
pub fn magnetic_only(s: &Prepared, initial: Option<&Pose>) -> Vec<Pose> {
    let f = &s.features;
    let Some(initial) = initial else {
        return (1..s.keyframes())
            .map(|k| {
                f.magnetic_pose_at(f.keyframes[k].timestamp_ns)
                    .or_else(|| f.first_magnetic_pose())
                    .unwrap_or(f.keyframes[0].truth)
            })
            .collect();
    };
    let mut camera = *initial;
    let mut next = 0;
    let mut out = Vec::with_capacity(s.keyframes());
    for k in 1..s.keyframes() {
        let t = f.keyframes[k].timestamp_ns;
        while next < f.magnetic.len() && f.magnetic[next].timestamp_ns <= t {
            let m = &f.magnetic[next];
            next += 1;
            if let Some(fit) = f.camera_pose_near(m, Some(&camera.rotation)) {
                camera = fit;
            }
        }
        out.push(camera);
    }
    out
}

/// Relative errors against path length over one session.
fn by_length(truth: &[Pose], estimate: &[Pose], lengths: &[f64], sums: &mut [(f64, f64, usize)]) {
    let n = truth.len();
    let mut along = vec![0.0; n];
    for i in 1..n {
        along[i] = along[i - 1] + (truth[i].translation.vector - truth[i - 1].translation.vector).norm();
    }
    for (li, &len) in lengths.iter().enumerate() {
        let mut j = 0;
        for i in 0..n {
            j = j.max(i);
            while j < n && along[j] - along[i] < len {
                j += 1;
            }
            if j >= n {
                break;
            }
            let g = truth[i].inverse() * truth[j];
            let e = estimate[i].inverse() * estimate[j];
            let d = g.inverse() * e;
            sums[li].0 += d.translation.vector.norm();
            sums[li].1 += rotation_angle(&d.rotation).to_degrees();
            sums[li].2 += 1;
        }
    }
}

/// The bundles, the split's prepared sessions and their recordings' paths.
type Loaded = (Vec<Model>, Vec<Prepared>, Vec<PathBuf>);

/// The bundles and the split's prepared sessions of `config`.
fn load(config: &EvalConfig, on_session: &(dyn Fn(&str) + Sync)) -> Result<Loaded, TrainError> {
    if config.bundles.is_empty() {
        return Err(TrainError::Config { field: "bundles".into(), reason: "give at least one bundle".into() });
    }
    if config.path_lengths_m.iter().any(|l| !(l.is_finite() && *l > 0.0)) {
        return Err(TrainError::Config {
            field: "path_lengths".into(),
            reason: format!("{:?}: lengths must be positive", config.path_lengths_m),
        });
    }
    validate_vo_noise(&config.vo_noise)?;
    let models: Vec<Model> = config
        .bundles
        .iter()
        .map(|b| Model::load(b).map_err(|e| TrainError::Export(format!("{}: {e}", b.display()))))
        .collect::<Result<_, _>>()?;
    let first = models[0].config().clone();
    for (m, b) in models.iter().zip(&config.bundles) {
        let c = m.config();
        if (c.flow_width, c.flow_height) != (first.flow_width, first.flow_height) {
            return Err(TrainError::Config {
                field: "bundles".into(),
                reason: format!(
                    "{} takes {}x{} flow, the first bundle {}x{}",
                    b.display(),
                    c.flow_width,
                    c.flow_height,
                    first.flow_width,
                    first.flow_height
                ),
            });
        }
    }
    let dataset = Dataset::open(&config.dataset)?;
    let entries = dataset.split(config.split);
    if entries.is_empty() {
        return Err(TrainError::Dataset(format!("no {} sessions in {}", config.split, config.dataset.display())));
    }
    let features = FeatureConfig {
        flow_width: first.flow_width,
        flow_height: first.flow_height,
        cache_dir: config.cache_dir.clone(),
        use_cache: config.use_cache,
        threads: config.feature_threads,
        keyframe_threshold_px: config.keyframe_threshold_px,
        session_seconds: config.session_seconds,
    };
    let (sessions, paths): (Vec<Prepared>, Vec<PathBuf>) =
        load_sessions(&dataset, &entries, &features, &|name, _| on_session(name))?
            .into_iter()
            .zip(&entries)
            .filter(|(s, _)| s.keyframes.len() >= 2)
            .map(|(s, e)| (Prepared::new(s), dataset.path_of(e)))
            .unzip();
    if sessions.is_empty() {
        return Err(TrainError::Dataset(format!("no {} session has two keyframes", config.split)));
    }
    Ok((models, sessions, paths))
}

/// The policy's pose of a bundle at keyframe 0, as [`run_bundle`] starts it.
fn bundle_start(m: &Model, s: &Prepared, config: &EvalConfig) -> Pose {
    config.initial_pose.unwrap_or(InitialPose::default_for(m.variant())).pose(&s.features, 0)
}

/// Where the filters start: the `--initial-pose` policy (magnetic when not given).
fn filter_start(s: &Prepared, config: &EvalConfig) -> Pose {
    config.initial_pose.unwrap_or(InitialPose::Magnetic).pose(&s.features, 0)
}

/// What `capsule eval --tune-vo` found: the grid for the DVO bundle's increments (when a DVO
/// bundle is given) and for the classical VO's (when configured).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct VoTuning {
    pub dvo: Option<Vec<VoTrial>>,
    pub classical: Option<Vec<VoTrial>>,
}

/// `capsule eval --tune-vo`: the grids of [`tune_vo_noise`] for the first DVO bundle's
/// increments, on the validation split only, and of [`tune_classical_vo_noise`] for the
/// classical VO, on the validation and train splits (nothing of it is trained). The test split
/// is refused: tuning on it would report a fitted figure.
pub fn tune_vo(config: &EvalConfig, on_session: &(dyn Fn(&str) + Sync)) -> Result<VoTuning, TrainError> {
    if config.split != Split::Validation {
        return Err(TrainError::Config {
            field: "split".into(),
            reason: format!("VO noise is tuned on the validation split only, not {}", config.split),
        });
    }
    let (models, sessions, paths) = load(config, on_session)?;
    let filters = FilterSettings::new(config);
    let initials: Vec<Pose> = sessions.iter().map(|s| filter_start(s, config)).collect();
    let dvo = match models.iter().find(|m| m.variant() == Variant::Dvo) {
        None => None,
        Some(dvo) => {
            let mut vo = Vec::with_capacity(sessions.len());
            for s in &sessions {
                let start = bundle_start(dvo, s, config);
                let policy = config.initial_pose.unwrap_or(InitialPose::default_for(Variant::Dvo));
                vo.push((start, run_bundle(dvo, s, policy)?));
            }
            Some(tune_vo_noise(&sessions, &initials, &vo, filters.ekf)?)
        }
    };
    let classical = match &config.classical_vo {
        None => None,
        Some(vc) => {
            // Nothing of the classical VO or its filter is trained, so its noise is tuned on the
            // train sessions as well as the validation ones (every trajectory level, rolling
            // ones included); the test split stays held out.
            let mut sessions = sessions;
            let mut initials = initials;
            let mut paths = paths;
            let mut more = vec![EvalConfig { split: Split::Train, ..config.clone() }];
            for dataset in &config.tuning_datasets {
                for split in [Split::Validation, Split::Train] {
                    more.push(EvalConfig { split, dataset: dataset.clone(), cache_dir: None, ..config.clone() });
                }
            }
            for extra in &more {
                let (_, extra_sessions, extra_paths) = load(extra, on_session)?;
                initials.extend(extra_sessions.iter().map(|s| filter_start(s, config)));
                sessions.extend(extra_sessions);
                paths.extend(extra_paths);
            }
            let runs = run_classical_vo(&paths, vc, config.session_seconds, config.feature_threads, &|p, _| {
                on_session(&format!("classical VO: {}", p.display()))
            })?;
            Some(tune_classical_vo_noise(&sessions, &initials, &runs, filters)?)
        }
    };
    if dvo.is_none() && classical.is_none() {
        return Err(TrainError::Config {
            field: "bundles".into(),
            reason: "tuning needs a DVO bundle or the classical VO".into(),
        });
    }
    Ok(VoTuning { dvo, classical })
}

/// Evaluates `config.bundles` and the baselines on a split.
pub fn evaluate(config: &EvalConfig, on_session: &(dyn Fn(&str) + Sync)) -> Result<EvalReport, TrainError> {
    let (models, sessions, paths) = load(config, on_session)?;
    let filters = FilterSettings::new(config);
    let classical = match &config.classical_vo {
        None => None,
        Some(vc) => Some(run_classical_vo(&paths, vc, config.session_seconds, config.feature_threads, &|p, _| {
            on_session(&format!("classical VO: {}", p.display()))
        })?),
    };
    let dvo = models.iter().position(|m| m.variant() == Variant::Dvo);
    let fusion = models.iter().position(|m| m.variant() == Variant::Fusion);
    let mut notes = vec![TILT_ROLL_NOTE.to_owned()];
    let mut names: Vec<String> = models.iter().map(|m| m.version().to_owned()).collect();
    names.push(MAGNETIC_ONLY.to_owned());
    names.push(MAGNETIC_KALMAN.to_owned());
    if dvo.is_some() {
        names.push(EKF_DVO.to_owned());
    } else {
        notes.push(format!("{EKF_DVO} skipped: no DVO bundle given (its increments are the VO)"));
    }
    if fusion.is_some() {
        names.push(EKF_FUSION.to_owned());
        notes.push(format!(
            "{EKF_FUSION}: the fusion bundle's increments as VO; they are not independent of the magnetic fits the EKF \
             also weighs (the network saw them), so the EKF over-trusts them"
        ));
    }
    if let Some(runs) = &classical {
        names.push(VO_GEOMETRIC.to_owned());
        names.push(EKF_VO.to_owned());
        let (frames, steps, losses, secs) = runs
            .iter()
            .fold((0, 0, 0, 0.0), |(f, st, l, t), r| (f + r.frames, st + r.steps, l + r.losses, t + r.vo_seconds));
        notes.push(format!(
            "classical VO (capsule-vo, frames reduced {}x): {frames} frames, {steps} keyframe steps, {losses} losses, \
             {:.1} ms a frame; its translation's scale is the magnetic Kalman filter's travelled distance, so only \
             its rotation and direction are the frames' own",
            config.classical_vo.map_or(1, |c| c.input_reduction),
            1e3 * secs / frames.max(1) as f64
        ));
    } else {
        notes.push(format!("{VO_GEOMETRIC} and {EKF_VO} skipped (classical VO off)"));
    }
    let methods = names.len();
    let mut scores = Vec::new();
    let mut all_trans: Vec<Vec<f64>> = vec![Vec::new(); methods];
    let mut all_rot: Vec<Vec<f64>> = vec![Vec::new(); methods];
    let mut all_tilt: Vec<Vec<f64>> = vec![Vec::new(); methods];
    let mut all_roll: Vec<Vec<f64>> = vec![Vec::new(); methods];
    let mut sums: Vec<Vec<(f64, f64, usize)>> = vec![vec![(0.0, 0.0, 0); config.path_lengths_m.len()]; methods];
    for (si, s) in sessions.iter().enumerate() {
        let truth: Vec<Pose> = s.features.keyframes[1..].iter().map(|k| k.truth).collect();
        let mut estimates: Vec<Vec<Pose>> = Vec::with_capacity(methods);
        for m in &models {
            estimates.push(run_bundle(m, s, config.initial_pose.unwrap_or(InitialPose::default_for(m.variant())))?);
        }
        let initial = (config.initial_pose == Some(InitialPose::Truth)).then(|| s.features.keyframes[0].truth);
        estimates.push(magnetic_only(s, initial.as_ref()));
        let start = filter_start(s, config);
        estimates.push(magnetic_kalman(s, &start, filters.kalman)?);
        for bundle in [dvo, fusion].into_iter().flatten() {
            let vo_start = bundle_start(&models[bundle], s, config);
            let vo = (&vo_start, estimates[bundle].as_slice());
            let e = ekf_track(s, &start, filters.ekf, Some(vo), &config.vo_noise)?;
            estimates.push(e);
        }
        if let Some(runs) = &classical {
            let run = &runs[si];
            let (vo, ekf) = crate::vo::vo_estimates(
                s,
                run,
                &start,
                filters.kalman,
                filters.classical_ekf,
                &config.classical_vo_noise,
            )?;
            estimates.push(vo);
            estimates.push(ekf);
        }
        let axis = magnet_axis(&s.features);
        for ((mi, name), estimate) in names.iter().enumerate().zip(&estimates) {
            let t = absolute_errors(&truth, estimate, PoseRelation::TranslationPart, Alignment::None)
                .map_err(|e| TrainError::Internal(e.to_string()))?;
            let r = absolute_errors(&truth, estimate, PoseRelation::RotationAngleDeg, Alignment::None)
                .map_err(|e| TrainError::Internal(e.to_string()))?;
            let (tilt, roll): (Vec<f64>, Vec<f64>) = tilt_roll_errors_deg(&truth, estimate, &axis)
                .map_err(|e| TrainError::Internal(e.to_string()))?
                .into_iter()
                .unzip();
            scores.push(SessionScore {
                session: s.features.name.clone(),
                method: name.clone(),
                keyframes: truth.len(),
                ate_translation_m: rmse(&t),
                ate_rotation_deg: rmse(&r),
                ate_tilt_deg: rmse(&tilt),
                ate_roll_deg: rmse(&roll),
            });
            all_trans[mi].extend(t);
            all_rot[mi].extend(r);
            all_tilt[mi].extend(tilt);
            all_roll[mi].extend(roll);
            by_length(&truth, estimate, &config.path_lengths_m, &mut sums[mi]);
        }
    }
    let methods = names
        .iter()
        .enumerate()
        .map(|(mi, name)| MethodScore {
            method: name.clone(),
            ate_translation_m: rmse(&all_trans[mi]),
            ate_rotation_deg: rmse(&all_rot[mi]),
            ate_tilt_deg: rmse(&all_tilt[mi]),
            ate_roll_deg: rmse(&all_roll[mi]),
            keyframes: all_trans[mi].len(),
            by_length: config
                .path_lengths_m
                .iter()
                .zip(&sums[mi])
                .map(|(&length_m, &(t, r, n))| LengthError {
                    length_m,
                    translation_m: if n > 0 { t / n as f64 } else { f64::NAN },
                    rotation_deg: if n > 0 { r / n as f64 } else { f64::NAN },
                    pairs: n,
                })
                .collect(),
        })
        .collect();
    Ok(EvalReport {
        split: config.split,
        sessions: scores,
        methods,
        vo_noise: config.vo_noise,
        classical_vo_noise: classical.is_some().then_some(config.classical_vo_noise),
        notes,
    })
}

/// The report as the tables `capsule eval` prints.
pub fn format_report(report: &EvalReport) -> String {
    use std::fmt::Write as _;
    let mut out = String::new();
    let _ = writeln!(out, "split: {}", report.split);
    let v = &report.vo_noise;
    let _ = writeln!(
        out,
        "EKF VO noise per axis: translation {:.2} mm + {:.2} x |t|, rotation {:.2} deg + {:.2} x angle",
        v.translation_m * 1e3,
        v.translation_rel,
        v.rotation_deg,
        v.rotation_rel
    );
    if let Some(v) = &report.classical_vo_noise {
        let _ = writeln!(
            out,
            "EKF classical-VO noise per axis: translation {:.2} mm + {:.2} x |t|, rotation {:.2} deg + {:.2} x angle",
            v.translation_m * 1e3,
            v.translation_rel,
            v.rotation_deg,
            v.rotation_rel
        );
    }
    let _ = writeln!(out, "\nper session (ATE, no alignment):");
    let _ = writeln!(
        out,
        "{:<22} {:<30} {:>9} {:>11} {:>10} {:>10} {:>10}",
        "session", "method", "keyframes", "trans (mm)", "rot (deg)", "tilt (deg)", "roll (deg)"
    );
    for s in &report.sessions {
        let _ = writeln!(
            out,
            "{:<22} {:<30} {:>9} {:>11.3} {:>10.3} {:>10.3} {:>10.3}",
            s.session,
            s.method,
            s.keyframes,
            s.ate_translation_m * 1e3,
            s.ate_rotation_deg,
            s.ate_tilt_deg,
            s.ate_roll_deg
        );
    }
    let _ = writeln!(out, "\ntranslation ATE (mm) per session:");
    let mut sessions: Vec<&str> = Vec::new();
    for s in &report.sessions {
        if !sessions.contains(&s.session.as_str()) {
            sessions.push(&s.session);
        }
    }
    let _ = write!(out, "{:<22}", "session");
    for m in &report.methods {
        let _ = write!(out, " {:>14}", short(&m.method));
    }
    let _ = writeln!(out);
    for name in &sessions {
        let _ = write!(out, "{name:<22}");
        for m in &report.methods {
            let v = report
                .sessions
                .iter()
                .find(|s| s.session == *name && s.method == m.method)
                .map_or(f64::NAN, |s| s.ate_translation_m * 1e3);
            let _ = write!(out, " {v:>14.3}");
        }
        let _ = writeln!(out);
    }
    let _ = writeln!(out, "\noverall (RMSE over every keyframe):");
    let _ = writeln!(
        out,
        "{:<30} {:>9} {:>11} {:>10} {:>10} {:>10}",
        "method", "keyframes", "trans (mm)", "rot (deg)", "tilt (deg)", "roll (deg)"
    );
    for m in &report.methods {
        let _ = writeln!(
            out,
            "{:<30} {:>9} {:>11.3} {:>10.3} {:>10.3} {:>10.3}",
            m.method,
            m.keyframes,
            m.ate_translation_m * 1e3,
            m.ate_rotation_deg,
            m.ate_tilt_deg,
            m.ate_roll_deg
        );
    }
    let _ = writeln!(out, "\nerror against path length (mean relative error over pairs this far apart):");
    let _ =
        writeln!(out, "{:<30} {:>10} {:>14} {:>14} {:>8}", "method", "length (mm)", "trans (mm)", "rot (deg)", "pairs");
    for m in &report.methods {
        for l in &m.by_length {
            let _ = writeln!(
                out,
                "{:<30} {:>10.1} {:>14.3} {:>14.3} {:>8}",
                m.method,
                l.length_m * 1e3,
                l.translation_m * 1e3,
                l.rotation_deg,
                l.pairs
            );
        }
    }
    if !report.notes.is_empty() {
        let _ = writeln!(out, "\nnotes:");
        for n in &report.notes {
            let _ = writeln!(out, "- {n}");
        }
    }
    out
}

/// A method name cut to a table column.
fn short(name: &str) -> String {
    let name = name.split(' ').next().unwrap_or(name);
    name.chars().take(14).collect()
}

/// The grid search as `capsule eval --tune-vo` prints it (best first, the first `top`).
pub fn format_trials(trials: &[VoTrial], top: usize) -> String {
    use std::fmt::Write as _;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{:>8} {:>8} {:>9} {:>8} {:>8} {:>12} {:>11} {:>10} {:>8}",
        "t (mm)", "t rel", "r (deg)", "r rel", "lateral", "roll (rad/s)", "trans (mm)", "rot (deg)", "score"
    );
    for t in trials.iter().take(top) {
        let _ = writeln!(
            out,
            "{:>8.2} {:>8.2} {:>9.2} {:>8.2} {:>8.1} {:>12.3} {:>11.3} {:>10.3} {:>8.3}",
            t.noise.translation_m * 1e3,
            t.noise.translation_rel,
            t.noise.rotation_deg,
            t.noise.rotation_rel,
            t.noise.lateral_rotation_factor,
            t.roll_rate_sigma,
            t.ate_translation_m * 1e3,
            t.ate_rotation_deg,
            t.score
        );
    }
    out
}

/// Opens a bundle directory (for a quick check of a path before evaluating).
pub fn bundle_exists(dir: &Path) -> bool {
    dir.join(capsule_model::bundle::MANIFEST_FILE).is_file()
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn ate(truth: &[Pose], estimate: &[Pose]) -> f64 {
        rmse(&absolute_errors(truth, estimate, PoseRelation::TranslationPart, Alignment::None).unwrap())
    }

    /// On noisy synthetic fits the filters beat the raw latest fit, and the EKF given the true
    /// increments as VO beats the Kalman filter in rotation (it carries the roll).
    #[test]
    fn the_filters_beat_the_raw_fits_on_synthetic_data() {
        let s = Prepared::new(crate::synthetic::session("x.mcap", 200, 4, 3, 3));
        let truth: Vec<Pose> = s.features.keyframes[1..].iter().map(|k| k.truth).collect();
        let start = s.features.keyframes[0].truth;
        let raw = magnetic_only(&s, Some(&start));
        let kalman = magnetic_kalman(&s, &start, KalmanConfig::default()).unwrap();
        let ekf = ekf_track(&s, &start, EkfConfig::default(), Some((&start, &truth)), &VoNoise::default()).unwrap();
        let (r, k, e) = (ate(&truth, &raw), ate(&truth, &kalman), ate(&truth, &ekf));
        assert!(k < r, "kalman {k} raw {r}");
        assert!(e < r, "ekf {e} raw {r}");
        let rot = |est: &[Pose]| {
            rmse(&absolute_errors(&truth, est, PoseRelation::RotationAngleDeg, Alignment::None).unwrap())
        };
        assert!(rot(&ekf) < rot(&kalman), "ekf {} kalman {}", rot(&ekf), rot(&kalman));
    }
}
