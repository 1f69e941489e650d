//! The whole capsule localization chain on one machine, as the demo, the integration tests and
//! the load generator use it.
//!
//! | module | owns |
//! | --- | --- |
//! | [`cluster`] | [`Cluster::start`]: preprocess, magloc and fusion in-process on loopback (fusion pointed at the others), health-checked |
//! | [`client`] | a remote client: [`client::stream_session`] streams a session to `Fusion.Localize` with real-time or as-fast-as-possible pacing and end-to-end latencies; [`client::track_magnetic`] |
//! | [`session`] | a session in memory ([`RecordedSession`]): simulated or read from a session file, written back with estimates |
//! | [`magnetic`] | the magnetic-only baseline: camera poses from 5-DoF fits through the hand-eye calibration |
//! | [`models`] | the newest fusion and DVO bundles of a registry, or random-weights bundles |
//! | [`eval`] | ATE against the ground truth, latency percentiles |
//! | [`health`] | waiting on `grpc.health.v1` (the `Watch` stream: no polling, no sleeping) |

pub mod client;
pub mod cluster;
mod error;
pub mod eval;
mod fusion_glue;
pub mod health;
pub mod magnetic;
pub mod models;
pub mod session;

pub use cluster::{Cluster, ClusterConfig, JwtSettings, url_of};
pub use error::ClusterError;
pub use session::{Input, RecordedSession};
