//! Bad input is an error naming what is wrong; a fit that cannot be trusted says so in its status.
#![allow(clippy::unwrap_used)]

use capsule_magnetics::sim::magnet_channel_field;
use capsule_magnetics::{
    Error, FitMethod, FitStatus, Localizer, LocalizerConfig, MagnetPose, MagneticSetup, MomentModel, Sample, Sensor,
    SensorArray, Tracker, Workspace,
};
use nalgebra::{Unit, UnitQuaternion, Vector3};

const STRENGTH: f64 = 0.3;

fn localizer(sigma: Option<f64>) -> Localizer {
    let mut config = LocalizerConfig::new(Workspace::default_above_grid(), MomentModel::Known(STRENGTH));
    config.noise_sigma = sigma;
    Localizer::new(config).unwrap()
}

fn pose(x: f64, y: f64, z: f64) -> MagnetPose {
    MagnetPose {
        position: Vector3::new(x, y, z),
        axis: Unit::new_normalize(Vector3::new(0.2, -0.3, 0.9)),
        strength: STRENGTH,
    }
}

#[test]
fn bad_samples_are_errors_naming_the_problem() {
    let array = SensorArray::default_hall_8x8();
    let setup = MagneticSetup::bare(array.clone());
    let loc = localizer(None);
    let mut readings = magnet_channel_field(&array, &pose(0.0, 0.0, 0.05));
    readings[17] = f64::NAN;
    assert!(matches!(loc.locate(&setup, &Sample::new(&readings)), Err(Error::NonFiniteReading { channel: 17, .. })));
    readings[17] = f64::INFINITY;
    assert!(matches!(
        loc.track(&setup, &Sample::new(&readings), &pose(0.0, 0.0, 0.05)),
        Err(Error::NonFiniteReading { channel: 17, .. })
    ));
    readings[17] = 0.2; // beyond the default 10 mT full scale
    assert!(matches!(loc.locate(&setup, &Sample::new(&readings)), Err(Error::Saturated { channel: 17, .. })));
    assert_eq!(
        loc.locate(&setup, &Sample::new(&readings[..63])).unwrap_err(),
        Error::WrongReadingCount { expected: 64, got: 63 }
    );
    let mut bad_prior = pose(0.0, 0.0, 0.05);
    bad_prior.position.x = f64::NAN;
    let ok = magnet_channel_field(&array, &pose(0.0, 0.0, 0.05));
    assert!(matches!(loc.track(&setup, &Sample::new(&ok), &bad_prior), Err(Error::InvalidPrior(_))));
}

#[test]
fn invalid_configurations_are_rejected() {
    let ws = Workspace::default_above_grid();
    assert!(Localizer::new(LocalizerConfig::new(ws, MomentModel::Known(-1.0))).is_err());
    assert!(Localizer::new(LocalizerConfig::new(ws, MomentModel::Known(f64::NAN))).is_err());
    let mut c = LocalizerConfig::new(ws, MomentModel::Free);
    c.init_grid = [0, 4, 4];
    assert!(Localizer::new(c).is_err());
    let mut c = LocalizerConfig::new(ws, MomentModel::Free);
    c.tolerance = -1.0;
    assert!(Localizer::new(c).is_err());
    assert!(Workspace::new(Vector3::zeros(), Vector3::new(1.0, 0.0, 1.0)).is_err());
    // Differentiation on a layout that is not a grid.
    let array = SensorArray::new(
        (0..8).map(|i| Sensor::triaxial(Vector3::new(i as f64 * 0.01, 0.0, 0.0), UnitQuaternion::identity())).collect(),
    )
    .unwrap();
    let setup = MagneticSetup::bare(array);
    let c = LocalizerConfig::new(ws, MomentModel::Free)
        .with_residual(capsule_magnetics::ResidualModel::SecondDerivative(capsule_magnetics::EdgeHandling::Shifted));
    let loc = Localizer::new(c).unwrap();
    assert_eq!(loc.locate(&setup, &Sample::new(&[1e-6; 24])).unwrap_err(), Error::NotAGrid);
}

#[test]
fn too_few_residuals_is_an_error() {
    let array = SensorArray::new(vec![Sensor::triaxial(Vector3::zeros(), UnitQuaternion::identity())]).unwrap();
    let setup = MagneticSetup::bare(array);
    let err = localizer(None).locate(&setup, &Sample::new(&[1e-5, 2e-5, 3e-5])).unwrap_err();
    assert_eq!(err, Error::TooFewResiduals { residuals: 3, parameters: 5 });
}

#[test]
fn no_magnet_is_no_signal() {
    let array = SensorArray::default_hall_8x8();
    let setup = MagneticSetup::bare(array);
    let est = localizer(None).locate(&setup, &Sample::new(&[0.0; 64])).unwrap();
    assert_eq!(est.status, FitStatus::NoSignal);
    let noise: Vec<f64> = (0..64).map(|i| if i % 2 == 0 { 2e-6 } else { -2e-6 }).collect();
    let est = localizer(Some(2e-6)).locate(&setup, &Sample::new(&noise)).unwrap();
    assert_eq!(est.status, FitStatus::NoSignal);
}

#[test]
fn magnet_outside_the_workspace_is_flagged() {
    let array = SensorArray::default_hall_8x8();
    let setup = MagneticSetup::bare(array.clone());
    let readings = magnet_channel_field(&array, &pose(0.02, 0.0, 0.16));
    let est = localizer(None).locate(&setup, &Sample::new(&readings)).unwrap();
    assert_eq!(est.status, FitStatus::OutOfWorkspace, "{est:?}");
}

#[test]
fn two_magnets_do_not_fit_one_dipole() {
    let array = SensorArray::default_hall_8x8();
    let setup = MagneticSetup::bare(array.clone());
    let a = magnet_channel_field(&array, &pose(-0.03, 0.0, 0.04));
    let b = magnet_channel_field(&array, &pose(0.03, 0.02, 0.04));
    let both: Vec<f64> = a.iter().zip(&b).map(|(x, y)| x + y).collect();
    let est = localizer(Some(2e-6)).locate(&setup, &Sample::new(&both)).unwrap();
    assert_eq!(est.status, FitStatus::ResidualTooHigh, "{est:?}");
    let est = localizer(None).locate(&setup, &Sample::new(&both)).unwrap();
    assert_ne!(est.status, FitStatus::Ok, "{est:?}");
}

#[test]
fn degenerate_layout_is_ill_conditioned() {
    // Eight sensors at one point, all measuring z: eight copies of one number.
    let array = SensorArray::new(
        (0..8).map(|_| Sensor::single_axis(Vector3::zeros(), UnitQuaternion::identity(), Vector3::z())).collect(),
    )
    .unwrap();
    let setup = MagneticSetup::bare(array.clone());
    let readings = magnet_channel_field(&array, &pose(0.0, 0.01, 0.05));
    let est = localizer(None).locate(&setup, &Sample::new(&readings)).unwrap();
    assert!(matches!(est.status, FitStatus::IllConditioned | FitStatus::Ambiguous | FitStatus::Diverged), "{est:?}");
}

#[test]
fn mirror_solutions_across_the_array_are_ambiguous() {
    // A planar array measuring only the normal component cannot tell a dipole from its mirror
    // image through the array's plane: allow both sides and the result must say so.
    let array = SensorArray::default_hall_8x8();
    let setup = MagneticSetup::bare(array.clone());
    let ws = Workspace::new(Vector3::new(-0.05, -0.05, -0.09), Vector3::new(0.05, 0.05, 0.09)).unwrap();
    let mut config = LocalizerConfig::new(ws, MomentModel::Known(STRENGTH));
    config.init_grid = [8, 8, 6];
    config.init_starts = 8;
    let readings = magnet_channel_field(&array, &pose(0.01, -0.01, 0.05));
    let est = Localizer::new(config).unwrap().locate(&setup, &Sample::new(&readings)).unwrap();
    assert_eq!(est.status, FitStatus::Ambiguous, "{est:?}");
}

#[test]
fn tracker_tracks_and_reinitializes_after_a_gap() {
    let array = SensorArray::default_hall_8x8();
    let setup = MagneticSetup::bare(array.clone());
    let mut tracker = Tracker::new(localizer(None));
    let mut methods = Vec::new();
    for step in 0..30 {
        let t = step as f64 * 0.05;
        let truth = pose(0.03 * t.cos(), 0.03 * t.sin(), 0.05 + 0.01 * t);
        let readings = if step == 15 { vec![0.0; 64] } else { magnet_channel_field(&array, &truth) };
        let est = tracker.update(&setup, &Sample::new(&readings)).unwrap();
        if step == 15 {
            assert_eq!(est.status, FitStatus::NoSignal);
            assert!(tracker.last().is_none());
        } else {
            assert_eq!(est.status, FitStatus::Ok);
            assert!((est.position() - truth.position).norm() < 1e-7);
        }
        methods.push(est.method);
    }
    assert!(matches!(methods[0], FitMethod::Global { .. }));
    assert!(matches!(methods[16], FitMethod::Global { .. }));
    assert_eq!(methods.iter().filter(|m| **m == FitMethod::Tracking).count(), 28 - 1);
}

mod never_panics {
    use super::*;
    use proptest::prelude::*;

    fn any_reading() -> impl Strategy<Value = f64> {
        prop_oneof![
            4 => -1e-3f64..1e-3,
            1 => Just(0.0),
            1 => Just(f64::NAN),
            1 => Just(f64::INFINITY),
            1 => proptest::num::f64::ANY,
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        #[test]
        fn arbitrary_samples_on_the_default_grid(readings in proptest::collection::vec(any_reading(), 60..68)) {
            let setup = MagneticSetup::bare(SensorArray::default_hall_8x8());
            for residual in [
                capsule_magnetics::ResidualModel::Raw,
                capsule_magnetics::ResidualModel::WhitenedSecondDerivative(capsule_magnetics::EdgeHandling::Shifted),
            ] {
                let config = LocalizerConfig::new(Workspace::default_above_grid(), MomentModel::Free).with_residual(residual);
                let loc = Localizer::new(config).unwrap();
                let sample = Sample::new(&readings);
                if let Ok(est) = loc.locate(&setup, &sample) {
                    prop_assert!(est.pose.position.iter().all(|v| v.is_finite()) || est.status != FitStatus::Ok);
                }
                let _ = loc.track(&setup, &sample, &pose(0.0, 0.0, 0.05));
            }
        }

        #[test]
        fn arbitrary_layouts_and_magnets(
            positions in proptest::collection::vec((-0.05f64..0.05, -0.05f64..0.05, -0.01f64..0.01), 1..12),
            coincident in proptest::bool::ANY,
            magnet in (-0.05f64..0.05, -0.05f64..0.05, 0.0f64..0.1),
        ) {
            let sensors: Vec<Sensor> = positions
                .iter()
                .map(|&(x, y, z)| {
                    let p = if coincident { Vector3::zeros() } else { Vector3::new(x, y, z) };
                    Sensor::triaxial(p, UnitQuaternion::from_euler_angles(x * 10.0, y * 10.0, z))
                })
                .collect();
            let array = SensorArray::new(sensors).unwrap();
            let setup = MagneticSetup::bare(array.clone());
            // The magnet may sit on a sensor (the model's singularity).
            let truth = pose(magnet.0, magnet.1, magnet.2);
            let readings = capsule_magnetics::sim::magnet_channel_field(&array, &truth);
            let loc = localizer(None);
            match loc.locate(&setup, &Sample::new(&readings)) {
                Ok(est) => {
                    if est.status == FitStatus::Ok {
                        prop_assert!(est.pose.position.iter().all(|v| v.is_finite()));
                        prop_assert!(est.covariance.iter().all(|v| v.is_finite()));
                    }
                }
                Err(e) => {
                    let expected = matches!(e, Error::TooFewResiduals { .. } | Error::NonFiniteReading { .. });
                    prop_assert!(expected, "unexpected error {:?}", e);
                }
            }
        }
    }
}
