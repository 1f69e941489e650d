//! `capsule vo`: the classical visual odometry over a recording, alone (the fusion paper's
//! EVO baseline, scaled by the magnetic filter) or fused with the magnetic fits (`ekf-vo`).

use std::path::PathBuf;

use anyhow::Context as _;
use capsule_geometry::{Alignment, ErrorStats, Pose, PoseRelation, absolute_errors};
use capsule_train::vo::{DEFAULT_CLASSICAL_VO_NOISE, vo_track};
use capsule_vo::VoConfig;
use clap::{Args, ValueEnum};

use crate::stream::write_poses_tum;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Method {
    /// The EKF over the magnetic fits and the VO's rotation and direction (`ekf-vo`, the most
    /// accurate method measured: models/README.md).
    Ekf,
    /// The geometric VO alone: essential matrix + recovered pose per keyframe step, each step's
    /// length from the magnetic Kalman filter (monocular VO sees no scale).
    Geometric,
}

#[derive(Debug, Args)]
pub struct VoArgs {
    /// Session file (MCAP, as `capsule simulate` or the fusion service's recorder writes).
    session: PathBuf,
    /// Output trajectory (TUM: one pose per VO keyframe).
    #[arg(long)]
    out: PathBuf,
    /// Which estimate to write.
    #[arg(long, value_enum, default_value_t = Method::Ekf)]
    method: Method,
    /// Start at the recording's ground truth (simulated sessions) instead of the first valid
    /// magnetic fit, whose roll about the magnet's axis is unobservable.
    #[arg(long)]
    initial_pose_from_truth: bool,
}

fn rmse(truth: &[Pose], estimate: &[Pose], relation: PoseRelation) -> Option<f64> {
    let errors = absolute_errors(truth, estimate, relation, Alignment::None).ok()?;
    ErrorStats::from_errors(&errors).map(|s| s.rmse).ok()
}

pub fn run(args: VoArgs) -> anyhow::Result<()> {
    let track =
        vo_track(&args.session, &VoConfig::default(), &DEFAULT_CLASSICAL_VO_NOISE, args.initial_pose_from_truth)
            .with_context(|| format!("visual odometry over {}", args.session.display()))?;
    let chosen: Vec<(u64, Pose)> =
        track.poses.iter().map(|(t, vo, ekf, _)| (*t, if args.method == Method::Ekf { *ekf } else { *vo })).collect();
    write_poses_tum(&args.out, &chosen)?;
    let r = &track.run;
    println!(
        "{}: {} frames, {} keyframe steps, {} losses, {} undecodable; VO {:.1} ms a frame; started at the {} pose",
        args.session.display(),
        r.frames,
        r.steps,
        r.losses,
        r.undecodable,
        1e3 * r.vo_seconds / r.frames.max(1) as f64,
        track.initial
    );
    let with_truth: Vec<_> = track.poses.iter().filter_map(|(_, vo, ekf, t)| t.map(|t| (t, *vo, *ekf))).collect();
    if with_truth.len() >= 2 {
        let truth: Vec<Pose> = with_truth.iter().map(|p| p.0).collect();
        for (name, estimate) in [
            ("vo (geometric, magnetic scale)", with_truth.iter().map(|p| p.1).collect::<Vec<_>>()),
            ("ekf-vo", with_truth.iter().map(|p| p.2).collect()),
        ] {
            let t = rmse(&truth, &estimate, PoseRelation::TranslationPart).unwrap_or(f64::NAN);
            let rot = rmse(&truth, &estimate, PoseRelation::RotationAngleDeg).unwrap_or(f64::NAN);
            println!("  {name:<32} ATE {:.3} mm, {rot:.2} deg over {} keyframes", t * 1e3, truth.len());
        }
        if track.initial == "magnetic" {
            println!(
                "  (started at a magnetic fit: the roll about the magnet's axis is unobservable, so the rotation error \
                 includes the initial roll; --initial-pose-from-truth removes it)"
            );
        }
    }
    println!("wrote {} ({} poses, {:?})", args.out.display(), chosen.len(), args.method);
    Ok(())
}
