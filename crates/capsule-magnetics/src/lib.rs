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
//! 5. [`track`] is the per-stream core the magnetic localizer service runs: described layouts,
//!    coils, magnet and options (validated there), the solver defaults ([`SolverSettings`]), a
//!    [`TrackSession`] answering each sample, and a one-off [`track::locate`].
//!
//! Units are SI: metres, tesla, amperes, A*m^2.
//!
//! ```
//! use capsule_magnetics::{
//!     Background, Coil, EdgeHandling, Localizer, LocalizerConfig, MagnetPose, MagneticSetup,
//!     MomentModel, ResidualModel, Sample, SensorArray, Tracker, Workspace,
//! };
//! use nalgebra::{Unit, Vector3};
//!
//! // Layout, background and coils: validated once (or per sample for a flexible array).
//! let array = SensorArray::default_hall_8x8();
//! let coil = Coil::dipole(Vector3::new(0.15, 0.0, 0.07), Vector3::new(-1.0, 0.0, 0.0), 10.0);
//! let setup = MagneticSetup::new(array.clone(), Background::Uniform(Vector3::new(2e-5, 0.0, -4.5e-5)), &[coil])?;
//!
//! // Solver: known strength, whitened second-derivative residuals, 2 uT sensor noise.
//! let config = LocalizerConfig::new(Workspace::default_above_grid(), MomentModel::Known(0.43))
//!     .with_residual(ResidualModel::WhitenedSecondDerivative(EdgeHandling::Shifted))
//!     .with_noise_sigma(2e-6);
//! let mut tracker = Tracker::new(Localizer::new(config)?);
//!
//! // A sample: one raw reading per channel, one current per coil (here simulated).
//! let truth = MagnetPose {
//!     position: Vector3::new(0.01, 0.02, 0.05),
//!     axis: Unit::new_normalize(Vector3::new(0.0, 1.0, 1.0)),
//!     strength: 0.43,
//! };
//! let currents = [1.5];
//! let readings: Vec<f64> = capsule_magnetics::sim::magnet_channel_field(&array, &truth)
//!     .iter()
//!     .enumerate()
//!     .map(|(c, b)| b + setup.background()[c] + currents[0] * setup.coil_field(0).unwrap()[c])
//!     .collect();
//!
//! let estimate = tracker.update(&setup, &Sample::with_currents(&readings, &currents))?;
//! assert!(estimate.is_ok());
//! assert!((estimate.position() - truth.position).norm() < 1e-6);
//! # Ok::<(), capsule_magnetics::Error>(())
//! ```

pub mod checkpoint;
pub mod cylinder;
pub mod diff;
pub mod dipole;
mod error;
pub mod layout;
pub mod selfcal;
mod setup;
pub mod sim;
mod solver;
pub mod track;

pub use checkpoint::StateError;
pub use diff::{EdgeHandling, GridInfo, SecondDerivative};
pub use error::{Error, Result};
pub use layout::{Channel, GridSpec, Sensor, SensorArray, SensorAxes};
pub use selfcal::{SelfCalConfig, SelfCalibration};
pub use setup::{Background, Coil, CoilField, MagneticSetup, Sample};
pub use solver::{
    ASSUMED_SAMPLE_RATE_HZ, Estimate, FitMethod, FitStatus, Localizer, LocalizerConfig, MagnetModel, MagnetPose,
    MomentModel, ResidualModel, Tracker, Workspace, quaternion_from_axis,
};
pub use track::{
    CoilSpec, Fit, HallSample, InitialGuess, Layout, LayoutSpec, LocateRequest, MagnetSpec, MeasuredAxis,
    SampleRejection, SensorSpec, SolverOptions, SolverSettings, TrackSession, TrackStart,
};
