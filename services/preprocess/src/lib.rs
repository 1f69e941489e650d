//! `capsule.v1.Preprocess`: the vision front end of the fusion paper (vessel enhancement,
//! keyframe selection, Farneback flow between keyframes, quantization) as a gRPC service, one
//! bidirectional `Process` stream per camera session.
//!
//! | module | owns |
//! | --- | --- |
//! | [`config`] | clap/env configuration, defaults as constants |
//! | [`convert`] | the service's defaults under a stream's `PreprocessConfig` (conversions: `capsule-wire`) |
//! | [`error`] | [`PreprocessError`] and its one `tonic::Status` mapping; in-band [`error::FrameError`] |
//! | [`session`] | the synchronous core is `capsule_vision`'s [`PreprocessSession`]; [`session::answer`] is its wire side |
//! | [`service`] | the tonic service: stream cap, bounded queue, frames on the CPU pool |
//! | [`metrics`] | `preprocess_*` counters, gauge and per-stage latency histograms |
//!
//! Behaviour of `Process`: the stream may begin with a `config` (absent fields take the
//! service's defaults; an invalid value ends the stream with `INVALID_ARGUMENT` naming the
//! field); a `config` anywhere else ends it with `FAILED_PRECONDITION`, an empty message with
//! `INVALID_ARGUMENT`. Every frame then gets exactly one `FrameFeatures`, in order. The first
//! good frame is keyframe 0 (its own reference); a frame whose mean flow magnitude to the
//! reference keyframe reaches the threshold becomes the next keyframe and carries the quantized
//! flow from the previous one; `keyframe_index` is set on keyframes only, `reference_sequence`
//! on every answer. A bad frame (unknown or unspecified encoding, zero size, more pixels than
//! the maximum, raw byte count not matching the declared size, JPEG/PNG signature or header
//! size not matching the declaration, undecodable bytes, a size other than the stream's,
//! sequence not increasing, timestamp going backwards) gets an in-band error naming its
//! sequence number; the reference keyframe is unchanged and the stream goes on. Beyond
//! `max_streams` streams, `RESOURCE_EXHAUSTED`; on shutdown, `UNAVAILABLE`.
//!
//! Backpressure: one frame of a stream is processed at a time, on the CPU pool (never on a
//! tokio worker); its result goes into a bounded queue (`queue_depth`); when the client does
//! not read, the stream stops reading frames, and HTTP/2 flow control stops the client.

pub mod config;
pub mod convert;
pub mod error;
pub mod metrics;
pub mod service;
pub mod session;

use std::future::Future;

use capsule_proto::v1::preprocess_server::PreprocessServer;
use capsule_service::metrics::Registry;
use capsule_service::{GrpcServer, ServerHandle, ServiceError};

pub use config::Config;
pub use error::PreprocessError;
pub use session::PreprocessSession;

/// Starts the service (with health, reflection and metrics) and returns once it listens; the
/// server stops when `shutdown` completes (or [`ServerHandle::shutdown`] is called).
pub async fn serve(
    config: Config,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<ServerHandle, ServiceError> {
    if config.max_streams == 0 {
        return Err(ServiceError::Config("max_streams must be at least 1".into()));
    }
    convert::pipeline_config(&config.pipeline, None)
        .and_then(PreprocessSession::new)
        .map_err(|e| ServiceError::Config(format!("default pipeline: {e}")))?;
    config.pipeline.vo_config().map_err(ServiceError::Config)?;
    let registry = Registry::new("preprocess");
    let metrics = metrics::PreprocessMetrics::new(&registry);
    let signal = GrpcServer::shutdown_signal();
    let service = service::PreprocessService::new(&config, metrics, signal.1.clone());
    let max = config.server.max_message_bytes;
    let server = PreprocessServer::new(service).max_decoding_message_size(max).max_encoding_message_size(max);
    GrpcServer::new(config.server.clone(), registry).add_service(server).start_with(shutdown, signal).await
}
