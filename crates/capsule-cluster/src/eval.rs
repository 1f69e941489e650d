//! Summaries of a run: absolute trajectory error against the ground truth, and latency
//! percentiles.

use std::time::Duration;

use capsule_geometry::{Alignment, ErrorStats, Pose, PoseRelation, absolute_errors, tilt_roll_errors_deg};
use capsule_proto::v1;
use capsule_record::pose_from_proto;

/// Absolute trajectory error of an estimate (no alignment: every estimate lives in the world
/// frame of the sensor array, and the session's initial pose is shared).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ate {
    /// Translation RMSE, metres.
    pub translation_rmse_m: f64,
    /// Rotation-angle RMSE, degrees.
    pub rotation_rmse_deg: f64,
    /// Poses compared.
    pub count: usize,
}

/// The ATE of `estimate` (timestamp ns, camera -> world) against `truth_at`, which gives the
/// exact pose at a timestamp; `None` when no estimate has a truth.
pub fn ate(estimate: &[(u64, Pose)], truth_at: impl Fn(u64) -> Option<Pose>) -> Option<Ate> {
    let (truth, est): (Vec<Pose>, Vec<Pose>) = estimate.iter().filter_map(|(t, p)| Some((truth_at(*t)?, *p))).unzip();
    if truth.is_empty() {
        return None;
    }
    let trans = absolute_errors(&truth, &est, PoseRelation::TranslationPart, Alignment::None).ok()?;
    let rot = absolute_errors(&truth, &est, PoseRelation::RotationAngleDeg, Alignment::None).ok()?;
    Some(Ate {
        translation_rmse_m: ErrorStats::from_errors(&trans).ok()?.rmse,
        rotation_rmse_deg: ErrorStats::from_errors(&rot).ok()?.rmse,
        count: truth.len(),
    })
}

/// The rotation error of `estimate` split about the magnet's axis (`axis_in_camera`: the
/// hand-eye's `camera_from_magnet` rotation applied to +z): RMSE of the tilt (the axis' direction,
/// which every 5-DoF magnetic fit observes) and of the roll (the turn about it, which magnetics
/// cannot observe: only an initial pose, continuity or vision carry it), degrees.
pub fn tilt_roll(
    estimate: &[(u64, Pose)],
    truth_at: impl Fn(u64) -> Option<Pose>,
    axis_in_camera: &nalgebra::Unit<nalgebra::Vector3<f64>>,
) -> Option<(f64, f64)> {
    let (truth, est): (Vec<Pose>, Vec<Pose>) = estimate.iter().filter_map(|(t, p)| Some((truth_at(*t)?, *p))).unzip();
    let errors = tilt_roll_errors_deg(&truth, &est, axis_in_camera).ok()?;
    let tilt: Vec<f64> = errors.iter().map(|e| e.0).collect();
    let roll: Vec<f64> = errors.iter().map(|e| e.1).collect();
    Some((ErrorStats::from_errors(&tilt).ok()?.rmse, ErrorStats::from_errors(&roll).ok()?.rmse))
}

/// The poses of the keyframe estimates of `estimates` (those carrying a valid pose), by
/// timestamp, ns; for a timestamp given twice, the later estimate. Estimates of the frames
/// between keyframes (a fusion service answering every frame) repeat the latest keyframe's
/// pose and are left out.
pub fn poses_of<'a>(estimates: impl IntoIterator<Item = &'a v1::PoseEstimate>) -> Vec<(u64, Pose)> {
    let mut out: Vec<(u64, Pose)> = Vec::new();
    for e in estimates {
        if e.error.is_some() || !e.keyframe {
            continue;
        }
        let Some(pose) = e.pose.as_ref().and_then(pose_from_proto) else { continue };
        match out.last_mut() {
            Some(last) if last.0 == e.timestamp_ns => *last = (e.timestamp_ns, pose),
            Some(last) if last.0 > e.timestamp_ns => {}
            _ => out.push((e.timestamp_ns, pose)),
        }
    }
    out
}

/// Latency percentiles (nearest rank) of a set of durations.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LatencyStats {
    pub p50: Duration,
    pub p99: Duration,
    pub max: Duration,
    pub mean: Duration,
    pub count: usize,
}

impl LatencyStats {
    /// `None` for an empty set.
    pub fn of(latencies: &[Duration]) -> Option<Self> {
        if latencies.is_empty() {
            return None;
        }
        let mut sorted = latencies.to_vec();
        sorted.sort();
        let rank = |q: f64| sorted[((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1];
        let total: Duration = sorted.iter().sum();
        Some(Self {
            p50: rank(0.50),
            p99: rank(0.99),
            max: sorted[sorted.len() - 1],
            mean: total / sorted.len() as u32,
            count: sorted.len(),
        })
    }
}

/// Milliseconds, for printing.
pub fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn percentiles_by_nearest_rank() {
        let l: Vec<Duration> = (1..=100).map(Duration::from_millis).collect();
        let s = LatencyStats::of(&l).unwrap();
        assert_eq!(
            (s.p50, s.p99, s.max, s.count),
            (Duration::from_millis(50), Duration::from_millis(99), Duration::from_millis(100), 100)
        );
        assert_eq!(LatencyStats::of(&[Duration::from_millis(7)]).unwrap().p99, Duration::from_millis(7));
        assert!(LatencyStats::of(&[]).is_none());
    }

    #[test]
    fn ate_of_a_shifted_trajectory_is_the_shift() {
        let truth = |t: u64| Some(Pose::translation(t as f64 * 0.001, 0.0, 0.0));
        let est: Vec<(u64, Pose)> = (0..10).map(|t| (t, Pose::translation(t as f64 * 0.001, 0.002, 0.0))).collect();
        let a = ate(&est, truth).unwrap();
        assert!((a.translation_rmse_m - 0.002).abs() < 1e-12);
        assert!(a.rotation_rmse_deg.abs() < 1e-9);
        assert_eq!(a.count, 10);
        assert!(ate(&est, |_| None).is_none());
    }
}
