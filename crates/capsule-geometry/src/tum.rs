//! TUM RGB-D trajectory files: one pose per line, `timestamp x y z qx qy qz qw`
//! (seconds, metres, unit quaternion in TUM's x-y-z-w order), `#` starts a comment line.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use nalgebra::{Translation3, Vector3};

use crate::se3::{Pose, quat_from_tum, quat_to_tum};
use crate::trajectory::{StampedPose, Trajectory, TrajectoryError};

/// How far a quaternion's norm may stray from 1 before the line is rejected as corrupt
/// (values written with 6+ decimals stay far inside this).
const QUATERNION_NORM_TOLERANCE: f64 = 1e-2;

/// Largest position coordinate accepted, metres: far beyond any trajectory, small enough that
/// squares and sums of squares never overflow.
const MAX_COORDINATE_M: f64 = 1e12;

/// An error reading a TUM file; its message names the file and, where it applies, the line.
#[derive(Debug, thiserror::Error)]
pub enum TumError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}:{line}: {reason}")]
    Malformed { path: PathBuf, line: usize, reason: String },
    #[error("{path}: no poses (a TUM file has one `timestamp x y z qx qy qz qw` line per pose)")]
    Empty { path: PathBuf },
    #[error("{path}: larger than {limit} bytes, the most a TUM file may hold")]
    TooLarge { path: PathBuf, limit: u64 },
}

/// Largest TUM file read, bytes: about 25 million poses, a day at 300 Hz. Bounds memory for any
/// input, including devices and pipes that never end.
pub const MAX_TUM_BYTES: u64 = 2 << 30;

/// Reads and validates a TUM trajectory file.
pub fn read_tum(path: &Path) -> Result<Trajectory, TumError> {
    use std::io::Read as _;
    let io = |source| TumError::Io { path: path.to_owned(), source };
    let file = std::fs::File::open(path).map_err(io)?;
    let mut text = String::new();
    let read = file.take(MAX_TUM_BYTES + 1).read_to_string(&mut text).map_err(io)?;
    if read as u64 > MAX_TUM_BYTES {
        return Err(TumError::TooLarge { path: path.to_owned(), limit: MAX_TUM_BYTES });
    }
    read_tum_str(&text, path)
}

/// Parses TUM text; `path` only names the source in errors.
pub fn read_tum_str(text: &str, path: &Path) -> Result<Trajectory, TumError> {
    let malformed = |line: usize, reason: String| TumError::Malformed { path: path.to_owned(), line, reason };
    let mut poses: Vec<StampedPose> = Vec::new();
    let mut lines_of_poses = Vec::new();
    for (index, raw) in text.lines().enumerate() {
        let line_no = index + 1;
        let line = raw.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut values = [0.0f64; 8];
        let mut count = 0;
        for token in line.split(|c: char| c.is_whitespace() || c == ',').filter(|t| !t.is_empty()) {
            if count == 8 {
                count += 1;
                break;
            }
            values[count] =
                token.parse::<f64>().map_err(|_| malformed(line_no, format!("`{token}` is not a number")))?;
            count += 1;
        }
        if count != 8 {
            let found = if count > 8 { "more than 8".to_string() } else { count.to_string() };
            return Err(malformed(line_no, format!("expected 8 numbers (timestamp x y z qx qy qz qw), found {found}")));
        }
        if let Some(bad) = values.iter().find(|v| !v.is_finite()) {
            return Err(malformed(line_no, format!("value {bad} is not finite")));
        }
        if let Some(bad) = values[1..4].iter().find(|v| v.abs() > MAX_COORDINATE_M) {
            return Err(malformed(line_no, format!("position {bad} m is beyond {MAX_COORDINATE_M:e} m")));
        }
        let [t, x, y, z, qx, qy, qz, qw] = values;
        let norm = (qx * qx + qy * qy + qz * qz + qw * qw).sqrt();
        if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
            return Err(malformed(line_no, format!("quaternion (qx qy qz qw) has norm {norm:.6}, expected 1")));
        }
        let rotation =
            quat_from_tum(qx, qy, qz, qw).ok_or_else(|| malformed(line_no, "quaternion is zero".to_string()))?;
        poses.push(StampedPose {
            timestamp_s: t,
            pose: Pose::from_parts(Translation3::from(Vector3::new(x, y, z)), rotation),
        });
        lines_of_poses.push(line_no);
    }
    if poses.is_empty() {
        return Err(TumError::Empty { path: path.to_owned() });
    }
    Trajectory::new(poses).map_err(|e| {
        let (index, reason) = match &e {
            TrajectoryError::NotIncreasing { index, timestamp, previous } => {
                (*index, format!("timestamp {timestamp} does not increase on the previous line's {previous}"))
            }
            TrajectoryError::NonFiniteTimestamp { index, .. } | TrajectoryError::NonFinitePose { index } => {
                (*index, e.to_string())
            }
        };
        malformed(lines_of_poses[index], reason)
    })
}

/// Writes a trajectory in TUM format with 9 decimals: nanometres, and nanoseconds for session
/// clocks (Unix-epoch seconds keep only about a microsecond in an `f64`).
pub fn write_tum(trajectory: &Trajectory, path: &Path) -> std::io::Result<()> {
    let mut out = String::with_capacity(trajectory.len() * 96);
    for p in trajectory.poses() {
        let t = p.pose.translation.vector;
        let [qx, qy, qz, qw] = quat_to_tum(&p.pose.rotation);
        // Writing to a String cannot fail.
        let _ = writeln!(
            out,
            "{:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}",
            p.timestamp_s, t.x, t.y, t.z, qx, qy, qz, qw
        );
    }
    std::fs::write(path, out)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn parse(text: &str) -> Result<Trajectory, TumError> {
        read_tum_str(text, Path::new("t.tum"))
    }

    #[test]
    fn parses_comments_and_blank_lines() {
        let t = parse("# header\n\n0.0 1 2 3 0 0 0 1\n0.1 1 2 3 0 0 0 1\n").unwrap();
        assert_eq!(t.len(), 2);
    }

    #[test]
    fn errors_name_file_and_line() {
        let cases = [
            ("0 1 2 3 0 0 0 1\n0.1 1 2 3 0 0\n", "t.tum:2: expected 8 numbers (timestamp x y z qx qy qz qw), found 6"),
            ("0 1 2 x 0 0 0 1\n", "t.tum:1: `x` is not a number"),
            ("0 1 2 3 0 0 0 1 9\n", "t.tum:1: expected 8 numbers (timestamp x y z qx qy qz qw), found more than 8"),
            ("0 1 2 3 0 0 0 2\n", "t.tum:1: quaternion (qx qy qz qw) has norm 2.000000, expected 1"),
            ("0 1 2 NaN 0 0 0 1\n", "t.tum:1: value NaN is not finite"),
            (
                "# c\n1 1 2 3 0 0 0 1\n\n0.5 1 2 3 0 0 0 1\n",
                "t.tum:4: timestamp 0.5 does not increase on the previous line's 1",
            ),
            ("# only a comment\n", "t.tum: no poses (a TUM file has one `timestamp x y z qx qy qz qw` line per pose)"),
        ];
        for (text, want) in cases {
            assert_eq!(parse(text).unwrap_err().to_string(), want);
        }
    }

    #[test]
    fn write_then_read_round_trips() {
        let t = parse("0.0 1 2 3 0 0 0.6 0.8\n0.25 -1 0.5 3 0.5 0.5 0.5 0.5\n").unwrap();
        let dir = std::env::temp_dir().join(format!("capsule-geometry-tum-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("t.tum");
        write_tum(&t, &path).unwrap();
        let back = read_tum(&path).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
        for (a, b) in t.poses().iter().zip(back.poses()) {
            assert!((a.timestamp_s - b.timestamp_s).abs() < 1e-9);
            assert!((a.pose.translation.vector - b.pose.translation.vector).norm() < 1e-9);
            assert!(a.pose.rotation.angle_to(&b.pose.rotation) < 1e-8);
        }
    }
}
