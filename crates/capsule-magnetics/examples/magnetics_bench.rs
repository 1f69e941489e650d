//! Timing of tracking fits and global initializations on the default 64-sensor array, one core.
//!
//! `cargo run --release -p capsule-magnetics --example magnetics_bench`
//!
//! Uses the realistic simulated scenario of `tests/common/scenario.rs` (noise, background drift,
//! actuator coils on); the magnet follows a smooth path through the workspace at 200 Hz.
#![allow(clippy::unwrap_used)]

#[path = "../tests/common/scenario.rs"]
mod scenario;

use std::time::Instant;

use capsule_magnetics::{
    EdgeHandling, Localizer, LocalizerConfig, MagnetPose, MomentModel, ResidualModel, Sample, SelfCalConfig, Tracker,
};
use nalgebra::{Unit, Vector3};
use scenario::{Disturbances, MAGNET_STRENGTH, NOISE_SIGMA, Scenario};

fn path(step: usize) -> MagnetPose {
    let t = step as f64 / 200.0;
    MagnetPose {
        position: Vector3::new(0.035 * (0.5 * t).cos(), 0.035 * (0.7 * t).sin(), 0.06 + 0.02 * (0.3 * t).sin()),
        axis: Unit::new_normalize(Vector3::new((0.4 * t).cos(), (0.4 * t).sin(), 0.5)),
        strength: MAGNET_STRENGTH,
    }
}

fn main() {
    let samples = 4000;
    let mut scenario = Scenario::new(11, Disturbances::realistic());
    let data: Vec<_> = (0..samples)
        .map(|i| {
            let p = path(i);
            (p, scenario.sample(&p))
        })
        .collect();
    println!("capsule-magnetics bench: default 8x8 Hall array (64 channels), 4 coils, {samples} samples, one thread");
    for residual in [
        ResidualModel::Raw,
        ResidualModel::SecondDerivative(EdgeHandling::Shifted),
        ResidualModel::WhitenedSecondDerivative(EdgeHandling::Shifted),
    ] {
        let config = LocalizerConfig::new(Scenario::workspace(), MomentModel::Known(MAGNET_STRENGTH))
            .with_residual(residual)
            .with_noise_sigma(NOISE_SIGMA);
        let localizer = Localizer::new(config).unwrap();

        // Tracking: each fit starts from the previous estimate.
        let mut tracker = Tracker::new(localizer.clone());
        let first = &data[0].1;
        tracker.update(&scenario.setup, &Sample::with_currents(&first.readings, &first.currents)).unwrap();
        let (mut iterations, mut ok, mut se) = (0usize, 0usize, 0.0);
        let start = Instant::now();
        for (truth, s) in &data {
            let est = tracker.update(&scenario.setup, &Sample::with_currents(&s.readings, &s.currents)).unwrap();
            iterations += est.iterations;
            ok += usize::from(est.is_ok());
            se += (est.position() - truth.position).norm_squared();
        }
        let elapsed = start.elapsed().as_secs_f64();
        println!(
            "{residual:?}: tracking {:.0} fits/s ({:.1} us/fit, {:.1} LM iterations/fit, {ok}/{samples} Ok, position RMSE {:.2} mm)",
            samples as f64 / elapsed,
            elapsed / samples as f64 * 1e6,
            iterations as f64 / samples as f64,
            (se / samples as f64).sqrt() * 1e3
        );

        // The same with the online self-calibration (the magloc service's default).
        let mut tracker =
            Tracker::with_self_calibration(localizer.clone(), SelfCalConfig::default(), &scenario.setup).unwrap();
        tracker.update(&scenario.setup, &Sample::with_currents(&first.readings, &first.currents)).unwrap();
        let (mut ok, mut se) = (0usize, 0.0);
        let start = Instant::now();
        for (truth, s) in &data {
            let est = tracker.update(&scenario.setup, &Sample::with_currents(&s.readings, &s.currents)).unwrap();
            ok += usize::from(est.is_ok());
            se += (est.position() - truth.position).norm_squared();
        }
        let elapsed = start.elapsed().as_secs_f64();
        println!(
            "{residual:?}: tracking + self-calibration {:.0} fits/s ({:.1} us/fit, {ok}/{samples} Ok, position RMSE {:.2} mm)",
            samples as f64 / elapsed,
            elapsed / samples as f64 * 1e6,
            (se / samples as f64).sqrt() * 1e3
        );

        // Global initialization: no prior.
        let n_global = 400;
        let mut times: Vec<f64> = Vec::with_capacity(n_global);
        for (_, s) in data.iter().step_by(samples / n_global).take(n_global) {
            let t0 = Instant::now();
            let est = localizer.locate(&scenario.setup, &Sample::with_currents(&s.readings, &s.currents)).unwrap();
            times.push(t0.elapsed().as_secs_f64() * 1e3);
            std::hint::black_box(est);
        }
        times.sort_by(|a, b| a.total_cmp(b));
        let mean = times.iter().sum::<f64>() / times.len() as f64;
        println!(
            "{residual:?}: global initialization mean {mean:.2} ms, median {:.2} ms, p99 {:.2} ms, max {:.2} ms ({} grid nodes, {} starts)",
            times[times.len() / 2],
            times[times.len() * 99 / 100],
            times[times.len() - 1],
            localizer.config().init_grid.iter().product::<usize>(),
            localizer.config().init_starts
        );
    }
}
