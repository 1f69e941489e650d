//! A whole training run: fit ([`crate::train::fit`]), then export and publish
//! ([`crate::export::publish`]). Kept apart from both so that neither imports the other's
//! caller (no import circle between `train` and `export`).

use std::path::Path;
use std::sync::atomic::AtomicBool;

use crate::TrainError;
use crate::dataset::Dataset;
use crate::train::{BundleInfo, Progress, TrainConfig, fit};

/// Trains on `dataset` and publishes a verified bundle into `registry_dir`.
///
/// `progress` receives feature, step and epoch reports; setting `cancel` stops at the next
/// step with [`TrainError::Cancelled`]. Nothing is published unless the export check passes
/// ([`TrainError::ExportMismatch`]).
pub fn train(
    config: &TrainConfig,
    dataset: &Path,
    registry_dir: &Path,
    progress: &mut dyn FnMut(Progress),
    cancel: &AtomicBool,
) -> Result<BundleInfo, TrainError> {
    config.validate()?;
    let data = Dataset::open(dataset)?;
    let model = fit(config, &data, progress, cancel)?;
    progress(Progress::Exporting { best_epoch: model.best_epoch });
    crate::export::publish(config, &data, &model, registry_dir)
}
