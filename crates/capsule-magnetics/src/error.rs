//! The crate's error type. Every variant names what was wrong with the caller's input; none of
//! them is a fit outcome (those are [`crate::FitStatus`] values inside a result).

/// Errors from building layouts and setups, validating samples, and configuring the solver.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// The layout has no sensors.
    #[error("the sensor layout is empty")]
    EmptyLayout,
    /// A sensor's description is unusable.
    #[error("sensor {sensor}: {reason}")]
    InvalidSensor {
        /// Index of the sensor in the layout.
        sensor: usize,
        /// What is wrong.
        reason: String,
    },
    /// A planar grid description is unusable.
    #[error("invalid planar grid: {0}")]
    InvalidGrid(String),
    /// A coil's description is unusable.
    #[error("coil {coil}: {reason}")]
    InvalidCoil {
        /// Index of the coil.
        coil: usize,
        /// What is wrong.
        reason: String,
    },
    /// The background field description is unusable.
    #[error("invalid background field: {0}")]
    InvalidBackground(String),
    /// A sample's reading count differs from the layout's channel count.
    #[error("sample has {got} readings but the layout has {expected} channels")]
    WrongReadingCount {
        /// Channels in the layout.
        expected: usize,
        /// Readings in the sample.
        got: usize,
    },
    /// A sample's coil-current count differs from the setup's coil count.
    #[error("sample has {got} coil currents but the setup has {expected} coils")]
    WrongCurrentCount {
        /// Coils in the setup.
        expected: usize,
        /// Currents in the sample.
        got: usize,
    },
    /// A reading is NaN or infinite.
    #[error("reading {channel} is not finite ({value})")]
    NonFiniteReading {
        /// Channel index.
        channel: usize,
        /// The offending value.
        value: f64,
    },
    /// A coil current is NaN or infinite.
    #[error("coil current {coil} is not finite ({value})")]
    NonFiniteCurrent {
        /// Coil index.
        coil: usize,
        /// The offending value.
        value: f64,
    },
    /// A raw reading is at or beyond its sensor's full scale.
    #[error("reading {channel} ({value}) is saturated (full scale {full_scale})")]
    Saturated {
        /// Channel index.
        channel: usize,
        /// The raw reading.
        value: f64,
        /// The sensor's full scale (raw units).
        full_scale: f64,
    },
    /// Fewer residuals than the fit needs (parameters + 1, for the residual variance).
    #[error("{residuals} residuals cannot determine {parameters} parameters")]
    TooFewResiduals {
        /// Residuals available.
        residuals: usize,
        /// Parameters to estimate.
        parameters: usize,
    },
    /// Second-order differentiation was requested on a layout that is not a planar grid.
    #[error("second-order differentiation needs a planar-grid layout")]
    NotAGrid,
    /// A solver setting is unusable.
    #[error("invalid localizer configuration: {0}")]
    InvalidConfig(String),
    /// A prior pose given for tracking is unusable.
    #[error("invalid prior pose: {0}")]
    InvalidPrior(String),
    /// A described layout, coil set, magnet or solver option is unusable (the sentence names
    /// the field; see [`crate::track`]).
    #[error("{0}")]
    InvalidSetup(String),
    /// A checkpoint given to resume a stream cannot be restored ([`crate::TrackSession::resume`]).
    #[error("resume_state cannot be restored: {0}")]
    InvalidResumeState(#[from] crate::checkpoint::StateError),
}

/// Result alias.
pub type Result<T> = std::result::Result<T, Error>;
