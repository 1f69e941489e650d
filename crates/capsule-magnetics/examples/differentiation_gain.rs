//! What second-order differentiation gains against fitting raw readings, as the disturbances
//! that it rejects grow: every non-noise disturbance of the realistic scenario
//! (`tests/common/scenario.rs`) is scaled by a factor, white noise stays at 2 uT.
//!
//! `cargo run --release -p capsule-magnetics --example differentiation_gain`
#![allow(clippy::unwrap_used)]

#[path = "../tests/common/scenario.rs"]
mod scenario;

use capsule_magnetics::{EdgeHandling, Localizer, LocalizerConfig, MomentModel, ResidualModel, Sample};
use scenario::{Disturbances, MAGNET_STRENGTH, NOISE_SIGMA, Scenario};

fn main() {
    let models = [
        ResidualModel::Raw,
        ResidualModel::SecondDerivative(EdgeHandling::Shifted),
        ResidualModel::SecondDerivative(EdgeHandling::InteriorOnly),
        ResidualModel::WhitenedSecondDerivative(EdgeHandling::Shifted),
    ];
    println!("position RMSE (mm) / axis RMSE (deg) over 300 independent poses, global initialization");
    println!("| disturbance scale | {} |", models.map(|m| format!("{m:?}")).join(" | "));
    println!("|---|{}", "---|".repeat(models.len()));
    let r = Disturbances::realistic();
    for scale in [0.0, 0.5, 1.0, 2.0, 4.0] {
        let d = Disturbances {
            noise: r.noise,
            gain: r.gain * scale,
            offset: r.offset * scale,
            drift: r.drift * scale,
            gradient: r.gradient * scale,
            coil_gain: r.coil_gain * scale,
        };
        let mut cells = Vec::new();
        for residual in models {
            let mut scenario = Scenario::new(7, d);
            let config = LocalizerConfig::new(Scenario::workspace(), MomentModel::Known(MAGNET_STRENGTH))
                .with_residual(residual)
                .with_noise_sigma(NOISE_SIGMA);
            let localizer = Localizer::new(config).unwrap();
            let (mut sp, mut sa, n) = (0.0, 0.0, 300);
            for _ in 0..n {
                let pose = scenario.random_pose();
                let s = scenario.sample(&pose);
                let est = localizer.locate(&scenario.setup, &Sample::with_currents(&s.readings, &s.currents)).unwrap();
                sp += (est.position() - pose.position).norm_squared();
                sa += est.axis().dot(&pose.axis).clamp(-1.0, 1.0).acos().powi(2);
            }
            cells.push(format!("{:.2} / {:.2}", (sp / n as f64).sqrt() * 1e3, (sa / n as f64).sqrt().to_degrees()));
        }
        println!("| {scale} | {} |", cells.join(" | "));
    }
}
