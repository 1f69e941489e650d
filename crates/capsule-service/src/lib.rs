//! What every gRPC service of the capsule cluster shares (preprocess, magloc, fusion, trainer).
//!
//! | need | here |
//! | --- | --- |
//! | serve tonic services with `grpc.health.v1.Health` (SERVING) and server reflection (v1 and v1alpha, every `capsule.v1` file), port 0 allowed, graceful shutdown | [`GrpcServer`] -> [`ServerHandle`] |
//! | typed config: clap derive, `env` fallbacks, named default constants, `Default` for tests | [`ServerArgs`] (flatten it into a service's own `Args`) |
//! | CPU-heavy work off the async reactor, bounded | [`CpuPool`] ([`CpuPool::run`]) |
//! | a cap on concurrent unary calls, refused `RESOURCE_EXHAUSTED` beyond it | [`CallLimit`] |
//! | counters, gauges (in-flight streams), latency histograms (p50/p99), Prometheus text over HTTP | [`metrics`] |
//! | the skeleton of every streaming call: stream slots freed before the stream closes, the start message under a timeout, the in-band error, the input-order check, one status per condition ([`stream::ServiceCode`]) | [`stream`] |
//! | bearer tokens from a token file or JWTs verified against an identity provider's public keys, scopes per method (`UNAUTHENTICATED` / `PERMISSION_DENIED`), health open, the caller's identity for handlers | [`auth`] (`--auth-tokens`), [`jwt`] (`--auth-jwt-key`), [`jwks`] (`--auth-jwks-url`: the provider's key set over HTTPS, by `kid`, kept fresh) |
//! | certificates, keys, token files and JWT keys re-read when they change, a broken change never replacing a working one | [`reload`] (`--reload-interval-ms`) |
//! | TLS on every server (`--tls-cert`/`--tls-key`, mutual with `--tls-client-ca`), plaintext only on loopback unless `--insecure`, client TLS settings, a development PKI | [`tls`] |
//! | a shutdown signal services can watch to end long streams; SIGINT/SIGTERM for binaries | [`Shutdown`], [`termination`] |
//!
//! A service crate builds its tonic service, then:
//!
//! ```no_run
//! # async fn example(svc: capsule_proto::v1::magnetic_localizer_server::MagneticLocalizerServer<impl capsule_proto::v1::magnetic_localizer_server::MagneticLocalizer>) -> Result<(), capsule_service::ServiceError> {
//! use capsule_service::{GrpcServer, ServerArgs, metrics::Registry};
//! let registry = Registry::new("magloc");
//! let handle = GrpcServer::new(ServerArgs::default(), registry)
//!     .add_service(svc)
//!     .start(capsule_service::termination())
//!     .await?;
//! println!("listening on {}", handle.local_addr());
//! handle.wait().await
//! # }
//! ```

pub mod auth;
mod calls;
mod config;
mod cpu;
mod error;
pub mod jwks;
pub mod jwt;
pub mod metrics;
pub mod reload;
mod server;
mod shutdown;
pub mod stream;
pub mod tls;

pub use calls::{CallLimit, CallPermit};
pub use config::{
    DEFAULT_GRPC_ADDR, DEFAULT_MAX_CONCURRENT_STREAMS, DEFAULT_MAX_MESSAGE_BYTES, DEFAULT_SHUTDOWN_GRACE_MS, ServerArgs,
};
pub use cpu::{CpuError, CpuPool, CpuTiming};
pub use error::ServiceError;
pub use server::{GrpcServer, ServerHandle, ShutdownTrigger};
pub use shutdown::{Shutdown, termination};
pub use stream::{ServiceCode, StreamError, StreamLimits, StreamSlots};
