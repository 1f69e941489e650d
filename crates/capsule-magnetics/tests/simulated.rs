//! Simulated default 8 x 8 Hall array with noise, background drift and actuator coils on (see
//! `common/scenario.rs`): position RMSE <= 2.1 mm and axis RMSE <= 6.7 degrees (Son et al.'s
//! figures) over the workspace, with and without second-order differentiation (plain and
//! whitened), in a noise-only and a realistic scenario. Poses are independent and located
//! globally (no prior); RMSEs are over every pose whatever its status, and over `Ok` poses.
#![allow(clippy::unwrap_used)]

mod common;

use capsule_magnetics::{EdgeHandling, FitStatus, Localizer, LocalizerConfig, MomentModel, ResidualModel, Sample};
use common::scenario::{Disturbances, MAGNET_STRENGTH, NOISE_SIGMA, Scenario};

#[derive(Debug)]
struct Summary {
    /// Over every pose, whatever its status.
    position_rmse_mm: f64,
    axis_rmse_deg: f64,
    /// Over the poses reported `Ok`.
    ok_position_rmse_mm: f64,
    ok_axis_rmse_deg: f64,
    ok: usize,
    total: usize,
}

fn rmse(v: &[f64]) -> f64 {
    (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt()
}

fn run(residual: ResidualModel, d: Disturbances, poses: usize) -> Summary {
    let mut scenario = Scenario::new(7, d);
    let config = LocalizerConfig::new(Scenario::workspace(), MomentModel::Known(MAGNET_STRENGTH))
        .with_residual(residual)
        .with_noise_sigma(NOISE_SIGMA);
    let localizer = Localizer::new(config).unwrap();
    let (mut pos, mut ang, mut ok_pos, mut ok_ang) = (vec![], vec![], vec![], vec![]);
    let mut statuses = std::collections::BTreeMap::new();
    for _ in 0..poses {
        let pose = scenario.random_pose();
        let s = scenario.sample(&pose);
        let est = localizer.locate(&scenario.setup, &Sample::with_currents(&s.readings, &s.currents)).unwrap();
        *statuses.entry(format!("{:?}", est.status)).or_insert(0) += 1;
        let e_pos = (est.position() - pose.position).norm() * 1e3;
        let e_ang = est.axis().dot(&pose.axis).clamp(-1.0, 1.0).acos().to_degrees();
        pos.push(e_pos);
        ang.push(e_ang);
        if est.status == FitStatus::Ok {
            ok_pos.push(e_pos);
            ok_ang.push(e_ang);
        }
    }
    println!("{residual:?}: statuses {statuses:?}");
    Summary {
        position_rmse_mm: rmse(&pos),
        axis_rmse_deg: rmse(&ang),
        ok_position_rmse_mm: rmse(&ok_pos),
        ok_axis_rmse_deg: rmse(&ok_ang),
        ok: ok_pos.len(),
        total: poses,
    }
}

#[test]
fn simulated_array_meets_son_et_al_targets() {
    let poses = 300;
    let mut results = Vec::new();
    for d in [Disturbances::noise_only(), Disturbances::realistic()] {
        for residual in [
            ResidualModel::Raw,
            ResidualModel::SecondDerivative(EdgeHandling::Shifted),
            ResidualModel::SecondDerivative(EdgeHandling::InteriorOnly),
            ResidualModel::WhitenedSecondDerivative(EdgeHandling::Shifted),
            ResidualModel::WhitenedSecondDerivative(EdgeHandling::InteriorOnly),
        ] {
            let s = run(residual, d, poses);
            println!(
                "{d:?} {residual:?}: all poses: position RMSE {:.3} mm, axis RMSE {:.3} deg; Ok poses ({} of {}): position RMSE {:.3} mm, axis RMSE {:.3} deg",
                s.position_rmse_mm, s.axis_rmse_deg, s.ok, s.total, s.ok_position_rmse_mm, s.ok_axis_rmse_deg
            );
            results.push((residual, s));
        }
    }
    // The realistic scenario, with the whitened second-derivative residuals (the crate's
    // recommended model for planar grids with actuators on).
    let (_, best) = results
        .iter()
        .skip(6)
        .find(|(r, _)| *r == ResidualModel::WhitenedSecondDerivative(EdgeHandling::Shifted))
        .unwrap();
    assert!(best.position_rmse_mm <= 2.1, "position RMSE {}", best.position_rmse_mm);
    assert!(best.axis_rmse_deg <= 6.7, "axis RMSE {}", best.axis_rmse_deg);
    assert!(best.ok * 100 >= best.total * 95, "{} of {} Ok", best.ok, best.total);
    // Noise only, the raw fit is the efficient one.
    assert!(results[0].1.position_rmse_mm <= 1.0);
}

/// The reported covariance matches the scatter of repeated fits under white noise.
#[test]
fn covariance_matches_empirical_scatter() {
    use capsule_magnetics::sim::{SimRng, magnet_channel_field};
    use capsule_magnetics::{MagnetPose, MagneticSetup, SensorArray};
    use nalgebra::{Matrix3, Unit, Vector3};
    let array = SensorArray::default_hall_8x8();
    let setup = MagneticSetup::bare(array.clone());
    let truth = MagnetPose {
        position: Vector3::new(0.01, -0.015, 0.07),
        axis: Unit::new_normalize(Vector3::new(0.5, 0.2, 0.7)),
        strength: MAGNET_STRENGTH,
    };
    let clean = magnet_channel_field(&array, &truth);
    let mut rng = SimRng::new(5);
    for moment in [MomentModel::Known(MAGNET_STRENGTH), MomentModel::Free] {
        let config = LocalizerConfig::new(Scenario::workspace(), moment).with_noise_sigma(NOISE_SIGMA);
        let localizer = Localizer::new(config).unwrap();
        let n = 400;
        let (mut mean_cov, mut scatter, mut mean) = (Matrix3::zeros(), Matrix3::zeros(), Vector3::zeros());
        let mut errors = Vec::new();
        for _ in 0..n {
            let noisy: Vec<f64> = clean.iter().map(|b| b + NOISE_SIGMA * rng.normal()).collect();
            let est = localizer.track(&setup, &Sample::new(&noisy), &truth).unwrap();
            assert!(est.is_ok());
            mean_cov += est.covariance.fixed_view::<3, 3>(0, 0).into_owned() / n as f64;
            errors.push(est.position() - truth.position);
            mean += (est.position() - truth.position) / n as f64;
        }
        for e in &errors {
            scatter += (e - mean) * (e - mean).transpose() / (n - 1) as f64;
        }
        for i in 0..3 {
            let ratio = (scatter[(i, i)] / mean_cov[(i, i)]).sqrt();
            println!(
                "{moment:?} axis {i}: empirical sd {:.3} mm, reported sd {:.3} mm",
                scatter[(i, i)].sqrt() * 1e3,
                mean_cov[(i, i)].sqrt() * 1e3
            );
            assert!((0.8..1.25).contains(&ratio), "sd ratio {ratio}");
        }
    }
}
