//! Real recordings: 16 three-axis magnetometers on a flexible patch, OptiTrack ground truth.
//! Targets: median position error <= 0.5 mm, max <= 1.5 mm, median axis error <= 2 degrees.
#![allow(clippy::unwrap_used)]

mod common;

use capsule_magnetics::{Localizer, LocalizerConfig, MomentModel, Sample, Tracker, Workspace};
use common::{load, median};
use nalgebra::Vector3;

/// The patch lies near the plane x = 600.7 mm with the magnet on its -x side; the workspace
/// is that side of the patch: 5-90 mm from its plane, within 50 mm of its extent laterally.
fn workspace(steps: &[common::Step]) -> Workspace {
    let (lo, hi) = steps[0].setup.array().bounding_box();
    Workspace::new(
        Vector3::new(lo.x - 0.09, lo.y - 0.05, lo.z - 0.05),
        Vector3::new(lo.x - 0.005, hi.y + 0.05, hi.z + 0.05),
    )
    .unwrap()
}

fn evaluate(recording: usize, tracking: bool) -> (f64, f64, f64, usize) {
    let steps = load(recording);
    let localizer = Localizer::new(LocalizerConfig::new(workspace(&steps), MomentModel::Free)).unwrap();
    let mut tracker = Tracker::new(localizer.clone());
    let mut pos = Vec::new();
    let mut ang = Vec::new();
    let mut not_ok = 0;
    for step in &steps {
        let sample = Sample::new(&step.readings);
        let est = if tracking {
            tracker.update(&step.setup, &sample).unwrap()
        } else {
            localizer.locate(&step.setup, &sample).unwrap()
        };
        if !est.is_ok() {
            not_ok += 1;
            eprintln!("recording {recording}: status {:?} rel {:.3}", est.status, est.relative_residual);
        }
        pos.push((est.position() - step.true_position).norm() * 1e3);
        ang.push(est.axis().dot(&step.true_axis).clamp(-1.0, 1.0).acos().to_degrees());
    }
    let max = pos.iter().copied().fold(0.0, f64::max);
    (median(&mut pos), max, median(&mut ang), not_ok)
}

#[test]
fn real_recordings_meet_targets() {
    for recording in 1..=3 {
        for tracking in [false, true] {
            let (med, max, med_ang, not_ok) = evaluate(recording, tracking);
            println!(
                "recording {recording} ({}): median position error {med:.3} mm, max {max:.3} mm, median axis error {med_ang:.3} deg, {not_ok} not ok",
                if tracking { "tracking" } else { "global" }
            );
            assert!(med <= 0.5, "median {med}");
            assert!(max <= 1.5, "max {max}");
            assert!(med_ang <= 2.0, "axis {med_ang}");
            assert_eq!(not_ok, 0);
        }
    }
}
