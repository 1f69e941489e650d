//! Trajectory alignment (Umeyama) and error metrics (APE/ATE and RPE), with evo's semantics.

use nalgebra::{Matrix3, Rotation3, Translation3, Unit, UnitQuaternion, Vector3};

use crate::se3::{Pose, rotation_angle};

/// Which part of a pose error a metric measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PoseRelation {
    /// Norm of the translation of the error transform, metres (evo's `trans_part`).
    TranslationPart,
    /// Rotation angle of the error transform, degrees (evo's `angle_deg`).
    RotationAngleDeg,
    /// Rotation angle of the error transform, radians (evo's `angle_rad`).
    RotationAngleRad,
}

/// How the estimate is aligned to the reference before absolute errors are taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Alignment {
    None,
    /// Rotation and translation (Umeyama without scale; evo's `-a`).
    Se3,
    /// Rotation, translation and scale (Umeyama with scale; evo's `-a -s`).
    Sim3,
}

/// Why an alignment could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AlignError {
    #[error("alignment needs at least {needed} matched poses, got {got}")]
    TooFewPoints { needed: usize, got: usize },
    #[error(
        "alignment is degenerate: the {0} matched positions are (nearly) all on one line or one point, so the rotation is undetermined"
    )]
    Degenerate(usize),
    #[error("the reference and the estimate have different lengths ({0} and {1})")]
    LengthMismatch(usize, usize),
    #[error("relative error delta must be at least 1 pose, got {0}")]
    BadDelta(usize),
}

/// Why statistics could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StatsError {
    #[error("no errors to summarize")]
    Empty,
}

/// The similarity transform `p -> scale * rotation * p + translation` found by Umeyama.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sim3 {
    pub rotation: Rotation3<f64>,
    pub translation: Vector3<f64>,
    pub scale: f64,
}

/// Least-squares similarity (or rigid, if `with_scale` is false) transform taking the points
/// `source` onto `target` (S. Umeyama, IEEE TPAMI 13(4), 1991): minimizes
/// `sum |target_i - (c R source_i + t)|^2` with `R` a proper rotation.
pub fn align_umeyama(source: &[Vector3<f64>], target: &[Vector3<f64>], with_scale: bool) -> Result<Sim3, AlignError> {
    if source.len() != target.len() {
        return Err(AlignError::LengthMismatch(source.len(), target.len()));
    }
    let n = source.len();
    if n < 2 {
        return Err(AlignError::TooFewPoints { needed: 2, got: n });
    }
    let inv_n = 1.0 / n as f64;
    let mean_s = source.iter().sum::<Vector3<f64>>() * inv_n;
    let mean_t = target.iter().sum::<Vector3<f64>>() * inv_n;
    let mut cov = Matrix3::zeros();
    let mut var_s = 0.0;
    for (s, t) in source.iter().zip(target) {
        let ds = s - mean_s;
        cov += (t - mean_t) * ds.transpose();
        var_s += ds.norm_squared();
    }
    cov *= inv_n;
    var_s *= inv_n;
    if var_s <= f64::EPSILON * mean_s.norm_squared().max(1e-300) {
        return Err(AlignError::Degenerate(n));
    }
    let svd = cov.svd(true, true);
    // As evo: the rotation is determined only if the cross-covariance has rank >= 2 (points on a
    // line, or a reference that does not move, leave a free rotation about that line).
    let largest = svd.singular_values.max();
    let significant =
        svd.singular_values.iter().filter(|&&s| s > f64::EPSILON * largest.max(f64::MIN_POSITIVE) * 8.0).count();
    if largest.is_nan() || largest <= 0.0 || significant < 2 {
        return Err(AlignError::Degenerate(n));
    }
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(AlignError::Degenerate(n));
    };
    let mut s = Matrix3::identity();
    if u.determinant() * v_t.determinant() < 0.0 {
        s[(2, 2)] = -1.0;
    }
    let r = u * s * v_t;
    let scale = if with_scale { (Matrix3::from_diagonal(&svd.singular_values) * s).trace() / var_s } else { 1.0 };
    let translation = mean_t - r * mean_s * scale;
    Ok(Sim3 { rotation: Rotation3::from_matrix_unchecked(r), translation, scale })
}

fn aligned(estimate: &[Pose], reference: &[Pose], alignment: Alignment) -> Result<Vec<Pose>, AlignError> {
    let with_scale = match alignment {
        Alignment::None => return Ok(estimate.to_vec()),
        Alignment::Se3 => false,
        Alignment::Sim3 => true,
    };
    let src: Vec<Vector3<f64>> = estimate.iter().map(|p| p.translation.vector).collect();
    let dst: Vec<Vector3<f64>> = reference.iter().map(|p| p.translation.vector).collect();
    let sim = align_umeyama(&src, &dst, with_scale)?;
    let q = UnitQuaternion::from_rotation_matrix(&sim.rotation);
    Ok(estimate
        .iter()
        .map(|p| {
            Pose::from_parts(
                Translation3::from(sim.rotation * p.translation.vector * sim.scale + sim.translation),
                q * p.rotation,
            )
        })
        .collect())
}

fn error_of(e: &Pose, relation: PoseRelation) -> f64 {
    match relation {
        PoseRelation::TranslationPart => e.translation.vector.norm(),
        PoseRelation::RotationAngleDeg => rotation_angle(&e.rotation).to_degrees(),
        PoseRelation::RotationAngleRad => rotation_angle(&e.rotation),
    }
}

/// Absolute pose errors of matched poses (`reference[i]` and `estimate[i]` at the same time),
/// after aligning the estimate as asked: for each pair, the chosen part of
/// `reference^-1 * estimate`.
pub fn absolute_errors(
    reference: &[Pose],
    estimate: &[Pose],
    relation: PoseRelation,
    alignment: Alignment,
) -> Result<Vec<f64>, AlignError> {
    if reference.len() != estimate.len() {
        return Err(AlignError::LengthMismatch(reference.len(), estimate.len()));
    }
    let estimate = aligned(estimate, reference, alignment)?;
    Ok(reference.iter().zip(&estimate).map(|(r, e)| error_of(&(r.inverse() * e), relation)).collect())
}

/// Relative pose errors over `delta` poses (evo's `--delta N --delta_unit f`, consecutive
/// pairs of the indices `0, delta, 2 delta, ...`): for each pair `(i, j)`, the chosen part of
/// `(ref_i^-1 ref_j)^-1 (est_i^-1 est_j)`.
pub fn relative_errors(
    reference: &[Pose],
    estimate: &[Pose],
    delta: usize,
    relation: PoseRelation,
) -> Result<Vec<f64>, AlignError> {
    if reference.len() != estimate.len() {
        return Err(AlignError::LengthMismatch(reference.len(), estimate.len()));
    }
    if delta == 0 {
        return Err(AlignError::BadDelta(delta));
    }
    if reference.len() <= delta {
        return Err(AlignError::TooFewPoints { needed: delta + 1, got: reference.len() });
    }
    let ids: Vec<usize> = (0..reference.len()).step_by(delta).collect();
    Ok(ids
        .windows(2)
        .map(|w| {
            let (i, j) = (w[0], w[1]);
            let ref_rel = reference[i].inverse() * reference[j];
            let est_rel = estimate[i].inverse() * estimate[j];
            error_of(&(ref_rel.inverse() * est_rel), relation)
        })
        .collect())
}

/// The rotation error of matched poses split about a body axis (swing-twist decomposition of
/// `reference^-1 * estimate`), degrees: `(tilt, roll)` per pair, where `tilt` is the angle
/// between the axis as the reference and as the estimate point it in the world, and `roll` the
/// remaining turn about the axis, in `[0, 180]`.
///
/// What it is for: a 5-DoF magnetic fit observes the magnet's axis but not the turn about it,
/// so with the axis `camera_from_magnet * e_z` the tilt is what magnetics can observe and the
/// roll is what only an initial pose, continuity or vision can supply.
pub fn tilt_roll_errors_deg(
    reference: &[Pose],
    estimate: &[Pose],
    axis: &Unit<Vector3<f64>>,
) -> Result<Vec<(f64, f64)>, AlignError> {
    if reference.len() != estimate.len() {
        return Err(AlignError::LengthMismatch(reference.len(), estimate.len()));
    }
    Ok(reference
        .iter()
        .zip(estimate)
        .map(|(r, e)| {
            let error = r.rotation.inverse() * e.rotation;
            let a = axis.into_inner();
            let tilt = (error * a).dot(&a).clamp(-1.0, 1.0).acos();
            // Twist: the error quaternion's vector part projected on the axis.
            let q = error.quaternion();
            let along = q.imag().dot(&a);
            let roll = 2.0 * along.abs().atan2(q.w.abs());
            (tilt.to_degrees(), roll.to_degrees())
        })
        .collect())
}

/// Summary statistics of a set of errors, as evo reports them (population standard deviation,
/// median averaging the two middle values of an even count).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ErrorStats {
    pub rmse: f64,
    pub mean: f64,
    pub median: f64,
    pub std: f64,
    pub min: f64,
    pub max: f64,
    pub sse: f64,
    pub count: usize,
}

impl ErrorStats {
    pub fn from_errors(errors: &[f64]) -> Result<Self, StatsError> {
        if errors.is_empty() {
            return Err(StatsError::Empty);
        }
        let n = errors.len() as f64;
        let sse: f64 = errors.iter().map(|e| e * e).sum();
        let mean = errors.iter().sum::<f64>() / n;
        let var = errors.iter().map(|e| (e - mean) * (e - mean)).sum::<f64>() / n;
        let mut sorted = errors.to_vec();
        sorted.sort_by(f64::total_cmp);
        let mid = sorted.len() / 2;
        let median = if sorted.len().is_multiple_of(2) { 0.5 * (sorted[mid - 1] + sorted[mid]) } else { sorted[mid] };
        Ok(Self {
            rmse: (sse / n).sqrt(),
            mean,
            median,
            std: var.sqrt(),
            min: sorted[0],
            max: sorted[sorted.len() - 1],
            sse,
            count: errors.len(),
        })
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn umeyama_recovers_a_known_similarity() {
        let src: Vec<Vector3<f64>> = (0..10)
            .map(|i| {
                let f = i as f64;
                Vector3::new(f.sin(), (1.3 * f).cos(), 0.1 * f)
            })
            .collect();
        let rot = Rotation3::from_euler_angles(0.3, -0.4, 2.0);
        let t = Vector3::new(1.0, -2.0, 0.5);
        let dst: Vec<Vector3<f64>> = src.iter().map(|p| rot * p * 2.5 + t).collect();
        let sim = align_umeyama(&src, &dst, true).unwrap();
        assert!((sim.scale - 2.5).abs() < 1e-12);
        let angle = rotation_angle(
            &(UnitQuaternion::from_rotation_matrix(&sim.rotation).inverse()
                * UnitQuaternion::from_rotation_matrix(&rot)),
        );
        assert!(angle < 1e-12, "{angle}");
        assert!((sim.translation - t).norm() < 1e-12);
    }

    #[test]
    fn umeyama_rejects_coincident_points() {
        let p = vec![Vector3::new(1.0, 1.0, 1.0); 5];
        assert!(matches!(align_umeyama(&p, &p, false), Err(AlignError::Degenerate(5))));
    }

    #[test]
    fn umeyama_rejects_collinear_and_stationary_points() {
        let line: Vec<Vector3<f64>> = (0..10).map(|i| Vector3::new(i as f64, 2.0 * i as f64, -(i as f64))).collect();
        let moved: Vec<Vector3<f64>> = line.iter().map(|p| p + Vector3::new(1.0, 0.0, 0.0)).collect();
        assert!(matches!(align_umeyama(&line, &moved, false), Err(AlignError::Degenerate(10))));
        let still = vec![Vector3::new(0.5, 0.5, 0.5); 10];
        let spread: Vec<Vector3<f64>> =
            (0..10).map(|i| Vector3::new((i as f64).sin(), (i as f64).cos(), 0.1 * i as f64)).collect();
        assert!(matches!(align_umeyama(&spread, &still, true), Err(AlignError::Degenerate(10))));
        // A planar, non-collinear set is enough (rank 2).
        let plane: Vec<Vector3<f64>> = (0..10).map(|i| Vector3::new((i as f64).sin(), (i as f64).cos(), 0.0)).collect();
        assert!(align_umeyama(&plane, &plane, false).is_ok());
    }

    #[test]
    fn relative_error_of_a_known_drift() {
        // The estimate moves 10% too far per step along x: each relative error is 0.1 m.
        let reference: Vec<Pose> = (0..5).map(|i| Pose::translation(i as f64, 0.0, 0.0)).collect();
        let estimate: Vec<Pose> = (0..5).map(|i| Pose::translation(1.1 * i as f64, 0.0, 0.0)).collect();
        let e = relative_errors(&reference, &estimate, 1, PoseRelation::TranslationPart).unwrap();
        assert_eq!(e.len(), 4);
        assert!(e.iter().all(|x| (x - 0.1).abs() < 1e-12), "{e:?}");
        let a = absolute_errors(&reference, &estimate, PoseRelation::TranslationPart, Alignment::None).unwrap();
        assert!((a[4] - 0.4).abs() < 1e-12);
        assert!(absolute_errors(&reference, &estimate[..4], PoseRelation::TranslationPart, Alignment::None).is_err());
    }

    #[test]
    fn stats_match_hand_computation() {
        let s = ErrorStats::from_errors(&[1.0, 2.0, 3.0, 4.0]).unwrap();
        assert_eq!(s.median, 2.5);
        assert_eq!(s.mean, 2.5);
        assert!((s.std - 1.25f64.sqrt()).abs() < 1e-15);
        assert!((s.rmse - 7.5f64.sqrt()).abs() < 1e-15);
        assert_eq!((s.min, s.max, s.sse, s.count), (1.0, 4.0, 30.0, 4));
        assert!(ErrorStats::from_errors(&[]).is_err());
    }

    #[test]
    fn relative_errors_of_identical_trajectories_vanish() {
        let poses: Vec<Pose> = (0..5).map(|i| Pose::translation(i as f64, 0.0, 0.0)).collect();
        let e = relative_errors(&poses, &poses, 2, PoseRelation::TranslationPart).unwrap();
        assert_eq!(e.len(), 2);
        assert!(e.iter().all(|&x| x < 1e-15));
        assert!(relative_errors(&poses, &poses, 0, PoseRelation::TranslationPart).is_err());
        assert!(relative_errors(&poses, &poses, 5, PoseRelation::TranslationPart).is_err());
    }

    #[test]
    fn tilt_and_roll_split_a_rotation_error_about_the_axis() {
        let axis = Vector3::z_axis();
        let reference = vec![Pose::identity(); 3];
        let roll = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.5);
        let tilt = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 0.2);
        let estimate = vec![
            Pose::from_parts(Translation3::identity(), roll),
            Pose::from_parts(Translation3::identity(), tilt),
            Pose::from_parts(Translation3::identity(), tilt * roll),
        ];
        let e = tilt_roll_errors_deg(&reference, &estimate, &axis).unwrap();
        assert!((e[0].0).abs() < 1e-9 && (e[0].1 - 0.5f64.to_degrees()).abs() < 1e-9);
        assert!((e[1].0 - 0.2f64.to_degrees()).abs() < 1e-9 && e[1].1.abs() < 1e-9);
        // Swing after twist: both parts come back.
        assert!((e[2].0 - 0.2f64.to_degrees()).abs() < 1e-9 && (e[2].1 - 0.5f64.to_degrees()).abs() < 1e-9);
        assert!(tilt_roll_errors_deg(&reference, &estimate[..1], &axis).is_err());
    }
}
