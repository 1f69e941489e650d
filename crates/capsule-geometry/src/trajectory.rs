//! Timestamped trajectories and their association by timestamp.

use crate::se3::Pose;

/// A pose with its time of validity, seconds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StampedPose {
    pub timestamp_s: f64,
    pub pose: Pose,
}

/// Why a list of poses is not a valid trajectory.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrajectoryError {
    #[error("pose {index}: timestamp {timestamp} is not finite")]
    NonFiniteTimestamp { index: usize, timestamp: f64 },
    #[error("pose {index}: timestamp {timestamp} s does not increase on the previous {previous} s")]
    NotIncreasing { index: usize, timestamp: f64, previous: f64 },
    #[error("pose {index}: position or orientation is not finite")]
    NonFinitePose { index: usize },
}

/// Poses ordered by strictly increasing timestamp.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Trajectory {
    poses: Vec<StampedPose>,
}

impl Trajectory {
    /// Validates and wraps `poses`: timestamps finite and strictly increasing, poses finite.
    pub fn new(poses: Vec<StampedPose>) -> Result<Self, TrajectoryError> {
        for (index, p) in poses.iter().enumerate() {
            if !p.timestamp_s.is_finite() {
                return Err(TrajectoryError::NonFiniteTimestamp { index, timestamp: p.timestamp_s });
            }
            let finite = p.pose.translation.vector.iter().all(|v| v.is_finite())
                && p.pose.rotation.coords.iter().all(|v| v.is_finite());
            if !finite {
                return Err(TrajectoryError::NonFinitePose { index });
            }
            if index > 0 && p.timestamp_s <= poses[index - 1].timestamp_s {
                return Err(TrajectoryError::NotIncreasing {
                    index,
                    timestamp: p.timestamp_s,
                    previous: poses[index - 1].timestamp_s,
                });
            }
        }
        Ok(Self { poses })
    }

    pub fn poses(&self) -> &[StampedPose] {
        &self.poses
    }

    pub fn len(&self) -> usize {
        self.poses.len()
    }

    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }

    /// Index of the pose nearest in time to `t` (the earlier one on a tie), if any.
    pub fn nearest_index(&self, t: f64) -> Option<usize> {
        if self.poses.is_empty() {
            return None;
        }
        let after = self.poses.partition_point(|p| p.timestamp_s < t);
        if after == 0 {
            return Some(0);
        }
        if after == self.poses.len() {
            return Some(after - 1);
        }
        let before_gap = t - self.poses[after - 1].timestamp_s;
        let after_gap = self.poses[after].timestamp_s - t;
        Some(if after_gap < before_gap { after } else { after - 1 })
    }
}

/// Why two trajectories could not be associated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AssociateError {
    #[error("no pose pairs within {max_diff_s} s of each other: check that both trajectories use the same clock")]
    NoMatches { max_diff_s: f64 },
    #[error("max_diff must be finite and non-negative, got {0}")]
    BadMaxDiff(f64),
}

/// Pairs poses of `reference` and `estimate` whose timestamps differ by at most `max_diff_s`,
/// in the way evo does: every pose of the shorter trajectory (the estimate when both have the
/// same length) is paired with the nearest-in-time pose of the other, if near enough.
/// Returns the pairs in the shorter trajectory's order, as `(reference, estimate)`.
pub fn associate(
    reference: &Trajectory,
    estimate: &Trajectory,
    max_diff_s: f64,
) -> Result<Vec<(StampedPose, StampedPose)>, AssociateError> {
    if !max_diff_s.is_finite() || max_diff_s < 0.0 {
        return Err(AssociateError::BadMaxDiff(max_diff_s));
    }
    let estimate_is_shorter = estimate.len() <= reference.len();
    let (short, long) = if estimate_is_shorter { (estimate, reference) } else { (reference, estimate) };
    let mut pairs = Vec::with_capacity(short.len());
    for s in short.poses() {
        let Some(i) = long.nearest_index(s.timestamp_s) else { break };
        let l = long.poses()[i];
        if (l.timestamp_s - s.timestamp_s).abs() <= max_diff_s {
            pairs.push(if estimate_is_shorter { (l, *s) } else { (*s, l) });
        }
    }
    if pairs.is_empty() {
        return Err(AssociateError::NoMatches { max_diff_s });
    }
    Ok(pairs)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn traj(ts: &[f64]) -> Trajectory {
        Trajectory::new(
            ts.iter().map(|&t| StampedPose { timestamp_s: t, pose: Pose::translation(t, 0.0, 0.0) }).collect(),
        )
        .unwrap()
    }

    #[test]
    fn rejects_unordered_timestamps() {
        let poses = vec![
            StampedPose { timestamp_s: 1.0, pose: Pose::identity() },
            StampedPose { timestamp_s: 1.0, pose: Pose::identity() },
        ];
        assert!(matches!(Trajectory::new(poses), Err(TrajectoryError::NotIncreasing { index: 1, .. })));
    }

    #[test]
    fn nearest_prefers_earlier_on_tie() {
        let t = traj(&[0.0, 1.0, 2.0]);
        assert_eq!(t.nearest_index(0.5), Some(0));
        assert_eq!(t.nearest_index(0.6), Some(1));
        assert_eq!(t.nearest_index(-5.0), Some(0));
        assert_eq!(t.nearest_index(9.0), Some(2));
    }

    #[test]
    fn associates_within_max_diff_only() {
        let reference = traj(&[0.0, 0.1, 0.2, 0.3]);
        let estimate = traj(&[0.005, 0.2, 0.9]);
        let pairs = associate(&reference, &estimate, 0.01).unwrap();
        let stamps: Vec<(f64, f64)> = pairs.iter().map(|(r, e)| (r.timestamp_s, e.timestamp_s)).collect();
        assert_eq!(stamps, vec![(0.0, 0.005), (0.2, 0.2)]);
        assert!(matches!(associate(&reference, &traj(&[5.0]), 0.01), Err(AssociateError::NoMatches { .. })));
    }
}
