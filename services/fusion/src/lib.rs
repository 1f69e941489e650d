//! `capsule.v1.Fusion`: the cluster's client entry point. One bidirectional `Localize` stream
//! per capsule session: the client sends `start`, then camera frames and Hall-array samples;
//! the service streams them to the preprocessing and magnetic localization services, joins
//! their results by timestamp, runs the fusion network (tract, off the async reactor, steps of
//! concurrent sessions batched) with the session's recurrent state, records the session, and
//! returns a `PoseEstimate` per keyframe.
//!
//! | module | owns |
//! | --- | --- |
//! | [`config`] | clap/env configuration, defaults as constants, [`Config::for_tests`] |
//! | [`convert`] | wire <-> validated domain types: the `start`, poses, magnetic poses through the hand-eye calibration, flows into the network's input |
//! | [`error`] | [`FusionError`] and its one `tonic::Status` mapping; in-band [`error::InBand`] |
//! | [`session`] | the synchronous core of a session: magnetic poses and keyframes in, model [`session::Step`]s and estimates out; the pose-source rules |
//! | [`filter`] | the built-in estimators served as models (`ekf-vo`, the default: capsule-filter's `ScaledVoEkf` over the fits and the classical VO's steps; `magnetic-kalman`: capsule-filter's `MagneticKalman` over the fits; `<bundle>+ekf`) |
//! | [`library`] | the model bundles served ([`Models`]) and hot model swap: the registry directory scanned for new, changed and removed bundles, the set new sessions get swapped whole ([`library::LiveModels`]) |
//! | [`engine`] | the batcher running steps on the CPU pool ([`engine::Engine`]), the warm-up of a loaded model |
//! | [`recorder`] | the session's MCAP recording, flushed at least every second |
//! | [`service`] | the tonic service: session cap, downstream streams, reader and joiner, backpressure, failover of a session's downstream stream to another replica |
//! | [`balance`] | the downstream replicas (URLs, `dns:///` names re-resolved), one channel each, the replica picked per session (fewest active sessions, ties in turn), replicas that failed avoided |
//! | [`metrics`] | `fusion_*` counters, gauges and per-stage latency histograms |
//! | [`health`] | every downstream replica health-checked; this service NOT_SERVING while a downstream service has no replica up |
//! | [`http`] | `capsule.v1.Sessions` over HTTP/JSON and server-sent events (`--http-addr`), described by `openapi.json`; TLS with the gRPC port's reloaded certificate |
//! | [`resume`] | session snapshots in `--resume-dir` (shared by the replicas): resume tokens, the snapshot file format, locks, expiry |
//! | [`catalog`] | the session store (capsule-store) fed by every session, and `capsule.v1.Sessions` over it: list, get, watch live, export (TUM, CSV, FHIR R4, MCAP), delete, audit trail, retention, the replica's lease (sessions of dead replicas marked `interrupted`) |
//! | [`live`] | the live view (`--foxglove-addr`): every running session's camera, estimates and magnetic fits on a Foxglove WebSocket server, never waited for |
//! | [`fhir_push`] | each ended session's FHIR R4 transaction Bundle POSTed to `--fhir-url`, retried, audited |
//!
//! Behaviour of `Localize`:
//! - The first message must be a valid `start`: `session_id` of 1-128 characters from
//!   `[A-Za-z0-9._-]`, a camera (positive size and focal lengths, finite intrinsics), and either
//!   a sensor layout with a magnet and the camera's `camera_from_magnet` hand-eye calibration,
//!   or (a vision-only session) an `initial_pose`. The layout, coils and magnet are validated by
//!   the magnetic localizer when the session opens its `Track` stream. An invalid start or an
//!   unknown `model_version` ends the stream with `INVALID_ARGUMENT`; a frame, sample or `end`
//!   before `start`, or a second `start`, with `FAILED_PRECONDITION`; an empty message with
//!   `INVALID_ARGUMENT`; beyond `max_sessions` sessions, `RESOURCE_EXHAUSTED`.
//! - The service opens one `Preprocess.Process` stream (configured with the model's input size
//!   and bins) and, with a sensor layout, one `MagneticLocalizer.Track` stream, each on the
//!   replica of that service with the fewest active sessions ([`balance`]). When the replica
//!   fails mid-session (as soon as its stream reports it; HTTP/2 keep-alives detect a silent
//!   peer within about two `keepalive_ms`), the stream reopens on another replica and goes on:
//!   the frames (samples) not answered yet are sent again after the one that set the
//!   downstream state (the reference keyframe's frame, the last well-fitted sample), whose
//!   answer is dropped. A network session's flows continue exactly; a classical-VO session's VO
//!   restarts its chain (reported once in-band, reason `failover`). A downstream service with
//!   no replica left (or that cannot be reached at all) ends the stream with `UNAVAILABLE`
//!   naming it.
//! - Each keyframe gets one `PoseEstimate` (`keyframe` true), in frame order: source `INITIAL`
//!   for the first, then `FUSED`, `VISION_ONLY` (no valid magnetic fit within
//!   `magnetic_timeout_ms`, or a DVO model) or `MAGNETIC_ONLY` (no usable flow); see
//!   [`session`]. With `estimate_every_frame`, the other frames get the latest pose too
//!   (`keyframe` false). Latencies: `decode_ns` and `preprocess_ns` from the preprocessing
//!   service, `magnetic_ns` the fit time of the magnetic pose used, `inference_ns` the model
//!   call, `total_ns` from receipt of the frame to the estimate being sent.
//! - Bad input inside a session is answered in-band by a `PoseEstimate` carrying only `error`
//!   (and `sequence`/`timestamp_ns` of the input), and the session goes on: a frame the
//!   preprocessing service rejects (undecodable, wrong size, timestamp going backwards, ...) or
//!   whose size is not the camera's; a sample the magnetic localizer rejects (NaN, wrong count,
//!   saturated, timestamp going backwards, ...; its message names the sample); a sample in a
//!   session without a sensor layout; a keyframe with no initial pose yet or no estimate
//!   possible. After `end` (or the client closing its side) the remaining estimates are sent
//!   and the stream closes with OK.
//! - With `record`, the session's inputs and estimates go to `<data_dir>/<session_id>.mcap`
//!   (see [`recorder`]).
//!
//! Backpressure: every queue is bounded (`frame_queue`, `sample_queue`, `response_queue`,
//! `record_queue`, and the batcher's); when a stage is slow, the one before it waits, down to
//! HTTP/2 flow control on the client's stream.

pub mod balance;
pub mod catalog;
pub mod config;
pub mod convert;
pub mod engine;
pub mod error;
pub mod fhir_push;
pub mod filter;
pub mod health;
pub mod http;
pub mod library;
pub mod live;
pub mod metrics;
pub mod recorder;
pub mod resume;
pub mod service;
pub mod session;

use std::future::Future;

use capsule_proto::v1::fusion_server::FusionServer;
use capsule_service::metrics::Registry;
use capsule_service::{GrpcServer, ServerHandle, ServiceError};

pub use config::Config;
pub use error::FusionError;
pub use library::Models;
pub use service::FusionService;

/// The live view's address (`--foxglove-addr`, with the port bound) of the fusion server
/// listening on `handle`, while it serves; `None` without a live view.
pub fn live_view_addr(handle: &ServerHandle) -> Option<std::net::SocketAddr> {
    live::lookup(handle.local_addr())
}

/// Loads the model registry, starts the service (with health, reflection and metrics) and
/// returns once it listens; the server stops when `shutdown` completes (or
/// [`ServerHandle::shutdown`] is called). Downstream services are connected on first use, so
/// they may start after this one. The registry is scanned again every `models_poll_ms` (and on
/// `Fusion.ReloadModels`): see [`library`].
pub async fn serve(
    config: Config,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<ServerHandle, ServiceError> {
    config.validate().map_err(ServiceError::Config)?;
    let scanner = library::Scanner::new(&config.models_dir, config.max_batch, config.max_models, &config.default_model);
    serve_scanned(config, scanner, shutdown).await
}

/// As [`serve`], with models already loaded: they are served for the replica's life
/// (`config.default_model` applies to them), and the registry directory `config.models_dir`
/// adds its bundles to them (a directory of the same version as one of them is taken to be
/// its, not loaded again).
pub async fn serve_with_models(
    config: Config,
    models: Models,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<ServerHandle, ServiceError> {
    config.validate().map_err(ServiceError::Config)?;
    let scanner = library::Scanner::new(&config.models_dir, config.max_batch, config.max_models, &config.default_model)
        .with_given(models.bundles().cloned().collect::<Vec<_>>());
    serve_scanned(config, scanner, shutdown).await
}

async fn serve_scanned(
    config: Config,
    mut scanner: library::Scanner,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<ServerHandle, ServiceError> {
    let (scanner, first) = tokio::task::spawn_blocking(move || {
        let report = scanner.scan(false);
        (scanner, report)
    })
    .await
    .map_err(|e| ServiceError::Config(format!("loading the models failed: {e}")))?;
    let first = first.map_err(ServiceError::Config)?;
    let loaded = scanner.models();
    library::warn_if_empty(scanner.dir(), &loaded, &first);
    let models = Models::from_models(loaded)
        .and_then(|m| m.with_default(&config.default_model))
        .map_err(ServiceError::Config)?;
    let registry = Registry::new("fusion");
    let metrics = metrics::FusionMetrics::new(&registry);
    metrics.model_loads_loaded.add(first.loaded.len() as u64);
    metrics.model_loads_failed.add(first.newly_failed as u64);
    let models = library::LiveModels::new(models, scanner, &config.default_model, metrics.clone());
    let signal = GrpcServer::shutdown_signal();
    let downstream = {
        let stop = signal.1.clone();
        service::Downstream::new(&config, &registry, async move { stop.wait().await })
            .await
            .map_err(ServiceError::Config)?
    };
    let targets = vec![
        health::Checked {
            pool: downstream.preprocess.clone(),
            service: capsule_proto::v1::preprocess_server::SERVICE_NAME,
        },
        health::Checked {
            pool: downstream.magloc.clone(),
            service: capsule_proto::v1::magnetic_localizer_server::SERVICE_NAME,
        },
    ];
    let pools = vec![downstream.preprocess.clone(), downstream.magloc.clone()];
    let watch = signal.1.clone();
    let signal_for_resolve = signal.1.clone();
    let catalog = match config.catalog() {
        Some(c) => {
            let gauges = catalog::StoreGauges {
                pending: registry.gauge("store_pending_writes", "Session store writes not yet committed (spooled)."),
                dropped: registry
                    .gauge("store_dropped_writes", "Estimates not stored because the store's spool was full."),
                failed_batches: registry
                    .gauge("store_failed_batches", "Store write batches the database refused (each retried)."),
                fhir_push: if c.fhir_push.is_some() {
                    fhir_push::PushCounters::register(&registry)
                } else {
                    fhir_push::PushCounters::default()
                },
            };
            Some(catalog::Catalog::open(c, gauges).await.map_err(ServiceError::Config)?)
        }
        None => None,
    };
    if config.models_poll_ms > 0 {
        let stop = signal.1.clone();
        let interval = std::time::Duration::from_millis(config.models_poll_ms);
        tokio::spawn(models.clone().watch(interval, async move { stop.wait().await }));
    }
    let resume = match &config.resume_dir {
        Some(dir) => {
            let ttl = std::time::Duration::from_secs(config.resume_ttl_s.max(1));
            let store = std::sync::Arc::new(
                resume::ResumeStore::open(dir, ttl, config.resume_max_bytes).map_err(ServiceError::Config)?,
            );
            let stop = signal.1.clone();
            let every = (ttl / 4).clamp(std::time::Duration::from_secs(1), std::time::Duration::from_secs(60));
            tokio::spawn(store.clone().sweep_every(every, metrics.clone(), async move { stop.wait().await }));
            Some(store)
        }
        None => None,
    };
    let live = match config.foxglove_addr {
        Some(addr) => {
            let clients =
                registry.gauge("live_view_clients", "Foxglove live-view clients connected (--foxglove-addr).");
            let view =
                live::LiveView::start(addr, config.foxglove_backlog, clients).await.map_err(ServiceError::Config)?;
            tracing::info!(
                addr = %view.addr(),
                "live view: Foxglove WebSocket on ws://{} (no authentication: keep it on loopback or behind an \
                 authenticated proxy)",
                view.addr()
            );
            Some(view)
        }
        None => None,
    };
    let service = FusionService::new(&config, models, downstream, metrics, signal.1.clone(), catalog.clone())
        .with_resume(resume)
        .with_live(live.clone());
    let max = config.server.max_message_bytes;
    let server = FusionServer::new(service).max_decoding_message_size(max).max_encoding_message_size(max);
    let mut grpc = GrpcServer::new(config.server.clone(), registry).add_service(server);
    if let Some(catalog) = &catalog {
        grpc = grpc.add_service(
            capsule_proto::v1::sessions_server::SessionsServer::new(catalog::SessionsService::new(catalog.clone()))
                .max_decoding_message_size(max)
                .max_encoding_message_size(max),
        );
    }
    let http_stop = signal.1.clone();
    let live_stop = signal.1.clone();
    let handle = match grpc.start_with(shutdown, signal).await {
        Ok(h) => h,
        Err(e) => {
            // A dropped handle would leave the live view's server running.
            if let Some(view) = &live {
                view.stop().await;
            }
            return Err(e);
        }
    };
    if let Some(view) = live {
        let grpc_addr = handle.local_addr();
        live::register(grpc_addr, view.addr());
        tokio::spawn(async move {
            live_stop.wait().await;
            live::unregister(grpc_addr);
            view.stop().await;
        });
    }
    if let Some(addr) = config.http_addr {
        let catalog = catalog.ok_or_else(|| {
            ServiceError::Config("--http-addr serves the session store, which --store-url none turns off".into())
        })?;
        let server = &config.server;
        // The gRPC server's credentials (one token file watcher, one JWKS fetcher).
        let credentials = handle.credentials();
        // The gRPC server's TLS (same files, same reloads, mutual when it is).
        let tls = handle.tls();
        let stop = http_stop.clone();
        http::serve(addr, server.insecure, catalog::SessionsService::new(catalog), credentials, tls, async move {
            stop.wait().await;
        })
        .await
        .map_err(ServiceError::Config)?;
    }
    tokio::spawn(balance::resolve_every(
        pools,
        std::time::Duration::from_millis(config.downstream_resolve_ms),
        signal_for_resolve,
    ));
    if config.downstream_health_ms > 0 {
        let interval = std::time::Duration::from_millis(config.downstream_health_ms);
        tokio::spawn(health::follow_downstream(targets, interval, handle.health().clone(), watch));
    }
    Ok(handle)
}
