//! `capsule train` and `capsule eval`: arguments (clap) and entry points, for the `capsule`
//! binary to mount as subcommands.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

use anyhow::Context as _;
use capsule_model::Variant;
use clap::{Args, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};

use crate::dataset::Split;
use crate::eval::{
    DEFAULT_PATH_LENGTHS_M, DEFAULT_VO_NOISE, EvalConfig, EvalReport, VoNoise, evaluate, format_report, format_trials,
    tune_vo,
};
use crate::train::{self, InitialPose, Progress, Selection, TrainConfig};
use crate::vo::DEFAULT_CLASSICAL_VO_NOISE;

/// Network variant.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum VariantArg {
    /// CNN over flow + magnetic LSTM + core LSTM (the fusion paper's network).
    Fusion,
    /// The same network without the magnetic path (the paper's DVO ablation).
    Dvo,
}

impl From<VariantArg> for Variant {
    fn from(v: VariantArg) -> Self {
        match v {
            VariantArg::Fusion => Variant::Fusion,
            VariantArg::Dvo => Variant::Dvo,
        }
    }
}

/// Where sessions start.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum InitialPoseArg {
    /// The first valid magnetic fit through the hand-eye calibration (the fusion service's
    /// default when the client gives no initial pose).
    Magnetic,
    /// The ground-truth pose (what the demo gives DVO).
    Truth,
}

impl From<InitialPoseArg> for InitialPose {
    fn from(v: InitialPoseArg) -> Self {
        match v {
            InitialPoseArg::Magnetic => InitialPose::Magnetic,
            InitialPoseArg::Truth => InitialPose::Truth,
        }
    }
}

#[derive(Debug, Clone, Args)]
pub struct TrainArgs {
    /// Dataset directory made by `capsule dataset` (session files and manifest.json).
    #[arg(long)]
    pub data: PathBuf,
    /// Model registry directory; the bundle is written to OUT/<version>/.
    #[arg(long, default_value = "models")]
    pub out: PathBuf,
    /// Network variant.
    #[arg(long, value_enum, default_value_t = VariantArg::Fusion)]
    pub variant: VariantArg,
    /// Upper bound on epochs (early stopping usually ends sooner).
    #[arg(long, default_value_t = train::DEFAULT_MAX_EPOCHS)]
    pub max_epochs: u32,
    /// Lanes (session chunks) per batch.
    #[arg(long, default_value_t = train::DEFAULT_BATCH_SIZE)]
    pub batch_size: u32,
    /// Adam learning rate (beta1 0.9, beta2 0.999, epsilon 1e-8).
    #[arg(long, default_value_t = train::DEFAULT_LEARNING_RATE)]
    pub learning_rate: f64,
    /// Multiplicative learning-rate decay per epoch.
    #[arg(long, default_value_t = train::DEFAULT_LR_DECAY)]
    pub lr_decay: f64,
    /// Truncated back-propagation window, keyframes.
    #[arg(long, default_value_t = train::DEFAULT_WINDOW)]
    pub window: u32,
    /// Windows per lane (a lane is WINDOW x LANE_WINDOWS keyframes of one session).
    #[arg(long, default_value_t = train::DEFAULT_LANE_WINDOWS)]
    pub lane_windows: u32,
    /// Dropout probability on the CNN feature layer.
    #[arg(long, default_value_t = train::DEFAULT_DROPOUT)]
    pub dropout: f64,
    /// Epochs without validation improvement before stopping.
    #[arg(long, default_value_t = train::DEFAULT_PATIENCE)]
    pub patience: u32,
    /// The validation figure that picks the kept epoch and drives early stopping: `loss`
    /// (translation + beta x orientation) or `translation` (ATE).
    #[arg(long, value_enum, default_value_t = Selection::default())]
    pub select_on: Selection,
    /// Seed of initialisation, lane offsets, shuffling and dropout.
    #[arg(long, default_value_t = train::DEFAULT_SEED)]
    pub seed: u64,
    /// Weight of the orientation term of the loss (default: estimated from the training split
    /// as mean position change / mean quaternion change between keyframes).
    #[arg(long)]
    pub beta: Option<f64>,
    /// Hidden units of the core LSTM (paper: 200).
    #[arg(long, default_value_t = train::DEFAULT_CORE_HIDDEN)]
    pub core_hidden: u32,
    /// Keyframe threshold of the preprocessing, pixels (the service's default is 20; the fusion
    /// service must preprocess with the value the model was trained with).
    #[arg(long, default_value_t = capsule_vision::DEFAULT_KEYFRAME_THRESHOLD_PX)]
    pub keyframe_threshold_px: f64,
    /// Use only the first SECONDS of each session (default: all).
    #[arg(long)]
    pub session_seconds: Option<f64>,
    /// Wall-time budget of the epochs, minutes: no epoch starts after it (default: none).
    #[arg(long)]
    pub max_minutes: Option<f64>,
    /// Where training lanes start (default: magnetic for fusion, truth for DVO).
    #[arg(long, value_enum)]
    pub initial_pose: Option<InitialPoseArg>,
    /// Feature cache directory (default: DATA/.feature-cache).
    #[arg(long)]
    pub cache_dir: Option<PathBuf>,
    /// Recompute every session's features and write no cache.
    #[arg(long)]
    pub no_cache: bool,
    /// Sessions whose features are computed at once (one thread each).
    #[arg(long, default_value_t = 2)]
    pub feature_threads: usize,
}

impl TrainArgs {
    /// The training configuration these arguments describe.
    pub fn config(&self) -> TrainConfig {
        let mut c = TrainConfig::new(self.variant.into());
        c.max_epochs = self.max_epochs;
        c.batch_size = self.batch_size;
        c.learning_rate = self.learning_rate;
        c.lr_decay = self.lr_decay;
        c.window = self.window;
        c.lane_windows = self.lane_windows;
        c.dropout = self.dropout;
        c.patience = self.patience;
        c.select_on = self.select_on;
        c.seed = self.seed;
        c.beta = self.beta;
        c.core_hidden = self.core_hidden;
        c.initial_pose = self.initial_pose.map(Into::into);
        c.max_seconds = self.max_minutes.map(|m| m * 60.0);
        c.keyframe_threshold_px = self.keyframe_threshold_px;
        c.session_seconds = self.session_seconds;
        c.cache_dir = self.cache_dir.clone();
        c.use_cache = !self.no_cache;
        c.feature_threads = self.feature_threads;
        c.command_line = std::env::args().collect::<Vec<_>>().join(" ");
        c
    }
}

/// A line above the bar, or on stderr when the bar is hidden (not a terminal: a log file).
fn say(bar: &ProgressBar, line: String) {
    if bar.is_hidden() {
        eprintln!("{line}");
    } else {
        bar.println(line);
    }
}

fn bar_style(template: &str) -> Option<ProgressStyle> {
    ProgressStyle::with_template(template).ok().map(|s| s.progress_chars("=> "))
}

/// `capsule train`: trains, verifies the export and publishes the bundle; prints one line per
/// epoch and the bundle's path.
pub fn run(args: &TrainArgs) -> anyhow::Result<()> {
    let config = args.config();
    config.validate()?;
    let cancel = AtomicBool::new(false);
    let bar = ProgressBar::new(0);
    if let Some(s) = bar_style("{msg} [{bar:30}] {pos}/{len} {per_sec} eta {eta}") {
        bar.set_style(s);
    }
    bar.set_message("features");
    let mut current_epoch = 0;
    let mut progress = |p: Progress| match p {
        Progress::Features { done, total, session, cached } => {
            bar.set_length(total as u64);
            bar.set_position(done as u64);
            say(&bar, format!("features {done}/{total}: {session}{}", if cached { " (cached)" } else { "" }));
        }
        Progress::Started { train_sessions, validation_sessions, train_keyframes, beta } => {
            say(
                &bar,
                format!(
                    "training {} on {train_sessions} sessions ({train_keyframes} keyframes), validating on \
                 {validation_sessions}; beta {beta:.5}",
                    config.variant
                ),
            );
        }
        Progress::Step { epoch, step: _, steps_in_epoch, loss } => {
            if epoch != current_epoch {
                current_epoch = epoch;
                bar.set_length(steps_in_epoch);
                bar.set_position(0);
                bar.set_message(format!("epoch {epoch}"));
            }
            bar.inc(1);
            bar.set_message(format!("epoch {epoch} loss {loss:.5}"));
        }
        Progress::Epoch(e) => {
            say(
                &bar,
                format!(
                    "epoch {:>3}  train loss {:.6}  validation loss {:.6}  validation ATE {:.3} mm  rotation {:.3} deg  \
                 lr {:.2e}  {:.0} s{}",
                    e.epoch,
                    e.train_loss,
                    e.validation_loss,
                    e.validation_ate_m * 1e3,
                    e.validation_rotation_rmse_deg,
                    e.learning_rate,
                    e.elapsed.as_secs_f64(),
                    if e.improved { "  *" } else { "" }
                ),
            );
        }
        Progress::Skipped { session, reason } => say(&bar, format!("skipping {session}: {reason}")),
        Progress::Exporting { best_epoch } => {
            say(&bar, format!("exporting epoch {best_epoch}: writing ONNX, checking tract against burn"));
        }
    };
    let info = crate::train(&config, &args.data, &args.out, &mut progress, &cancel)
        .with_context(|| format!("training on {}", args.data.display()))?;
    bar.finish_and_clear();
    println!(
        "published {} in {} ({} bytes): validation ATE {:.3} mm, rotation {:.3} deg, loss {:.6}; export check max \
         |tract - burn| {:.2e} over {} steps; beta {:.5}; {} epochs (best {}), {:.0} s",
        info.version,
        info.dir.display(),
        info.size_bytes,
        info.metrics.validation_ate_m * 1e3,
        info.metrics.validation_rotation_rmse_deg,
        info.metrics.validation_loss,
        info.export_max_abs_diff,
        info.export_inputs,
        info.beta,
        info.epochs,
        info.best_epoch,
        info.training_seconds
    );
    Ok(())
}

#[derive(Debug, Clone, Args)]
pub struct EvalArgs {
    /// Bundle directories (e.g. models/fusion-20261212-1a2b3c4d); each is evaluated.
    #[arg(required = true)]
    pub bundles: Vec<PathBuf>,
    /// Dataset directory made by `capsule dataset`.
    #[arg(long)]
    pub data: PathBuf,
    /// Which split to evaluate on.
    #[arg(long, default_value = "test")]
    pub split: Split,
    /// Where sessions start (default: magnetic for fusion bundles, truth for DVO bundles).
    #[arg(long, value_enum)]
    pub initial_pose: Option<InitialPoseArg>,
    /// Path lengths of the error-against-length table, millimetres, comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = DEFAULT_PATH_LENGTHS_M.map(|m| m * 1e3))]
    pub path_lengths_mm: Vec<f64>,
    /// Keyframe threshold of the preprocessing, pixels (as the bundles were trained with).
    #[arg(long, default_value_t = capsule_vision::DEFAULT_KEYFRAME_THRESHOLD_PX)]
    pub keyframe_threshold_px: f64,
    /// Use only the first SECONDS of each session (as in training).
    #[arg(long)]
    pub session_seconds: Option<f64>,
    /// Also write the report as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Feature cache directory (default: DATA/.feature-cache).
    #[arg(long)]
    pub cache_dir: Option<PathBuf>,
    /// Recompute features and write no cache.
    #[arg(long)]
    pub no_cache: bool,
    /// Sessions whose features are computed at once.
    #[arg(long, default_value_t = 2)]
    pub feature_threads: usize,
    /// EKF VO noise: constant translation sigma per axis, millimetres.
    #[arg(long, default_value_t = DEFAULT_VO_NOISE.translation_m * 1e3)]
    pub vo_sigma_translation_mm: f64,
    /// EKF VO noise: translation sigma per axis proportional to the increment's length.
    #[arg(long, default_value_t = DEFAULT_VO_NOISE.translation_rel)]
    pub vo_sigma_translation_rel: f64,
    /// EKF VO noise: constant rotation sigma per axis, degrees.
    #[arg(long, default_value_t = DEFAULT_VO_NOISE.rotation_deg)]
    pub vo_sigma_rotation_deg: f64,
    /// EKF VO noise: rotation sigma per axis proportional to the increment's angle.
    #[arg(long, default_value_t = DEFAULT_VO_NOISE.rotation_rel)]
    pub vo_sigma_rotation_rel: f64,
    /// EKF VO noise: the rotation sigma about the camera's lateral (x, y) axes as a multiple of
    /// the one about its optical axis.
    #[arg(long, default_value_t = DEFAULT_VO_NOISE.lateral_rotation_factor)]
    pub vo_sigma_lateral_factor: f64,
    /// Sigma scale of flagged magnetic fits in both filters (default: the filters' own).
    #[arg(long)]
    pub flagged_sigma_scale: Option<f64>,
    /// Skip the classical VO (`vo (geometric)` and `ekf-vo`: it decodes and tracks every frame).
    #[arg(long)]
    pub no_classical_vo: bool,
    /// Classical VO: integer reduction of the frames before tracking (default: capsule-vo's).
    #[arg(long)]
    pub classical_vo_reduction: Option<u32>,
    /// Classical VO: track every N-th frame only (default: capsule-vo's).
    #[arg(long)]
    pub classical_vo_stride: Option<u32>,
    /// Classical VO: most corners tracked (default: capsule-vo's).
    #[arg(long)]
    pub classical_vo_corners: Option<usize>,
    /// ekf-vo noise: constant translation sigma per axis, millimetres.
    #[arg(long, default_value_t = DEFAULT_CLASSICAL_VO_NOISE.translation_m * 1e3)]
    pub classical_vo_sigma_translation_mm: f64,
    /// ekf-vo noise: translation sigma per axis proportional to the increment's length.
    #[arg(long, default_value_t = DEFAULT_CLASSICAL_VO_NOISE.translation_rel)]
    pub classical_vo_sigma_translation_rel: f64,
    /// ekf-vo noise: constant rotation sigma per axis, degrees.
    #[arg(long, default_value_t = DEFAULT_CLASSICAL_VO_NOISE.rotation_deg)]
    pub classical_vo_sigma_rotation_deg: f64,
    /// ekf-vo noise: rotation sigma per axis proportional to the increment's angle.
    #[arg(long, default_value_t = DEFAULT_CLASSICAL_VO_NOISE.rotation_rel)]
    pub classical_vo_sigma_rotation_rel: f64,
    /// ekf-vo noise: the rotation sigma about the camera's lateral (x, y) axes as a multiple of
    /// the one about its optical axis.
    #[arg(long, default_value_t = DEFAULT_CLASSICAL_VO_NOISE.lateral_rotation_factor)]
    pub classical_vo_sigma_lateral_factor: f64,
    /// ekf-vo: sigma of the prior that the capsule does not turn about its own axis while vision
    /// is present, rad/s (`inf`: no prior).
    #[arg(long, default_value_t = capsule_filter::DEFAULT_CLASSICAL_VO_ROLL_RATE_SIGMA)]
    pub classical_vo_roll_rate_sigma: f64,
    /// Grid-search the EKF VO noise for the DVO bundle's increments (on the validation split)
    /// and for the classical VO's (with its roll prior, on the validation and train splits:
    /// nothing of it is trained) instead of evaluating; give `--split validation`.
    #[arg(long)]
    pub tune_vo: bool,
    /// With `--tune-vo`: also tune the classical VO on this data set's train and validation
    /// sessions (repeatable; for example the clinical world beside the ideal one).
    #[arg(long)]
    pub tune_data: Vec<PathBuf>,
    /// Draw the error against path length of every method as a PNG here (`capsule` binary).
    #[arg(long)]
    pub plot: Option<PathBuf>,
}

/// `capsule eval`: per-session and overall ATE of each bundle and of magnetic-only, and the
/// error against path length; the report (`None` when tuning).
pub fn run_eval(args: &EvalArgs) -> anyhow::Result<Option<EvalReport>> {
    let config = EvalConfig {
        bundles: args.bundles.clone(),
        dataset: args.data.clone(),
        split: args.split,
        initial_pose: args.initial_pose.map(Into::into),
        path_lengths_m: args.path_lengths_mm.iter().map(|mm| mm * 1e-3).collect(),
        feature_threads: args.feature_threads,
        cache_dir: args.cache_dir.clone(),
        use_cache: !args.no_cache,
        keyframe_threshold_px: args.keyframe_threshold_px,
        session_seconds: args.session_seconds,
        vo_noise: VoNoise {
            translation_m: args.vo_sigma_translation_mm * 1e-3,
            translation_rel: args.vo_sigma_translation_rel,
            rotation_deg: args.vo_sigma_rotation_deg,
            rotation_rel: args.vo_sigma_rotation_rel,
            lateral_rotation_factor: args.vo_sigma_lateral_factor,
        },
        flagged_sigma_scale: args.flagged_sigma_scale,
        classical_vo: (!args.no_classical_vo).then(|| {
            let mut vo = capsule_vo::VoConfig::default();
            if let Some(r) = args.classical_vo_reduction {
                vo.input_reduction = r;
            }
            if let Some(n) = args.classical_vo_stride {
                vo.frame_stride = n;
            }
            if let Some(n) = args.classical_vo_corners {
                vo.corners.max_corners = n;
            }
            vo
        }),
        classical_vo_noise: VoNoise {
            translation_m: args.classical_vo_sigma_translation_mm * 1e-3,
            translation_rel: args.classical_vo_sigma_translation_rel,
            rotation_deg: args.classical_vo_sigma_rotation_deg,
            rotation_rel: args.classical_vo_sigma_rotation_rel,
            lateral_rotation_factor: args.classical_vo_sigma_lateral_factor,
        },
        classical_vo_roll_rate_sigma: args.classical_vo_roll_rate_sigma,
        tuning_datasets: args.tune_data.clone(),
    };
    if args.tune_vo {
        let tuning = tune_vo(&config, &|name| eprintln!("features: {name}"))?;
        for (what, trials) in [("DVO bundle", &tuning.dvo), ("classical VO (ekf-vo)", &tuning.classical)] {
            if let Some(trials) = trials {
                let on = if what == "DVO bundle" {
                    format!("the {} split", config.split)
                } else {
                    let mut sets = vec![args.data.display().to_string()];
                    sets.extend(args.tune_data.iter().map(|d| d.display().to_string()));
                    format!("the train and validation splits of {}", sets.join(", "))
                };
                println!("{what}: VO noise grid on {on}, best first (score = trans mm + rot deg / 10):");
                print!("{}", format_trials(trials, 15));
            }
        }
        if let Some(path) = &args.json {
            std::fs::write(path, serde_json::to_string_pretty(&tuning)?)
                .with_context(|| format!("cannot write {}", path.display()))?;
        }
        return Ok(None);
    }
    let report = evaluate(&config, &|name| eprintln!("features: {name}"))?;
    print!("{}", format_report(&report));
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(Some(report))
}

#[derive(Debug, Clone, Args)]
pub struct FeaturesArgs {
    /// Session files (MCAP).
    #[arg(required = true)]
    pub sessions: Vec<PathBuf>,
    /// Cache directory (default: .feature-cache beside each session file).
    #[arg(long)]
    pub cache_dir: Option<PathBuf>,
    /// Network flow input width, pixels.
    #[arg(long, default_value_t = 80)]
    pub flow_width: usize,
    /// Network flow input height, pixels.
    #[arg(long, default_value_t = 60)]
    pub flow_height: usize,
    /// Keyframe threshold of the preprocessing, pixels.
    #[arg(long, default_value_t = capsule_vision::DEFAULT_KEYFRAME_THRESHOLD_PX)]
    pub keyframe_threshold_px: f64,
    /// Use only the first SECONDS of each session.
    #[arg(long)]
    pub session_seconds: Option<f64>,
}

/// Fills the feature cache for session files (what training does first), printing each
/// session's keyframes, valid magnetic fits and time.
pub fn run_features(args: &FeaturesArgs) -> anyhow::Result<()> {
    let mut config = crate::features::FeatureConfig::new(args.flow_width, args.flow_height);
    config.keyframe_threshold_px = args.keyframe_threshold_px;
    config.session_seconds = args.session_seconds;
    for path in &args.sessions {
        let dir = match &args.cache_dir {
            Some(d) => d.clone(),
            None => path.parent().map(|p| p.join(".feature-cache")).unwrap_or_else(|| PathBuf::from(".feature-cache")),
        };
        let started = std::time::Instant::now();
        let (f, outcome) = crate::features::load_session(path, Some(&dir), &config)
            .with_context(|| format!("features of {}", path.display()))?;
        let valid = f.magnetic.iter().filter(|m| m.valid).count();
        println!(
            "{}: {} keyframes, {}/{} valid magnetic fits, {} rejected frames, {:?}, {:.1} s",
            path.display(),
            f.keyframes.len(),
            valid,
            f.magnetic.len(),
            f.rejected_frames,
            outcome,
            started.elapsed().as_secs_f64()
        );
    }
    Ok(())
}
