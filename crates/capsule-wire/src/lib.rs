//! The edge between the `capsule.v1` wire types (`capsule-proto`) and the domain crates: every
//! conversion between the two lives here, once. Services, the cluster, the CLI, the recorder and
//! the trainer call these; domain crates never see a prost type.
//!
//! Neither side is this crate's, so conversions are free functions (the orphan rule forbids
//! `From` impls between two foreign types). Conversions of descriptions a client sends
//! (layouts, coils, solver options, frames) are structural: the checks, with their messages
//! naming the field, are the domain's, so that a bad value is refused in the same order
//! whether it arrived over gRPC or from a file.
//!
//! | module | converts |
//! | --- | --- |
//! | [`geometry`] | vectors, quaternions, poses (lenient for recorded files, checked for client input) |
//! | [`vision`] | frames, per-frame answers and in-band errors, quantized flow (and the network's planar input), the preprocessing configuration |
//! | [`magnetics`] | Hall samples, sensor layouts, coils, magnets, solver options, `Track` starts and `Locate` requests; fits to `MagneticPose` and back to a camera pose |

pub mod geometry;
pub mod magnetics;
pub mod vision;
