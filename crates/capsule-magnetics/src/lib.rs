//! Magnetic localization of a capsule's permanent magnet from an array of magnetic sensors.
//!
//! The pipeline (Son, Yim and Sitti 2016, as used by the fusion paper's section 2.3):
//!
//! 1. a [`SensorArray`] describes any set of sensors (1-axis Hall elements or 3-axis
//!    magnetometers) with their poses and calibration; [`SensorArray::default_hall_8x8`] is the
//!    default planar grid;
//! 2. a [`MagneticSetup`] adds the background field and the actuator [`Coil`]s, and turns each
//!    raw [`Sample`] into the magnet's field alone ([`MagneticSetup::magnet_field`]);
//! 3. optionally, second-order directional differentiation ([`diff`]) rejects uniform and
//!    smoothly varying residual fields on planar grids;
//! 4. a [`Localizer`] fits a point dipole ([`dipole`]) by Levenberg-Marquardt: globally
//!    ([`Localizer::locate`]) or from a prior ([`Localizer::track`]); a [`Tracker`] chains them
//!    over a stream. Every [`Estimate`] carries a [`FitStatus`].
//!
//! Units are SI: metres, tesla, amperes, A*m^2.

pub mod diff;
pub mod dipole;
mod error;
pub mod layout;
mod setup;
pub mod sim;
mod solver;

pub use diff::{EdgeHandling, SecondDerivative};
pub use error::{Error, Result};
pub use layout::{Channel, GridInfo, GridSpec, Sensor, SensorArray, SensorAxes};
pub use setup::{Background, Coil, CoilField, MagneticSetup, Sample};
pub use solver::{
    Estimate, FitMethod, FitStatus, Localizer, LocalizerConfig, MagnetPose, MomentModel, ResidualModel, Tracker,
    Workspace, quaternion_from_axis,
};
