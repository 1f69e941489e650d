//! Export and its verification: the trained weights go through `capsule_model`'s ONNX writer,
//! tract loads the graphs, and tract's outputs are compared with burn's forward pass (the same
//! inference path, dropout off) on random inputs and on real inputs from the dataset, over
//! chained steps. If any output differs by more than [`EXPORT_TOLERANCE`] the bundle is not
//! published ([`TrainError::ExportMismatch`]); otherwise the largest difference goes into the
//! manifest's `export_check`.

use std::collections::BTreeMap;
use std::path::Path;

use burn::module::Module;
use burn::tensor::{Device, Tensor};
use capsule_model::bundle::{BundleMeta, ExportCheck, Metrics as ManifestMetrics, TrainingInfo, write_bundle};
use capsule_model::runtime::{Flow, MagneticInput, Model, RuntimeOptions, State};
use capsule_model::weights::{ANCHOR_LEN, MAGNETIC_LEN, POSE_LEN};
use capsule_model::{Variant, Weights};

use crate::TrainError;
use crate::dataset::Dataset;
use crate::features::pose_to_array;
use crate::net::{FusionNet, NetState, matrix, read};
use crate::rng::Rng;
use crate::train::{BETA_METHOD, BundleInfo, InitialPose, Metrics, Prepared, TrainConfig, TrainedModel};

/// Largest accepted |tract - burn| over every output value.
pub const EXPORT_TOLERANCE: f64 = 1e-4;
/// Sessions and chained steps of the random-input check.
const RANDOM_SESSIONS: usize = 4;
const RANDOM_STEPS: usize = 6;
const RANDOM_MAGNETIC_PER_STEP: usize = 3;
/// Chained keyframes of each real session compared.
const REAL_STEPS: usize = 40;
/// Real sessions compared.
const REAL_SESSIONS: usize = 2;

/// One magnetic input of a check: the graph's raw values and the camera position for the
/// anchor (`None`: not given).
type Sample = ([f32; MAGNETIC_LEN], Option<[f32; 3]>);
/// Chained steps of a check: per step, each session's magnetic inputs and its planar flow.
type Steps = Vec<(Vec<Vec<Sample>>, Vec<Vec<f32>>)>;

/// Result of the export check.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CheckReport {
    /// Largest |tract - burn| over every output value compared.
    pub max_abs_diff: f64,
    /// Steps (magnetic and core) compared.
    pub inputs: usize,
    /// Where the largest difference occurred (for the error message).
    pub worst: &'static str,
}

fn model_err(e: capsule_model::ModelError) -> TrainError {
    TrainError::Export(e.to_string())
}

struct Tracker {
    max: f64,
    worst: &'static str,
    inputs: usize,
}

impl Tracker {
    fn compare(&mut self, burn: &[f32], tract: &[f32], what: &'static str) {
        for (a, b) in burn.iter().zip(tract) {
            let d = (f64::from(*a) - f64::from(*b)).abs();
            // A NaN on either side is a failure, not a silently ignored value.
            let d = if d.is_nan() { f64::INFINITY } else { d };
            if d > self.max {
                self.max = d;
                self.worst = what;
            }
        }
        if burn.len() != tract.len() {
            self.max = f64::INFINITY;
            self.worst = what;
        }
    }
}

fn state_values(s: &[State], f: impl Fn(&State) -> &[f32]) -> Vec<f32> {
    s.iter().flat_map(|st| f(st).to_vec()).collect()
}

/// Runs burn and tract side by side from the same initial poses, feeding both the same
/// magnetic and flow inputs, and compares every output after every step.
fn chained(
    net: &FusionNet,
    tract: &Model,
    initial: &[[f32; POSE_LEN]],
    steps: &Steps,
    tracker: &mut Tracker,
    device: &Device,
) -> Result<(), TrainError> {
    let n = initial.len();
    let fusion = net.config.variant == Variant::Fusion;
    let mut states: Vec<State> =
        initial.iter().map(|p| tract.new_state(*p)).collect::<Result<_, _>>().map_err(model_err)?;
    let pose0 = matrix(initial.iter().flatten().copied().collect(), n, POSE_LEN, device);
    let mut burn = NetState::zeros(net, pose0);
    // The anchor as `capsule_model::State` keeps it, mirrored for burn.
    let mut anchors = vec![[0f32; ANCHOR_LEN]; n];
    for (magnetic, flows) in steps {
        // Magnetic samples: the k-th sample of every session at once.
        let count = magnetic.iter().map(Vec::len).max().unwrap_or(0);
        if fusion {
            for k in 0..count {
                if magnetic.iter().any(|m| m.len() <= k) {
                    return Err(TrainError::Internal("the export check needs equal sample counts".into()));
                }
                let raw: Vec<f32> = magnetic.iter().flat_map(|m| m[k].0).collect();
                for (a, m) in anchors.iter_mut().zip(magnetic) {
                    if let (v, Some(p)) = m[k]
                        && v[6] > 0.5
                    {
                        *a = [p[0], p[1], p[2], 1.0];
                    }
                }
                let (h, c) = net.magnetic_step(
                    matrix(raw, n, MAGNETIC_LEN, device),
                    &burn.pose,
                    burn.mag_h.take().ok_or_else(|| TrainError::Internal("no magnetic state".into()))?,
                    burn.mag_c.take().ok_or_else(|| TrainError::Internal("no magnetic state".into()))?,
                );
                let mut batch: Vec<(&mut State, MagneticInput)> = states
                    .iter_mut()
                    .zip(magnetic)
                    .map(|(s, m)| {
                        let (v, camera) = m[k];
                        let input = MagneticInput {
                            position_m: [v[0], v[1], v[2]],
                            axis: [v[3], v[4], v[5]],
                            valid: v[6] > 0.5,
                            dt_s: v[7],
                            camera_position_m: camera,
                        };
                        (s, input)
                    })
                    .collect();
                tract.step_magnetic(&mut batch).map_err(model_err)?;
                tracker.compare(&read(h.clone())?, &state_values(&states, |s| &s.mag_h), "mag_h_out");
                tracker.compare(&read(c.clone())?, &state_values(&states, |s| &s.mag_c), "mag_c_out");
                tracker.inputs += n;
                burn.mag_h = Some(h);
                burn.mag_c = Some(c);
            }
        }
        let cfg = &net.config;
        let flow_values: Vec<f32> = flows.iter().flatten().copied().collect();
        let flow = Tensor::<4>::from_data(
            burn::tensor::TensorData::new(flow_values, vec![n, 2, cfg.flow_height, cfg.flow_width]),
            device,
        );
        let anchor = matrix(anchors.iter().flatten().copied().collect(), n, ANCHOR_LEN, device);
        let (pose, h, c) =
            net.core_step(flow, &burn.pose, burn.mag_h.as_ref(), Some(&anchor), burn.core_h, burn.core_c, None);
        for a in &mut anchors {
            a[3] = 0.0;
        }
        let mut batch: Vec<(&mut State, Flow<'_>)> =
            states.iter_mut().zip(flows).map(|(s, f)| (s, Flow::PlanarF32(f.as_slice()))).collect();
        tract.step_core(&mut batch).map_err(model_err)?;
        tracker.compare(&read(pose.clone())?, &state_values(&states, |s| &s.pose), "pose_out");
        tracker.compare(&read(h.clone())?, &state_values(&states, |s| &s.core_h), "core_h_out");
        tracker.compare(&read(c.clone())?, &state_values(&states, |s| &s.core_c), "core_c_out");
        tracker.inputs += n;
        burn = NetState { pose, mag_h: burn.mag_h, mag_c: burn.mag_c, core_h: h, core_c: c };
    }
    Ok(())
}

/// Random inputs: poses near the training volume, magnetic fits around them (some invalid),
/// flow bins spread around zero motion with a few extreme bins.
fn random_inputs(net: &FusionNet, seed: u64) -> (Vec<[f32; POSE_LEN]>, Steps) {
    let mut rng = Rng::new(seed ^ 0xE4_0000);
    let cfg = &net.config;
    let nrm = &net.normalization;
    let bins = cfg.bins as f64;
    let mut initial = Vec::new();
    for _ in 0..RANDOM_SESSIONS {
        let q: Vec<f64> = (0..4).map(|_| rng.unit() * 2.0 - 1.0).collect();
        let qn = q.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-3);
        let mut p = [0f32; POSE_LEN];
        for (v, c) in p.iter_mut().zip(nrm.pos_center_m) {
            *v = (c + (rng.unit() * 2.0 - 1.0) * 2.0 * nrm.pos_scale_m) as f32;
        }
        for i in 0..4 {
            p[3 + i] = (q[i] / qn) as f32;
        }
        initial.push(p);
    }
    let mut steps = Vec::new();
    for _ in 0..RANDOM_STEPS {
        let magnetic = initial
            .iter()
            .map(|p| {
                (0..RANDOM_MAGNETIC_PER_STEP)
                    .map(|_| {
                        let valid = rng.unit() > 0.2;
                        let mut v = [0f32; MAGNETIC_LEN];
                        if valid {
                            for i in 0..3 {
                                v[i] = p[i] + rng.symmetric(0.01);
                            }
                            let a: Vec<f64> = (0..3).map(|_| rng.unit() * 2.0 - 1.0).collect();
                            let an = a.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-3);
                            for i in 0..3 {
                                v[3 + i] = (a[i] / an) as f32;
                            }
                            v[6] = 1.0;
                        }
                        v[7] = (rng.unit() * 0.03) as f32;
                        // The camera 12 mm ahead of the magnet along its axis, as in the simulator.
                        let camera = valid.then(|| [0, 1, 2].map(|i| v[i] + 0.012 * v[3 + i]));
                        (v, camera)
                    })
                    .collect()
            })
            .collect();
        let flows = (0..RANDOM_SESSIONS)
            .map(|_| {
                (0..2 * cfg.flow_width * cfg.flow_height)
                    .map(|_| {
                        let u = rng.unit();
                        let b = if u < 0.01 {
                            if rng.unit() < 0.5 { 0.0 } else { bins - 1.0 }
                        } else {
                            (bins / 2.0 + (rng.unit() * 2.0 - 1.0) * 30.0).round()
                        };
                        b.clamp(0.0, bins - 1.0) as f32
                    })
                    .collect()
            })
            .collect();
        steps.push((magnetic, flows));
    }
    (initial, steps)
}

/// The first keyframes of a real session, with the magnetic poses the trainer applies before
/// each.
fn real_inputs(s: &Prepared, policy: InitialPose) -> ([f32; POSE_LEN], Steps) {
    let init = pose_to_array(&policy.pose(&s.features, 0)).map(|v| v as f32);
    let last = (s.keyframes() - 1).min(REAL_STEPS);
    let steps = (1..=last)
        .map(|k| {
            let (lo, hi) = s.mag_range[k];
            let flow = s.features.keyframes[k].flow.iter().map(|&b| f32::from(b)).collect();
            let samples = s.magnetic[lo..hi].iter().copied().zip(s.camera[lo..hi].iter().copied()).collect();
            (vec![samples], vec![flow])
        })
        .collect();
    (init, steps)
}

/// Compares burn (`net`) with tract running the graphs written from `exported`, on random
/// and real (`real`, up to two sessions) inputs. `exported` is normally `net.to_weights()`;
/// tests pass altered weights to see the check fail.
pub fn check_export(
    net: &FusionNet,
    exported: &Weights,
    real: &[Prepared],
    policy: InitialPose,
    seed: u64,
) -> Result<CheckReport, TrainError> {
    let device = Device::flex();
    let net = net.valid();
    let options = RuntimeOptions { batch_sizes: vec![1, RANDOM_SESSIONS] };
    let tract = Model::from_weights(exported, &options).map_err(model_err)?;
    let mut tracker = Tracker { max: 0.0, worst: "nothing", inputs: 0 };
    let (initial, steps) = random_inputs(&net, seed);
    chained(&net, &tract, &initial, &steps, &mut tracker, &device)?;
    for s in real.iter().take(REAL_SESSIONS) {
        let (init, steps) = real_inputs(s, policy);
        chained(&net, &tract, &[init], &steps, &mut tracker, &device)?;
    }
    Ok(CheckReport { max_abs_diff: tracker.max, inputs: tracker.inputs, worst: tracker.worst })
}

/// The check of [`check_export`] as a pass/fail.
pub fn verify_export(
    net: &FusionNet,
    exported: &Weights,
    real: &[Prepared],
    policy: InitialPose,
    seed: u64,
) -> Result<CheckReport, TrainError> {
    let report = check_export(net, exported, real, policy, seed)?;
    if report.max_abs_diff.is_nan() || report.max_abs_diff > EXPORT_TOLERANCE {
        return Err(TrainError::ExportMismatch {
            max_abs_diff: report.max_abs_diff,
            tolerance: EXPORT_TOLERANCE,
            input: format!("{} (over {} chained steps of random and real inputs)", report.worst, report.inputs),
        });
    }
    Ok(report)
}

fn hyperparameters(config: &TrainConfig) -> BTreeMap<String, serde_json::Value> {
    match serde_json::to_value(config) {
        Ok(serde_json::Value::Object(map)) => map.into_iter().filter(|(k, _)| k != "command_line").collect(),
        _ => BTreeMap::new(),
    }
}

fn dir_size(dir: &Path) -> u64 {
    std::fs::read_dir(dir)
        .map(|entries| entries.filter_map(Result::ok).filter_map(|e| e.metadata().ok()).map(|m| m.len()).sum())
        .unwrap_or(0)
}

/// Verifies the trained model's export and publishes it as a bundle in `registry_dir`.
pub fn publish(
    config: &TrainConfig,
    dataset: &Dataset,
    model: &TrainedModel,
    registry_dir: &Path,
) -> Result<BundleInfo, TrainError> {
    let device = Device::flex();
    let net = FusionNet::from_weights(&model.weights, &device)?;
    let report = verify_export(&net, &model.weights, &model.validation, config.initial_pose(), config.seed)?;
    let verified = Model::from_weights(&model.weights, &RuntimeOptions { batch_sizes: vec![1] }).map_err(model_err)?;
    let verified_sha =
        verified.manifest().files.get(capsule_model::onnx::FUSION_FILE).map(|f| f.sha256.clone()).unwrap_or_default();

    let mut splits = BTreeMap::new();
    splits.insert("train".to_owned(), model.train_files.clone());
    splits.insert("validation".to_owned(), model.validation_files.clone());
    let mut extra = BTreeMap::new();
    extra.insert("normalization_method".to_owned(), serde_json::Value::from(model.normalization_method));
    extra.insert("epochs".to_owned(), serde_json::Value::from(model.epochs));
    extra.insert("best_epoch".to_owned(), serde_json::Value::from(model.best_epoch));
    extra.insert("initial_pose".to_owned(), serde_json::to_value(config.initial_pose()).unwrap_or_default());
    extra.insert("split_rule".to_owned(), serde_json::Value::from(dataset.split_rule()));
    extra.insert("preprocessing".to_owned(), serde_json::Value::from(config.feature_config().pipeline_description()?));
    extra.insert("history".to_owned(), serde_json::to_value(&model.history).unwrap_or_default());
    let dataset_sha256 =
        std::fs::read(dataset.root().join("manifest.json")).ok().map(|b| capsule_model::onnx::sha256_hex(&b));
    let training = TrainingInfo {
        dataset: dataset.root().display().to_string(),
        dataset_sha256,
        splits,
        hyperparameters: hyperparameters(config),
        beta_method: if config.beta.is_some() { "given".to_owned() } else { BETA_METHOD.to_owned() },
        command: config.command_line.clone(),
        duration_s: Some(model.training_seconds),
        preprocess: Some(config.feature_config().preprocess_record()?),
        extra,
    };
    let mut metric_extra = BTreeMap::new();
    metric_extra.insert(
        "validation_rotation_rmse_deg".to_owned(),
        serde_json::Value::from(model.metrics.validation_rotation_rmse_deg),
    );
    let metrics = ManifestMetrics {
        validation_loss: Some(model.metrics.validation_loss),
        validation_ate_m: Some(model.metrics.validation_ate_m),
        validation_rotation_rmse_rad: Some(model.metrics.validation_rotation_rmse_deg.to_radians()),
        extra: metric_extra,
    };
    let meta = BundleMeta {
        beta: model.beta,
        training,
        metrics,
        export_check: Some(ExportCheck {
            max_abs_diff: report.max_abs_diff,
            inputs: report.inputs as u64,
            reference: "burn 0.22.1 flex forward (the trainer's inference path, dropout off), random and real \
                        inputs over chained steps"
                .to_owned(),
        }),
        created_unix_ns: None,
    };
    let info = write_bundle(registry_dir, &model.weights, meta).map_err(model_err)?;
    let written = info.manifest.files.get(capsule_model::onnx::FUSION_FILE).map(|f| f.sha256.clone());
    if written.as_deref() != Some(verified_sha.as_str()) {
        let _ = std::fs::remove_dir_all(&info.dir);
        return Err(TrainError::Export(format!(
            "the written fusion.onnx (sha256 {written:?}) is not the verified one ({verified_sha}); removed {}",
            info.dir.display()
        )));
    }
    Ok(BundleInfo {
        version: info.version.clone(),
        variant: config.variant,
        created_unix_ns: info.manifest.created_unix_ns,
        onnx_sha256: verified_sha,
        metrics: Metrics { ..model.metrics.clone() },
        trained_on: format!(
            "{} (train: {}; validation: {})",
            dataset.root().display(),
            model.train_files.join(", "),
            model.validation_files.join(", ")
        ),
        size_bytes: dir_size(&info.dir),
        beta: model.beta,
        export_max_abs_diff: report.max_abs_diff,
        export_inputs: report.inputs,
        epochs: model.epochs,
        best_epoch: model.best_epoch,
        training_seconds: model.training_seconds,
        dir: info.dir,
    })
}
