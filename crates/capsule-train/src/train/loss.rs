//! The loss (`docs/model.md`), the validation figures it is reported with, and the
//! normalisation constants and beta estimated from the training split.

use burn::tensor::Tensor;
use capsule_geometry::log_se3;
use capsule_model::Normalization;
use serde::Serialize;

use crate::features::{SessionFeatures, pose_to_array};

/// Inside the square roots of the loss, so its gradient is finite at zero error.
const LOSS_EPS: f32 = 1e-12;

/// Validation figures of the kept model.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct Metrics {
    pub validation_loss: f64,
    pub validation_ate_m: f64,
    pub validation_rotation_rmse_deg: f64,
}

/// Per-row loss `[N, 1]` of predicted against true poses.
pub(crate) fn pose_loss(pred: &Tensor<2>, truth: &Tensor<2>, beta: f32) -> Tensor<2> {
    let dx = pred.clone().narrow(1, 0, 3) - truth.clone().narrow(1, 0, 3);
    let lx = (dx.powi_scalar(2).sum_dim(1) + LOSS_EPS).sqrt();
    let qp = pred.clone().narrow(1, 3, 4);
    let qt = truth.clone().narrow(1, 3, 4);
    let d1 = ((qp.clone() - qt.clone()).powi_scalar(2).sum_dim(1) + LOSS_EPS).sqrt();
    let d2 = ((qp + qt).powi_scalar(2).sum_dim(1) + LOSS_EPS).sqrt();
    lx + d1.min_pair(d2) * beta
}

/// The loss of one pose pair, in f64 (validation).
pub(crate) fn pose_loss_f64(pred: &[f64; 7], truth: &[f64; 7], beta: f64) -> f64 {
    let lx = (0..3).map(|i| (pred[i] - truth[i]).powi(2)).sum::<f64>().sqrt();
    let d1 = (3..7).map(|i| (pred[i] - truth[i]).powi(2)).sum::<f64>().sqrt();
    let d2 = (3..7).map(|i| (pred[i] + truth[i]).powi(2)).sum::<f64>().sqrt();
    lx + beta * d1.min(d2)
}

/// How the normalisation constants and beta were estimated, for the manifest.
pub const NORMALIZATION_METHOD: &str = "pos_center_m: mean of the training keyframes' positions; pos_scale_m: \
     their RMS deviation per axis; t_scale_m, r_scale_rad: RMS per component of the translation and rotation parts \
     of log(T_{k-1}^-1 T_k) over consecutive training keyframes; flow_scale_px, mag_pos_scale_m, dt_scale_s: \
     the defaults of docs/model.md";
pub const BETA_METHOD: &str = "mean ||x_k - x_{k-1}|| / mean min(||q_k - q_{k-1}||, ||q_k + q_{k-1}||) over \
     consecutive keyframes of the training split (the ratio of expected position to orientation change)";

/// Normalisation constants from the training sessions (see [`NORMALIZATION_METHOD`]).
pub fn estimate_normalization(sessions: &[SessionFeatures]) -> Normalization {
    let mut n = Normalization::default();
    let positions: Vec<[f64; 3]> =
        sessions.iter().flat_map(|s| s.keyframes.iter().map(|k| k.truth.translation.vector.into())).collect();
    if positions.is_empty() {
        return n;
    }
    let count = positions.len() as f64;
    let mut c = [0.0; 3];
    for p in &positions {
        for i in 0..3 {
            c[i] += p[i] / count;
        }
    }
    let var = positions.iter().map(|p| (0..3).map(|i| (p[i] - c[i]).powi(2)).sum::<f64>()).sum::<f64>() / (3.0 * count);
    n.pos_center_m = c;
    n.pos_scale_m = var.sqrt().max(1e-3);
    let (mut t2, mut r2, mut m) = (0.0, 0.0, 0.0);
    for s in sessions {
        for w in s.keyframes.windows(2) {
            let xi = log_se3(&(w[0].truth.inverse() * w[1].truth));
            t2 += (0..3).map(|i| xi[i] * xi[i]).sum::<f64>();
            r2 += (3..6).map(|i| xi[i] * xi[i]).sum::<f64>();
            m += 3.0;
        }
    }
    if m > 0.0 {
        n.t_scale_m = (t2 / m).sqrt().max(1e-5);
        n.r_scale_rad = (r2 / m).sqrt().max(1e-5);
    }
    n
}

/// Beta from the training sessions (see [`BETA_METHOD`]); 1 if they do not move.
pub fn estimate_beta(sessions: &[SessionFeatures]) -> f64 {
    let (mut dx, mut dq, mut m) = (0.0, 0.0, 0.0);
    for s in sessions {
        for w in s.keyframes.windows(2) {
            let (a, b) = (pose_to_array(&w[0].truth), pose_to_array(&w[1].truth));
            dx += (0..3).map(|i| (b[i] - a[i]).powi(2)).sum::<f64>().sqrt();
            let d1 = (3..7).map(|i| (b[i] - a[i]).powi(2)).sum::<f64>().sqrt();
            let d2 = (3..7).map(|i| (b[i] + a[i]).powi(2)).sum::<f64>().sqrt();
            dq += d1.min(d2);
            m += 1.0;
        }
    }
    if m == 0.0 || dq <= 1e-12 || dx <= 0.0 { 1.0 } else { dx / dq }
}
