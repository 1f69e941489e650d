//! Cheaper keyframe decisions against the served one: the same frames through pipelines whose
//! decision flow differs (fewer Farneback iterations or pyramid levels, optionally started from
//! the previous frame's flow to the same reference keyframe), compared on the keyframes they
//! select, over simulated sessions of every stomach, camera and trajectory level.
//!
//! `cargo run --release -p capsule-preprocess-service --example decision_agreement -- [SECONDS]`
//!
//! For each variant: the decision's mean time a frame, the keyframes selected, how many of
//! them are the reference's (same frame), and the mean and largest shift of the others.

use std::time::Duration;

use anyhow::Context as _;
use capsule_preprocess_service::config::PipelineDefaults;
use capsule_preprocess_service::convert::pipeline_config;
use capsule_proto::v1;
use capsule_vision::{FarnebackParams, FrameBytes, FrameOutcome, Pipeline, PipelineConfig};

struct Variant {
    name: &'static str,
    /// Farneback levels and iterations of the decision; `None`: the served configuration's.
    decision: Option<(usize, usize)>,
    warm: bool,
}

/// The first is the served decision, the reference of the others.
const VARIANTS: [Variant; 7] = [
    Variant { name: "served (levels 5, 10 iterations, from zero)", decision: None, warm: false },
    Variant { name: "levels 5, 3 iterations, from zero", decision: Some((5, 3)), warm: false },
    Variant { name: "levels 5, 3 iterations, warm", decision: Some((5, 3)), warm: true },
    Variant { name: "levels 5, 2 iterations, warm", decision: Some((5, 2)), warm: true },
    Variant { name: "one level, 3 iterations, warm", decision: Some((0, 3)), warm: true },
    Variant { name: "one level, 2 iterations, warm", decision: Some((0, 2)), warm: true },
    Variant { name: "one level, 1 iteration, warm", decision: Some((0, 1)), warm: true },
];

fn keyframes(frames: &[Vec<u8>], config: &PipelineConfig, v: &Variant) -> anyhow::Result<(Vec<usize>, Duration)> {
    let mut config = config.clone();
    if let Some((levels, iterations)) = v.decision {
        config.decision_flow = FarnebackParams { levels, iterations, ..config.decision_flow };
    }
    let mut p = Pipeline::new(config)?;
    p.set_warm_decision(v.warm);
    let mut out = Vec::new();
    let mut decide = Duration::ZERO;
    for (i, f) in frames.iter().enumerate() {
        let r = p.process(FrameBytes::Encoded(f))?;
        decide += r.timings.decide;
        if matches!(r.outcome, FrameOutcome::Keyframe { .. }) {
            out.push(i);
        }
    }
    Ok((out, decide / frames.len().max(1) as u32))
}

fn main() -> anyhow::Result<()> {
    let seconds: f64 = std::env::args().nth(1).map_or(Ok(8.0), |a| a.parse()).context("SECONDS is a number")?;
    let defaults = PipelineDefaults::default();
    let wire = v1::PreprocessConfig { keyframe_threshold_px: Some(8.0), ..Default::default() };
    let config = pipeline_config(&defaults, Some(&wire)).map_err(anyhow::Error::msg)?;
    // Every stomach and camera once, trajectory levels 1-6 spread over them.
    let sessions: Vec<(u32, u32, u32)> =
        (0..5).flat_map(|s| (0..4).map(move |c| (s, c, 1 + (s * 4 + c) % 6))).collect();
    let n = VARIANTS.len();
    let (mut total, mut same, mut shift_sum, mut shift_max, mut shifted) =
        (vec![0; n], vec![0; n], vec![0; n], vec![0; n], vec![0; n]);
    // Keyframes of a variant in a session where the served decision selected none.
    let mut unmatched = vec![0; n];
    let mut time = vec![Duration::ZERO; n];
    for &(stomach, camera, trajectory) in &sessions {
        let spec = capsule_sim::SessionSpec {
            stomach,
            camera,
            trajectory,
            seed: 11,
            seconds,
            frame_rate_hz: None,
            hall_rate_hz: 100.0,
        };
        let session = capsule_sim::Session::new(spec)?;
        let frames: Vec<Vec<u8>> =
            (0..session.frame_count()).map(|k| session.frame(k).map(|f| f.jpeg)).collect::<Result<_, _>>()?;
        let (reference, t0) = keyframes(&frames, &config, &VARIANTS[0])?;
        print!("s{stomach} c{camera} t{trajectory}: {} keyframes", reference.len());
        time[0] += t0;
        total[0] += reference.len();
        same[0] += reference.len();
        for (i, v) in VARIANTS.iter().enumerate().skip(1) {
            let (k, t) = keyframes(&frames, &config, v)?;
            time[i] += t;
            total[i] += k.len();
            let mut same_here = 0;
            for &f in &k {
                match reference.iter().map(|&r| f.abs_diff(r)).min() {
                    None => unmatched[i] += 1,
                    Some(0) => same_here += 1,
                    Some(shift) => {
                        shifted[i] += 1;
                        shift_sum[i] += shift;
                        shift_max[i] = shift_max[i].max(shift);
                    }
                }
            }
            same[i] += same_here;
            print!(" | {i}: {} ({same_here} same)", k.len());
        }
        println!();
    }
    println!("\n{} sessions of {seconds} s, keyframe threshold 8 px, decision on frames reduced 4x:", sessions.len());
    println!(
        "| variant | decision ms a frame | keyframes | same frame as served | others: mean / largest shift (frames) |"
    );
    println!("| --- | --- | --- | --- | --- |");
    for (i, v) in VARIANTS.iter().enumerate() {
        let mean_shift = if shifted[i] > 0 { shift_sum[i] as f64 / shifted[i] as f64 } else { 0.0 };
        println!(
            "| {} | {:.2} | {} | {} ({:.1} %) | {:.2} / {} |",
            v.name,
            time[i].as_secs_f64() * 1e3 / sessions.len() as f64,
            total[i],
            same[i],
            100.0 * same[i] as f64 / total[i].max(1) as f64,
            mean_shift,
            shift_max[i]
        );
    }
    if unmatched.iter().any(|&u| u > 0) {
        println!("keyframes in sessions where the served decision selected none, per variant: {unmatched:?}");
    }
    Ok(())
}
