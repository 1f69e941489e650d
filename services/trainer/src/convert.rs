//! Wire <-> domain for the trainer: `TrainRequest` -> a validated `TrainConfig` and dataset
//! path; bundle manifests and training progress -> `ModelInfo` and `TrainProgress`.

use std::path::{Component, Path, PathBuf};

use capsule_model::{Manifest, Variant};
use capsule_proto::v1;
use capsule_train::{Progress, TrainConfig};

use crate::error::TrainerError;

/// `TrainRequest` -> validated `TrainConfig` (capsule-train's own conversion); errors name the
/// request field. The dataset path is resolved separately, under the data root.
pub fn train_config(req: &v1::TrainRequest) -> Result<TrainConfig, TrainerError> {
    TrainConfig::from_request(req).map(|(_, config)| config).map_err(|e| TrainerError::InvalidRequest(e.to_string()))
}

/// Resolves `dataset_dir` under `root`: relative names are taken from `root`; `..` components
/// are refused; the result must be a directory with a `manifest.json`.
pub fn resolve_dataset(root: &Path, dataset_dir: &str) -> Result<PathBuf, TrainerError> {
    if dataset_dir.trim().is_empty() {
        return Err(TrainerError::InvalidRequest(
            "dataset_dir is empty: name a directory made by `capsule dataset` (it holds manifest.json)".to_string(),
        ));
    }
    let requested = Path::new(dataset_dir);
    if requested.components().any(|c| matches!(c, Component::ParentDir)) {
        return Err(TrainerError::InvalidRequest(format!("dataset_dir {dataset_dir:?} must not contain `..`")));
    }
    let root = root.canonicalize().map_err(|e| {
        TrainerError::Precondition(format!("the trainer's data root {} is unusable: {e}", root.display()))
    })?;
    let joined = if requested.is_absolute() { requested.to_path_buf() } else { root.join(requested) };
    let path = joined.canonicalize().map_err(|e| {
        TrainerError::InvalidRequest(format!(
            "dataset_dir {dataset_dir:?} ({}) cannot be opened: {e}",
            joined.display()
        ))
    })?;
    if !path.starts_with(&root) {
        return Err(TrainerError::InvalidRequest(format!(
            "dataset_dir {dataset_dir:?} is outside the trainer's data root {}",
            root.display()
        )));
    }
    if !path.join("manifest.json").is_file() {
        return Err(TrainerError::InvalidRequest(format!(
            "dataset_dir {dataset_dir:?} has no manifest.json: make one with `capsule dataset --out DIR`"
        )));
    }
    Ok(path)
}

pub fn variant_to_wire(v: Variant) -> v1::ModelVariant {
    match v {
        Variant::Fusion => v1::ModelVariant::Fusion,
        Variant::Dvo => v1::ModelVariant::Dvo,
    }
}

/// A bundle's manifest as the wire's `ModelInfo`.
pub fn model_info(manifest: &Manifest, dir: &Path) -> v1::ModelInfo {
    let mut size = manifest.files.values().map(|f| f.bytes).sum::<u64>();
    if let Ok(m) = std::fs::metadata(dir.join("manifest.json")) {
        size += m.len();
    }
    v1::ModelInfo {
        version: manifest.version.clone(),
        variant: variant_to_wire(manifest.variant) as i32,
        created_unix_ns: manifest.created_unix_ns,
        onnx_sha256: manifest.files.get("fusion.onnx").map(|f| f.sha256.clone()).unwrap_or_default(),
        metrics: Some(v1::ModelMetrics {
            validation_loss: manifest.metrics.validation_loss.unwrap_or(f64::NAN),
            validation_ate_m: manifest.metrics.validation_ate_m.unwrap_or(f64::NAN),
            validation_rotation_rmse_deg: manifest
                .metrics
                .validation_rotation_rmse_rad
                .map(f64::to_degrees)
                .unwrap_or(f64::NAN),
        }),
        trained_on: manifest.training.dataset.clone(),
        size_bytes: size,
        beta: manifest.beta,
    }
}

pub fn epoch_to_wire(e: &capsule_train::EpochReport) -> v1::TrainProgress {
    v1::TrainProgress {
        progress: Some(v1::train_progress::Progress::Epoch(v1::EpochReport {
            epoch: e.epoch,
            train_loss: e.train_loss,
            validation_loss: e.validation_loss,
            validation_ate_m: e.validation_ate_m,
            learning_rate: e.learning_rate,
            elapsed_ns: u64::try_from(e.elapsed.as_nanos()).unwrap_or(u64::MAX),
        })),
    }
}

/// A finished training's bundle on the wire.
pub fn finished_to_wire(manifest: &Manifest, dir: &Path) -> v1::TrainProgress {
    v1::TrainProgress { progress: Some(v1::train_progress::Progress::Finished(model_info(manifest, dir))) }
}

/// The progress reports that go on the wire as they come (`None`: not sent).
pub fn progress_to_wire(p: &Progress) -> Option<v1::TrainProgress> {
    match p {
        Progress::Step { epoch, step, steps_in_epoch, loss } => Some(v1::TrainProgress {
            progress: Some(v1::train_progress::Progress::Step(v1::StepReport {
                epoch: *epoch,
                step: *step,
                steps_in_epoch: *steps_in_epoch,
                loss: *loss,
            })),
        }),
        Progress::Epoch(e) => Some(epoch_to_wire(e)),
        _ => None,
    }
}
