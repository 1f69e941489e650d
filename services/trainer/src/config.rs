//! The service's typed configuration: clap derive with `env` fallbacks, defaults as constants.

use std::path::PathBuf;

use capsule_service::ServerArgs;

/// Default model registry directory (one bundle directory per version).
pub const DEFAULT_REGISTRY: &str = "models";
/// Default root under which `TrainRequest.dataset_dir` must lie.
pub const DEFAULT_DATA_ROOT: &str = ".";
/// Default size of a `GetModel` chunk, bytes.
pub const DEFAULT_CHUNK_BYTES: usize = 256 * 1024;
/// Default number of step reports buffered for a slow client before further step reports are
/// dropped (epoch and final reports are never dropped).
pub const DEFAULT_PROGRESS_BUFFER: usize = 64;
/// Default cap on concurrent `ListModels` calls (each scans the registry directory).
pub const DEFAULT_MAX_CONCURRENT_LIST_MODELS: usize = 16;
/// Default cap on concurrent `GetModel` transfers (each reads and streams a whole bundle).
pub const DEFAULT_MAX_CONCURRENT_GET_MODEL: usize = 4;

/// Everything `capsule-trainer` is configured with.
#[derive(Debug, Clone, PartialEq, clap::Parser)]
#[command(name = "capsule-trainer", version, about = "Training and model registry gRPC service (capsule.v1.Trainer)")]
pub struct Config {
    #[command(flatten)]
    pub server: ServerArgs,
    /// Model registry: trained bundles are published here and served from here.
    #[arg(long, env = "TRAINER_REGISTRY", default_value = DEFAULT_REGISTRY)]
    pub registry: PathBuf,
    /// Datasets named by `Train` requests must lie under this directory (relative names are
    /// taken from it).
    #[arg(long, env = "TRAINER_DATA_ROOT", default_value = DEFAULT_DATA_ROOT)]
    pub data_root: PathBuf,
    /// Bytes per `GetModel` chunk.
    #[arg(long, env = "TRAINER_CHUNK_BYTES", default_value_t = DEFAULT_CHUNK_BYTES)]
    pub chunk_bytes: usize,
    /// Step reports buffered for a slow client before more are dropped.
    #[arg(long, env = "TRAINER_PROGRESS_BUFFER", default_value_t = DEFAULT_PROGRESS_BUFFER)]
    pub progress_buffer: usize,
    /// Concurrent `ListModels` calls allowed; more get RESOURCE_EXHAUSTED at once.
    #[arg(long, env = "TRAINER_MAX_CONCURRENT_LIST_MODELS", default_value_t = DEFAULT_MAX_CONCURRENT_LIST_MODELS)]
    pub max_concurrent_list_models: usize,
    /// Concurrent `GetModel` transfers allowed (a transfer holds its place until its last chunk
    /// is sent or the client goes away); more get RESOURCE_EXHAUSTED at once.
    #[arg(long, env = "TRAINER_MAX_CONCURRENT_GET_MODEL", default_value_t = DEFAULT_MAX_CONCURRENT_GET_MODEL)]
    pub max_concurrent_get_model: usize,
}

impl Config {
    /// Loopback, any free port, metrics on, the given registry and data root: what tests use.
    pub fn for_tests(registry: PathBuf, data_root: PathBuf) -> Self {
        Self {
            server: ServerArgs::loopback_any_port(true),
            registry,
            data_root,
            chunk_bytes: DEFAULT_CHUNK_BYTES,
            progress_buffer: DEFAULT_PROGRESS_BUFFER,
            max_concurrent_list_models: DEFAULT_MAX_CONCURRENT_LIST_MODELS,
            max_concurrent_get_model: DEFAULT_MAX_CONCURRENT_GET_MODEL,
        }
    }

    /// Checks what clap cannot.
    pub fn validate(&self) -> Result<(), String> {
        if !(1024..=(4 << 20)).contains(&self.chunk_bytes) {
            return Err(format!("chunk_bytes must be in 1024..=4194304, got {}", self.chunk_bytes));
        }
        if self.progress_buffer == 0 {
            return Err("progress_buffer must be at least 1".into());
        }
        Ok(())
    }
}
