//! Synthetic capsule sessions, shaped like the fusion paper's data (section 3): several
//! stomachs x several cameras x trajectories of increasing complexity, with the exact 6-DoF
//! pose at every camera frame and every magnetic sample.
//!
//! - [`stomach`]: five cavities (deformed ellipsoids with folds, mucosa albedo, branching
//!   vessels, specular sheen);
//! - [`camera`]: four camera models (intrinsics, Brown-Conrady distortion, vignetting, LED,
//!   noise, colour response, JPEG quality);
//! - [`trajectory`]: six complexity levels of smooth capsule motion;
//! - [`magnetic`]: the capsule magnet, Hall array, actuator coils, background, noise;
//! - [`clinical`]: the clinical magnetic world (calibration residuals, finite magnet, coil
//!   table error, drift, interference, clock offset) beside the ideal one;
//! - [`session`]: all of it as one timestamp-ordered stream of events.
//!
//! Conventions are those of `capsule-geometry`: world = sensor-array frame (z up), poses body ->
//! world, camera +z forward, +x right, +y down; SI units; timestamps in nanoseconds from the
//! session's start. Optional bubbles and debris are not simulated yet.

pub mod camera;
pub mod clinical;
pub mod magnetic;
mod noise;
pub mod render;
pub mod session;
pub mod sheet;
pub mod stomach;
pub mod trajectory;

pub use camera::{CAMERAS, CameraSpec};
pub use clinical::{ClinicalParams, ClinicalWorld, MagneticWorld};
pub use magnetic::{HallReading, MagnetSpec, MagneticRig};
pub use render::Renderer;
pub use session::{Session, SessionSpec, SimEvent, SimFrame, SimHall};
pub use sheet::contact_sheet;
pub use stomach::{STOMACHS, Stomach, StomachSpec};
pub use trajectory::{LEVELS, Trajectory};

/// Why a simulation could not be set up or run. Messages name the option at fault.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimError {
    #[error("--stomach {id}: unknown stomach, choose 0-{}", count - 1)]
    UnknownStomach { id: u32, count: usize },
    #[error("--camera {id}: unknown camera, choose 0-{}", count - 1)]
    UnknownCamera { id: u32, count: usize },
    #[error("--trajectory {level}: unknown trajectory level, choose 1-6")]
    UnknownTrajectory { level: u32 },
    #[error("--{option} {reason}")]
    InvalidOption { option: &'static str, reason: String },
    #[error("invalid magnetic rig: {0}")]
    InvalidRig(String),
    #[error("cannot encode a frame: {0}")]
    Encode(String),
}
