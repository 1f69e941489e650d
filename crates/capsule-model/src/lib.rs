//! The fusion model's contract (see `docs/model.md`): weights, the ONNX graph writer, bundles
//! (ONNX + manifest), the tract runtime the fusion service uses, and a reference forward pass.
//!
//! - [`write_graphs`] turns [`Weights`] into `fusion.onnx` and `magnetic.onnx` (opset 17).
//! - [`write_bundle`] publishes them with a [`Manifest`] into a registry directory;
//!   [`Bundle::open`] verifies a bundle; [`Registry`] lists the valid bundles of a directory.
//! - [`Model`] runs a bundle with tract: plans built once, shared by all sessions, batched
//!   steps over per-session [`State`]s.
//! - [`reference`] is the same network in f64 plain Rust, for checking.

pub mod bundle;
pub mod error;
pub mod onnx;
pub mod preprocess;
pub mod reference;
pub mod registry;
pub mod runtime;
pub mod weights;

pub use bundle::{
    Bundle, BundleInfo, BundleMeta, ExportCheck, FileEntry, MANIFEST_FILE, Manifest, Metrics, TrainingInfo,
    build_manifest, version_string, write_bundle,
};
pub use error::{InputError, ModelError, Result};
pub use onnx::{Dim, FUSION_FILE, GraphIo, Graphs, MAGNETIC_FILE, OPSET, TensorSpec, write_graphs};
pub use preprocess::{FarnebackRecord, PreprocessRecord, VesselResolutionRecord};
pub use registry::{InvalidBundle, Registry, RegistryEntry};
pub use runtime::{Flow, MagneticInput, Model, RuntimeOptions, State};
pub use weights::{Conv, Linear, LstmWeights, NetConfig, Normalization, SplitMix64, Tensor, Variant, Weights};
