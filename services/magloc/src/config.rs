//! The service's typed configuration: clap derive with `env` fallbacks, defaults as constants.

use capsule_magnetics::SolverSettings;
use capsule_magnetics::track as magnetics;
use capsule_service::ServerArgs;

/// Default cap on concurrent `Track` streams (the whole service); beyond it `RESOURCE_EXHAUSTED`.
pub const DEFAULT_MAX_STREAMS: usize = 64;
/// Default capacity of each stream's response queue (poses computed but not yet sent). When it
/// is full the stream stops reading samples, so HTTP/2 flow control slows a fast client.
pub const DEFAULT_RESPONSE_BUFFER: usize = 16;
/// Default number of fits running at once (0: one per core).
pub const DEFAULT_CPU_JOBS: usize = 0;
/// Default time a `Track` stream may take to send its `start` message, milliseconds.
pub const DEFAULT_START_TIMEOUT_MS: u64 = 10_000;
/// Default cap on concurrent unary `Locate` calls (each one fit on the CPU pool).
pub const DEFAULT_MAX_CONCURRENT_LOCATE: usize = 32;
/// Default time a started `Track` stream may go without a message, milliseconds (0: no limit).
pub const DEFAULT_IDLE_TIMEOUT_MS: u64 = capsule_service::stream::DEFAULT_IDLE_TIMEOUT_MS;
/// Default workspace box (m), for clients that send none: the box over the default 8x8 array
/// (`capsule_magnetics::Workspace::default_above_grid`).
pub const DEFAULT_WORKSPACE_MIN_M: [f64; 3] = magnetics::DEFAULT_WORKSPACE_MIN_M;
/// Upper corner of the default workspace (m).
pub const DEFAULT_WORKSPACE_MAX_M: [f64; 3] = magnetics::DEFAULT_WORKSPACE_MAX_M;
/// Default LM iteration cap.
pub const DEFAULT_MAX_ITERATIONS: u32 = magnetics::DEFAULT_MAX_ITERATIONS;

/// Solver defaults, used where a client's `SolverOptions` leaves a field out: flags over the
/// domain defaults of [`capsule_magnetics::SolverSettings`] ([`SolverDefaults::settings`] is
/// their domain form).
#[derive(Debug, Clone, PartialEq, clap::Args)]
pub struct SolverDefaults {
    /// Use second-order directional differentiation (whitened; planar grids only) by default.
    #[arg(long, env = "MAGLOC_DIFFERENTIATE", default_value_t = false)]
    pub differentiate: bool,
    /// Residual RMS above which a fit is HIGH_RESIDUAL, tesla; absent: a 10 % relative residual.
    #[arg(long, env = "MAGLOC_MAX_RESIDUAL_RMS_T")]
    pub max_residual_rms_t: Option<f64>,
    /// Lower corner of the default workspace, metres, `x,y,z`.
    #[arg(long, env = "MAGLOC_WORKSPACE_MIN_M", value_delimiter = ',', allow_hyphen_values = true,
          default_values_t = DEFAULT_WORKSPACE_MIN_M)]
    pub workspace_min_m: Vec<f64>,
    /// Upper corner of the default workspace, metres, `x,y,z`.
    #[arg(long, env = "MAGLOC_WORKSPACE_MAX_M", value_delimiter = ',', allow_hyphen_values = true,
          default_values_t = DEFAULT_WORKSPACE_MAX_M)]
    pub workspace_max_m: Vec<f64>,
    /// LM iteration cap (evaluations, rounded up to a multiple of parameters + 1).
    #[arg(long, env = "MAGLOC_MAX_ITERATIONS", default_value_t = DEFAULT_MAX_ITERATIONS)]
    pub max_iterations: u32,
    /// Learn each Track stream's coil-table and background errors from its own fits, for
    /// streams that do not say (`true` or `false`).
    #[arg(long, env = "MAGLOC_SELF_CALIBRATE", default_value_t = true, action = clap::ArgAction::Set)]
    pub self_calibrate: bool,
}

impl SolverDefaults {
    /// The domain settings, checked (three workspace coordinates each, a valid box, positive
    /// limits).
    pub fn settings(&self) -> Result<SolverSettings, String> {
        let corner = |v: &[f64]| match v {
            [x, y, z] => Ok([*x, *y, *z]),
            _ => Err("workspace corners take three numbers each, x,y,z in metres".to_string()),
        };
        let settings = SolverSettings {
            differentiate: self.differentiate,
            max_residual_rms_t: self.max_residual_rms_t,
            workspace_min_m: corner(&self.workspace_min_m)?,
            workspace_max_m: corner(&self.workspace_max_m)?,
            max_iterations: self.max_iterations,
            self_calibrate: self.self_calibrate,
        };
        settings.validate()?;
        Ok(settings)
    }

    /// Checks what clap cannot: three workspace coordinates each, a valid box, positive limits.
    pub fn validate(&self) -> Result<(), String> {
        self.settings().map(|_| ())
    }
}

impl Default for SolverDefaults {
    fn default() -> Self {
        let d = SolverSettings::default();
        Self {
            differentiate: d.differentiate,
            max_residual_rms_t: d.max_residual_rms_t,
            workspace_min_m: d.workspace_min_m.to_vec(),
            workspace_max_m: d.workspace_max_m.to_vec(),
            max_iterations: d.max_iterations,
            self_calibrate: d.self_calibrate,
        }
    }
}

/// Everything `capsule-magloc` is configured with.
#[derive(Debug, Clone, PartialEq, clap::Parser)]
#[command(
    name = "capsule-magloc",
    version,
    about = "Magnetic localization gRPC service (capsule.v1.MagneticLocalizer)"
)]
pub struct Config {
    #[command(flatten)]
    pub server: ServerArgs,
    /// Concurrent `Track` streams allowed; more get RESOURCE_EXHAUSTED.
    #[arg(long, env = "MAGLOC_MAX_STREAMS", default_value_t = DEFAULT_MAX_STREAMS)]
    pub max_streams: usize,
    /// Poses buffered per stream before the stream stops reading samples.
    #[arg(long, env = "MAGLOC_RESPONSE_BUFFER", default_value_t = DEFAULT_RESPONSE_BUFFER)]
    pub response_buffer: usize,
    /// Fits running at once over all streams (0: one per core).
    #[arg(long, env = "MAGLOC_CPU_JOBS", default_value_t = DEFAULT_CPU_JOBS)]
    pub cpu_jobs: usize,
    /// Time a `Track` stream may take to send `start`, milliseconds.
    #[arg(long, env = "MAGLOC_START_TIMEOUT_MS", default_value_t = DEFAULT_START_TIMEOUT_MS)]
    pub start_timeout_ms: u64,
    /// Time a started `Track` stream may go without a sample, milliseconds; then it ends with
    /// DEADLINE_EXCEEDED and frees its slot (0: no limit).
    #[arg(long, env = "MAGLOC_IDLE_TIMEOUT_MS", default_value_t = DEFAULT_IDLE_TIMEOUT_MS)]
    pub idle_timeout_ms: u64,
    /// Concurrent unary `Locate` calls allowed; more get RESOURCE_EXHAUSTED at once.
    #[arg(long, env = "MAGLOC_MAX_CONCURRENT_LOCATE", default_value_t = DEFAULT_MAX_CONCURRENT_LOCATE)]
    pub max_concurrent_locate: usize,
    #[command(flatten)]
    pub solver: SolverDefaults,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            server: ServerArgs::default(),
            max_streams: DEFAULT_MAX_STREAMS,
            response_buffer: DEFAULT_RESPONSE_BUFFER,
            cpu_jobs: DEFAULT_CPU_JOBS,
            start_timeout_ms: DEFAULT_START_TIMEOUT_MS,
            idle_timeout_ms: DEFAULT_IDLE_TIMEOUT_MS,
            max_concurrent_locate: DEFAULT_MAX_CONCURRENT_LOCATE,
            solver: SolverDefaults::default(),
        }
    }
}

impl Config {
    /// Loopback, any free port, metrics on: what tests use.
    pub fn for_tests() -> Self {
        Self { server: ServerArgs::loopback_any_port(true), ..Self::default() }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use clap::Parser;

    use super::*;

    #[test]
    fn flags_parse_and_defaults_validate() {
        let c = Config::try_parse_from(["x"]).unwrap();
        assert_eq!(c, Config::default());
        assert!(c.solver.validate().is_ok());
        let c = Config::try_parse_from(["x", "--workspace-min-m", "-0.1,-0.1,0.02", "--max-streams", "3"]).unwrap();
        assert_eq!(c.solver.workspace_min_m, vec![-0.1, -0.1, 0.02]);
        assert_eq!(c.max_streams, 3);
        let c = Config::try_parse_from(["x", "--workspace-min-m", "0,0"]).unwrap();
        assert!(c.solver.validate().is_err());
    }
}
