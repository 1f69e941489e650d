//! Hyperparameters: [`TrainConfig`] and its defaults, where a lane starts ([`InitialPose`]) and
//! which validation figure selects the kept epoch ([`Selection`]).

use std::path::PathBuf;

use capsule_geometry::Pose;
use capsule_model::{NetConfig, Variant};
use capsule_proto::v1;
use serde::Serialize;

use super::loss::Metrics;
use crate::TrainError;
use crate::features::{FeatureConfig, SessionFeatures};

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
