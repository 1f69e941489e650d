//! Training: configuration, normalisation and beta from the training split, truncated
//! back-propagation over lanes of keyframes, Adam, validation and early stopping.
//!
//! **Lanes.** Each epoch cuts every training session into lanes of `window * lane_windows`
//! core steps, starting at a random offset (so lane boundaries move from epoch to epoch), and
//! shuffles them into batches of `batch_size` lanes. A lane starts at its first keyframe with
//! zero recurrent state and the initial pose the service would use ([`InitialPose`]), and runs
//! window by window: after each window of `window` keyframes the loss is back-propagated, Adam
//! steps, and the state and pose are carried on, detached, to the lane's next window.
//!
//! **Magnetic steps.** Before the core step of keyframe `k`, every magnetic pose with a
//! timestamp in `(t_{k-1}, t_k]` (for the session's first core step: every one at or before
//! `t_1`) steps the magnetic LSTM at the current pose, as the service orders them. The
//! variable number of samples per interval is padded across the batch with a mask.
//!
//! **Loss** (`docs/model.md`): `||x_hat - x|| + beta * min(||q_hat - q||, ||q_hat + q||)` per
//! keyframe, averaged over the window's keyframes.
//!
//! **Validation** runs every validation session statefully from its start, as the service
//! would, after every epoch: mean loss per keyframe, translation ATE (RMSE, metres, no
//! alignment: the poses are absolute) and rotation RMSE (degrees). The epoch with the lowest
//! validation loss is kept; training stops after `patience` epochs without improvement.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Tensor};
use capsule_geometry::{Alignment, ErrorStats, Pose, PoseRelation, absolute_errors, log_se3};
use capsule_model::weights::{ANCHOR_LEN, MAGNETIC_LEN, POSE_LEN};
use capsule_model::{NetConfig, Normalization, Variant, Weights};
use capsule_proto::v1;
use serde::Serialize;

use crate::TrainError;
use crate::dataset::{Dataset, Split};
use crate::features::{FeatureConfig, SessionFeatures, load_sessions, pose_from_array, pose_to_array};
use crate::net::{FusionNet, NetState, matrix, read};
use crate::rng::Rng;

pub const DEFAULT_MAX_EPOCHS: u32 = 100;
pub const DEFAULT_BATCH_SIZE: u32 = 64;
pub const DEFAULT_LEARNING_RATE: f64 = 1e-3;
/// Multiplicative learning-rate decay per epoch.
pub const DEFAULT_LR_DECAY: f64 = 0.97;
/// Truncated back-propagation window, keyframes.
pub const DEFAULT_WINDOW: u32 = 8;
pub const DEFAULT_DROPOUT: f64 = 0.2;
pub const DEFAULT_PATIENCE: u32 = 10;
pub const DEFAULT_SEED: u64 = 0;
/// The paper's core LSTM size.
pub const DEFAULT_CORE_HIDDEN: u32 = 200;
/// Windows per lane.
pub const DEFAULT_LANE_WINDOWS: u32 = 4;
/// Adam's moments and epsilon (the paper's; burn's default epsilon is 1e-5).
pub const ADAM_BETA1: f32 = 0.9;
pub const ADAM_BETA2: f32 = 0.999;
pub const ADAM_EPSILON: f32 = 1e-8;
/// Inside the square roots of the loss, so its gradient is finite at zero error.
const LOSS_EPS: f32 = 1e-12;

/// Where a lane (and a served session) starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum InitialPose {
    /// The latest valid magnetic fit at the lane's first keyframe (a session's first valid fit
    /// at its start) through the hand-eye calibration, roll as the localizer reports it: what
    /// the fusion service does when the client gives no initial pose (`docs/model.md`).
    /// Ground truth when the session has no valid fit.
    Magnetic,
    /// The ground-truth pose at the lane's first keyframe (what the demo gives DVO).
    Truth,
}

impl InitialPose {
    /// The pose each variant starts from by default: fusion from the magnetic fit, DVO from
    /// the ground truth.
    pub fn default_for(variant: Variant) -> Self {
        match variant {
            Variant::Fusion => InitialPose::Magnetic,
            Variant::Dvo => InitialPose::Truth,
        }
    }

    /// The initial pose at keyframe `k` of `s`.
    pub fn pose(self, s: &SessionFeatures, k: usize) -> Pose {
        let truth = s.keyframes[k].truth;
        match self {
            InitialPose::Truth => truth,
            InitialPose::Magnetic if k == 0 => s.first_magnetic_pose().unwrap_or(truth),
            InitialPose::Magnetic => {
                s.magnetic_pose_at(s.keyframes[k].timestamp_ns).or_else(|| s.first_magnetic_pose()).unwrap_or(truth)
            }
        }
    }
}

/// Which validation figure picks the epoch whose weights are kept (and drives early stopping).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize, Default, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Selection {
    /// The validation loss: translation error plus beta times the orientation error.
    #[default]
    Loss,
    /// The validation ATE in translation (the paper's figure of merit).
    Translation,
}

impl Selection {
    /// The figure to minimise.
    pub fn figure(self, m: &Metrics) -> f64 {
        match self {
            Selection::Loss => m.validation_loss,
            Selection::Translation => m.validation_ate_m,
        }
    }
}

/// Hyperparameters: the fields of `TrainRequest` (`proto/capsule/v1/trainer.proto`) and a few
/// more; `TrainConfig::new` gives the documented defaults.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrainConfig {
    pub variant: Variant,
    /// Upper bound on epochs (early stopping usually ends sooner).
    pub max_epochs: u32,
    /// Lanes per batch.
    pub batch_size: u32,
    pub learning_rate: f64,
    /// Multiplicative learning-rate decay per epoch.
    pub lr_decay: f64,
    /// Truncated back-propagation window, keyframes.
    pub window: u32,
    /// Dropout probability on the feature layer.
    pub dropout: f64,
    /// Epochs without validation improvement before stopping.
    pub patience: u32,
    /// What "improvement" is measured on.
    pub select_on: Selection,
    pub seed: u64,
    /// Weight of the orientation term; `None`: estimated from the training split.
    pub beta: Option<f64>,
    /// Hidden units of the core LSTM.
    pub core_hidden: u32,
    /// Windows per lane (a lane is `window * lane_windows` keyframes).
    pub lane_windows: u32,
    /// Where lanes start; `None`: [`InitialPose::default_for`] the variant.
    pub initial_pose: Option<InitialPose>,
    /// Network sizes other than the defaults (`core_hidden` above still applies).
    pub net: Option<NetConfig>,
    /// Wall-time budget of the epochs, seconds: no epoch starts after it (`None`: no limit).
    pub max_seconds: Option<f64>,
    /// Keyframe threshold of the preprocessing, pixels (the service's default 20); the fusion
    /// service must preprocess with the same value.
    pub keyframe_threshold_px: f64,
    /// Only the first this many seconds of each session (`None`: all).
    pub session_seconds: Option<f64>,
    /// Sessions whose features are computed at once.
    pub feature_threads: usize,
    /// Feature cache directory (default `<dataset>/.feature-cache`).
    pub cache_dir: Option<PathBuf>,
    pub use_cache: bool,
    /// The command that started the run, recorded in the manifest.
    pub command_line: String,
}

impl TrainConfig {
    /// The documented defaults for `variant`.
    pub fn new(variant: Variant) -> Self {
        Self {
            variant,
            max_epochs: DEFAULT_MAX_EPOCHS,
            batch_size: DEFAULT_BATCH_SIZE,
            learning_rate: DEFAULT_LEARNING_RATE,
            lr_decay: DEFAULT_LR_DECAY,
            window: DEFAULT_WINDOW,
            dropout: DEFAULT_DROPOUT,
            patience: DEFAULT_PATIENCE,
            select_on: Selection::default(),
            seed: DEFAULT_SEED,
            beta: None,
            core_hidden: DEFAULT_CORE_HIDDEN,
            lane_windows: DEFAULT_LANE_WINDOWS,
            initial_pose: None,
            net: None,
            max_seconds: None,
            keyframe_threshold_px: capsule_vision::DEFAULT_KEYFRAME_THRESHOLD_PX,
            session_seconds: None,
            feature_threads: 2,
            cache_dir: None,
            use_cache: true,
            command_line: String::new(),
        }
    }

    /// A request's dataset directory and configuration (absent fields: the defaults; an
    /// unspecified variant: fusion). Invalid values are refused naming the field.
    pub fn from_request(req: &v1::TrainRequest) -> Result<(PathBuf, Self), TrainError> {
        if req.dataset_dir.trim().is_empty() {
            return Err(TrainError::Config { field: "dataset_dir".into(), reason: "is empty".into() });
        }
        let variant = match v1::ModelVariant::try_from(req.variant) {
            Ok(v1::ModelVariant::Dvo) => Variant::Dvo,
            Ok(v1::ModelVariant::Fusion | v1::ModelVariant::Unspecified) => Variant::Fusion,
            Err(_) => {
                return Err(TrainError::Config {
                    field: "variant".into(),
                    reason: format!("{} is not a ModelVariant (1 fusion, 2 dvo)", req.variant),
                });
            }
        };
        let mut c = Self::new(variant);
        if let Some(v) = req.max_epochs {
            c.max_epochs = v;
        }
        if let Some(v) = req.batch_size {
            c.batch_size = v;
        }
        if let Some(v) = req.learning_rate {
            c.learning_rate = v;
        }
        if let Some(v) = req.lr_decay {
            c.lr_decay = v;
        }
        if let Some(v) = req.window {
            c.window = v;
        }
        if let Some(v) = req.dropout {
            c.dropout = v;
        }
        if let Some(v) = req.patience {
            c.patience = v;
        }
        if let Some(v) = req.seed {
            c.seed = v;
        }
        c.beta = req.beta;
        if let Some(v) = req.core_hidden {
            c.core_hidden = v;
        }
        c.select_on = match v1::Selection::try_from(req.select_on) {
            Ok(v1::Selection::Unspecified) => Selection::default(),
            Ok(v1::Selection::Loss) => Selection::Loss,
            Ok(v1::Selection::Translation) => Selection::Translation,
            Err(_) => {
                return Err(TrainError::Config {
                    field: "select_on".into(),
                    reason: format!("{} is not a Selection (1 loss, 2 translation)", req.select_on),
                });
            }
        };
        c.command_line = format!("Trainer.Train {req:?}");
        c.validate()?;
        Ok((PathBuf::from(&req.dataset_dir), c))
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), TrainError> {
        let bad = |field: &str, reason: String| Err(TrainError::Config { field: field.into(), reason });
        if !(1..=100_000).contains(&self.max_epochs) {
            return bad("max_epochs", format!("{} is not in 1..=100000", self.max_epochs));
        }
        if !(1..=4096).contains(&self.batch_size) {
            return bad("batch_size", format!("{} is not in 1..=4096", self.batch_size));
        }
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0 && self.learning_rate <= 1.0) {
            return bad("learning_rate", format!("{} is not in (0, 1]", self.learning_rate));
        }
        if !(self.lr_decay.is_finite() && self.lr_decay > 0.0 && self.lr_decay <= 1.0) {
            return bad("lr_decay", format!("{} is not in (0, 1] (a factor per epoch)", self.lr_decay));
        }
        if !(1..=10_000).contains(&self.window) {
            return bad("window", format!("{} keyframes is not in 1..=10000", self.window));
        }
        if !(self.dropout.is_finite() && (0.0..1.0).contains(&self.dropout)) {
            return bad("dropout", format!("{} is not in [0, 1)", self.dropout));
        }
        if !(1..=100_000).contains(&self.patience) {
            return bad("patience", format!("{} is not in 1..=100000", self.patience));
        }
        if let Some(b) = self.beta
            && !(b.is_finite() && b > 0.0)
        {
            return bad("beta", format!("{b} must be positive and finite (leave it out to estimate it)"));
        }
        if !(1..=4096).contains(&self.core_hidden) {
            return bad("core_hidden", format!("{} is not in 1..=4096", self.core_hidden));
        }
        if !(1..=10_000).contains(&self.lane_windows) {
            return bad("lane_windows", format!("{} is not in 1..=10000", self.lane_windows));
        }
        if let Some(s) = self.max_seconds
            && !(s.is_finite() && s > 0.0)
        {
            return bad("max_seconds", format!("{s} must be positive"));
        }
        if !(self.keyframe_threshold_px.is_finite() && self.keyframe_threshold_px >= 0.0) {
            return bad("keyframe_threshold_px", format!("{} must be finite and >= 0", self.keyframe_threshold_px));
        }
        if let Some(s) = self.session_seconds
            && !(s.is_finite() && s > 0.0)
        {
            return bad("session_seconds", format!("{s} must be positive"));
        }
        if !(1..=64).contains(&self.feature_threads) {
            return bad("feature_threads", format!("{} is not in 1..=64", self.feature_threads));
        }
        crate::net::validate_config(&self.net_config())?;
        if let Some(n) = &self.net
            && n.variant != self.variant
        {
            return bad("net", format!("its variant {} differs from the run's {}", n.variant, self.variant));
        }
        Ok(())
    }

    /// The network's sizes.
    pub fn net_config(&self) -> NetConfig {
        let mut c = self.net.clone().unwrap_or_else(|| NetConfig::default_for(self.variant));
        c.core_hidden = self.core_hidden as usize;
        c
    }

    pub fn initial_pose(&self) -> InitialPose {
        self.initial_pose.unwrap_or(InitialPose::default_for(self.variant))
    }

    pub fn feature_config(&self) -> FeatureConfig {
        let net = self.net_config();
        FeatureConfig {
            flow_width: net.flow_width,
            flow_height: net.flow_height,
            cache_dir: self.cache_dir.clone(),
            use_cache: self.use_cache,
            threads: self.feature_threads,
            keyframe_threshold_px: self.keyframe_threshold_px,
            session_seconds: self.session_seconds,
        }
    }
}

/// One epoch's summary.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpochReport {
    pub epoch: u32,
    pub train_loss: f64,
    pub validation_loss: f64,
    /// Translation RMSE over the validation sessions' keyframes, metres.
    pub validation_ate_m: f64,
    pub validation_rotation_rmse_deg: f64,
    pub learning_rate: f64,
    /// Since training started (after the features).
    pub elapsed: Duration,
    /// Whether this epoch is the best so far (its weights are kept).
    pub improved: bool,
}

/// What [`train`] reports while it runs.
#[derive(Debug, Clone, PartialEq)]
pub enum Progress {
    /// A session's features are ready (`cached`: read from the cache).
    Features {
        done: usize,
        total: usize,
        session: String,
        cached: bool,
    },
    /// Normalisation and beta are fixed; training starts.
    Started {
        train_sessions: usize,
        validation_sessions: usize,
        train_keyframes: usize,
        beta: f64,
    },
    /// One optimizer step.
    Step {
        epoch: u32,
        step: u64,
        steps_in_epoch: u64,
        loss: f64,
    },
    Epoch(EpochReport),
    /// A session is left out (fewer than two keyframes: nothing to step).
    Skipped {
        session: String,
        reason: String,
    },
    /// Early stopping or the epoch limit ended training; the export check runs.
    Exporting {
        best_epoch: u32,
    },
}

/// Validation figures of the kept model.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct Metrics {
    pub validation_loss: f64,
    pub validation_ate_m: f64,
    pub validation_rotation_rmse_deg: f64,
}

/// A published bundle.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BundleInfo {
    pub version: String,
    pub variant: Variant,
    pub dir: PathBuf,
    pub created_unix_ns: u64,
    /// Hex SHA-256 of `fusion.onnx`.
    pub onnx_sha256: String,
    pub metrics: Metrics,
    /// The dataset and splits trained on.
    pub trained_on: String,
    /// Bytes of the bundle's files.
    pub size_bytes: u64,
    pub beta: f64,
    /// Largest |tract - burn| of the export check, and over how many compared outputs.
    pub export_max_abs_diff: f64,
    pub export_inputs: usize,
    pub epochs: u32,
    pub best_epoch: u32,
    pub training_seconds: f64,
}

/// A session ready for tensors: its features, truth as f32 arrays, the magnetic inputs and which
/// of them precede each keyframe.
#[derive(Debug)]
pub struct Prepared {
    pub features: SessionFeatures,
    /// Per keyframe, `[x, y, z, w, qx, qy, qz]`.
    pub truth: Vec<[f32; POSE_LEN]>,
    /// Per magnetic pose, the network's raw input (`docs/model.md`).
    pub magnetic: Vec<[f32; MAGNETIC_LEN]>,
    /// Per keyframe `k >= 1`, the magnetic poses applied before its core step.
    pub mag_range: Vec<(usize, usize)>,
    /// Per magnetic pose, the camera position it implies through the hand-eye calibration
    /// (`None` for an invalid fit): what the fusion service puts in `MagneticInput`.
    pub camera: Vec<Option<[f32; 3]>>,
    /// Per keyframe, the core step's magnetic anchor (`docs/model.md` step 9): the camera
    /// position of the latest valid fit among the poses applied before it, fresh flag 1, or
    /// the previous anchor with fresh flag 0 when there is none (as `capsule_model::State`).
    pub anchor: Vec<[f32; ANCHOR_LEN]>,
}

impl Prepared {
    pub fn new(features: SessionFeatures) -> Self {
        let truth = features.keyframes.iter().map(|k| pose_to_array(&k.truth).map(|v| v as f32)).collect();
        let mut magnetic = Vec::with_capacity(features.magnetic.len());
        let mut previous: Option<u64> = None;
        for m in &features.magnetic {
            let dt = previous.map_or(0.0, |p| (m.timestamp_ns.saturating_sub(p) as f64 * 1e-9).clamp(0.0, 1.0));
            previous = Some(m.timestamp_ns);
            let mut raw = [0f32; MAGNETIC_LEN];
            if m.valid {
                for i in 0..3 {
                    raw[i] = m.position[i] as f32;
                    raw[3 + i] = m.axis[i] as f32;
                }
                raw[6] = 1.0;
            }
            raw[7] = dt as f32;
            magnetic.push(raw);
        }
        let times: Vec<u64> = features.magnetic.iter().map(|m| m.timestamp_ns).collect();
        let upto = |t: u64| times.partition_point(|&x| x <= t);
        let mut mag_range = vec![(0, 0)];
        for k in 1..features.keyframes.len() {
            let lo = if k == 1 { 0 } else { upto(features.keyframes[k - 1].timestamp_ns) };
            let hi = upto(features.keyframes[k].timestamp_ns);
            mag_range.push((lo, hi.max(lo)));
        }
        let camera: Vec<Option<[f32; 3]>> = features
            .magnetic
            .iter()
            .map(|m| features.camera_pose_of(m).map(|p| p.translation.vector.map(|v| v as f32).into()))
            .collect();
        let mut anchor = Vec::with_capacity(mag_range.len());
        let mut current = [0f32; ANCHOR_LEN];
        for &(lo, hi) in &mag_range {
            current[3] = 0.0;
            if let Some(p) = camera[lo..hi].iter().rev().find_map(|c| *c) {
                current = [p[0], p[1], p[2], 1.0];
            }
            anchor.push(current);
        }
        Self { features, truth, magnetic, mag_range, camera, anchor }
    }

    pub fn keyframes(&self) -> usize {
        self.truth.len()
    }
}

/// A run of consecutive core steps of one session: it starts at keyframe `start` (initial
/// pose, zero state) and steps keyframes `start + 1 ..= last`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Lane {
    pub session: usize,
    pub start: usize,
    pub last: usize,
}

impl Lane {
    pub fn steps(&self) -> usize {
        self.last - self.start
    }
}

/// Cuts every session into lanes of `len` steps from a random offset.
fn make_lanes(sessions: &[Prepared], len: usize, rng: &mut Rng) -> Vec<Lane> {
    let mut lanes = Vec::new();
    for (i, s) in sessions.iter().enumerate() {
        let last = s.keyframes() - 1;
        let offset = rng.below(len);
        let mut start = 0;
        let mut end = if offset == 0 { len } else { offset };
        while start < last {
            let stop = end.min(last);
            lanes.push(Lane { session: i, start, last: stop });
            start = stop;
            end = start + len;
        }
    }
    lanes
}

/// Inputs of one core step for a batch of lanes.
struct StepBatch {
    flow: Vec<f32>,
    truth: Vec<f32>,
    mask: Vec<f32>,
    magnetic: Vec<f32>,
    mag_mask: Vec<f32>,
    anchor: Vec<f32>,
    samples: usize,
}

/// Step `j` (0-based) of each lane. Lanes past their end get mask 0 and neutral inputs.
fn step_batch(sessions: &[Prepared], lanes: &[Lane], j: usize, flow_len: usize, neutral_bin: f32) -> StepBatch {
    let n = lanes.len();
    let key = |l: &Lane| {
        let k = l.start + 1 + j;
        (k <= l.last).then_some(k)
    };
    let samples = lanes
        .iter()
        .filter_map(|l| key(l).map(|k| sessions[l.session].mag_range[k]))
        .map(|(lo, hi)| hi - lo)
        .max()
        .unwrap_or(0);
    let mut b = StepBatch {
        flow: Vec::with_capacity(n * flow_len),
        truth: Vec::with_capacity(n * POSE_LEN),
        mask: Vec::with_capacity(n),
        magnetic: vec![0.0; n * samples * MAGNETIC_LEN],
        mag_mask: vec![0.0; n * samples],
        anchor: Vec::with_capacity(n * ANCHOR_LEN),
        samples,
    };
    for (row, l) in lanes.iter().enumerate() {
        let s = &sessions[l.session];
        match key(l) {
            Some(k) => {
                b.flow.extend(s.features.keyframes[k].flow.iter().map(|&v| f32::from(v)));
                b.truth.extend_from_slice(&s.truth[k]);
                b.mask.push(1.0);
                b.anchor.extend_from_slice(&s.anchor[k]);
                let (lo, hi) = s.mag_range[k];
                for (i, raw) in s.magnetic[lo..hi].iter().enumerate() {
                    let at = (row * samples + i) * MAGNETIC_LEN;
                    b.magnetic[at..at + MAGNETIC_LEN].copy_from_slice(raw);
                    b.mag_mask[row * samples + i] = 1.0;
                }
            }
            None => {
                b.flow.extend(std::iter::repeat_n(neutral_bin, flow_len));
                b.truth.extend_from_slice(&[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]);
                b.mask.push(0.0);
                b.anchor.extend_from_slice(&[0.0; ANCHOR_LEN]);
            }
        }
    }
    b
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

fn initial_poses(sessions: &[Prepared], lanes: &[Lane], policy: InitialPose, device: &Device) -> Tensor<2> {
    let mut v = Vec::with_capacity(lanes.len() * POSE_LEN);
    for l in lanes {
        let p = policy.pose(&sessions[l.session].features, l.start);
        v.extend(pose_to_array(&p).map(|x| x as f32));
    }
    matrix(v, lanes.len(), POSE_LEN, device)
}

/// Runs steps `from..from + count` of `lanes` from `state`. With `train`, returns the summed
/// masked loss (a graph to back-propagate) and the number of keyframes in it; `poses`
/// receives each step's predicted poses (`[N * 7]`) when given.
#[allow(clippy::too_many_arguments)]
pub(crate) fn run_steps(
    net: &FusionNet,
    sessions: &[Prepared],
    lanes: &[Lane],
    from: usize,
    count: usize,
    mut state: NetState,
    beta: f32,
    dropout: Option<(&mut Rng, f64)>,
    mut poses: Option<&mut Vec<Vec<f32>>>,
) -> Result<(NetState, Option<Tensor<2>>, f64), TrainError> {
    let cfg = &net.config;
    let device = state.pose.device();
    let n = lanes.len();
    let flow_len = 2 * cfg.flow_width * cfg.flow_height;
    let neutral_bin = (cfg.bins / 2) as f32;
    let mut total: Option<Tensor<2>> = None;
    let mut keyframes = 0.0;
    let mut dropout = dropout;
    for j in from..from + count {
        let b = step_batch(sessions, lanes, j, flow_len, neutral_bin);
        let active: f64 = b.mask.iter().map(|&m| f64::from(m)).sum();
        if active == 0.0 {
            break;
        }
        if let (Some(h), Some(c)) = (state.mag_h.take(), state.mag_c.take()) {
            let (h, c) = if b.samples > 0 {
                let raw = Tensor::<3>::from_data(
                    burn::tensor::TensorData::new(b.magnetic, vec![n, b.samples, MAGNETIC_LEN]),
                    &device,
                );
                let mask = matrix(b.mag_mask, n, b.samples, &device);
                net.magnetic_sequence(raw, mask, &state.pose, h, c)
            } else {
                (h, c)
            };
            state.mag_h = Some(h);
            state.mag_c = Some(c);
        }
        let flow = Tensor::<4>::from_data(
            burn::tensor::TensorData::new(b.flow, vec![n, 2, cfg.flow_height, cfg.flow_width]),
            &device,
        );
        let mask_tensor = match dropout.as_mut() {
            Some((rng, p)) if *p > 0.0 => {
                let keep = 1.0 - *p;
                let values =
                    (0..n * cfg.feature).map(|_| if rng.unit() < keep { (1.0 / keep) as f32 } else { 0.0 }).collect();
                Some(matrix(values, n, cfg.feature, &device))
            }
            _ => None,
        };
        let anchor = matrix(b.anchor, n, ANCHOR_LEN, &device);
        let (pose, h, c) = net.core_step(
            flow,
            &state.pose,
            state.mag_h.as_ref(),
            Some(&anchor),
            state.core_h,
            state.core_c,
            mask_tensor,
        );
        if let Some(out) = poses.as_deref_mut() {
            out.push(read(pose.clone())?);
        }
        if dropout.is_some() {
            let truth = matrix(b.truth, n, POSE_LEN, &device);
            let mask = matrix(b.mask, n, 1, &device);
            let l = (pose_loss(&pose, &truth, beta) * mask).sum_dim(0);
            total = Some(match total {
                None => l,
                Some(t) => t + l,
            });
            keyframes += active;
        }
        state = NetState { pose, mag_h: state.mag_h, mag_c: state.mag_c, core_h: h, core_c: c };
    }
    Ok((state, total, keyframes))
}

/// Poses predicted for every keyframe after the first of each session, run from its start as
/// the service would (no dropout). `net` should be on a plain device.
pub(crate) fn predict_sessions(
    net: &FusionNet,
    sessions: &[Prepared],
    policy: InitialPose,
    device: &Device,
) -> Result<Vec<Vec<[f64; 7]>>, TrainError> {
    let lanes: Vec<Lane> =
        sessions.iter().enumerate().map(|(i, s)| Lane { session: i, start: 0, last: s.keyframes() - 1 }).collect();
    let longest = lanes.iter().map(Lane::steps).max().unwrap_or(0);
    let state = NetState::zeros(net, initial_poses(sessions, &lanes, policy, device));
    let mut steps = Vec::with_capacity(longest);
    run_steps(net, sessions, &lanes, 0, longest, state, 1.0, None, Some(&mut steps))?;
    let mut out: Vec<Vec<[f64; 7]>> = lanes.iter().map(|l| Vec::with_capacity(l.steps())).collect();
    for (j, values) in steps.iter().enumerate() {
        for (row, l) in lanes.iter().enumerate() {
            if j < l.steps() {
                let mut p = [0f64; 7];
                for (i, v) in p.iter_mut().enumerate() {
                    *v = f64::from(values[row * POSE_LEN + i]);
                }
                out[row].push(p);
            }
        }
    }
    Ok(out)
}

/// Loss, translation ATE (m) and rotation RMSE (deg) of predictions against the truth.
pub(crate) fn score(sessions: &[Prepared], predicted: &[Vec<[f64; 7]>], beta: f64) -> Result<Metrics, TrainError> {
    let mut loss = 0.0;
    let mut count = 0usize;
    let mut trans = Vec::new();
    let mut rot = Vec::new();
    for (s, pred) in sessions.iter().zip(predicted) {
        let mut reference = Vec::with_capacity(pred.len());
        let mut estimate = Vec::with_capacity(pred.len());
        for (j, p) in pred.iter().enumerate() {
            let truth = &s.features.keyframes[j + 1].truth;
            let t = pose_to_array(truth);
            if !p.iter().all(|v| v.is_finite()) {
                return Err(TrainError::Diverged(format!("a predicted pose of {} is not finite", s.features.name)));
            }
            loss += pose_loss_f64(p, &t, beta);
            count += 1;
            reference.push(*truth);
            estimate.push(pose_from_array(p).ok_or_else(|| {
                TrainError::Diverged(format!("a predicted pose of {} is degenerate", s.features.name))
            })?);
        }
        trans.extend(
            absolute_errors(&reference, &estimate, PoseRelation::TranslationPart, Alignment::None)
                .map_err(|e| TrainError::Internal(e.to_string()))?,
        );
        rot.extend(
            absolute_errors(&reference, &estimate, PoseRelation::RotationAngleDeg, Alignment::None)
                .map_err(|e| TrainError::Internal(e.to_string()))?,
        );
    }
    let rmse = |v: &[f64]| ErrorStats::from_errors(v).map(|s| s.rmse).unwrap_or(f64::NAN);
    Ok(Metrics {
        validation_loss: if count > 0 { loss / count as f64 } else { f64::NAN },
        validation_ate_m: rmse(&trans),
        validation_rotation_rmse_deg: rmse(&rot),
    })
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

fn check_features<'a>(
    config: &NetConfig,
    sessions: impl Iterator<Item = &'a SessionFeatures>,
) -> Result<(u32, f64), TrainError> {
    let mut quant: Option<(u32, f64)> = None;
    for s in sessions {
        if (s.flow_width, s.flow_height) != (config.flow_width, config.flow_height) {
            return Err(TrainError::Dataset(format!(
                "{}: features are {}x{}, the network takes {}x{}",
                s.name, s.flow_width, s.flow_height, config.flow_width, config.flow_height
            )));
        }
        let q = (s.bins, s.range_px);
        match quant {
            None => quant = Some(q),
            Some(p) if p != q => {
                return Err(TrainError::Dataset(format!(
                    "{}: flow quantised with {} bins over +-{} px, other sessions {} over +-{} px (one network \
                     takes one quantisation: use one camera resolution)",
                    s.name, q.0, q.1, p.0, p.1
                )));
            }
            Some(_) => {}
        }
    }
    quant.ok_or_else(|| TrainError::Dataset("no sessions".into()))
}

/// Everything the export and the manifest need about a finished run.
#[derive(Debug)]
pub struct TrainedModel {
    pub weights: Weights,
    pub beta: f64,
    pub metrics: Metrics,
    pub epochs: u32,
    pub best_epoch: u32,
    pub training_seconds: f64,
    pub history: Vec<EpochReport>,
    /// Validation sessions, for the export check on real inputs.
    pub validation: Vec<Prepared>,
    pub train_files: Vec<String>,
    pub validation_files: Vec<String>,
    pub normalization_method: &'static str,
}

/// Loads the features of the training and validation splits on worker threads, reporting each
/// session as it is ready.
#[allow(clippy::type_complexity)]
fn load_splits(
    dataset: &Dataset,
    config: &TrainConfig,
    progress: &mut dyn FnMut(Progress),
) -> Result<(Vec<SessionFeatures>, Vec<SessionFeatures>, Vec<String>, Vec<String>), TrainError> {
    let train = dataset.split(Split::Train);
    let validation = dataset.split(Split::Validation);
    let files = |v: &[&crate::SessionEntry]| v.iter().map(|e| e.file.clone()).collect::<Vec<_>>();
    let (train_files, validation_files) = (files(&train), files(&validation));
    let all: Vec<&crate::SessionEntry> = train.iter().chain(&validation).copied().collect();
    let total = all.len();
    let feature_config = config.feature_config();
    let (tx, rx) = std::sync::mpsc::sync_channel::<(String, bool)>(total.max(1));
    let loaded = std::thread::scope(|scope| {
        let worker = scope.spawn(move || {
            load_sessions(dataset, &all, &feature_config, &|name, outcome| {
                let _ = tx.send((name.to_owned(), *outcome == crate::features::CacheOutcome::Hit));
            })
        });
        for (done, (session, cached)) in rx.iter().enumerate() {
            progress(Progress::Features { done: done + 1, total, session, cached });
        }
        worker.join().map_err(|_| TrainError::Internal("the feature thread panicked".into()))
    })??;
    let mut loaded = loaded;
    let validation_features = loaded.split_off(train.len());
    Ok((loaded, validation_features, train_files, validation_files))
}

/// Trains a network (no export): features, normalisation, epochs with early stopping.
pub fn fit(
    config: &TrainConfig,
    dataset: &Dataset,
    progress: &mut dyn FnMut(Progress),
    cancel: &AtomicBool,
) -> Result<TrainedModel, TrainError> {
    config.validate()?;
    let n_train = dataset.split(Split::Train).len();
    let n_val = dataset.split(Split::Validation).len();
    if n_train == 0 {
        return Err(TrainError::Dataset(format!("{} has no training sessions", dataset.root().display())));
    }
    if n_val == 0 {
        return Err(TrainError::Dataset(format!(
            "{} has no validation sessions (early stopping needs them)",
            dataset.root().display()
        )));
    }
    let (train_features, validation_features, train_files, validation_files) = load_splits(dataset, config, progress)?;
    if cancel.load(Ordering::SeqCst) {
        return Err(TrainError::Cancelled);
    }
    let mut model = fit_features(config, train_features, validation_features, progress, cancel)?;
    model.train_files = train_files;
    model.validation_files = validation_files;
    Ok(model)
}

/// Trains on features already in memory (what [`fit`] does after loading them).
pub fn fit_features(
    config: &TrainConfig,
    train_features: Vec<SessionFeatures>,
    validation_features: Vec<SessionFeatures>,
    progress: &mut dyn FnMut(Progress),
    cancel: &AtomicBool,
) -> Result<TrainedModel, TrainError> {
    config.validate()?;
    let mut usable = |v: Vec<SessionFeatures>| -> Vec<SessionFeatures> {
        v.into_iter()
            .filter(|s| {
                let ok = s.keyframes.len() >= 2;
                if !ok {
                    progress(Progress::Skipped {
                        session: s.name.clone(),
                        reason: format!("{} keyframe(s): nothing to step", s.keyframes.len()),
                    });
                }
                ok
            })
            .collect()
    };
    let train_features = usable(train_features);
    let validation_features = usable(validation_features);
    if train_features.is_empty() || validation_features.is_empty() {
        return Err(TrainError::Dataset("training needs at least one training and one validation session".into()));
    }
    let train_files = train_features.iter().map(|s| s.name.clone()).collect();
    let validation_files = validation_features.iter().map(|s| s.name.clone()).collect();
    let mut net_config = config.net_config();
    let (bins, range) = check_features(&net_config, train_features.iter().chain(&validation_features))?;
    net_config.bins = bins;
    net_config.range_px = range;
    let normalization = estimate_normalization(&train_features);
    let beta = config.beta.unwrap_or_else(|| estimate_beta(&train_features));
    let train: Vec<Prepared> = train_features.into_iter().map(Prepared::new).collect();
    let validation: Vec<Prepared> = validation_features.into_iter().map(Prepared::new).collect();
    let train_keyframes: usize = train.iter().map(|s| s.keyframes() - 1).sum();
    progress(Progress::Started {
        train_sessions: train.len(),
        validation_sessions: validation.len(),
        train_keyframes,
        beta,
    });

    let plain = Device::flex();
    plain.seed(config.seed);
    let device = plain.clone().autodiff();
    let mut net = FusionNet::init(&net_config, &normalization, config.seed, &device)?;
    let mut optimizer =
        AdamConfig::new().with_beta_1(ADAM_BETA1).with_beta_2(ADAM_BETA2).with_epsilon(ADAM_EPSILON).init();
    let policy = config.initial_pose();
    let mut rng = Rng::new(config.seed.wrapping_add(1));
    let window = config.window as usize;
    let lane_len = window * config.lane_windows as usize;
    let beta32 = beta as f32;
    let started = Instant::now();
    let mut lr = config.learning_rate;
    let mut best: Option<(f64, u32, Weights, Metrics)> = None;
    let mut history = Vec::new();
    let mut since_best = 0;
    let mut epochs = 0;
    let mut step: u64 = 0;
    for epoch in 1..=config.max_epochs {
        epochs = epoch;
        let mut lanes = make_lanes(&train, lane_len, &mut rng);
        rng.shuffle(&mut lanes);
        let batches: Vec<&[Lane]> = lanes.chunks(config.batch_size as usize).collect();
        let steps_in_epoch: u64 =
            batches.iter().map(|b| b.iter().map(Lane::steps).max().unwrap_or(0).div_ceil(window) as u64).sum();
        let mut epoch_loss = 0.0;
        let mut epoch_keyframes = 0.0;
        let mut epoch_step = 0u64;
        for batch in &batches {
            let longest = batch.iter().map(Lane::steps).max().unwrap_or(0);
            let mut state = NetState::zeros(&net, initial_poses(&train, batch, policy, &device));
            let mut from = 0;
            while from < longest {
                if cancel.load(Ordering::SeqCst) {
                    return Err(TrainError::Cancelled);
                }
                let count = window.min(longest - from);
                let (next, loss, keyframes) =
                    run_steps(&net, &train, batch, from, count, state, beta32, Some((&mut rng, config.dropout)), None)?;
                from += count;
                state = next.detach();
                let Some(loss) = loss else { break };
                let mean = loss / keyframes as f32;
                let value = f64::from(read(mean.clone())?.first().copied().unwrap_or(f32::NAN));
                if !value.is_finite() {
                    return Err(TrainError::Diverged(format!(
                        "epoch {epoch}: the loss is {value}; lower learning_rate"
                    )));
                }
                let grads = GradientsParams::from_grads(mean.backward(), &net);
                net = optimizer.step(lr, net, grads);
                epoch_loss += value * keyframes;
                epoch_keyframes += keyframes;
                step += 1;
                epoch_step += 1;
                progress(Progress::Step { epoch, step, steps_in_epoch, loss: value });
            }
        }
        let valid = net.valid();
        let predicted = predict_sessions(&valid, &validation, policy, &plain)?;
        let metrics = score(&validation, &predicted, beta)?;
        let figure = config.select_on.figure(&metrics);
        let improved = best.as_ref().is_none_or(|(b, ..)| figure < *b);
        let report = EpochReport {
            epoch,
            train_loss: if epoch_keyframes > 0.0 { epoch_loss / epoch_keyframes } else { f64::NAN },
            validation_loss: metrics.validation_loss,
            validation_ate_m: metrics.validation_ate_m,
            validation_rotation_rmse_deg: metrics.validation_rotation_rmse_deg,
            learning_rate: lr,
            elapsed: started.elapsed(),
            improved,
        };
        let _ = epoch_step;
        history.push(report.clone());
        progress(Progress::Epoch(report));
        if improved {
            best = Some((figure, epoch, valid.to_weights()?, metrics));
            since_best = 0;
        } else {
            since_best += 1;
            if since_best >= config.patience {
                break;
            }
        }
        lr *= config.lr_decay;
        if config.max_seconds.is_some_and(|s| started.elapsed().as_secs_f64() >= s) {
            break;
        }
    }
    let (_, best_epoch, weights, metrics) = best.ok_or_else(|| TrainError::Internal("no epoch ran".into()))?;
    Ok(TrainedModel {
        weights,
        beta,
        metrics,
        epochs,
        best_epoch,
        training_seconds: started.elapsed().as_secs_f64(),
        history,
        validation,
        train_files,
        validation_files,
        normalization_method: NORMALIZATION_METHOD,
    })
}

/// Trains on `dataset` and publishes a verified bundle into `registry_dir`.
///
/// `progress` receives feature, step and epoch reports; setting `cancel` stops at the next
/// step with [`TrainError::Cancelled`]. Nothing is published unless the export check passes
/// ([`TrainError::ExportMismatch`]).
pub fn train(
    config: &TrainConfig,
    dataset: &Path,
    registry_dir: &Path,
    progress: &mut dyn FnMut(Progress),
    cancel: &AtomicBool,
) -> Result<BundleInfo, TrainError> {
    config.validate()?;
    let data = Dataset::open(dataset)?;
    let model = fit(config, &data, progress, cancel)?;
    progress(Progress::Exporting { best_epoch: model.best_epoch });
    crate::export::publish(config, &data, &model, registry_dir)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn bad_hyperparameters_name_the_field() {
        let ok = TrainConfig::new(Variant::Fusion);
        assert!(ok.validate().is_ok());
        let field = |c: TrainConfig| match c.validate() {
            Err(TrainError::Config { field, .. }) => field,
            other => panic!("{other:?}"),
        };
        assert_eq!(field(TrainConfig { batch_size: 0, ..ok.clone() }), "batch_size");
        assert_eq!(field(TrainConfig { learning_rate: -1.0, ..ok.clone() }), "learning_rate");
        assert_eq!(field(TrainConfig { learning_rate: f64::NAN, ..ok.clone() }), "learning_rate");
        assert_eq!(field(TrainConfig { lr_decay: 1.5, ..ok.clone() }), "lr_decay");
        assert_eq!(field(TrainConfig { window: 0, ..ok.clone() }), "window");
        assert_eq!(field(TrainConfig { dropout: 1.0, ..ok.clone() }), "dropout");
        assert_eq!(field(TrainConfig { patience: 0, ..ok.clone() }), "patience");
        assert_eq!(field(TrainConfig { beta: Some(0.0), ..ok.clone() }), "beta");
        assert_eq!(field(TrainConfig { core_hidden: 0, ..ok.clone() }), "core_hidden");
        assert_eq!(field(TrainConfig { max_epochs: 0, ..ok.clone() }), "max_epochs");
        let req = v1::TrainRequest { dataset_dir: "/x".into(), batch_size: Some(0), ..Default::default() };
        assert!(
            matches!(TrainConfig::from_request(&req), Err(TrainError::Config { field, .. }) if field == "batch_size")
        );
        let req = v1::TrainRequest { dataset_dir: "/x".into(), variant: 2, window: Some(4), ..Default::default() };
        let (dir, c) = TrainConfig::from_request(&req).unwrap();
        assert_eq!((dir, c.variant, c.window, c.batch_size), (PathBuf::from("/x"), Variant::Dvo, 4, 64));
        let req = v1::TrainRequest { dataset_dir: "/x".into(), variant: 9, ..Default::default() };
        assert!(matches!(TrainConfig::from_request(&req), Err(TrainError::Config { field, .. }) if field == "variant"));
        assert_eq!(c.select_on, Selection::Loss);
        let req = v1::TrainRequest { dataset_dir: "/x".into(), select_on: 2, ..Default::default() };
        assert_eq!(TrainConfig::from_request(&req).unwrap().1.select_on, Selection::Translation);
        let req = v1::TrainRequest { dataset_dir: "/x".into(), select_on: 5, ..Default::default() };
        assert!(
            matches!(TrainConfig::from_request(&req), Err(TrainError::Config { field, .. }) if field == "select_on")
        );
    }

    #[test]
    fn selection_reads_the_figure_it_names() {
        let m = Metrics { validation_loss: 0.5, validation_ate_m: 0.002, validation_rotation_rmse_deg: 3.0 };
        assert_eq!(Selection::Loss.figure(&m), 0.5);
        assert_eq!(Selection::Translation.figure(&m), 0.002);
    }

    #[test]
    fn lanes_cover_every_step_once() {
        let mut rng = Rng::new(3);
        // Fake sessions only need their keyframe counts here.
        let counts = [2usize, 9, 40];
        for len in [1, 3, 8] {
            let mut covered: Vec<Vec<u32>> = counts.iter().map(|&k| vec![0; k]).collect();
            let sessions: Vec<Prepared> = counts.iter().map(|&k| fake(k)).collect();
            for l in make_lanes(&sessions, len, &mut rng) {
                assert!(l.steps() >= 1 && l.steps() <= len, "{l:?}");
                for c in &mut covered[l.session][l.start + 1..=l.last] {
                    *c += 1;
                }
            }
            for (c, &k) in covered.iter().zip(&counts) {
                assert_eq!(c[0], 0);
                assert!(c[1..k].iter().all(|&n| n == 1), "{c:?}");
            }
        }
    }

    fn fake(keyframes: usize) -> Prepared {
        Prepared {
            features: crate::synthetic::session("fake", keyframes, 4, 3, 1),
            truth: vec![[0.0; 7]; keyframes],
            magnetic: vec![],
            mag_range: vec![(0, 0); keyframes],
            camera: vec![],
            anchor: vec![[0.0; 4]; keyframes],
        }
    }
}
