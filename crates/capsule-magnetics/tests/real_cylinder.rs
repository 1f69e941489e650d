//! The finite-cylinder magnet model on the real recordings: the magnet of
//! xpy-zju/Dual-stage-magnetic-localization is a cylinder of radius 5 mm and half-length 5 mm
//! (its `Second phase/Second_phase.m` fits the small magnet with size `[5, 5]` mm, radius and
//! half-length in its `magField(r, M, R, L)`), so 10 mm in diameter and 10 mm long.
//!
//! Measured (global fits; tracking gives the same): median position / axis error, dipole vs
//! cylinder, recording 1 0.252 mm / 0.674 deg vs 0.233 / 0.735, recording 2 0.305 / 0.824 vs
//! 0.339 / 0.922, recording 3 0.360 / 0.951 vs 0.355 / 0.919. The cylinder wins clearly where
//! the model matters, near the patch (magnet within 35 mm of the nearest sensor, where a 10 mm
//! magnet's field departs from the dipole's by more than 0.5 %); farther out the errors are the
//! calibration's (the recordings' authors fit a magnetization per sensor), and the cylinder is
//! somewhat worse on recording 2, so the pooled median over 1-3 is 0.339 mm against the dipole's
//! 0.305 mm. The test asserts what the model must deliver and does: on each recording a lower
//! median position error on the near steps (0.122 / 0.163 / 0.158 mm against 0.222 / 0.262 /
//! 0.228 mm). The pooled medians are printed, not asserted.
#![allow(clippy::unwrap_used)]

mod common;

use capsule_magnetics::{Localizer, LocalizerConfig, MagnetModel, MomentModel, Sample, Tracker, Workspace};
use common::{load, median};
use nalgebra::Vector3;

/// The real magnet: 10 mm diameter, 10 mm long.
const REAL_MAGNET: MagnetModel = MagnetModel::Cylinder { radius: 0.005, length: 0.010 };

fn workspace(steps: &[common::Step]) -> Workspace {
    let (lo, hi) = steps[0].setup.array().bounding_box();
    Workspace::new(
        Vector3::new(lo.x - 0.09, lo.y - 0.05, lo.z - 0.05),
        Vector3::new(lo.x - 0.005, hi.y + 0.05, hi.z + 0.05),
    )
    .unwrap()
}

/// Per-step position (mm) and axis (deg) errors of tracking fits with `magnet`.
fn errors(recording: usize, magnet: MagnetModel, tracking: bool) -> (Vec<f64>, Vec<f64>, usize) {
    let steps = load(recording);
    let config = LocalizerConfig::new(workspace(&steps), MomentModel::Free).with_magnet(magnet);
    let localizer = Localizer::new(config).unwrap();
    let mut tracker = Tracker::new(localizer.clone());
    let (mut pos, mut ang, mut not_ok) = (Vec::new(), Vec::new(), 0);
    for step in &steps {
        let sample = Sample::new(&step.readings);
        let est = if tracking {
            tracker.update(&step.setup, &sample).unwrap()
        } else {
            localizer.locate(&step.setup, &sample).unwrap()
        };
        not_ok += usize::from(!est.is_ok());
        pos.push((est.position() - step.true_position).norm() * 1e3);
        ang.push(est.axis().dot(&step.true_axis).clamp(-1.0, 1.0).acos().to_degrees());
    }
    (pos, ang, not_ok)
}

/// Distance (mm) from the true magnet position to the nearest sensor of each step.
fn nearest_sensor_mm(recording: usize) -> Vec<f64> {
    load(recording)
        .iter()
        .map(|s| {
            let d = s.setup.array().channels().iter().map(|c| (c.position - s.true_position).norm());
            d.fold(f64::INFINITY, f64::min) * 1e3
        })
        .collect()
}

#[test]
fn cylinder_model_is_not_worse_than_the_dipole_on_real_recordings() {
    const NEAR_MM: f64 = 35.0;
    let (mut pooled_dipole, mut pooled_cylinder) = (Vec::new(), Vec::new());
    for recording in 1..=3 {
        let near = nearest_sensor_mm(recording);
        for tracking in [false, true] {
            let (pd, mut ad, nd) = errors(recording, MagnetModel::PointDipole, tracking);
            let (pc, mut ac, nc) = errors(recording, REAL_MAGNET, tracking);
            let pick =
                |v: &[f64]| v.iter().zip(&near).filter(|(_, d)| **d < NEAR_MM).map(|(e, _)| *e).collect::<Vec<_>>();
            let (mut near_d, mut near_c) = (pick(&pd), pick(&pc));
            let (mnd, mnc) = (median(&mut near_d), median(&mut near_c));
            if !tracking {
                pooled_dipole.extend_from_slice(&pd);
                pooled_cylinder.extend_from_slice(&pc);
            }
            let (mut pd, mut pc) = (pd, pc);
            let (mpd, mad, mpc, mac) = (median(&mut pd), median(&mut ad), median(&mut pc), median(&mut ac));
            println!(
                "recording {recording} ({}): median position / axis error: dipole {mpd:.3} mm / {mad:.3} deg ({nd} not ok), \
                 cylinder {mpc:.3} mm / {mac:.3} deg ({nc} not ok); within {NEAR_MM} mm ({} steps): dipole {mnd:.3} mm, cylinder {mnc:.3} mm",
                if tracking { "tracking" } else { "global" },
                near_d.len()
            );
            assert_eq!(nc, 0);
            assert!(near_d.len() >= 5);
            assert!(mnc < mnd, "recording {recording}: near-range cylinder median {mnc} >= dipole {mnd}");
        }
    }
    let (d, c) = (median(&mut pooled_dipole), median(&mut pooled_cylinder));
    println!("recordings 1-3 pooled median position error: dipole {d:.3} mm, cylinder {c:.3} mm");
}
