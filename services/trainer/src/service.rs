//! The `capsule.v1.Trainer` gRPC service.
//!
//! One training runs at a time: a `Train` call while another runs gets `RESOURCE_EXHAUSTED`
//! (naming the running job), never a queue, so a client always knows whether its job started.
//! Training runs on its own OS thread (it is minutes of CPU work); progress flows through a
//! bounded channel: step reports are dropped (and counted) when the client reads slowly, epoch
//! and final reports never are. A client that goes away cancels its training at the next step.

use std::path::{Component, Path, PathBuf};
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use capsule_model::{Manifest, Registry, Variant};
use capsule_proto::v1;
use capsule_proto::v1::trainer_server::Trainer;
use capsule_service::Shutdown;
use capsule_train::{Progress, TrainConfig, TrainError};
use tokio::sync::mpsc;
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Code, Request, Response, Status};

use crate::config::Config;
use crate::metrics::TrainerMetrics;

/// What the service shares between calls.
#[derive(Debug, Clone)]
pub struct TrainerService {
    registry: PathBuf,
    data_root: PathBuf,
    chunk_bytes: usize,
    progress_buffer: usize,
    running: Arc<Mutex<Option<RunningJob>>>,
    metrics: TrainerMetrics,
    shutdown: Shutdown,
}

/// The training in progress, for the message refusing a second one.
#[derive(Debug, Clone)]
struct RunningJob {
    dataset: String,
    variant: Variant,
    started: Instant,
    cancel: Arc<AtomicBool>,
}

impl TrainerService {
    /// A service configured by `config`.
    pub fn new(config: &Config, metrics: TrainerMetrics, shutdown: Shutdown) -> Self {
        Self {
            registry: config.registry.clone(),
            data_root: config.data_root.clone(),
            chunk_bytes: config.chunk_bytes,
            progress_buffer: config.progress_buffer.max(1),
            running: Arc::new(Mutex::new(None)),
            metrics,
            shutdown,
        }
    }

    /// Cancels the running training, if any (used on shutdown).
    pub fn cancel_running(&self) {
        if let Ok(guard) = self.running.lock()
            && let Some(job) = guard.as_ref()
        {
            job.cancel.store(true, Ordering::Relaxed);
        }
    }
}

/// Frees the training slot when the job's thread ends, however it ends.
struct SlotGuard(Arc<Mutex<Option<RunningJob>>>);

impl Drop for SlotGuard {
    fn drop(&mut self) {
        if let Ok(mut g) = self.0.lock() {
            *g = None;
        }
    }
}

/// `TrainRequest` -> validated `TrainConfig` (capsule-train's own conversion); errors name the
/// request field. The dataset path is resolved separately, under the data root.
pub fn train_config(req: &v1::TrainRequest) -> Result<TrainConfig, Status> {
    TrainConfig::from_request(req).map(|(_, config)| config).map_err(|e| Status::invalid_argument(e.to_string()))
}

/// Resolves `dataset_dir` under `root`: relative names are taken from `root`; `..` components
/// are refused; the result must be a directory with a `manifest.json`.
pub fn resolve_dataset(root: &Path, dataset_dir: &str) -> Result<PathBuf, Status> {
    if dataset_dir.trim().is_empty() {
        return Err(Status::invalid_argument(
            "dataset_dir is empty: name a directory made by `capsule dataset` (it holds manifest.json)",
        ));
    }
    let requested = Path::new(dataset_dir);
    if requested.components().any(|c| matches!(c, Component::ParentDir)) {
        return Err(Status::invalid_argument(format!("dataset_dir {dataset_dir:?} must not contain `..`")));
    }
    let root = root.canonicalize().map_err(|e| {
        Status::failed_precondition(format!("the trainer's data root {} is unusable: {e}", root.display()))
    })?;
    let joined = if requested.is_absolute() { requested.to_path_buf() } else { root.join(requested) };
    let path = joined.canonicalize().map_err(|e| {
        Status::invalid_argument(format!("dataset_dir {dataset_dir:?} ({}) cannot be opened: {e}", joined.display()))
    })?;
    if !path.starts_with(&root) {
        return Err(Status::invalid_argument(format!(
            "dataset_dir {dataset_dir:?} is outside the trainer's data root {}",
            root.display()
        )));
    }
    if !path.join("manifest.json").is_file() {
        return Err(Status::invalid_argument(format!(
            "dataset_dir {dataset_dir:?} has no manifest.json: make one with `capsule dataset --out DIR`"
        )));
    }
    Ok(path)
}

/// The one mapping of training failures to statuses.
pub fn status_of(e: &TrainError) -> Status {
    let code = match e {
        TrainError::Config { .. } | TrainError::Dataset(_) | TrainError::Session { .. } => Code::InvalidArgument,
        TrainError::ExportMismatch { .. } | TrainError::Diverged(_) => Code::Aborted,
        TrainError::Cancelled => Code::Cancelled,
        TrainError::Weights(_) | TrainError::Export(_) | TrainError::Io { .. } | TrainError::Internal(_) => {
            Code::Internal
        }
    };
    Status::new(code, e.to_string())
}

fn variant_to_wire(v: Variant) -> v1::ModelVariant {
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

fn open_registry(dir: &Path) -> Result<Registry, Status> {
    if !dir.exists() {
        std::fs::create_dir_all(dir).map_err(|e| {
            Status::failed_precondition(format!("the model registry {} cannot be created: {e}", dir.display()))
        })?;
    }
    Registry::open(dir).map_err(|e| Status::failed_precondition(format!("the model registry is unusable: {e}")))
}

/// Files of a bundle in the order `GetModel` streams them: the manifest, then the graphs.
fn bundle_files(manifest: &Manifest) -> Vec<String> {
    let mut files = vec!["manifest.json".to_string()];
    files.extend(manifest.files.keys().cloned());
    files
}

type ProgressStream = Pin<Box<dyn Stream<Item = Result<v1::TrainProgress, Status>> + Send>>;
type ChunkStream = Pin<Box<dyn Stream<Item = Result<v1::ModelChunk, Status>> + Send>>;

fn epoch_to_wire(e: &capsule_train::EpochReport) -> v1::TrainProgress {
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

#[tonic::async_trait]
impl Trainer for TrainerService {
    type TrainStream = ProgressStream;
    type GetModelStream = ChunkStream;

    async fn train(&self, request: Request<v1::TrainRequest>) -> Result<Response<Self::TrainStream>, Status> {
        if self.shutdown.is_triggered() {
            return Err(Status::unavailable("the trainer is shutting down; retry on another replica"));
        }
        let req = request.into_inner();
        let dataset = resolve_dataset(&self.data_root, &req.dataset_dir)?;
        let config = train_config(&req)?;
        std::fs::create_dir_all(&self.registry).map_err(|e| {
            Status::failed_precondition(format!(
                "the model registry {} cannot be created: {e}",
                self.registry.display()
            ))
        })?;
        let cancel = Arc::new(AtomicBool::new(false));
        {
            let mut slot = self.running.lock().map_err(|_| Status::internal("training slot lock poisoned"))?;
            if let Some(job) = slot.as_ref() {
                self.metrics.refused.inc();
                return Err(Status::resource_exhausted(format!(
                    "a {} training on {} has been running for {} s; this trainer runs one at a time: retry when it finishes",
                    job.variant,
                    job.dataset,
                    job.started.elapsed().as_secs()
                )));
            }
            *slot = Some(RunningJob {
                dataset: dataset.display().to_string(),
                variant: config.variant,
                started: Instant::now(),
                cancel: cancel.clone(),
            });
        }
        let guard = SlotGuard(self.running.clone());
        let (tx, rx) = mpsc::channel::<Result<v1::TrainProgress, Status>>(self.progress_buffer);
        let registry = self.registry.clone();
        let metrics = self.metrics.clone();
        self.metrics.started.inc();
        let spawned = std::thread::Builder::new().name("capsule-train".into()).spawn(move || {
            let _guard = guard;
            let mut progress = |p: Progress| {
                let message = match &p {
                    Progress::Step { epoch, step, steps_in_epoch, loss } => {
                        let m = v1::TrainProgress {
                            progress: Some(v1::train_progress::Progress::Step(v1::StepReport {
                                epoch: *epoch,
                                step: *step,
                                steps_in_epoch: *steps_in_epoch,
                                loss: *loss,
                            })),
                        };
                        match tx.try_send(Ok(m)) {
                            Ok(()) => {}
                            Err(mpsc::error::TrySendError::Full(_)) => metrics.dropped_steps.inc(),
                            Err(mpsc::error::TrySendError::Closed(_)) => cancel.store(true, Ordering::Relaxed),
                        }
                        return;
                    }
                    Progress::Epoch(e) => epoch_to_wire(e),
                    _ => return,
                };
                if tx.blocking_send(Ok(message)).is_err() {
                    cancel.store(true, Ordering::Relaxed);
                }
            };
            let result = capsule_train::train(&config, &dataset, &registry, &mut progress, &cancel);
            let last = match result {
                Ok(info) => {
                    metrics.finished.inc();
                    match Registry::open(&registry).ok().and_then(|r| r.get(&info.version).cloned()) {
                        Some(entry) => Ok(v1::TrainProgress {
                            progress: Some(v1::train_progress::Progress::Finished(model_info(
                                &entry.manifest,
                                &entry.dir,
                            ))),
                        }),
                        None => Err(Status::internal(format!(
                            "bundle {} was published in {} but does not verify there",
                            info.version,
                            registry.display()
                        ))),
                    }
                }
                Err(e) => {
                    metrics.failed.inc();
                    Err(status_of(&e))
                }
            };
            let _ = tx.blocking_send(last);
        });
        if let Err(e) = spawned {
            return Err(Status::resource_exhausted(format!("cannot start a training thread: {e}")));
        }
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn list_models(
        &self,
        _request: Request<v1::ListModelsRequest>,
    ) -> Result<Response<v1::ListModelsResponse>, Status> {
        let dir = self.registry.clone();
        let models = tokio::task::spawn_blocking(move || -> Result<Vec<v1::ModelInfo>, Status> {
            let registry = open_registry(&dir)?;
            let mut models: Vec<v1::ModelInfo> =
                registry.bundles().iter().map(|b| model_info(&b.manifest, &b.dir)).collect();
            models.sort_by(|a, b| b.created_unix_ns.cmp(&a.created_unix_ns).then(a.version.cmp(&b.version)));
            Ok(models)
        })
        .await
        .map_err(|e| Status::internal(format!("listing the registry failed: {e}")))??;
        Ok(Response::new(v1::ListModelsResponse { models }))
    }

    async fn get_model(&self, request: Request<v1::GetModelRequest>) -> Result<Response<Self::GetModelStream>, Status> {
        let version = request.into_inner().version;
        let dir = self.registry.clone();
        let entry = tokio::task::spawn_blocking(move || -> Result<capsule_model::RegistryEntry, Status> {
            let registry = open_registry(&dir)?;
            let found = if version.is_empty() {
                registry.bundles().iter().max_by_key(|b| b.manifest.created_unix_ns).cloned()
            } else {
                registry.get(&version).cloned()
            };
            found.ok_or_else(|| {
                let known: Vec<&str> = registry.bundles().iter().map(|b| b.version()).collect();
                if version.is_empty() {
                    Status::not_found(format!("the registry {} holds no model", dir.display()))
                } else {
                    Status::not_found(format!("no model {version:?} in the registry; known: {}", known.join(", ")))
                }
            })
        })
        .await
        .map_err(|e| Status::internal(format!("reading the registry failed: {e}")))??;
        let info = model_info(&entry.manifest, &entry.dir);
        let files = bundle_files(&entry.manifest);
        let chunk = self.chunk_bytes;
        let (tx, rx) = mpsc::channel::<Result<v1::ModelChunk, Status>>(4);
        tokio::task::spawn_blocking(move || {
            let mut info = Some(info);
            for name in files {
                let path = entry.dir.join(&name);
                let bytes = match std::fs::read(&path) {
                    Ok(b) => b,
                    Err(e) => {
                        let _ = tx.blocking_send(Err(Status::internal(format!("cannot read {}: {e}", path.display()))));
                        return;
                    }
                };
                let mut offset = 0usize;
                loop {
                    let end = (offset + chunk).min(bytes.len());
                    let message = v1::ModelChunk {
                        file_name: name.clone(),
                        offset: offset as u64,
                        data: bytes[offset..end].to_vec(),
                        last: end == bytes.len(),
                        info: info.take(),
                    };
                    if tx.blocking_send(Ok(message)).is_err() {
                        return;
                    }
                    offset = end;
                    if offset >= bytes.len() {
                        break;
                    }
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }
}
