//! Tests across modules: burn against the reference forward, training lowers the loss, the
//! export check passes and catches a corrupted weight.
#![allow(clippy::unwrap_used)]

use std::sync::atomic::AtomicBool;

use burn::module::Module;
use burn::tensor::{Device, Tensor};
use capsule_model::reference::{ReferenceState, core_step, magnetic_step};
use capsule_model::weights::{MAGNETIC_LEN, POSE_LEN};
use capsule_model::{NetConfig, Normalization, Variant, Weights};

use crate::TrainError;
use crate::export::{EXPORT_TOLERANCE, check_export, verify_export};
use crate::net::{FusionNet, NetState, matrix, read};
use crate::rng::Rng;
use crate::synthetic;
use crate::train::{
    InitialPose, Prepared, TrainConfig, estimate_beta, estimate_normalization, fit_features, predict_sessions, score,
};

const W: usize = 16;
const H: usize = 12;

fn tiny(variant: Variant) -> NetConfig {
    NetConfig {
        variant,
        flow_width: W,
        flow_height: H,
        bins: 1024,
        range_px: 800.0,
        conv_channels: vec![4, 6],
        feature: 12,
        magnetic_hidden: 5,
        core_hidden: 9,
    }
}

fn normalization() -> Normalization {
    Normalization { t_scale_m: 0.004, r_scale_rad: 0.03, ..Normalization::default() }
}

#[test]
fn burn_forward_equals_the_reference_forward() {
    for variant in [Variant::Fusion, Variant::Dvo] {
        let weights = Weights::random(tiny(variant), normalization(), 11).unwrap();
        let device = Device::flex();
        let net = FusionNet::from_weights(&weights, &device).unwrap();
        assert_eq!(net.to_weights().unwrap(), weights, "round trip through burn's layout");
        let mut rng = Rng::new(5);
        let pose0 = [0.01, -0.02, 0.08, 0.9f64, 0.1, -0.3, 0.2];
        let qn = pose0[3..].iter().map(|v| v * v).sum::<f64>().sqrt();
        let pose0: Vec<f64> = pose0.iter().enumerate().map(|(i, v)| if i >= 3 { v / qn } else { *v }).collect();
        let mut reference = ReferenceState::new(&weights, pose0.clone().try_into().unwrap());
        let pose_t = matrix(pose0.iter().map(|&v| v as f32).collect(), 1, POSE_LEN, &device);
        let mut state = NetState::zeros(&net, pose_t);
        let mut max: f64 = 0.0;
        for step in 0..5 {
            if variant == Variant::Fusion {
                for _ in 0..3 {
                    let mut raw = [0f32; MAGNETIC_LEN];
                    let p = read(state.pose.clone()).unwrap();
                    for i in 0..3 {
                        raw[i] = p[i] + rng.symmetric(0.01);
                    }
                    let a = [rng.symmetric(1.0), rng.symmetric(1.0), 1.0f32];
                    let an = a.iter().map(|v| v * v).sum::<f32>().sqrt();
                    for i in 0..3 {
                        raw[3 + i] = a[i] / an;
                    }
                    raw[6] = 1.0;
                    raw[7] = 0.01;
                    let (h, c) = net.magnetic_step(
                        matrix(raw.to_vec(), 1, MAGNETIC_LEN, &device),
                        &state.pose,
                        state.mag_h.take().unwrap(),
                        state.mag_c.take().unwrap(),
                    );
                    state.mag_h = Some(h);
                    state.mag_c = Some(c);
                    magnetic_step(&weights, &raw.map(f64::from), &mut reference).unwrap();
                }
                for (b, r) in read(state.mag_h.clone().unwrap()).unwrap().iter().zip(&reference.mag_h) {
                    max = max.max((f64::from(*b) - r).abs());
                }
            }
            let flow: Vec<f32> =
                (0..2 * W * H).map(|_| (512.0 + rng.symmetric(40.0).round()).clamp(0.0, 1023.0)).collect();
            let t = Tensor::<4>::from_data(burn::tensor::TensorData::new(flow.clone(), vec![1, 2, H, W]), &device);
            // A fresh anchor on odd steps, a stale one on even steps.
            let p = read(state.pose.clone()).unwrap();
            let fresh = if step % 2 == 1 { 1.0 } else { 0.0 };
            let a = [p[0] + rng.symmetric(0.004), p[1] + rng.symmetric(0.004), p[2] + rng.symmetric(0.004), fresh];
            reference.anchor = a.map(f64::from);
            let anchor = matrix(a.to_vec(), 1, 4, &device);
            let (pose, h, c) =
                net.core_step(t, &state.pose, state.mag_h.as_ref(), Some(&anchor), state.core_h, state.core_c, None);
            core_step(&weights, &flow.iter().map(|&v| f64::from(v)).collect::<Vec<_>>(), &mut reference).unwrap();
            for (b, r) in read(pose.clone()).unwrap().iter().zip(&reference.pose) {
                max = max.max((f64::from(*b) - r).abs());
            }
            for (b, r) in read(h.clone()).unwrap().iter().zip(&reference.core_h) {
                max = max.max((f64::from(*b) - r).abs());
            }
            state = NetState { pose, mag_h: state.mag_h, mag_c: state.mag_c, core_h: h, core_c: c };
        }
        assert!(max < 1e-5, "{variant}: burn and the reference differ by {max}");
        // The pose moved: the comparison is not of two constants.
        let moved = (reference.pose[0] - pose0[0]).abs() + (reference.pose[3] - pose0[3]).abs();
        assert!(moved > 1e-6, "{moved}");
    }
}

fn sessions(n: usize, keyframes: usize, seed: u64) -> Vec<crate::SessionFeatures> {
    (0..n).map(|i| synthetic::session(&format!("s{i}"), keyframes, W, H, seed + i as u64)).collect()
}

/// Training lowers the validation loss. The DVO network starts far off and must gain 10 %; the
/// fusion network starts near the magnetic fits (its anchor gain starts at about 0.5) and must
/// still gain 5 %.
#[test]
fn a_few_epochs_lower_the_loss() {
    for (variant, factor) in [(Variant::Dvo, 0.9), (Variant::Fusion, 0.95)] {
        a_few_epochs_lower_the_loss_of(variant, factor);
    }
}

fn a_few_epochs_lower_the_loss_of(variant: Variant, factor: f64) {
    let train = sessions(2, 24, 1);
    let mut config = TrainConfig::new(variant);
    config.net = Some(tiny(variant));
    config.core_hidden = 9;
    config.batch_size = 8;
    config.window = 4;
    config.lane_windows = 2;
    config.dropout = 0.0;
    config.max_epochs = 6;
    config.patience = 6;
    config.learning_rate = 3e-3;
    config.lr_decay = 1.0;
    config.seed = 4;
    // Before: the initial network on the same sessions (normalisation and beta as training
    // estimates them; the training set doubles as the validation set here).
    let mut net_config = config.net_config();
    net_config.bins = 1024;
    net_config.range_px = 800.0;
    let normalization = estimate_normalization(&train);
    let beta = estimate_beta(&train);
    let device = Device::flex();
    let initial =
        FusionNet::init(&net_config, &normalization, config.seed, &device.clone().autodiff()).unwrap().valid();
    let prepared: Vec<Prepared> = train.iter().cloned().map(Prepared::new).collect();
    let policy = InitialPose::default_for(variant);
    let before = score(&prepared, &predict_sessions(&initial, &prepared, policy, &device).unwrap(), beta).unwrap();
    let mut steps = 0;
    let model = fit_features(
        &config,
        train.clone(),
        train.clone(),
        &mut |p| {
            if let crate::Progress::Step { .. } = p {
                steps += 1
            }
        },
        &AtomicBool::new(false),
    )
    .unwrap();
    assert!(steps >= 6, "{steps} steps");
    assert!(
        model.metrics.validation_loss < factor * before.validation_loss,
        "{variant}: loss {} -> {}",
        before.validation_loss,
        model.metrics.validation_loss
    );
    // Same seed, same result.
    let again = fit_features(&config, train.clone(), train, &mut |_| {}, &AtomicBool::new(false)).unwrap();
    assert_eq!(again.weights, model.weights);
    // Cancelling stops.
    let e = fit_features(&config, sessions(1, 10, 9), sessions(1, 10, 9), &mut |_| {}, &AtomicBool::new(true));
    assert!(matches!(e, Err(TrainError::Cancelled)), "{e:?}");
}

#[test]
fn export_check_passes_and_catches_a_corrupted_weight() {
    for variant in [Variant::Fusion, Variant::Dvo] {
        let weights = Weights::random(tiny(variant), normalization(), 3).unwrap();
        let net = FusionNet::from_weights(&weights, &Device::flex()).unwrap();
        let real: Vec<Prepared> = sessions(1, 12, 5).into_iter().map(Prepared::new).collect();
        let report = verify_export(&net, &weights, &real, InitialPose::Magnetic, 1).unwrap();
        assert!(report.max_abs_diff <= EXPORT_TOLERANCE && report.inputs > 20, "{report:?}");
        let mut bad = weights.clone();
        bad.core.w_hh.data[3] += 0.5;
        let e = verify_export(&net, &bad, &real, InitialPose::Magnetic, 1).unwrap_err();
        assert!(matches!(e, TrainError::ExportMismatch { .. }), "{e}");
        let report = check_export(&net, &bad, &real, InitialPose::Magnetic, 1).unwrap();
        assert!(report.max_abs_diff > 1e-3, "{report:?}");
    }
}
