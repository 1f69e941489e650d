//! `capsule traj`: evo_ape / evo_rpe equivalents over TUM trajectory files.

use std::path::{Path, PathBuf};

use anyhow::Context as _;
use capsule_geometry::{
    Alignment, ErrorStats, Pose, PoseRelation, Trajectory, absolute_errors, associate, read_tum, relative_errors,
};
use clap::{Args, Subcommand, ValueEnum};
use serde::Serialize;

#[derive(Debug, Subcommand)]
pub enum TrajCommand {
    /// Absolute pose error (APE/ATE) of ESTIMATE against GROUNDTRUTH, like `evo_ape tum`.
    Ape(ApeArgs),
    /// Relative pose error (RPE) over DELTA frames, like `evo_rpe tum --delta N --delta_unit f`.
    Rpe(RpeArgs),
}

#[derive(Debug, Args)]
pub struct Inputs {
    /// Ground-truth trajectory, TUM format (`timestamp x y z qx qy qz qw`, seconds, metres).
    groundtruth: PathBuf,
    /// Estimated trajectory, TUM format.
    estimate: PathBuf,
    /// Which part of the pose error to measure.
    #[arg(long, short = 'r', value_enum, default_value_t = Relation::Trans)]
    relation: Relation,
    /// Largest timestamp difference for two poses to be associated, seconds (evo's default).
    #[arg(long, default_value_t = 0.01)]
    max_diff: f64,
    /// Print one JSON object (rmse, mean, median, std, min, max, sse, count) instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub struct ApeArgs {
    #[command(flatten)]
    inputs: Inputs,
    /// Align the estimate to the ground truth first: none, rigid (Umeyama, evo's `-a`), or
    /// rigid with scale (evo's `-as`).
    #[arg(long, short = 'a', value_enum, default_value_t = AlignArg::None)]
    align: AlignArg,
}

#[derive(Debug, Args)]
pub struct RpeArgs {
    #[command(flatten)]
    inputs: Inputs,
    /// Distance between the two poses of each relative pair, in frames (at least 1).
    #[arg(long, short = 'd', default_value_t = 1)]
    delta: usize,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum Relation {
    /// Translation of the error, metres (evo's `trans_part`).
    Trans,
    /// Rotation angle of the error, degrees (evo's `angle_deg`).
    #[value(name = "angle_deg", alias = "angle-deg")]
    AngleDeg,
    /// Rotation angle of the error, radians (evo's `angle_rad`).
    #[value(name = "angle_rad", alias = "angle-rad")]
    AngleRad,
}

impl Relation {
    fn to_geometry(self) -> PoseRelation {
        match self {
            Relation::Trans => PoseRelation::TranslationPart,
            Relation::AngleDeg => PoseRelation::RotationAngleDeg,
            Relation::AngleRad => PoseRelation::RotationAngleRad,
        }
    }

    fn describe(self) -> (&'static str, &'static str) {
        match self {
            Relation::Trans => ("translation part", "m"),
            Relation::AngleDeg => ("rotation angle", "deg"),
            Relation::AngleRad => ("rotation angle", "rad"),
        }
    }
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum AlignArg {
    None,
    Se3,
    Sim3,
}

impl AlignArg {
    fn to_geometry(self) -> Alignment {
        match self {
            AlignArg::None => Alignment::None,
            AlignArg::Se3 => Alignment::Se3,
            AlignArg::Sim3 => Alignment::Sim3,
        }
    }
}

#[derive(Debug, Serialize)]
struct Report<'a> {
    metric: &'a str,
    relation: &'a str,
    unit: &'a str,
    alignment: &'a str,
    rmse: f64,
    mean: f64,
    median: f64,
    std: f64,
    min: f64,
    max: f64,
    sse: f64,
    count: usize,
}

pub fn run(cmd: TrajCommand) -> anyhow::Result<()> {
    match cmd {
        TrajCommand::Ape(args) => {
            let (reference, estimate) = load_pairs(&args.inputs)?;
            let errors =
                absolute_errors(&reference, &estimate, args.inputs.relation.to_geometry(), args.align.to_geometry())
                    .context("cannot compute the absolute pose error")?;
            let alignment = match args.align {
                AlignArg::None => "none",
                AlignArg::Se3 => "se3",
                AlignArg::Sim3 => "sim3",
            };
            print_report("APE", &args.inputs, alignment, &errors)
        }
        TrajCommand::Rpe(args) => {
            let (reference, estimate) = load_pairs(&args.inputs)?;
            let errors = relative_errors(&reference, &estimate, args.delta, args.inputs.relation.to_geometry())
                .context("cannot compute the relative pose error")?;
            print_report("RPE", &args.inputs, "none", &errors)
        }
    }
}

fn load(path: &Path) -> anyhow::Result<Trajectory> {
    Ok(read_tum(path)?)
}

fn load_pairs(inputs: &Inputs) -> anyhow::Result<(Vec<Pose>, Vec<Pose>)> {
    let reference = load(&inputs.groundtruth)?;
    let estimate = load(&inputs.estimate)?;
    let pairs = associate(&reference, &estimate, inputs.max_diff).with_context(|| {
        format!("cannot associate {} with {}", inputs.groundtruth.display(), inputs.estimate.display())
    })?;
    Ok(pairs.into_iter().map(|(r, e)| (r.pose, e.pose)).unzip())
}

fn print_report(metric: &str, inputs: &Inputs, alignment: &str, errors: &[f64]) -> anyhow::Result<()> {
    let stats = ErrorStats::from_errors(errors)?;
    let (relation, unit) = inputs.relation.describe();
    if inputs.json {
        let report = Report {
            metric,
            relation,
            unit,
            alignment,
            rmse: stats.rmse,
            mean: stats.mean,
            median: stats.median,
            std: stats.std,
            min: stats.min,
            max: stats.max,
            sse: stats.sse,
            count: stats.count,
        };
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!("{metric} w.r.t. {relation} ({unit}), alignment: {alignment}, {} pairs", stats.count);
        for (name, value) in [
            ("max", stats.max),
            ("mean", stats.mean),
            ("median", stats.median),
            ("min", stats.min),
            ("rmse", stats.rmse),
            ("sse", stats.sse),
            ("std", stats.std),
        ] {
            println!("{name:>10}  {value:.9}");
        }
    }
    Ok(())
}
