//! Trainer of the fusion network (see `docs/model.md`): burn on CPU, ONNX export through
//! `capsule-model`, verified with tract before publishing.
//!
//! | module | owns |
//! | --- | --- |
//! | [`dataset`] | a `capsule dataset` directory and its manifest (splits by stomach and camera) |
//! | [`features`] | sessions through the session cores the services run (`capsule_vision::PreprocessSession`, `capsule_magnetics::TrackSession`); the on-disk feature cache |
//! | [`net`] | the network in burn and its conversion to `capsule_model::Weights` |
//! | [`train`] | fitting: [`TrainConfig`] (`config`), lanes and batches (`lanes`), loss and normalisation (`loss`), the fitting loop (`fit`) |
//! | [`export`] | writing the graphs, checking tract against burn, publishing the bundle |
//! | `run` | [`train()`]: fit, then export and publish (above both, so neither imports the other) |
//! | [`eval`] | trajectory errors of bundles, magnetic-only and against path length |
//! | [`cli`] | `capsule train` and `capsule eval` arguments and entry points |

pub mod cli;
pub mod dataset;
pub mod eval;
pub mod export;
pub mod features;
pub mod net;
mod rng;
mod run;
pub mod synthetic;
pub mod train;
pub mod vo;

pub use dataset::{Dataset, SessionEntry, Split};
pub use features::{FeatureConfig, SessionFeatures};
pub use net::FusionNet;
pub use run::train;
pub use train::{BundleInfo, EpochReport, InitialPose, Progress, Selection, TrainConfig};

/// Why training, export or evaluation failed. Messages say what to change.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A hyperparameter or size is invalid; `field` is its name (as in `TrainRequest`).
    #[error("invalid {field}: {reason}")]
    Config { field: String, reason: String },
    /// The dataset directory or its manifest is unusable.
    #[error("dataset: {0}")]
    Dataset(String),
    /// A session file could not be read or processed.
    #[error("session {path}: {reason}")]
    Session { path: String, reason: String },
    /// Weights do not fit their configuration.
    #[error("weights: {0}")]
    Weights(String),
    /// The ONNX writer, the bundle writer or the tract runtime failed.
    #[error("export: {0}")]
    Export(String),
    /// The exported graphs do not compute what the trainer computes: nothing was published.
    #[error(
        "export check failed: tract and burn differ by {max_abs_diff:e} (tolerance {tolerance:e}) on {input}; the bundle was not published"
    )]
    ExportMismatch { max_abs_diff: f64, tolerance: f64, input: String },
    /// Training diverged (a loss or a parameter became non-finite).
    #[error("training diverged: {0}")]
    Diverged(String),
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    /// Stopped by the caller.
    #[error("training was cancelled")]
    Cancelled,
    #[error("internal error: {0}")]
    Internal(String),
}

#[cfg(test)]
mod tests;
