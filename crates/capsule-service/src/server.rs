//! The gRPC server every service runs: its services, health, reflection, metrics, shutdown.

use std::convert::Infallible;
use std::future::Future;
use std::net::SocketAddr;

use tokio::task::JoinHandle;
use tonic::body::Body;
use tonic::server::NamedService;
use tonic::service::RoutesBuilder;
use tonic::transport::server::TcpIncoming;
use tonic_health::ServingStatus;
use tonic_health::server::HealthReporter;

use crate::config::ServerArgs;
use crate::error::ServiceError;
use crate::metrics::{self, Registry};
use crate::reload::Reloadable;
use crate::shutdown::Shutdown;

type HttpRequest = tonic::codegen::http::Request<Body>;

/// Builds and starts a gRPC server: add the service's tonic servers, then [`GrpcServer::start`].
///
/// Every server also serves `grpc.health.v1.Health` (overall `""` and each added service
/// SERVING once listening, NOT_SERVING once shutdown starts) and server reflection, both
/// `grpc.reflection.v1` and `grpc.reflection.v1alpha`, over
/// every `capsule.v1` file and the health service.
pub struct GrpcServer {
    args: ServerArgs,
    registry: Registry,
    routes: RoutesBuilder,
    names: Vec<&'static str>,
}

impl std::fmt::Debug for GrpcServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GrpcServer").field("args", &self.args).field("services", &self.names).finish_non_exhaustive()
    }
}

impl GrpcServer {
    /// A server listening per `args`, exporting `registry` on `args.metrics_addr` if set.
    pub fn new(args: ServerArgs, registry: Registry) -> Self {
        Self { args, registry, routes: RoutesBuilder::default(), names: Vec::new() }
    }

    /// Adds a tonic service (e.g. `MagneticLocalizerServer::new(..)`); its health status is
    /// reported under its full name (`capsule.v1.MagneticLocalizer`).
    #[must_use]
    pub fn add_service<S>(mut self, svc: S) -> Self
    where
        S: tonic::codegen::Service<HttpRequest, Error = Infallible> + NamedService + Clone + Send + Sync + 'static,
        S::Response: axum::response::IntoResponse,
        S::Future: Send + 'static,
    {
        self.names.push(S::NAME);
        self.routes.add_service(svc);
        self
    }

    /// Binds the listeners, starts serving in a background task and returns at once.
    ///
    /// When `shutdown` completes (or [`ServerHandle::shutdown`] is called): health turns
    /// NOT_SERVING, the [`Shutdown`] signal given to handlers fires, the listener closes, and open
    /// streams get `args.shutdown_grace_ms` to finish before the server task ends anyway.
    pub async fn start(
        self,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> Result<ServerHandle, ServiceError> {
        let (trigger, signal) = Shutdown::new();
        self.start_with_signal(shutdown, trigger, signal).await
    }

    /// A [`Shutdown`] signal for handlers, created before the server starts; pass the pair to
    /// [`GrpcServer::start_with`].
    pub fn shutdown_signal() -> (ShutdownTrigger, Shutdown) {
        let (trigger, signal) = Shutdown::new();
        (ShutdownTrigger(trigger), signal)
    }

    /// As [`GrpcServer::start`], firing `signal` (from [`GrpcServer::shutdown_signal`], already
    /// handed to the service's handlers) on shutdown.
    pub async fn start_with(
        self,
        shutdown: impl Future<Output = ()> + Send + 'static,
        (trigger, signal): (ShutdownTrigger, Shutdown),
    ) -> Result<ServerHandle, ServiceError> {
        self.start_with_signal(shutdown, trigger.0, signal).await
    }

    async fn start_with_signal(
        self,
        shutdown: impl Future<Output = ()> + Send + 'static,
        trigger: crate::shutdown::ShutdownTrigger,
        signal: Shutdown,
    ) -> Result<ServerHandle, ServiceError> {
        let Self { args, registry, mut routes, names } = self;
        // One internal signal drives everything: the caller's future, or ServerHandle::shutdown.
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        let stop_wait = {
            let stop_rx = stop_rx.clone();
            move || {
                let mut rx = stop_rx.clone();
                async move {
                    let _ = rx.wait_for(|s| *s).await;
                }
            }
        };
        let reload_every = args.reload_interval();
        let tls = match args.server_tls().map_err(ServiceError::Config)? {
            Some(files) => {
                let build = {
                    let files = files.clone();
                    move || files.build()
                };
                Some(
                    Reloadable::watch("TLS certificate", files.paths(), reload_every, build, stop_wait())
                        .map_err(ServiceError::Config)?,
                )
            }
            None => None,
        };
        let tls_on = tls.is_some();
        let tls_config = tls.clone();
        let tokens = crate::auth::server_credentials(&args, &stop_wait).await.map_err(ServiceError::Config)?;
        if let Some(creds) = &tokens {
            tracing::info!(credentials = ?creds.get(), "bearer-token authentication on");
        }
        let credentials = tokens.clone();
        let (reporter, health_service) = tonic_health::server::health_reporter();
        for name in &names {
            reporter.set_service_status(name, ServingStatus::Serving).await;
        }
        // Both reflection versions: grpcurl and grpcio-reflection ask for v1, older grpcurl
        // builds, Postman and some Python clients for v1alpha.
        let reflection = || {
            tonic_reflection::server::Builder::configure()
                .register_encoded_file_descriptor_set(capsule_proto::FILE_DESCRIPTOR_SET)
                .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        };
        let reflection_v1 = reflection().build_v1().map_err(|e| ServiceError::Reflection(e.to_string()))?;
        let reflection_v1alpha = reflection().build_v1alpha().map_err(|e| ServiceError::Reflection(e.to_string()))?;
        routes.add_service(health_service);
        routes.add_service(reflection_v1);
        routes.add_service(reflection_v1alpha);

        let listener = tokio::net::TcpListener::bind(args.grpc_addr)
            .await
            .map_err(|source| ServiceError::Bind { addr: args.grpc_addr, source })?;
        let local_addr = listener.local_addr().map_err(|source| ServiceError::Bind { addr: args.grpc_addr, source })?;
        let metrics_listener = match args.metrics_addr {
            Some(addr) => {
                Some(metrics::bind_metrics(addr).await.map_err(|source| ServiceError::Bind { addr, source })?)
            }
            None => None,
        };
        let metrics_addr = match &metrics_listener {
            Some(l) => Some(l.local_addr().map_err(ServiceError::Metrics)?),
            None => None,
        };

        let external_stop = stop_tx.clone();
        let watcher = tokio::spawn(async move {
            shutdown.await;
            external_stop.send_replace(true);
        });

        let metrics_task = metrics_listener.map(|listener| {
            let registry = registry.clone();
            tokio::spawn(metrics::serve_metrics(listener, registry, stop_wait()))
        });

        let grace = args.shutdown_grace();
        let health = reporter.clone();
        let drain_started = stop_wait();
        let names_for_stop = names.clone();
        let on_stop = async move {
            drain_started.await;
            tracing::info!("shutting down");
            health.set_service_status("", ServingStatus::NotServing).await;
            for name in &names_for_stop {
                health.set_service_status(name, ServingStatus::NotServing).await;
            }
            trigger.fire();
        };
        let router = tonic::transport::Server::builder()
            .max_concurrent_streams(args.max_concurrent_streams)
            // Pings on every connection: one whose peer stopped answering is closed with its
            // streams (and their slots), whatever the client's own deadline.
            .http2_keepalive_interval(args.http2_keepalive_interval())
            .http2_keepalive_timeout(Some(args.http2_keepalive_timeout()))
            .layer(crate::auth::AuthLayer::new(tokens))
            .add_routes(routes.routes());
        // TLS through our own acceptor (certificates reloaded while serving), plaintext through
        // tonic's.
        let server: std::pin::Pin<Box<dyn Future<Output = Result<(), tonic::transport::Error>> + Send>> = match tls {
            Some(config) => {
                Box::pin(router.serve_with_incoming_shutdown(crate::tls::tls_incoming(listener, config), on_stop))
            }
            None => {
                let incoming = TcpIncoming::from(listener).with_nodelay(Some(true));
                Box::pin(router.serve_with_incoming_shutdown(incoming, on_stop))
            }
        };
        let grace_over = {
            let after_stop = stop_wait();
            async move {
                after_stop.await;
                tokio::time::sleep(grace).await;
            }
        };
        let task = tokio::spawn(async move {
            let result = tokio::select! {
                r = server => r.map_err(ServiceError::from),
                () = grace_over => {
                    tracing::warn!(grace_ms = grace.as_millis() as u64, "streams still open after the grace period; closing");
                    Ok(())
                }
            };
            watcher.abort();
            if let Some(m) = metrics_task {
                // The metrics server stops on the same signal; a failure there is reported.
                match m.await {
                    Ok(Err(e)) if result.is_ok() => return Err(ServiceError::Metrics(e)),
                    _ => {}
                }
            }
            result
        });
        tracing::info!(%local_addr, ?metrics_addr, services = ?names, tls = tls_on, "serving");
        Ok(ServerHandle {
            local_addr,
            metrics_addr,
            stop: stop_tx,
            task,
            health: reporter,
            signal,
            credentials,
            tls: tls_config,
        })
    }
}

/// Fires a [`Shutdown`] created by [`GrpcServer::shutdown_signal`].
#[derive(Debug)]
pub struct ShutdownTrigger(crate::shutdown::ShutdownTrigger);

/// A running server.
#[derive(Debug)]
pub struct ServerHandle {
    local_addr: SocketAddr,
    metrics_addr: Option<SocketAddr>,
    stop: tokio::sync::watch::Sender<bool>,
    task: JoinHandle<Result<(), ServiceError>>,
    health: HealthReporter,
    signal: Shutdown,
    credentials: Option<Reloadable<crate::auth::Credentials>>,
    tls: Option<Reloadable<rustls::ServerConfig>>,
}

impl ServerHandle {
    /// The server's TLS configuration as reloaded from its files (`None`: plaintext), for other
    /// listeners of the same service to serve the same certificate
    /// ([`crate::tls::http1_tls_incoming`]).
    pub fn tls(&self) -> Option<Reloadable<rustls::ServerConfig>> {
        self.tls.clone()
    }

    /// The bound gRPC address (the real port when port 0 was asked for).
    pub fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }

    /// The bound metrics address, if metrics are served.
    pub fn metrics_addr(&self) -> Option<SocketAddr> {
        self.metrics_addr
    }

    /// The health reporter, to mark a service NOT_SERVING (for example while a model reloads).
    pub fn health(&self) -> &HealthReporter {
        &self.health
    }

    /// The credentials the server checks calls against (`None`: no authentication), for other
    /// listeners of the same service (fusion's HTTP API) to check the same way.
    pub fn credentials(&self) -> Option<Reloadable<crate::auth::Credentials>> {
        self.credentials.clone()
    }

    /// The shutdown signal handlers see.
    pub fn shutdown_signal(&self) -> Shutdown {
        self.signal.clone()
    }

    /// Asks the server to stop (as if the shutdown future had completed).
    pub fn shutdown(&self) {
        self.stop.send_replace(true);
    }

    /// Waits for the server to stop.
    pub async fn wait(self) -> Result<(), ServiceError> {
        match self.task.await {
            Ok(r) => r,
            Err(e) => Err(ServiceError::Join(e.to_string())),
        }
    }

    /// [`ServerHandle::shutdown`], then [`ServerHandle::wait`].
    pub async fn shutdown_and_wait(self) -> Result<(), ServiceError> {
        self.shutdown();
        self.wait().await
    }
}
