//! Latency of one core step and one magnetic step at the default sizes (tract, one thread),
//! and the per-session cost of batched steps.
//!
//! ```sh
//! cargo run --release -p capsule-model --example step_bench [-- --iterations 2000]
//! ```

use std::time::{Duration, Instant};

use capsule_model::{
    Flow, MagneticInput, Model, NetConfig, Normalization, RuntimeOptions, SplitMix64, State, Variant, Weights,
};

fn percentile(sorted: &[Duration], p: f64) -> Duration {
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i]
}

fn us(d: Duration) -> f64 {
    d.as_secs_f64() * 1e6
}

fn report(label: &str, mut samples: Vec<Duration>, sessions: usize) {
    samples.sort();
    let mean = samples.iter().sum::<Duration>() / samples.len() as u32;
    println!(
        "{label:<34} p50 {:>8.1} us  p99 {:>8.1} us  mean {:>8.1} us  per session p50 {:>8.1} us  ({} runs)",
        us(percentile(&samples, 0.5)),
        us(percentile(&samples, 0.99)),
        us(mean),
        us(percentile(&samples, 0.5)) / sessions as f64,
        samples.len()
    );
}

fn flow(rng: &mut SplitMix64, c: &NetConfig) -> Vec<u16> {
    (0..c.flow_len()).map(|_| (512.0 + (rng.next_f64() - 0.5) * 100.0) as u16).collect()
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let iterations: usize = args
        .iter()
        .position(|a| a == "--iterations")
        .and_then(|i| args.get(i + 1))
        .map(|v| v.parse())
        .transpose()?
        .unwrap_or(2000);
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!("load average at start: {}", load.split_whitespace().take(3).collect::<Vec<_>>().join(" "));

    for variant in [Variant::Fusion, Variant::Dvo] {
        let weights = Weights::random(NetConfig::default_for(variant), Normalization::default(), 1)?;
        let t0 = Instant::now();
        let model = Model::from_weights(&weights, &RuntimeOptions::default())?;
        println!(
            "\n{variant}: graphs written and plans for batch {:?} built in {:.2} s",
            model.batch_sizes(),
            t0.elapsed().as_secs_f64()
        );
        let c = model.config().clone();
        let mut rng = SplitMix64(7);
        let flows: Vec<Vec<u16>> = (0..16).map(|_| flow(&mut rng, &c)).collect();
        let pose = [0.0, 0.0, 0.08, 1.0, 0.0, 0.0, 0.0];

        for n in [1usize, 2, 4, 8] {
            let mut states: Vec<State> = (0..n).map(|_| model.new_state(pose)).collect::<Result<_, _>>()?;
            let runs = (iterations / n).max(50);
            let warmup = (runs / 10).max(5);
            let mut core = Vec::with_capacity(runs);
            for i in 0..runs + warmup {
                let mut batch: Vec<(&mut State, Flow<'_>)> = states
                    .iter_mut()
                    .enumerate()
                    .map(|(k, s)| (s, Flow::PlanarU16(&flows[(i + k) % flows.len()])))
                    .collect();
                let t = Instant::now();
                model.step_core(&mut batch)?;
                if i >= warmup {
                    core.push(t.elapsed());
                }
            }
            report(&format!("{variant} core step, N = {n}"), core, n);
            if variant == Variant::Fusion {
                let mut magnetic = Vec::with_capacity(runs);
                for i in 0..runs + warmup {
                    let mut batch: Vec<(&mut State, MagneticInput)> = states
                        .iter_mut()
                        .map(|s| {
                            let m = MagneticInput {
                                position_m: [0.001, -0.002, 0.081],
                                axis: [0.0, 0.6, 0.8],
                                valid: i % 7 != 0,
                                dt_s: 0.01,
                                camera_position_m: Some([0.001, -0.0092, 0.0714]),
                            };
                            (s, m)
                        })
                        .collect();
                    let t = Instant::now();
                    model.step_magnetic(&mut batch)?;
                    if i >= warmup {
                        magnetic.push(t.elapsed());
                    }
                }
                report(&format!("{variant} magnetic step, N = {n}"), magnetic, n);
            }
        }
    }
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!("\nload average at end: {}", load.split_whitespace().take(3).collect::<Vec<_>>().join(" "));
    Ok(())
}
