//! The crate's one error type.

use std::path::PathBuf;

/// Everything that can go wrong writing, verifying, loading or running a model.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// The network sizes or normalisation constants are unusable.
    #[error("invalid network config: {0}")]
    InvalidConfig(String),
    /// A weight tensor has the wrong shape or a non-finite value; `tensor` names it
    /// (e.g. `convs[1].weight`, `core.w_hh`).
    #[error("invalid weights: {tensor}: {reason}")]
    InvalidWeights { tensor: String, reason: String },
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A manifest is not valid JSON for [`crate::Manifest`].
    #[error("{}: invalid manifest: {source}", path.display())]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    /// A bundle file's content does not match its manifest (size, missing file, graph
    /// inputs/outputs, version, opset...). `file` is the offending file; `detail` says what differs.
    #[error("{}: {detail}", file.display())]
    Bundle { file: PathBuf, detail: String },
    /// A bundle file's sha256 differs from the manifest's (the file was altered or truncated).
    #[error("{}: sha256 is {actual}, the manifest says {expected}", file.display())]
    Checksum { file: PathBuf, expected: String, actual: String },
    /// [`crate::write_bundle`] found a bundle of the same version (same variant, same UTC day,
    /// same graphs) already in the registry, and leaves it untouched.
    #[error("bundle {version} already exists at {}", path.display())]
    BundleExists { version: String, path: PathBuf },
    /// The registry has no valid bundle of that version.
    #[error("no valid bundle {0} in the registry")]
    UnknownVersion(String),
    /// tract refused the graph (parsing, typing, optimisation) or failed to run it.
    #[error("tract: {context}: {message}")]
    Tract { context: String, message: String },
    /// An input to a step was refused before anything ran; no state was changed.
    #[error("invalid input: {0}")]
    Input(#[from] InputError),
}

/// Why a step's input was refused. `session` is the index of the entry in the batch.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InputError {
    /// The flow does not have `2 * height * width` values.
    #[error("session {session}: flow has {got} values, the model takes {expected} (2 x {height} x {width})")]
    FlowLength { session: usize, got: usize, expected: usize, width: usize, height: usize },
    /// A flow value is not an integer bin index in `[0, bins)`.
    #[error("session {session}: flow value {value} at index {index} is not a bin index in [0, {bins})")]
    FlowBin { session: usize, index: usize, value: f64, bins: u32 },
    /// A value is NaN or infinite.
    #[error("session {session}: {what}[{index}] is not finite ({value})")]
    NonFinite { session: usize, what: &'static str, index: usize, value: f64 },
    /// A pose's quaternion is (close to) zero, so it has no orientation.
    #[error("session {session}: pose quaternion has norm {norm}, expected a unit quaternion")]
    BadQuaternion { session: usize, norm: f64 },
    /// The session state does not have this model's hidden sizes.
    #[error("session {session}: state {what} has {got} values, the model has {expected}")]
    StateSize { session: usize, what: &'static str, got: usize, expected: usize },
    /// A magnetic step was asked of a DVO model, which has no magnetic graph.
    #[error("the {variant} model has no magnetic graph")]
    NoMagneticGraph { variant: crate::Variant },
}

impl ModelError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        ModelError::Io { path: path.into(), source }
    }

    pub(crate) fn bundle(file: impl Into<PathBuf>, detail: impl Into<String>) -> Self {
        ModelError::Bundle { file: file.into(), detail: detail.into() }
    }

    pub(crate) fn tract(context: impl Into<String>, error: impl std::fmt::Display) -> Self {
        ModelError::Tract { context: context.into(), message: format!("{error:#}") }
    }

    pub(crate) fn weights(tensor: impl Into<String>, reason: impl Into<String>) -> Self {
        ModelError::InvalidWeights { tensor: tensor.into(), reason: reason.into() }
    }
}

/// The crate's result type.
pub type Result<T, E = ModelError> = std::result::Result<T, E>;
