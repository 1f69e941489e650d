//! tract (the ONNX graphs) against the f64 reference forward, over chained steps.
#![allow(clippy::unwrap_used, clippy::needless_range_loop)]

use capsule_model::reference::{self, ReferenceState};
use capsule_model::{
    Flow, MagneticInput, Model, NetConfig, Normalization, RuntimeOptions, SplitMix64, State, Tensor, Variant, Weights,
};

/// Tolerance of tract (f32) against the reference (f64): absolute on poses and hidden states,
/// relative above 1 on cell states (see `state_diff`).
const TOLERANCE: f64 = 1e-5;

fn small_config(variant: Variant) -> NetConfig {
    NetConfig {
        flow_width: 20,
        flow_height: 15,
        conv_channels: vec![8, 8],
        feature: 32,
        magnetic_hidden: 12,
        core_hidden: 24,
        ..NetConfig::default_for(variant)
    }
}

fn initial_pose(rng: &mut SplitMix64) -> [f32; 7] {
    let mut q = [1.0, 0.0, 0.0, 0.0].map(|v: f64| v + (rng.next_f64() - 0.5) * 0.6);
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    for v in &mut q {
        *v /= n;
    }
    let p = [(rng.next_f64() - 0.5) * 0.05, (rng.next_f64() - 0.5) * 0.05, 0.08 + (rng.next_f64() - 0.5) * 0.05];
    [p[0], p[1], p[2], q[0], q[1], q[2], q[3]].map(|v| v as f32)
}

/// Flow bins around the centre (|flow| up to about 80 px at the default range), as the
/// preprocessing produces between keyframes, with a few far bins.
fn random_flow(rng: &mut SplitMix64, config: &NetConfig) -> Vec<u16> {
    let centre = (config.bins / 2) as f64;
    (0..config.flow_len())
        .map(|_| {
            let spread = if rng.next_f64() < 0.01 { config.bins as f64 * 0.49 } else { 50.0 };
            (centre + (rng.next_f64() - 0.5) * 2.0 * spread).floor() as u16
        })
        .collect()
}

fn random_magnetic(rng: &mut SplitMix64, pose: &[f32; 7]) -> MagneticInput {
    if rng.next_f64() < 0.15 {
        return MagneticInput::invalid((rng.next_f64() * 0.02) as f32);
    }
    let a = [rng.next_f64() - 0.5, rng.next_f64() - 0.5, rng.next_f64() - 0.5];
    let n = a.iter().map(|v| v * v).sum::<f64>().sqrt();
    MagneticInput {
        position_m: [0, 1, 2].map(|i| pose[i] + ((rng.next_f64() - 0.5) * 0.01) as f32),
        axis: a.map(|v| (v / n) as f32),
        valid: true,
        dt_s: (0.005 + rng.next_f64() * 0.01) as f32,
        camera_position_m: Some([0, 1, 2].map(|i| pose[i] + ((rng.next_f64() - 0.5) * 0.006) as f32)),
    }
}

fn magnetic_values(m: &MagneticInput) -> [f64; 8] {
    m.to_values().map(f64::from)
}

fn max_diff(a: &[f32], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(&x, &y)| (f64::from(x) - y).abs()).fold(0.0, f64::max)
}

/// Largest of `|a - b| / max(1, |b|)`: the LSTM cell state is unbounded (it reached |c| = 20
/// with random weights), so it is compared relative to its magnitude above 1.
fn max_scaled_diff(a: &[f32], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(&x, &y)| (f64::from(x) - y).abs() / y.abs().max(1.0)).fold(0.0, f64::max)
}

/// Pose and hidden states (bounded by tanh) absolutely, cell states relative above 1.
fn state_diff(s: &State, r: &ReferenceState) -> f64 {
    [
        max_diff(&s.pose, &r.pose),
        max_diff(&s.mag_h, &r.mag_h),
        max_scaled_diff(&s.mag_c, &r.mag_c),
        max_diff(&s.core_h, &r.core_h),
        max_scaled_diff(&s.core_c, &r.core_c),
        max_diff(&s.anchor, &r.anchor),
    ]
    .into_iter()
    .fold(0.0, f64::max)
}

/// Runs `steps` keyframes of `sessions` sessions (two or three magnetic samples before each)
/// through tract in one batch and through the reference one by one; returns the largest
/// difference seen after any step.
fn chained(weights: &Weights, sessions: usize, steps: usize, seed: u64) -> f64 {
    let model = Model::from_weights(weights, &RuntimeOptions::default()).unwrap();
    let config = weights.config.clone();
    let mut rng = SplitMix64(seed);
    let mut states: Vec<State> = Vec::new();
    let mut refs: Vec<ReferenceState> = Vec::new();
    for _ in 0..sessions {
        let pose = initial_pose(&mut rng);
        let s = model.new_state(pose).unwrap();
        refs.push(ReferenceState::new(weights, s.pose.map(f64::from)));
        states.push(s);
    }
    let initial: Vec<[f32; 7]> = states.iter().map(|s| s.pose).collect();
    let mut worst: f64 = 0.0;
    for step in 0..steps {
        if config.variant == Variant::Fusion {
            for _ in 0..2 + step % 2 {
                let inputs: Vec<MagneticInput> = states.iter().map(|s| random_magnetic(&mut rng, &s.pose)).collect();
                let mut batch: Vec<(&mut State, MagneticInput)> =
                    states.iter_mut().zip(inputs.iter().copied()).collect();
                model.step_magnetic(&mut batch).unwrap();
                for (r, m) in refs.iter_mut().zip(&inputs) {
                    reference::magnetic_step(weights, &magnetic_values(m), r).unwrap();
                    if let (true, Some(p)) = (m.valid, m.camera_position_m) {
                        r.anchor = [f64::from(p[0]), f64::from(p[1]), f64::from(p[2]), 1.0];
                    }
                }
                for (s, r) in states.iter().zip(&refs) {
                    worst = worst.max(state_diff(s, r));
                }
            }
        }
        let flows: Vec<Vec<u16>> = states.iter().map(|_| random_flow(&mut rng, &config)).collect();
        let mut batch: Vec<(&mut State, Flow<'_>)> =
            states.iter_mut().zip(&flows).map(|(s, f)| (s, Flow::PlanarU16(f))).collect();
        model.step_core(&mut batch).unwrap();
        for (r, f) in refs.iter_mut().zip(&flows) {
            let bins: Vec<f64> = f.iter().map(|&b| f64::from(b)).collect();
            reference::core_step(weights, &bins, r).unwrap();
            r.anchor[3] = 0.0;
        }
        for (s, r) in states.iter().zip(&refs) {
            worst = worst.max(state_diff(s, r));
        }
    }
    // The poses did move: the comparison is not between two constants.
    for (s, p0) in states.iter().zip(&initial) {
        let moved = s.pose.iter().zip(p0).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
        assert!(moved > 1e-5, "pose did not move: {:?}", s.pose);
    }
    worst
}

#[test]
fn fusion_default_sizes_matches_reference_over_24_steps() {
    let w = Weights::random(NetConfig::default_for(Variant::Fusion), Normalization::default(), 11).unwrap();
    let worst = chained(&w, 3, 24, 1);
    assert!(worst < TOLERANCE, "largest difference {worst:e}");
}

#[test]
fn dvo_default_sizes_matches_reference_over_24_steps() {
    let w = Weights::random(NetConfig::default_for(Variant::Dvo), Normalization::default(), 12).unwrap();
    let worst = chained(&w, 2, 24, 2);
    assert!(worst < TOLERANCE, "largest difference {worst:e}");
}

#[test]
fn small_networks_match_reference_for_several_seeds() {
    for seed in 0..4 {
        for variant in [Variant::Fusion, Variant::Dvo] {
            let w = Weights::random(small_config(variant), Normalization::default(), seed).unwrap();
            let worst = chained(&w, 5, 20, 100 + seed);
            assert!(worst < TOLERANCE, "{variant} seed {seed}: largest difference {worst:e}");
        }
    }
}

#[test]
fn pose_and_state_actually_change_with_the_inputs() {
    // Guards the equivalence tests against a degenerate network whose outputs ignore inputs.
    let w = Weights::random(small_config(Variant::Fusion), Normalization::default(), 5).unwrap();
    let model = Model::from_weights(&w, &RuntimeOptions::default()).unwrap();
    let c = &w.config;
    let mut a = model.new_state([0.0, 0.0, 0.08, 1.0, 0.0, 0.0, 0.0]).unwrap();
    let mut b = a.clone();
    let fa = vec![(c.bins / 2) as u16; c.flow_len()];
    let fb = vec![(c.bins / 2 + 40) as u16; c.flow_len()];
    model.step_core(&mut [(&mut a, Flow::PlanarU16(&fa)), (&mut b, Flow::PlanarU16(&fb))]).unwrap();
    assert!(max_diff(&a.pose, &b.pose.map(f64::from)) > 1e-6);
    assert!(max_diff(&a.core_h, &b.core_h.iter().map(|&v| f64::from(v)).collect::<Vec<_>>()) > 1e-4);
}

/// Closed-form SE(3) exponential in f64 (exact coefficients; Taylor series below 1e-4 rad).
fn closed_form_exp(rho: [f64; 3], omega: [f64; 3]) -> ([f64; 3], [f64; 4]) {
    let theta = (omega[0] * omega[0] + omega[1] * omega[1] + omega[2] * omega[2]).sqrt();
    let (a, b, k) = if theta < 1e-4 {
        (0.5 - theta * theta / 24.0, 1.0 / 6.0 - theta * theta / 120.0, 0.5 - theta * theta / 48.0)
    } else {
        (
            (1.0 - theta.cos()) / (theta * theta),
            (theta - theta.sin()) / (theta * theta * theta),
            (theta / 2.0).sin() / theta,
        )
    };
    let cross =
        |a: [f64; 3], b: [f64; 3]| [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
    let wr = cross(omega, rho);
    let wwr = cross(omega, wr);
    let t = [0, 1, 2].map(|i| rho[i] + a * wr[i] + b * wwr[i]);
    let q = [(theta / 2.0).cos(), k * omega[0], k * omega[1], k * omega[2]];
    (t, q)
}

/// A network whose head outputs exactly `u` (zero head weights, bias `u`), with unit output
/// scales, so one core step from the identity pose yields `exp(u)`.
fn exp_network(u: [f64; 6]) -> Weights {
    let norm = Normalization { t_scale_m: 1.0, r_scale_rad: 1.0, ..Normalization::default() };
    let mut w = Weights::random(small_config(Variant::Dvo), norm, 9).unwrap();
    w.head.weight = Tensor::zeros(&[6, w.config.core_hidden]);
    w.head.bias = Tensor { shape: vec![6], data: u.map(|v| v as f32).to_vec() };
    w
}

#[test]
fn exp_map_matches_closed_form_from_zero_to_large_rotations() {
    let axis = [0.48, -0.6, 0.64]; // unit
    let rho_dir = [0.3, 0.8, -0.52];
    let thetas = [0.0, 1e-9, 1e-6, 1e-4, 1e-3, 0.01, 0.0499, 0.0501, 0.1, 0.5, 1.0, 2.0, 3.0, 3.1];
    for &theta in &thetas {
        for rho_len in [0.0, 0.003, 0.05] {
            let omega = axis.map(|v| v * theta);
            let rho = rho_dir.map(|v| v * rho_len);
            // The head's bias is f32: compare against the exponential of the f32-rounded values.
            let omega32 = omega.map(|v| v as f32 as f64);
            let rho32 = rho.map(|v| v as f32 as f64);
            let w = exp_network([rho[0], rho[1], rho[2], omega[0], omega[1], omega[2]]);
            let model = Model::from_weights(&w, &RuntimeOptions { batch_sizes: vec![1] }).unwrap();
            let mut s = model.new_state([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]).unwrap();
            let flow = vec![0u16; w.config.flow_len()];
            model.step_core(&mut [(&mut s, Flow::PlanarU16(&flow))]).unwrap();
            let (t, q) = closed_form_exp(rho32, omega32);
            for i in 0..3 {
                let d = (f64::from(s.pose[i]) - t[i]).abs();
                assert!(d <= 1e-7 * (1.0 + rho_len / 0.01), "theta {theta}, |rho| {rho_len}: t[{i}] off by {d:e}");
            }
            for i in 0..4 {
                let d = (f64::from(s.pose[3 + i]) - q[i]).abs();
                assert!(d <= 3e-7, "theta {theta}, |rho| {rho_len}: q[{i}] off by {d:e}");
            }
            // The reference's formula agrees with the closed form in f64 far more tightly.
            let (rt, rq) = reference::exp_se3(&rho32, &omega32);
            for i in 0..3 {
                assert!((rt[i] - t[i]).abs() <= 1e-12 + 1e-9 * rho_len, "reference t at theta {theta}");
            }
            for i in 0..4 {
                assert!((rq[i] - q[i]).abs() <= 1e-12, "reference q at theta {theta}");
            }
        }
    }
}

#[test]
fn composition_applies_the_increment_in_the_camera_frame() {
    // A pure translation along the camera's x axis moves the position along R(q) x.
    let w = exp_network([0.01, 0.0, 0.0, 0.0, 0.0, 0.0]);
    let model = Model::from_weights(&w, &RuntimeOptions { batch_sizes: vec![1] }).unwrap();
    let h = std::f32::consts::FRAC_1_SQRT_2;
    // 90 degrees about z: camera x is world y.
    let mut s = model.new_state([0.1, 0.2, 0.3, h, 0.0, 0.0, h]).unwrap();
    let flow = vec![0u16; w.config.flow_len()];
    model.step_core(&mut [(&mut s, Flow::PlanarU16(&flow))]).unwrap();
    let expected = [0.1, 0.21, 0.3, h, 0.0, 0.0, h];
    for i in 0..7 {
        assert!((s.pose[i] - expected[i]).abs() < 1e-6, "pose {:?}", s.pose);
    }
}

#[test]
fn batched_steps_equal_single_steps() {
    for variant in [Variant::Fusion, Variant::Dvo] {
        let w = Weights::random(small_config(variant), Normalization::default(), 21).unwrap();
        let model = Model::from_weights(&w, &RuntimeOptions::default()).unwrap();
        let single = Model::from_weights(&w, &RuntimeOptions { batch_sizes: vec![1] }).unwrap();
        assert_eq!(model.batch_sizes(), vec![8, 4, 2, 1]);
        let mut rng = SplitMix64(4);
        // 11 sessions: runs of 8, 2 and 1.
        let mut batched: Vec<State> = (0..11).map(|_| model.new_state(initial_pose(&mut rng)).unwrap()).collect();
        let mut alone = batched.clone();
        for _ in 0..5 {
            if variant == Variant::Fusion {
                let inputs: Vec<MagneticInput> = batched.iter().map(|s| random_magnetic(&mut rng, &s.pose)).collect();
                let mut batch: Vec<_> = batched.iter_mut().zip(inputs.iter().copied()).collect();
                model.step_magnetic(&mut batch).unwrap();
                for (s, m) in alone.iter_mut().zip(&inputs) {
                    single.step_magnetic(&mut [(s, *m)]).unwrap();
                }
            }
            let flows: Vec<Vec<u16>> = batched.iter().map(|_| random_flow(&mut rng, &w.config)).collect();
            let mut batch: Vec<_> = batched.iter_mut().zip(&flows).map(|(s, f)| (s, Flow::PlanarU16(f))).collect();
            model.step_core(&mut batch).unwrap();
            for (s, f) in alone.iter_mut().zip(&flows) {
                single.step_core(&mut [(s, Flow::PlanarU16(f))]).unwrap();
            }
        }
        for (a, b) in batched.iter().zip(&alone) {
            let bd: Vec<f64> = b.pose.iter().map(|&v| f64::from(v)).collect();
            assert!(max_diff(&a.pose, &bd) < 1e-6, "{variant}: {:?} vs {:?}", a.pose, b.pose);
            let bh: Vec<f64> = b.core_h.iter().map(|&v| f64::from(v)).collect();
            assert!(max_diff(&a.core_h, &bh) < 1e-6);
            let bm: Vec<f64> = b.mag_h.iter().map(|&v| f64::from(v)).collect();
            assert!(max_diff(&a.mag_h, &bm) < 1e-6);
        }
    }
}

#[test]
fn flow_encodings_give_the_same_step() {
    let w = Weights::random(small_config(Variant::Dvo), Normalization::default(), 3).unwrap();
    let model = Model::from_weights(&w, &RuntimeOptions::default()).unwrap();
    let mut rng = SplitMix64(8);
    let planar = random_flow(&mut rng, &w.config);
    let plane = planar.len() / 2;
    let interleaved: Vec<u32> = (0..plane).flat_map(|i| [u32::from(planar[i]), u32::from(planar[plane + i])]).collect();
    let as_u32: Vec<u32> = planar.iter().map(|&b| u32::from(b)).collect();
    let as_f32: Vec<f32> = planar.iter().map(|&b| f32::from(b)).collect();
    let start = model.new_state([0.0, 0.0, 0.08, 1.0, 0.0, 0.0, 0.0]).unwrap();
    let mut states = [start.clone(), start.clone(), start.clone(), start];
    let [a, b, c, d] = &mut states;
    model
        .step_core(&mut [
            (a, Flow::PlanarU16(&planar)),
            (b, Flow::PlanarU32(&as_u32)),
            (c, Flow::PlanarF32(&as_f32)),
            (d, Flow::InterleavedU32(&interleaved)),
        ])
        .unwrap();
    for s in &states[1..] {
        assert_eq!(s, &states[0]);
    }
}

#[test]
fn reference_refuses_mismatched_inputs() {
    let w = Weights::random(small_config(Variant::Fusion), Normalization::default(), 1).unwrap();
    let mut s = ReferenceState::new(&w, [0.0, 0.0, 0.08, 1.0, 0.0, 0.0, 0.0]);
    let flow = vec![512.0; w.config.flow_len()];
    reference::core_step(&w, &flow, &mut s).unwrap();
    assert!(reference::core_step(&w, &flow[1..], &mut s).is_err());
    s.core_c.pop();
    assert!(reference::core_step(&w, &flow, &mut s).is_err());
    assert!(reference::magnetic_step(&w, &[0.0; 8], &mut s).is_err());
    let dvo = Weights::random(small_config(Variant::Dvo), Normalization::default(), 1).unwrap();
    let mut d = ReferenceState::new(&dvo, [0.0, 0.0, 0.08, 1.0, 0.0, 0.0, 0.0]);
    assert!(reference::magnetic_step(&dvo, &[0.0; 8], &mut d).is_err());
}

/// The magnetic anchor: with the gain saturated open the core step lands on the fresh anchor's
/// position, saturated shut (or with no fresh anchor) it ignores it; in between it moves the
/// pose part of the way, as the reference does.
#[test]
fn the_anchor_gain_blends_the_pose_toward_the_fresh_magnetic_position() {
    let base = Weights::random(small_config(Variant::Fusion), Normalization::default(), 5).unwrap();
    let with_gain = |bias: f32| {
        let mut w = base.clone();
        let g = w.gain.as_mut().unwrap();
        g.bias.data[0] = bias;
        g.weight.data.iter_mut().for_each(|v| *v = 0.0);
        Model::from_weights(&w, &RuntimeOptions::default()).unwrap()
    };
    let mut rng = SplitMix64(3);
    let flow = random_flow(&mut rng, &base.config);
    let pose = [0.01, -0.02, 0.09, 1.0, 0.0, 0.0, 0.0];
    let target = [0.03f32, 0.01, 0.07];
    let fit = MagneticInput {
        position_m: [0.03, 0.01, 0.06],
        axis: [0.0, 0.0, 1.0],
        valid: true,
        dt_s: 0.01,
        camera_position_m: Some(target),
    };
    let run = |model: &Model, input: MagneticInput| {
        let mut s = model.new_state(pose).unwrap();
        model.step_magnetic(&mut [(&mut s, input)]).unwrap();
        model.step_core(&mut [(&mut s, Flow::PlanarU16(&flow))]).unwrap();
        assert_eq!(s.anchor[3], 0.0, "the core step consumes the fresh anchor");
        s.pose
    };
    let open = run(&with_gain(30.0), fit);
    for i in 0..3 {
        assert!((open[i] - target[i]).abs() < 1e-6, "open gain: {open:?} vs {target:?}");
    }
    let shut = run(&with_gain(-30.0), fit);
    let stale = run(&with_gain(30.0), MagneticInput { valid: false, ..fit });
    let dist = |p: &[f32; 7]| (0..3).map(|i| (p[i] - target[i]).powi(2)).sum::<f32>().sqrt();
    assert!(dist(&shut) > 0.01 && dist(&stale) > 0.01, "shut {shut:?}, stale {stale:?}");
    let half = run(&with_gain(0.0), fit);
    for i in 0..3 {
        let mid = 0.5 * (shut[i] + target[i]);
        assert!((half[i] - mid).abs() < 1e-5, "half gain: {} vs {mid}", half[i]);
    }
}
