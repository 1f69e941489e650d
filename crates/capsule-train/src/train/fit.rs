//! The fitting loop: features of the splits, normalisation, epochs of TBPTT with Adam,
//! validation scoring and early stopping, and what it reports.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::Device;
use capsule_geometry::{Alignment, ErrorStats, PoseRelation, absolute_errors};
use capsule_model::{NetConfig, Variant, Weights};
use serde::Serialize;

use super::config::*;
use super::lanes::*;
use super::loss::*;
use crate::TrainError;
use crate::dataset::{Dataset, Split};
use crate::features::{SessionFeatures, load_sessions, pose_from_array, pose_to_array};
use crate::net::{FusionNet, NetState, read};
use crate::rng::Rng;

/// One epoch's summary.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpochReport {
    pub epoch: u32,
    pub train_loss: f64,
    pub validation_loss: f64,
    /// Translation RMSE over the validation sessions' keyframes, metres.
    pub validation_ate_m: f64,
    pub validation_rotation_rmse_deg: f64,
    pub learning_rate: f64,
    /// Since training started (after the features).
    pub elapsed: Duration,
    /// Whether this epoch is the best so far (its weights are kept).
    pub improved: bool,
}

/// What [`train`] reports while it runs.
#[derive(Debug, Clone, PartialEq)]
pub enum Progress {
    /// A session's features are ready (`cached`: read from the cache).
    Features {
        done: usize,
        total: usize,
        session: String,
        cached: bool,
    },
    /// Normalisation and beta are fixed; training starts.
    Started {
        train_sessions: usize,
        validation_sessions: usize,
        train_keyframes: usize,
        beta: f64,
    },
    /// One optimizer step.
    Step {
        epoch: u32,
        step: u64,
        steps_in_epoch: u64,
        loss: f64,
    },
    Epoch(EpochReport),
    /// A session is left out (fewer than two keyframes: nothing to step).
    Skipped {
        session: String,
        reason: String,
    },
    /// Early stopping or the epoch limit ended training; the export check runs.
    Exporting {
        best_epoch: u32,
    },
}

/// A published bundle.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BundleInfo {
    pub version: String,
    pub variant: Variant,
    pub dir: PathBuf,
    pub created_unix_ns: u64,
    /// Hex SHA-256 of `fusion.onnx`.
    pub onnx_sha256: String,
    pub metrics: Metrics,
    /// The dataset and splits trained on.
    pub trained_on: String,
    /// Bytes of the bundle's files.
    pub size_bytes: u64,
    pub beta: f64,
    /// Largest |tract - burn| of the export check, and over how many compared outputs.
    pub export_max_abs_diff: f64,
    pub export_inputs: usize,
    pub epochs: u32,
    pub best_epoch: u32,
    pub training_seconds: f64,
}

/// Loss, translation ATE (m) and rotation RMSE (deg) of predictions against the truth.
pub(crate) fn score(sessions: &[Prepared], predicted: &[Vec<[f64; 7]>], beta: f64) -> Result<Metrics, TrainError> {
    let mut loss = 0.0;
    let mut count = 0usize;
    let mut trans = Vec::new();
    let mut rot = Vec::new();
    for (s, pred) in sessions.iter().zip(predicted) {
        let mut reference = Vec::with_capacity(pred.len());
        let mut estimate = Vec::with_capacity(pred.len());
        for (j, p) in pred.iter().enumerate() {
            let truth = &s.features.keyframes[j + 1].truth;
            let t = pose_to_array(truth);
            if !p.iter().all(|v| v.is_finite()) {
                return Err(TrainError::Diverged(format!("a predicted pose of {} is not finite", s.features.name)));
            }
            loss += pose_loss_f64(p, &t, beta);
            count += 1;
            reference.push(*truth);
            estimate.push(pose_from_array(p).ok_or_else(|| {
                TrainError::Diverged(format!("a predicted pose of {} is degenerate", s.features.name))
            })?);
        }
        trans.extend(
            absolute_errors(&reference, &estimate, PoseRelation::TranslationPart, Alignment::None)
                .map_err(|e| TrainError::Internal(e.to_string()))?,
        );
        rot.extend(
            absolute_errors(&reference, &estimate, PoseRelation::RotationAngleDeg, Alignment::None)
                .map_err(|e| TrainError::Internal(e.to_string()))?,
        );
    }
    let rmse = |v: &[f64]| ErrorStats::from_errors(v).map(|s| s.rmse).unwrap_or(f64::NAN);
    Ok(Metrics {
        validation_loss: if count > 0 { loss / count as f64 } else { f64::NAN },
        validation_ate_m: rmse(&trans),
        validation_rotation_rmse_deg: rmse(&rot),
    })
}

fn check_features<'a>(
    config: &NetConfig,
    sessions: impl Iterator<Item = &'a SessionFeatures>,
) -> Result<(u32, f64), TrainError> {
    let mut quant: Option<(u32, f64)> = None;
    for s in sessions {
        if (s.flow_width, s.flow_height) != (config.flow_width, config.flow_height) {
            return Err(TrainError::Dataset(format!(
                "{}: features are {}x{}, the network takes {}x{}",
                s.name, s.flow_width, s.flow_height, config.flow_width, config.flow_height
            )));
        }
        let q = (s.bins, s.range_px);
        match quant {
            None => quant = Some(q),
            Some(p) if p != q => {
                return Err(TrainError::Dataset(format!(
                    "{}: flow quantised with {} bins over +-{} px, other sessions {} over +-{} px (one network \
                     takes one quantisation: use one camera resolution)",
                    s.name, q.0, q.1, p.0, p.1
                )));
            }
            Some(_) => {}
        }
    }
    quant.ok_or_else(|| TrainError::Dataset("no sessions".into()))
}

/// Everything the export and the manifest need about a finished run.
#[derive(Debug)]
pub struct TrainedModel {
    pub weights: Weights,
    pub beta: f64,
    pub metrics: Metrics,
    pub epochs: u32,
    pub best_epoch: u32,
    pub training_seconds: f64,
    pub history: Vec<EpochReport>,
    /// Validation sessions, for the export check on real inputs.
    pub validation: Vec<Prepared>,
    pub train_files: Vec<String>,
    pub validation_files: Vec<String>,
    pub normalization_method: &'static str,
}

/// Loads the features of the training and validation splits on worker threads, reporting each
/// session as it is ready.
#[allow(clippy::type_complexity)]
fn load_splits(
    dataset: &Dataset,
    config: &TrainConfig,
    progress: &mut dyn FnMut(Progress),
) -> Result<(Vec<SessionFeatures>, Vec<SessionFeatures>, Vec<String>, Vec<String>), TrainError> {
    let train = dataset.split(Split::Train);
    let validation = dataset.split(Split::Validation);
    let files = |v: &[&crate::SessionEntry]| v.iter().map(|e| e.file.clone()).collect::<Vec<_>>();
    let (train_files, validation_files) = (files(&train), files(&validation));
    let all: Vec<&crate::SessionEntry> = train.iter().chain(&validation).copied().collect();
    let total = all.len();
    let feature_config = config.feature_config();
    let (tx, rx) = std::sync::mpsc::sync_channel::<(String, bool)>(total.max(1));
    let loaded = std::thread::scope(|scope| {
        let worker = scope.spawn(move || {
            load_sessions(dataset, &all, &feature_config, &|name, outcome| {
                let _ = tx.send((name.to_owned(), *outcome == crate::features::CacheOutcome::Hit));
            })
        });
        for (done, (session, cached)) in rx.iter().enumerate() {
            progress(Progress::Features { done: done + 1, total, session, cached });
        }
        worker.join().map_err(|_| TrainError::Internal("the feature thread panicked".into()))
    })??;
    let mut loaded = loaded;
    let validation_features = loaded.split_off(train.len());
    Ok((loaded, validation_features, train_files, validation_files))
}

/// Trains a network (no export): features, normalisation, epochs with early stopping.
pub fn fit(
    config: &TrainConfig,
    dataset: &Dataset,
    progress: &mut dyn FnMut(Progress),
    cancel: &AtomicBool,
) -> Result<TrainedModel, TrainError> {
    config.validate()?;
    let n_train = dataset.split(Split::Train).len();
    let n_val = dataset.split(Split::Validation).len();
    if n_train == 0 {
        return Err(TrainError::Dataset(format!("{} has no training sessions", dataset.root().display())));
    }
    if n_val == 0 {
        return Err(TrainError::Dataset(format!(
            "{} has no validation sessions (early stopping needs them)",
            dataset.root().display()
        )));
    }
    let (train_features, validation_features, train_files, validation_files) = load_splits(dataset, config, progress)?;
    if cancel.load(Ordering::SeqCst) {
        return Err(TrainError::Cancelled);
    }
    let mut model = fit_features(config, train_features, validation_features, progress, cancel)?;
    model.train_files = train_files;
    model.validation_files = validation_files;
    Ok(model)
}

/// Trains on features already in memory (what [`fit`] does after loading them).
pub fn fit_features(
    config: &TrainConfig,
    train_features: Vec<SessionFeatures>,
    validation_features: Vec<SessionFeatures>,
    progress: &mut dyn FnMut(Progress),
    cancel: &AtomicBool,
) -> Result<TrainedModel, TrainError> {
    config.validate()?;
    let mut usable = |v: Vec<SessionFeatures>| -> Vec<SessionFeatures> {
        v.into_iter()
            .filter(|s| {
                let ok = s.keyframes.len() >= 2;
                if !ok {
                    progress(Progress::Skipped {
                        session: s.name.clone(),
                        reason: format!("{} keyframe(s): nothing to step", s.keyframes.len()),
                    });
                }
                ok
            })
            .collect()
    };
    let train_features = usable(train_features);
    let validation_features = usable(validation_features);
    if train_features.is_empty() || validation_features.is_empty() {
        return Err(TrainError::Dataset("training needs at least one training and one validation session".into()));
    }
    let train_files = train_features.iter().map(|s| s.name.clone()).collect();
    let validation_files = validation_features.iter().map(|s| s.name.clone()).collect();
    let mut net_config = config.net_config();
    let (bins, range) = check_features(&net_config, train_features.iter().chain(&validation_features))?;
    net_config.bins = bins;
    net_config.range_px = range;
    let normalization = estimate_normalization(&train_features);
    let beta = config.beta.unwrap_or_else(|| estimate_beta(&train_features));
    let train: Vec<Prepared> = train_features.into_iter().map(Prepared::new).collect();
    let validation: Vec<Prepared> = validation_features.into_iter().map(Prepared::new).collect();
    let train_keyframes: usize = train.iter().map(|s| s.keyframes() - 1).sum();
    progress(Progress::Started {
        train_sessions: train.len(),
        validation_sessions: validation.len(),
        train_keyframes,
        beta,
    });

    let plain = Device::flex();
    plain.seed(config.seed);
    let device = plain.clone().autodiff();
    let mut net = FusionNet::init(&net_config, &normalization, config.seed, &device)?;
    let mut optimizer =
        AdamConfig::new().with_beta_1(ADAM_BETA1).with_beta_2(ADAM_BETA2).with_epsilon(ADAM_EPSILON).init();
    let policy = config.initial_pose();
    let mut rng = Rng::new(config.seed.wrapping_add(1));
    let window = config.window as usize;
    let lane_len = window * config.lane_windows as usize;
    let beta32 = beta as f32;
    let started = Instant::now();
    let mut lr = config.learning_rate;
    let mut best: Option<(f64, u32, Weights, Metrics)> = None;
    let mut history = Vec::new();
    let mut since_best = 0;
    let mut epochs = 0;
    let mut step: u64 = 0;
    for epoch in 1..=config.max_epochs {
        epochs = epoch;
        let mut lanes = make_lanes(&train, lane_len, &mut rng);
        rng.shuffle(&mut lanes);
        let batches: Vec<&[Lane]> = lanes.chunks(config.batch_size as usize).collect();
        let steps_in_epoch: u64 =
            batches.iter().map(|b| b.iter().map(Lane::steps).max().unwrap_or(0).div_ceil(window) as u64).sum();
        let mut epoch_loss = 0.0;
        let mut epoch_keyframes = 0.0;
        let mut epoch_step = 0u64;
        for batch in &batches {
            let longest = batch.iter().map(Lane::steps).max().unwrap_or(0);
            let mut state = NetState::zeros(&net, initial_poses(&train, batch, policy, &device));
            let mut from = 0;
            while from < longest {
                if cancel.load(Ordering::SeqCst) {
                    return Err(TrainError::Cancelled);
                }
                let count = window.min(longest - from);
                let (next, loss, keyframes) =
                    run_steps(&net, &train, batch, from, count, state, beta32, Some((&mut rng, config.dropout)), None)?;
                from += count;
                state = next.detach();
                let Some(loss) = loss else { break };
                let mean = loss / keyframes as f32;
                let value = f64::from(read(mean.clone())?.first().copied().unwrap_or(f32::NAN));
                if !value.is_finite() {
                    return Err(TrainError::Diverged(format!(
                        "epoch {epoch}: the loss is {value}; lower learning_rate"
                    )));
                }
                let grads = GradientsParams::from_grads(mean.backward(), &net);
                net = optimizer.step(lr, net, grads);
                epoch_loss += value * keyframes;
                epoch_keyframes += keyframes;
                step += 1;
                epoch_step += 1;
                progress(Progress::Step { epoch, step, steps_in_epoch, loss: value });
            }
        }
        let valid = net.valid();
        let predicted = predict_sessions(&valid, &validation, policy, &plain)?;
        let metrics = score(&validation, &predicted, beta)?;
        let figure = config.select_on.figure(&metrics);
        let improved = best.as_ref().is_none_or(|(b, ..)| figure < *b);
        let report = EpochReport {
            epoch,
            train_loss: if epoch_keyframes > 0.0 { epoch_loss / epoch_keyframes } else { f64::NAN },
            validation_loss: metrics.validation_loss,
            validation_ate_m: metrics.validation_ate_m,
            validation_rotation_rmse_deg: metrics.validation_rotation_rmse_deg,
            learning_rate: lr,
            elapsed: started.elapsed(),
            improved,
        };
        let _ = epoch_step;
        history.push(report.clone());
        progress(Progress::Epoch(report));
        if improved {
            best = Some((figure, epoch, valid.to_weights()?, metrics));
            since_best = 0;
        } else {
            since_best += 1;
            if since_best >= config.patience {
                break;
            }
        }
        lr *= config.lr_decay;
        if config.max_seconds.is_some_and(|s| started.elapsed().as_secs_f64() >= s) {
            break;
        }
    }
    let (_, best_epoch, weights, metrics) = best.ok_or_else(|| TrainError::Internal("no epoch ran".into()))?;
    Ok(TrainedModel {
        weights,
        beta,
        metrics,
        epochs,
        best_epoch,
        training_seconds: started.elapsed().as_secs_f64(),
        history,
        validation,
        train_files,
        validation_files,
        normalization_method: NORMALIZATION_METHOD,
    })
}
