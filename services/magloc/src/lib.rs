//! `capsule.v1.MagneticLocalizer`: 5-DoF pose of the capsule magnet from a Hall-sensor array,
//! as a gRPC service (`Track`: bidirectional stream; `Locate`: unary).
//!
//! | module | owns |
//! | --- | --- |
//! | [`config`] | clap/env configuration, defaults as constants |
//! | [`convert`] | re-exports of `capsule_wire::magnetics` (the conversions live there, once) |
//! | [`error`] | [`MaglocError`] and its one `tonic::Status` mapping (`ServiceCode`); in-band [`error::SampleError`] |
//! | [`session`] | the synchronous core is `capsule_magnetics`' [`TrackSession`]; [`session::answer`], [`session::start`] and [`session::locate`] are its wire side |
//! | [`service`] | the tonic service on `capsule_service::stream`'s skeleton (slots, start timeout, bounded queues); fits on the CPU pool |
//! | [`metrics`] | `magloc_*` counters, gauge and latency histograms |
//!
//! Behaviour of `Track`: the first message must be `start` with a valid layout: an invalid one
//! ends the stream with `INVALID_ARGUMENT`, a sample first, no start at all or none within the
//! start timeout with `FAILED_PRECONDITION`; every sample then gets exactly one `MagneticPose`, in
//! order. A bad sample (non-finite value or current, wrong value or current count, saturated
//! value, invalid per-sample layout, sequence not increasing, timestamp going backwards) gets
//! status `REJECTED` and an in-band error naming its sequence number, and the stream goes on.
//! Fits track from the last `OK` estimate and fall back to a global search. A second `start`
//! ends the stream with `FAILED_PRECONDITION`; beyond `max_streams` streams,
//! `RESOURCE_EXHAUSTED`; on shutdown, `UNAVAILABLE`.
//!
//! Orientation: the roll about the magnet's axis is unobservable; the quaternion is the
//! shortest rotation taking world +z to the axis (a half turn about +x for an axis along -z).
//!
//! Backpressure: one sample of a stream is fitted at a time; its pose goes into a bounded
//! queue (`response_buffer`); when the client does not read, the stream stops reading, and
//! HTTP/2 flow control stops the client.

pub mod config;
pub mod convert;
pub mod error;
pub mod metrics;
pub mod service;
pub mod session;

use std::future::Future;

use capsule_proto::v1::magnetic_localizer_server::MagneticLocalizerServer;
use capsule_service::metrics::Registry;
use capsule_service::{GrpcServer, ServerHandle, ServiceError};

pub use config::Config;
pub use error::MaglocError;
pub use session::TrackSession;

/// Starts the service (with health, reflection and metrics) and returns once it listens.
pub async fn serve(
    config: Config,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<ServerHandle, ServiceError> {
    if config.max_streams == 0 {
        return Err(ServiceError::Config("max_streams must be at least 1".into()));
    }
    config.solver.validate().map_err(ServiceError::Config)?;
    let registry = Registry::new("magloc");
    let metrics = metrics::MaglocMetrics::new(&registry);
    let signal = GrpcServer::shutdown_signal();
    let service = service::MaglocService::new(&config, metrics, signal.1.clone());
    let max = config.server.max_message_bytes;
    let server = MagneticLocalizerServer::new(service).max_decoding_message_size(max).max_encoding_message_size(max);
    GrpcServer::new(config.server.clone(), registry).add_service(server).start_with(shutdown, signal).await
}
