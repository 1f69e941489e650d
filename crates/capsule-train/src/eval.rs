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
//!   averaged over all such pairs.

use std::path::{Path, PathBuf};

use capsule_geometry::{Alignment, ErrorStats, Pose, PoseRelation, absolute_errors, rotation_angle};
use capsule_model::Variant;
use capsule_model::runtime::{Flow, MagneticInput, Model};
use serde::Serialize;

use crate::TrainError;
use crate::dataset::{Dataset, Split};
use crate::features::{FeatureConfig, load_sessions, pose_from_array, pose_to_array};
use crate::train::{InitialPose, Prepared};

/// Path lengths of the relative errors by default, metres.
pub const DEFAULT_PATH_LENGTHS_M: [f64; 5] = [0.005, 0.01, 0.02, 0.04, 0.08];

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
}

/// Errors of one method on one session.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SessionScore {
    pub session: String,
    pub method: String,
    pub keyframes: usize,
    pub ate_translation_m: f64,
    pub ate_rotation_deg: f64,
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
    pub keyframes: usize,
    pub by_length: Vec<LengthError>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalReport {
    pub split: Split,
    pub sessions: Vec<SessionScore>,
    pub methods: Vec<MethodScore>,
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

/// Evaluates `config.bundles` and magnetic-only on a split.
pub fn evaluate(config: &EvalConfig, on_session: &(dyn Fn(&str) + Sync)) -> Result<EvalReport, TrainError> {
    if config.bundles.is_empty() {
        return Err(TrainError::Config { field: "bundles".into(), reason: "give at least one bundle".into() });
    }
    if config.path_lengths_m.iter().any(|l| !(l.is_finite() && *l > 0.0)) {
        return Err(TrainError::Config {
            field: "path_lengths".into(),
            reason: format!("{:?}: lengths must be positive", config.path_lengths_m),
        });
    }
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
    let sessions: Vec<Prepared> = load_sessions(&dataset, &entries, &features, &|name, _| on_session(name))?
        .into_iter()
        .filter(|s| s.keyframes.len() >= 2)
        .map(Prepared::new)
        .collect();
    if sessions.is_empty() {
        return Err(TrainError::Dataset(format!("no {} session has two keyframes", config.split)));
    }

    let mut names: Vec<String> = models.iter().map(|m| m.version().to_owned()).collect();
    names.push("magnetic-only".to_owned());
    let methods = names.len();
    let mut scores = Vec::new();
    let mut all_trans: Vec<Vec<f64>> = vec![Vec::new(); methods];
    let mut all_rot: Vec<Vec<f64>> = vec![Vec::new(); methods];
    let mut sums: Vec<Vec<(f64, f64, usize)>> = vec![vec![(0.0, 0.0, 0); config.path_lengths_m.len()]; methods];
    for s in &sessions {
        let truth: Vec<Pose> = s.features.keyframes[1..].iter().map(|k| k.truth).collect();
        for (mi, name) in names.iter().enumerate() {
            let estimate = match models.get(mi) {
                Some(m) => run_bundle(m, s, config.initial_pose.unwrap_or(InitialPose::default_for(m.variant())))?,
                None => {
                    let initial =
                        (config.initial_pose == Some(InitialPose::Truth)).then(|| s.features.keyframes[0].truth);
                    magnetic_only(s, initial.as_ref())
                }
            };
            let t = absolute_errors(&truth, &estimate, PoseRelation::TranslationPart, Alignment::None)
                .map_err(|e| TrainError::Internal(e.to_string()))?;
            let r = absolute_errors(&truth, &estimate, PoseRelation::RotationAngleDeg, Alignment::None)
                .map_err(|e| TrainError::Internal(e.to_string()))?;
            let rmse = |v: &[f64]| ErrorStats::from_errors(v).map(|s| s.rmse).unwrap_or(f64::NAN);
            scores.push(SessionScore {
                session: s.features.name.clone(),
                method: name.clone(),
                keyframes: truth.len(),
                ate_translation_m: rmse(&t),
                ate_rotation_deg: rmse(&r),
            });
            all_trans[mi].extend(t);
            all_rot[mi].extend(r);
            by_length(&truth, &estimate, &config.path_lengths_m, &mut sums[mi]);
        }
    }
    let rmse = |v: &[f64]| ErrorStats::from_errors(v).map(|s| s.rmse).unwrap_or(f64::NAN);
    let methods = names
        .iter()
        .enumerate()
        .map(|(mi, name)| MethodScore {
            method: name.clone(),
            ate_translation_m: rmse(&all_trans[mi]),
            ate_rotation_deg: rmse(&all_rot[mi]),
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
    Ok(EvalReport { split: config.split, sessions: scores, methods })
}

/// The report as the tables `capsule eval` prints.
pub fn format_report(report: &EvalReport) -> String {
    use std::fmt::Write as _;
    let mut out = String::new();
    let _ = writeln!(out, "split: {}", report.split);
    let _ = writeln!(out, "\nper session (ATE, no alignment):");
    let _ =
        writeln!(out, "{:<22} {:<30} {:>9} {:>14} {:>14}", "session", "method", "keyframes", "trans (mm)", "rot (deg)");
    for s in &report.sessions {
        let _ = writeln!(
            out,
            "{:<22} {:<30} {:>9} {:>14.3} {:>14.3}",
            s.session,
            s.method,
            s.keyframes,
            s.ate_translation_m * 1e3,
            s.ate_rotation_deg
        );
    }
    let _ = writeln!(out, "\noverall (RMSE over every keyframe):");
    let _ = writeln!(out, "{:<30} {:>9} {:>14} {:>14}", "method", "keyframes", "trans (mm)", "rot (deg)");
    for m in &report.methods {
        let _ = writeln!(
            out,
            "{:<30} {:>9} {:>14.3} {:>14.3}",
            m.method,
            m.keyframes,
            m.ate_translation_m * 1e3,
            m.ate_rotation_deg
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
    out
}

/// Opens a bundle directory (for a quick check of a path before evaluating).
pub fn bundle_exists(dir: &Path) -> bool {
    dir.join(capsule_model::bundle::MANIFEST_FILE).is_file()
}
