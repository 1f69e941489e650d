//! The `capsule.v1.Trainer` gRPC service.
//!
//! One training runs at a time: a `Train` call while another runs gets `RESOURCE_EXHAUSTED`
//! (naming the running job), never a queue, so a client always knows whether its job started.
//! Training runs on its own OS thread (it is minutes of CPU work); progress flows through a
//! bounded channel: step reports are dropped (and counted) when the client reads slowly, epoch
//! and final reports never are. A client that goes away cancels its training at the next step.

use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use capsule_model::{Manifest, Registry, Variant};
use capsule_proto::v1;
use capsule_proto::v1::trainer_server::Trainer;
use capsule_service::{CallLimit, Shutdown};
use capsule_train::Progress;
use tokio::sync::mpsc;
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status};

use crate::config::Config;
use crate::convert;
use crate::error::{TrainerError, status_of};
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
    list_calls: CallLimit,
    get_calls: CallLimit,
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
            list_calls: CallLimit::new("ListModels", "--max-concurrent-list-models", config.max_concurrent_list_models),
            get_calls: CallLimit::new("GetModel", "--max-concurrent-get-model", config.max_concurrent_get_model),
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

impl TrainerService {
    /// Checks a `Train` request, takes the training slot and starts the training on its own
    /// thread; the progress stream follows it.
    fn start_training(&self, req: v1::TrainRequest) -> Result<ProgressStream, TrainerError> {
        if self.shutdown.is_triggered() {
            return Err(TrainerError::shutting_down());
        }
        let dataset = convert::resolve_dataset(&self.data_root, &req.dataset_dir)?;
        let config = convert::train_config(&req)?;
        std::fs::create_dir_all(&self.registry).map_err(|e| {
            TrainerError::Precondition(format!("the model registry {} cannot be created: {e}", self.registry.display()))
        })?;
        let cancel = Arc::new(AtomicBool::new(false));
        {
            let mut slot = self.running.lock().map_err(|_| TrainerError::internal("training slot lock poisoned"))?;
            if let Some(job) = slot.as_ref() {
                self.metrics.refused.inc();
                return Err(TrainerError::Busy(format!(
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
                let Some(message) = convert::progress_to_wire(&p) else { return };
                if matches!(p, Progress::Step { .. }) {
                    // Step reports are dropped for a slow client; epoch reports never are.
                    match tx.try_send(Ok(message)) {
                        Ok(()) => {}
                        Err(mpsc::error::TrySendError::Full(_)) => metrics.dropped_steps.inc(),
                        Err(mpsc::error::TrySendError::Closed(_)) => cancel.store(true, Ordering::Relaxed),
                    }
                } else if tx.blocking_send(Ok(message)).is_err() {
                    cancel.store(true, Ordering::Relaxed);
                }
            };
            let result = capsule_train::train(&config, &dataset, &registry, &mut progress, &cancel);
            let last = match result {
                Ok(info) => {
                    metrics.finished.inc();
                    match Registry::open(&registry).ok().and_then(|r| r.get(&info.version).cloned()) {
                        Some(entry) => Ok(convert::finished_to_wire(&entry.manifest, &entry.dir)),
                        None => Err(TrainerError::internal(format!(
                            "bundle {} was published in {} but does not verify there",
                            info.version,
                            registry.display()
                        ))
                        .into()),
                    }
                }
                Err(e) => {
                    metrics.failed.inc();
                    Err(status_of(e))
                }
            };
            let _ = tx.blocking_send(last);
        });
        if let Err(e) = spawned {
            return Err(TrainerError::Busy(format!("cannot start a training thread: {e}")));
        }
        Ok(Box::pin(ReceiverStream::new(rx)))
    }
}

fn open_registry(dir: &Path) -> Result<Registry, TrainerError> {
    if !dir.exists() {
        std::fs::create_dir_all(dir).map_err(|e| {
            TrainerError::Precondition(format!("the model registry {} cannot be created: {e}", dir.display()))
        })?;
    }
    Registry::open(dir).map_err(|e| TrainerError::Precondition(format!("the model registry is unusable: {e}")))
}

/// Files of a bundle in the order `GetModel` streams them: the manifest, then the graphs.
fn bundle_files(manifest: &Manifest) -> Vec<String> {
    let mut files = vec!["manifest.json".to_string()];
    files.extend(manifest.files.keys().cloned());
    files
}

type ProgressStream = Pin<Box<dyn Stream<Item = Result<v1::TrainProgress, Status>> + Send>>;
type ChunkStream = Pin<Box<dyn Stream<Item = Result<v1::ModelChunk, Status>> + Send>>;

#[tonic::async_trait]
impl Trainer for TrainerService {
    type TrainStream = ProgressStream;
    type GetModelStream = ChunkStream;

    async fn train(&self, request: Request<v1::TrainRequest>) -> Result<Response<Self::TrainStream>, Status> {
        Ok(Response::new(self.start_training(request.into_inner())?))
    }

    async fn list_models(
        &self,
        _request: Request<v1::ListModelsRequest>,
    ) -> Result<Response<v1::ListModelsResponse>, Status> {
        let _place = self.list_calls.try_enter()?;
        let dir = self.registry.clone();
        let models = tokio::task::spawn_blocking(move || -> Result<Vec<v1::ModelInfo>, TrainerError> {
            let registry = open_registry(&dir)?;
            let mut models: Vec<v1::ModelInfo> =
                registry.bundles().iter().map(|b| convert::model_info(&b.manifest, &b.dir)).collect();
            models.sort_by(|a, b| b.created_unix_ns.cmp(&a.created_unix_ns).then(a.version.cmp(&b.version)));
            Ok(models)
        })
        .await
        .map_err(|e| TrainerError::internal(format!("listing the registry failed: {e}")))??;
        Ok(Response::new(v1::ListModelsResponse { models }))
    }

    async fn get_model(&self, request: Request<v1::GetModelRequest>) -> Result<Response<Self::GetModelStream>, Status> {
        // Held by the transfer until its last chunk is sent or the client goes away.
        let place = self.get_calls.try_enter()?;
        let version = request.into_inner().version;
        let dir = self.registry.clone();
        let entry = tokio::task::spawn_blocking(move || -> Result<capsule_model::RegistryEntry, TrainerError> {
            let registry = open_registry(&dir)?;
            let found = if version.is_empty() {
                registry.bundles().iter().max_by_key(|b| b.manifest.created_unix_ns).cloned()
            } else {
                registry.get(&version).cloned()
            };
            found.ok_or_else(|| {
                let known: Vec<&str> = registry.bundles().iter().map(|b| b.version()).collect();
                if version.is_empty() {
                    TrainerError::NotFound(format!("the registry {} holds no model", dir.display()))
                } else {
                    TrainerError::NotFound(format!("no model {version:?} in the registry; known: {}", known.join(", ")))
                }
            })
        })
        .await
        .map_err(|e| TrainerError::internal(format!("reading the registry failed: {e}")))??;
        let info = convert::model_info(&entry.manifest, &entry.dir);
        let files = bundle_files(&entry.manifest);
        let chunk = self.chunk_bytes;
        let (tx, rx) = mpsc::channel::<Result<v1::ModelChunk, Status>>(4);
        tokio::task::spawn_blocking(move || {
            let _place = place;
            let mut info = Some(info);
            for name in files {
                let path = entry.dir.join(&name);
                let bytes = match std::fs::read(&path) {
                    Ok(b) => b,
                    Err(e) => {
                        let e = TrainerError::internal(format!("cannot read {}: {e}", path.display()));
                        let _ = tx.blocking_send(Err(e.into()));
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
