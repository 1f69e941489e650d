//! `capsule.v1.Trainer`: training on CPU, ONNX export and the model registry, as a gRPC service.
//!
//! | module | owns |
//! | --- | --- |
//! | [`config`] | clap/env configuration, defaults as constants |
//! | [`convert`] | wire <-> domain: `TrainRequest` -> validated `TrainConfig` and dataset path (under the data root); manifests and progress -> `ModelInfo`, `TrainProgress` |
//! | [`error`] | [`TrainerError`] and its one `tonic::Status` mapping (training failures by kind) |
//! | [`service`] | the tonic service: the one-training slot, progress streaming, registry listing and bundle download |
//! | [`metrics`] | `trainer_*` counters |
//!
//! - `Train` validates the request (every hyperparameter, named in the message) and the dataset
//!   (`dataset_dir` under the configured data root, with a `manifest.json`) before anything
//!   starts: `INVALID_ARGUMENT`. One training at a time: another `Train` meanwhile gets
//!   `RESOURCE_EXHAUSTED` naming the running job (no queue). Progress streams step reports
//!   (dropped, and counted, when the client reads slowly), one report per epoch, then
//!   `finished` with the published bundle's `ModelInfo`. A failed export check ends the stream
//!   with `ABORTED` and publishes nothing; a client that disconnects cancels the training.
//! - `ListModels` lists the verified bundles of the registry directory, newest first.
//! - `GetModel` streams a bundle's `manifest.json`, then its graphs, in chunks; the first chunk
//!   carries the `ModelInfo`. An empty version means the newest bundle; an unknown one is
//!   `NOT_FOUND`, listing the known versions.

pub mod config;
pub mod convert;
pub mod error;
pub mod metrics;
pub mod service;

use std::future::Future;

use capsule_proto::v1::trainer_server::TrainerServer;
use capsule_service::metrics::Registry;
use capsule_service::{GrpcServer, ServerHandle, ServiceError};

pub use config::Config;
pub use error::TrainerError;
pub use service::TrainerService;

/// Starts the service (with health, reflection and metrics) and returns once it listens.
pub async fn serve(
    config: Config,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<ServerHandle, ServiceError> {
    config.validate().map_err(ServiceError::Config)?;
    let registry = Registry::new("trainer");
    let metrics = metrics::TrainerMetrics::new(&registry);
    let signal = GrpcServer::shutdown_signal();
    let service = TrainerService::new(&config, metrics, signal.1.clone());
    let cancel_on_shutdown = service.clone();
    let shutdown_watch = signal.1.clone();
    tokio::spawn(async move {
        shutdown_watch.wait().await;
        cancel_on_shutdown.cancel_running();
    });
    let max = config.server.max_message_bytes;
    let server = TrainerServer::new(service).max_decoding_message_size(max).max_encoding_message_size(max);
    GrpcServer::new(config.server.clone(), registry).add_service(server).start_with(shutdown, signal).await
}
