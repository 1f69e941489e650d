//! Two-view geometry of a calibrated camera: the essential matrix by the normalized 8-point
//! algorithm (Hartley) inside RANSAC, and the relative pose recovered from it as OpenCV's
//! `recoverPose` does.
//!
//! Conventions (OpenCV's): a point `X1` in the first camera's frame is `X2 = R X1 + t` in the
//! second's; `E = [t]x R` and `x2^T E x1 = 0` for normalized image points `x = K^-1 (u, v, 1)`.
//! Only the direction of `t` is observable; [`RelativePose::second_in_first`] gives the second
//! camera's pose in the first camera's frame with a caller-supplied translation norm.

use nalgebra::{
    Isometry3, Matrix3, Point2, Rotation3, SMatrix, SVector, Translation3, Unit, UnitQuaternion, Vector2, Vector3,
};

use crate::error::{Result, VoError};
use crate::rng::XorShift64;

/// A pinhole camera's intrinsics, pixels. Image points must be undistorted before they are
/// used here.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Intrinsics {
    /// Focal length along x.
    pub fx: f64,
    /// Focal length along y.
    pub fy: f64,
    /// Principal point x.
    pub cx: f64,
    /// Principal point y.
    pub cy: f64,
}

impl Intrinsics {
    /// Checks the values: finite, focal lengths > 0.
    pub fn validate(&self) -> Result<()> {
        let finite = [self.fx, self.fy, self.cx, self.cy].iter().all(|v| v.is_finite());
        if !finite || self.fx <= 0.0 || self.fy <= 0.0 {
            return Err(VoError::InvalidParameter {
                name: "intrinsics",
                reason: format!("{self:?}: values must be finite and the focal lengths > 0"),
            });
        }
        Ok(())
    }

    /// The normalized image point `((u - cx) / fx, (v - cy) / fy)`.
    pub fn normalize(&self, p: Point2<f32>) -> Vector2<f64> {
        Vector2::new((f64::from(p.x) - self.cx) / self.fx, (f64::from(p.y) - self.cy) / self.fy)
    }

    /// The pixel of a normalized point.
    pub fn denormalize(&self, x: Vector2<f64>) -> Point2<f64> {
        Point2::new(x.x * self.fx + self.cx, x.y * self.fy + self.cy)
    }
}

/// RANSAC's parameters.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RansacParams {
    /// Inlier threshold on the Sampson distance, pixels (divided by the mean focal length
    /// in normalized coordinates, as OpenCV's `findEssentialMat`; default 1.0).
    pub threshold_px: f64,
    /// Probability that at least one sample is outlier-free, for the adaptive iteration
    /// count (default 0.999).
    pub confidence: f64,
    /// Iterations at most (default 2000).
    pub max_iterations: usize,
    /// Seed of the sampler: the same data and seed give the same answer (default 1).
    pub seed: u64,
    /// Correspondences per hypothesis, >= 8 (default 12: the 8-point algorithm on a minimal
    /// sample of noisy points is too unsteady; on the synthetic test scenes with 0.5 px noise
    /// and 30 % outliers, 8 left 2 of 30 scenes about 22 degrees off, 12 none above 1.3).
    pub sample_size: usize,
    /// Triangulated points count as in front only closer than this many baselines
    /// (OpenCV's `recoverPose` distance threshold, default 50). Slow motion in front of a
    /// near wall puts most points beyond 50 baselines: the VO raises it.
    pub max_depth_baselines: f64,
    /// Refit the best model on all its inliers (least-squares 8-point, kept if it has at
    /// least as many inliers), then refine the pose by Levenberg-Marquardt on the inliers'
    /// Sampson error (kept if it keeps at least as many inliers in front; default true).
    pub refine: bool,
}

impl Default for RansacParams {
    fn default() -> Self {
        Self {
            threshold_px: 1.0,
            confidence: 0.999,
            max_iterations: 2000,
            seed: 1,
            sample_size: 12,
            max_depth_baselines: 50.0,
            refine: true,
        }
    }
}

impl RansacParams {
    /// Checks the ranges.
    pub fn validate(&self) -> Result<()> {
        if !(self.threshold_px.is_finite() && self.threshold_px > 0.0) {
            return Err(VoError::InvalidParameter {
                name: "threshold_px",
                reason: format!("{} is not a finite value > 0", self.threshold_px),
            });
        }
        if !(self.confidence > 0.0 && self.confidence < 1.0) {
            return Err(VoError::InvalidParameter {
                name: "confidence",
                reason: format!("{} is not in (0, 1)", self.confidence),
            });
        }
        if !(8..=64).contains(&self.sample_size) {
            return Err(VoError::InvalidParameter {
                name: "sample_size",
                reason: format!("{} is not in 8..=64", self.sample_size),
            });
        }
        if self.max_depth_baselines.is_nan() || self.max_depth_baselines <= 0.0 {
            return Err(VoError::InvalidParameter {
                name: "max_depth_baselines",
                reason: format!("{} is not > 0", self.max_depth_baselines),
            });
        }
        if self.max_iterations == 0 {
            return Err(VoError::InvalidParameter { name: "max_iterations", reason: "0".into() });
        }
        Ok(())
    }
}

/// A relative pose estimated from correspondences.
#[derive(Debug, Clone, PartialEq)]
pub struct RelativePose {
    /// `R` of `X2 = R X1 + t`.
    pub rotation: Rotation3<f64>,
    /// The direction of `t` (unit norm).
    pub translation: Unit<Vector3<f64>>,
    /// The essential matrix (unit Frobenius norm).
    pub essential: Matrix3<f64>,
    /// Per correspondence: a RANSAC inlier that triangulates in front of both cameras with the
    /// chosen pose (OpenCV's `recoverPose` mask).
    pub inliers: Vec<bool>,
    /// RANSAC's inlier count (before the cheirality test).
    pub ransac_inliers: usize,
    /// Inliers in front of both cameras (`inliers`' true count).
    pub cheirality_inliers: usize,
    /// RANSAC iterations run.
    pub iterations: usize,
    /// First-order standard deviations (degrees, worst axis) of the rotation and of the
    /// translation direction from the inliers' Sampson residuals; NaN when undetermined. A
    /// large direction sigma flags a step whose translation the data hardly constrain.
    pub rotation_sigma_deg: f64,
    /// See `rotation_sigma_deg`.
    pub direction_sigma_deg: f64,
}

impl RelativePose {
    /// The second camera's pose in the first camera's frame (maps second-camera coordinates to
    /// first-camera ones: `(R^T, -R^T t)`), the translation scaled to norm `translation_norm`.
    pub fn second_in_first(&self, translation_norm: f64) -> Isometry3<f64> {
        let r_inv = self.rotation.inverse();
        let t = -(r_inv * self.translation.into_inner()) * translation_norm;
        Isometry3::from_parts(Translation3::from(t), UnitQuaternion::from_rotation_matrix(&r_inv))
    }
}

/// Hartley's normalization of 2-D points: the similarity that moves the centroid to the
/// origin and the mean distance to sqrt(2).
fn hartley(points: &[Vector2<f64>]) -> Result<Matrix3<f64>> {
    let n = points.len() as f64;
    let c = points.iter().fold(Vector2::zeros(), |a, p| a + p) / n;
    let d = points.iter().map(|p| (p - c).norm()).sum::<f64>() / n;
    if !(d.is_finite() && d > 1e-12) {
        return Err(VoError::Degenerate("all points coincide"));
    }
    let s = std::f64::consts::SQRT_2 / d;
    Ok(Matrix3::new(s, 0.0, -s * c.x, 0.0, s, -s * c.y, 0.0, 0.0, 1.0))
}

/// SVD of a 3x3 matrix with the singular values in descending order (columns of `U`, rows
/// of `V^T` permuted alike).
fn sorted_svd3(m: &Matrix3<f64>) -> Result<(Matrix3<f64>, Vector3<f64>, Matrix3<f64>)> {
    let svd = m.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
        return Err(VoError::Degenerate("SVD did not converge"));
    };
    let s = svd.singular_values;
    let mut idx = [0usize, 1, 2];
    idx.sort_by(|&a, &b| s[b].total_cmp(&s[a]));
    let mut u2 = Matrix3::zeros();
    let mut vt2 = Matrix3::zeros();
    let mut s2 = Vector3::zeros();
    for (k, &i) in idx.iter().enumerate() {
        u2.set_column(k, &u.column(i));
        vt2.set_row(k, &vt.row(i));
        s2[k] = s[i];
    }
    Ok((u2, s2, vt2))
}

/// The essential matrix of normalized correspondences (`x2^T E x1 = 0`) by the normalized
/// 8-point algorithm: Hartley's normalization, the least-squares null vector of the stacked
/// constraints, denormalized, projected onto the essential manifold (singular values
/// `(s, s, 0)`), scaled to unit Frobenius norm. At least 8 correspondences.
pub fn essential_eight_point(x1: &[Vector2<f64>], x2: &[Vector2<f64>]) -> Result<Matrix3<f64>> {
    if x1.len() != x2.len() {
        return Err(VoError::LengthMismatch { what: "8-point correspondences", a: x1.len(), b: x2.len() });
    }
    if x1.len() < 8 {
        return Err(VoError::TooFewPoints { what: "8-point essential matrix", got: x1.len(), need: 8 });
    }
    if x1.iter().chain(x2).any(|p| !(p.x.is_finite() && p.y.is_finite())) {
        return Err(VoError::NonFinite("correspondences"));
    }
    let t1 = hartley(x1)?;
    let t2 = hartley(x2)?;
    // The null vector by SVD of the stacked constraints (9 x 9: the minimal case padded with
    // zero rows; larger sets reduced to the triangular factor `R` of `A = QR`, which has A's
    // singular values); the normal equations `A^T A` would square the condition number,
    // too much for noisy minimal samples.
    let mut rows: Vec<SVector<f64, 9>> = Vec::with_capacity(x1.len());
    for (a, b) in x1.iter().zip(x2) {
        let p = t1 * Vector3::new(a.x, a.y, 1.0);
        let q = t2 * Vector3::new(b.x, b.y, 1.0);
        let row = SVector::<f64, 9>::from_column_slice(&[
            q.x * p.x,
            q.x * p.y,
            q.x,
            q.y * p.x,
            q.y * p.y,
            q.y,
            p.x,
            p.y,
            1.0,
        ]);
        rows.push(row);
    }
    let square = if rows.len() <= 9 {
        let mut m = SMatrix::<f64, 9, 9>::zeros();
        for (i, r) in rows.iter().enumerate() {
            m.set_row(i, &r.transpose());
        }
        m
    } else {
        let a = nalgebra::DMatrix::from_fn(rows.len(), 9, |i, j| rows[i][j]);
        let r = a.qr().r();
        SMatrix::<f64, 9, 9>::from_fn(|i, j| if i < r.nrows() { r[(i, j)] } else { 0.0 })
    };
    let svd = square.svd(false, true);
    let Some(vt) = svd.v_t else {
        return Err(VoError::Degenerate("SVD of the 8-point system did not converge"));
    };
    let (k, _) = svd
        .singular_values
        .iter()
        .enumerate()
        .fold((0, f64::INFINITY), |best, (i, &v)| if v < best.1 { (i, v) } else { best });
    let e = vt.row(k).transpose();
    let en = Matrix3::new(e[0], e[1], e[2], e[3], e[4], e[5], e[6], e[7], e[8]);
    let raw = t2.transpose() * en * t1;
    let (u, s, vt) = sorted_svd3(&raw)?;
    let m = 0.5 * (s[0] + s[1]);
    let ess = u * Matrix3::from_diagonal(&Vector3::new(m, m, 0.0)) * vt;
    let norm = ess.norm();
    if !(norm.is_finite() && norm > 1e-300) {
        return Err(VoError::Degenerate("the 8-point system has no essential solution"));
    }
    Ok(ess / norm)
}

/// The squared Sampson distance of a normalized correspondence to `x2^T E x1 = 0`.
pub fn sampson_distance_sq(e: &Matrix3<f64>, x1: &Vector2<f64>, x2: &Vector2<f64>) -> f64 {
    let p = Vector3::new(x1.x, x1.y, 1.0);
    let q = Vector3::new(x2.x, x2.y, 1.0);
    let ep = e * p;
    let etq = e.transpose() * q;
    let c = q.dot(&ep);
    let den = ep.x * ep.x + ep.y * ep.y + etq.x * etq.x + etq.y * etq.y;
    if den > 0.0 { c * c / den } else { f64::INFINITY }
}

/// Inliers (into `mask`) and their count, and the MSAC score: the sum of the squared Sampson
/// distances truncated at the threshold (lower is better; more discriminating than the count
/// between models of equal support).
fn score(e: &Matrix3<f64>, x1: &[Vector2<f64>], x2: &[Vector2<f64>], thr2: f64, mask: &mut [bool]) -> (usize, f64) {
    let mut n = 0;
    let mut cost = 0.0;
    for ((m, a), b) in mask.iter_mut().zip(x1).zip(x2) {
        let d = sampson_distance_sq(e, a, b);
        *m = d < thr2;
        n += usize::from(*m);
        cost += d.min(thr2);
    }
    (n, cost)
}

/// RANSAC's iteration count for an inlier ratio `w` and 8-point samples.
fn adaptive_iterations(w: f64, sample: usize, confidence: f64, cap: usize) -> usize {
    let good = w.powi(sample as i32);
    if good >= 1.0 - 1e-12 {
        return 1;
    }
    if good <= 1e-300 {
        return cap;
    }
    let n = (1.0 - confidence).ln() / (1.0 - good).ln();
    if n.is_finite() { (n.ceil() as usize).clamp(1, cap) } else { cap }
}

/// The essential matrix by RANSAC over normalized correspondences; returns it, the inlier
/// mask and the iterations run.
pub fn ransac_essential(
    x1: &[Vector2<f64>],
    x2: &[Vector2<f64>],
    threshold_normalized: f64,
    params: &RansacParams,
) -> Result<(Matrix3<f64>, Vec<bool>, usize)> {
    params.validate()?;
    if x1.len() != x2.len() {
        return Err(VoError::LengthMismatch { what: "RANSAC correspondences", a: x1.len(), b: x2.len() });
    }
    let n = x1.len();
    if n < 8 {
        return Err(VoError::TooFewPoints { what: "RANSAC essential matrix", got: n, need: 8 });
    }
    if x1.iter().chain(x2).any(|p| !(p.x.is_finite() && p.y.is_finite())) {
        return Err(VoError::NonFinite("correspondences"));
    }
    let thr2 = threshold_normalized * threshold_normalized;
    // With fewer correspondences than `sample_size`, samples of all of them (at least 8).
    let sample_size = params.sample_size.min(n);
    let mut rng = XorShift64::new(params.seed);
    let mut sample = Vec::with_capacity(8);
    let (mut s1, mut s2) = (Vec::with_capacity(8), Vec::with_capacity(8));
    let mut mask = vec![false; n];
    let mut best_mask = vec![false; n];
    let mut best: Option<(Matrix3<f64>, usize, f64)> = None;
    let mut limit = params.max_iterations;
    let mut it = 0;
    while it < limit {
        it += 1;
        rng.sample_distinct(n, sample_size, &mut sample);
        s1.clear();
        s2.clear();
        s1.extend(sample.iter().map(|&i| x1[i]));
        s2.extend(sample.iter().map(|&i| x2[i]));
        let Ok(e) = essential_eight_point(&s1, &s2) else { continue };
        let (count, cost) = score(&e, x1, x2, thr2, &mut mask);
        if best.is_none_or(|(_, _, c)| cost < c) {
            let (mut e, mut count, mut cost) = (e, count, cost);
            std::mem::swap(&mut mask, &mut best_mask);
            if params.refine {
                // Local optimisation (LO-RANSAC): least squares on the consensus while it
                // improves; minimal samples of noisy points rarely give the best model.
                (e, count, cost) = refit_on_inliers(e, count, cost, x1, x2, thr2, &mut best_mask, &mut mask);
            }
            best = Some((e, count, cost));
            limit = limit.min(adaptive_iterations(
                count as f64 / n as f64,
                sample_size,
                params.confidence,
                params.max_iterations,
            ));
        }
    }
    let Some((e, _, _)) = best else {
        return Err(VoError::Degenerate("no 8-point sample gave an essential matrix"));
    };
    Ok((e, best_mask, it))
}

/// Least-squares 8-point refits on the support of `e` while the MSAC score improves (at most
/// 6 rounds); `best_mask` holds `e`'s inliers on entry and the result's on exit.
#[allow(clippy::too_many_arguments)]
fn refit_on_inliers(
    mut e: Matrix3<f64>,
    mut count: usize,
    mut cost: f64,
    x1: &[Vector2<f64>],
    x2: &[Vector2<f64>],
    thr2: f64,
    best_mask: &mut Vec<bool>,
    scratch: &mut Vec<bool>,
) -> (Matrix3<f64>, usize, f64) {
    let (mut a, mut b) = (Vec::new(), Vec::new());
    // The refit's support is taken with a threshold shrinking from 3x to 1x: a minimal
    // sample's model misjudges good points far from its eight, the wider set lets them in.
    for k in [3.0, 2.0, 1.5, 1.0, 1.0, 1.0] {
        a.clear();
        b.clear();
        let wide = thr2 * k * k;
        for (p, q) in x1.iter().zip(x2) {
            if sampson_distance_sq(&e, p, q) < wide {
                a.push(*p);
                b.push(*q);
            }
        }
        if a.len() < 8 {
            break;
        }
        let Ok(refit) = essential_eight_point(&a, &b) else { break };
        let (c, s) = score(&refit, x1, x2, thr2, scratch);
        if s >= cost {
            if k > 1.0 {
                continue;
            }
            break;
        }
        (e, count, cost) = (refit, c, s);
        std::mem::swap(scratch, best_mask);
    }
    (e, count, cost)
}

/// Depths `(z1, z2)` of the correspondence under `X2 = R X1 + t` (least squares on the two
/// rays), or `None` for (near) parallel rays.
fn depths(r: &Matrix3<f64>, t: &Vector3<f64>, x1: &Vector2<f64>, x2: &Vector2<f64>) -> Option<(f64, f64)> {
    let a = r * Vector3::new(x1.x, x1.y, 1.0);
    let b = Vector3::new(x2.x, x2.y, 1.0);
    // min |l1 a + t - l2 b|^2
    let (aa, ab, bb) = (a.dot(&a), a.dot(&b), b.dot(&b));
    let det = aa * bb - ab * ab;
    if det <= 1e-12 * aa * bb {
        return None;
    }
    let (at, bt) = (a.dot(t), b.dot(t));
    let l1 = (-bb * at + ab * bt) / det;
    let l2 = (ab * (-at) + aa * bt) / det;
    Some((l1, l2))
}

/// [`recover_pose`]'s answer: the rotation, the unit translation, the mask of the
/// correspondences in front of both cameras.
pub type RecoveredPose = (Rotation3<f64>, Unit<Vector3<f64>>, Vec<bool>);

/// The pose in `E`: of the four decompositions `(U W V^T | U W^T V^T, +-u3)` the one with the
/// most of the `mask`ed correspondences in front of both cameras, closer than
/// `max_depth |t|` (OpenCV's `recoverPose` uses 50). Returns the rotation, the unit
/// translation, and the mask of the masked correspondences in front.
pub fn recover_pose(
    e: &Matrix3<f64>,
    x1: &[Vector2<f64>],
    x2: &[Vector2<f64>],
    mask: &[bool],
    max_depth: f64,
) -> Result<RecoveredPose> {
    if x1.len() != x2.len() || x1.len() != mask.len() {
        return Err(VoError::LengthMismatch { what: "recover_pose inputs", a: x1.len(), b: x2.len().min(mask.len()) });
    }
    if e.iter().any(|v| !v.is_finite()) {
        return Err(VoError::NonFinite("essential matrix"));
    }
    let (mut u, _, mut vt) = sorted_svd3(e)?;
    if u.determinant() < 0.0 {
        u = -u;
    }
    if vt.determinant() < 0.0 {
        vt = -vt;
    }
    let w = Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
    let r1 = u * w * vt;
    let r2 = u * w.transpose() * vt;
    let t: Vector3<f64> = u.column(2).into();
    let candidates = [(r1, t), (r1, -t), (r2, t), (r2, -t)];
    let distance = max_depth;
    let good = |r: &Matrix3<f64>, t: &Vector3<f64>, i: usize| {
        mask[i]
            && depths(r, t, &x1[i], &x2[i])
                .is_some_and(|(z1, z2)| z1 > 0.0 && z2 > 0.0 && z1 < distance && z2 < distance)
    };
    let counts: Vec<usize> = candidates.iter().map(|(r, t)| (0..x1.len()).filter(|&i| good(r, t, i)).count()).collect();
    let (k, _) = counts.iter().enumerate().fold((0, 0), |b, (i, &c)| if c > b.1 { (i, c) } else { b });
    let (r, t) = candidates[k];
    let out: Vec<bool> = (0..x1.len()).map(|i| good(&r, &t, i)).collect();
    let tn = t.norm();
    if !(tn.is_finite() && tn > 0.0) {
        return Err(VoError::Degenerate("no translation direction"));
    }
    Ok((Rotation3::from_matrix_unchecked(r), Unit::new_unchecked(t / tn), out))
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Signed Sampson residuals of the masked correspondences for `E = [t]x R`.
fn sampson_residuals(
    r: &Matrix3<f64>,
    t: &Vector3<f64>,
    x1: &[Vector2<f64>],
    x2: &[Vector2<f64>],
    mask: &[bool],
    out: &mut Vec<f64>,
) {
    let e = skew(t) * r;
    out.clear();
    for ((a, b), _) in x1.iter().zip(x2).zip(mask).filter(|(_, m)| **m) {
        let p = Vector3::new(a.x, a.y, 1.0);
        let q = Vector3::new(b.x, b.y, 1.0);
        let ep = e * p;
        let etq = e.transpose() * q;
        let den = (ep.x * ep.x + ep.y * ep.y + etq.x * etq.x + etq.y * etq.y).sqrt();
        out.push(if den > 0.0 { q.dot(&ep) / den } else { 0.0 });
    }
}

/// Levenberg-Marquardt (iteratively reweighted) on the Cauchy-robustified Sampson error of
/// the masked correspondences, scale `c` (normalized units), over the 5 degrees of freedom of
/// `(R, t / |t|)` (rotation increments on the left, translation on its sphere's tangent
/// plane), from the 8-point solution: the linear estimate minimises an algebraic error, this a
/// (first-order) geometric one that the few outliers inside the threshold barely move.
fn refine_pose(
    r: &Matrix3<f64>,
    t: &Vector3<f64>,
    x1: &[Vector2<f64>],
    x2: &[Vector2<f64>],
    mask: &[bool],
    c: f64,
) -> (Matrix3<f64>, Vector3<f64>) {
    let apply = perturb;
    let c2 = c * c;
    let robust = |res: &[f64]| res.iter().map(|v| (v * v / c2).ln_1p()).sum::<f64>();
    let (mut r, mut t) = (*r, *t);
    let mut res = Vec::new();
    let mut trial = Vec::new();
    let mut minus = Vec::new();
    sampson_residuals(&r, &t, x1, x2, mask, &mut res);
    let m = res.len();
    if m < 6 {
        return (r, t);
    }
    let mut cost = robust(&res);
    let mut lambda = 1e-3;
    let mut jac = vec![SVector::<f64, 5>::zeros(); m];
    for _ in 0..50 {
        const H: f64 = 1e-7;
        for k in 0..5 {
            let mut d = SVector::<f64, 5>::zeros();
            d[k] = H;
            let (rp, tp) = apply(&r, &t, &d);
            sampson_residuals(&rp, &tp, x1, x2, mask, &mut trial);
            d[k] = -H;
            let (rm, tm) = apply(&r, &t, &d);
            sampson_residuals(&rm, &tm, x1, x2, mask, &mut minus);
            for (j, (p, q)) in jac.iter_mut().zip(trial.iter().zip(&minus)) {
                j[k] = (p - q) / (2.0 * H);
            }
        }
        // IRLS weights of the Cauchy loss at the current residuals.
        let mut jtj = SMatrix::<f64, 5, 5>::zeros();
        let mut jtr = SVector::<f64, 5>::zeros();
        for (j, e) in jac.iter().zip(&res) {
            let w = 1.0 / (1.0 + e * e / c2);
            jtj += j * j.transpose() * w;
            jtr += j * (*e * w);
        }
        let mut improved = false;
        for _ in 0..8 {
            let mut a = jtj;
            for k in 0..5 {
                a[(k, k)] += lambda * jtj[(k, k)].max(1e-12);
            }
            let Some(step) = a.cholesky().map(|ch| ch.solve(&(-jtr))) else {
                lambda *= 10.0;
                continue;
            };
            let (rn, tn) = apply(&r, &t, &step);
            sampson_residuals(&rn, &tn, x1, x2, mask, &mut trial);
            let k = robust(&trial);
            if k < cost {
                let done = cost - k < 1e-10 * cost;
                (r, t, cost) = (rn, tn, k);
                std::mem::swap(&mut res, &mut trial);
                lambda = (lambda * 0.1).max(1e-12);
                improved = !done;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    // Re-orthonormalize against drift.
    let r = Rotation3::from_matrix(&r).into_inner();
    (r, t)
}

/// The pose moved by `d`: a rotation increment on the left (`d[0..3]`) and the translation
/// direction along its tangent plane (`d[3..5]`).
fn perturb(r: &Matrix3<f64>, t: &Vector3<f64>, d: &SVector<f64, 5>) -> (Matrix3<f64>, Vector3<f64>) {
    let (b1, b2) = tangent_basis(t);
    let rn = Rotation3::from_scaled_axis(Vector3::new(d[0], d[1], d[2])).into_inner() * r;
    let tn = (t + b1 * d[3] + b2 * d[4]).normalize();
    (rn, tn)
}

/// First-order standard deviations (degrees) of the rotation and of the translation
/// direction, the worst axis of each: `sigma^2 (J^T J)^-1` of the masked correspondences'
/// Sampson residuals, `sigma^2` their mean square (5 degrees of freedom removed). `None` with
/// fewer than 6 correspondences or a singular `J^T J` (the direction is then undetermined).
fn pose_uncertainty(
    r: &Matrix3<f64>,
    t: &Vector3<f64>,
    x1: &[Vector2<f64>],
    x2: &[Vector2<f64>],
    mask: &[bool],
) -> Option<(f64, f64)> {
    let mut res = Vec::new();
    sampson_residuals(r, t, x1, x2, mask, &mut res);
    let m = res.len();
    if m < 6 {
        return None;
    }
    let sigma2 = res.iter().map(|v| v * v).sum::<f64>() / (m - 5) as f64;
    let (mut plus, mut minus) = (Vec::new(), Vec::new());
    let mut jtj = SMatrix::<f64, 5, 5>::zeros();
    let mut cols = vec![SVector::<f64, 5>::zeros(); m];
    const H: f64 = 1e-7;
    for k in 0..5 {
        let mut d = SVector::<f64, 5>::zeros();
        d[k] = H;
        let (rp, tp) = perturb(r, t, &d);
        sampson_residuals(&rp, &tp, x1, x2, mask, &mut plus);
        d[k] = -H;
        let (rm, tm) = perturb(r, t, &d);
        sampson_residuals(&rm, &tm, x1, x2, mask, &mut minus);
        for (j, (p, q)) in cols.iter_mut().zip(plus.iter().zip(&minus)) {
            j[k] = (p - q) / (2.0 * H);
        }
    }
    for j in &cols {
        jtj += j * j.transpose();
    }
    let cov = jtj.try_inverse()? * sigma2;
    let worst = |block: nalgebra::DMatrix<f64>| {
        block.symmetric_eigen().eigenvalues.iter().fold(0.0f64, |a, &v| a.max(v)).sqrt().to_degrees()
    };
    let rot = worst(cov.view((0, 0), (3, 3)).into_owned().resize(3, 3, 0.0));
    let dir = worst(cov.view((3, 3), (2, 2)).into_owned().resize(2, 2, 0.0));
    (rot.is_finite() && dir.is_finite()).then_some((rot, dir))
}

/// Two unit vectors orthogonal to `t` and to each other.
fn tangent_basis(t: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let n = t.normalize();
    let helper = if n.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
    let b1 = n.cross(&helper).normalize();
    (b1, n.cross(&b1))
}

/// The relative pose between two views of pixel correspondences `p1[i] <-> p2[i]`
/// (undistorted): normalized with `intrinsics`, essential matrix by RANSAC, pose by
/// [`recover_pose`].
pub fn estimate_relative_pose(
    intrinsics: &Intrinsics,
    p1: &[Point2<f32>],
    p2: &[Point2<f32>],
    params: &RansacParams,
) -> Result<RelativePose> {
    intrinsics.validate()?;
    if p1.len() != p2.len() {
        return Err(VoError::LengthMismatch { what: "relative pose correspondences", a: p1.len(), b: p2.len() });
    }
    let x1: Vec<Vector2<f64>> = p1.iter().map(|p| intrinsics.normalize(*p)).collect();
    let x2: Vec<Vector2<f64>> = p2.iter().map(|p| intrinsics.normalize(*p)).collect();
    let focal = 0.5 * (intrinsics.fx + intrinsics.fy);
    let threshold = params.threshold_px / focal;
    let (mut essential, mut mask, iterations) = ransac_essential(&x1, &x2, threshold, params)?;
    let (mut rotation, mut translation, mut inliers) =
        recover_pose(&essential, &x1, &x2, &mask, params.max_depth_baselines)?;
    if params.refine {
        // Geometric refinement on the inliers in front, repeated while the set changes.
        // Accepted while the MSAC score over all correspondences improves.
        let thr2 = threshold * threshold;
        let mut m = vec![false; x1.len()];
        let mut current = score(&essential, &x1, &x2, thr2, &mut m).1;
        let wide = 9.0 * thr2;
        for _ in 0..3 {
            // Everything within 3 thresholds of the current model, in front of both cameras:
            // true inliers the linear model misjudged come back, the Cauchy loss (scale: half
            // the threshold) keeps outliers' pull small.
            let e_now = essential;
            let (r_now, t_now) = (*rotation.matrix(), translation.into_inner());
            let near: Vec<bool> = x1
                .iter()
                .zip(&x2)
                .map(|(a, b)| {
                    sampson_distance_sq(&e_now, a, b) < wide
                        && depths(&r_now, &t_now, a, b).is_some_and(|(z1, z2)| z1 > 0.0 && z2 > 0.0)
                })
                .collect();
            let (r, t) = refine_pose(&r_now, &t_now, &x1, &x2, &near, 0.5 * threshold);
            let e = skew(&t) * r;
            let e = e / e.norm();
            let (_, cost) = score(&e, &x1, &x2, thr2, &mut m);
            if cost >= current {
                break;
            }
            let Ok((rr, tt, ii)) = recover_pose(&e, &x1, &x2, &m, params.max_depth_baselines) else { break };
            let front = |v: &[bool]| v.iter().filter(|&&b| b).count();
            if front(&ii) * 20 < front(&inliers) * 19 {
                // The refinement moved to a pose that puts points behind the cameras.
                break;
            }
            current = cost;
            let m = m.clone();
            let same = ii == inliers;
            (essential, mask, rotation, translation, inliers) = (e, m, rr, tt, ii);
            if same {
                break;
            }
        }
    }
    let ransac_inliers = mask.iter().filter(|&&m| m).count();
    let cheirality_inliers = inliers.iter().filter(|&&m| m).count();
    let (rotation_sigma_deg, direction_sigma_deg) =
        pose_uncertainty(rotation.matrix(), &translation.into_inner(), &x1, &x2, &inliers)
            .unwrap_or((f64::NAN, f64::NAN));
    Ok(RelativePose {
        rotation,
        translation,
        essential,
        inliers,
        ransac_inliers,
        cheirality_inliers,
        iterations,
        rotation_sigma_deg,
        direction_sigma_deg,
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    const K: Intrinsics = Intrinsics { fx: 500.0, fy: 520.0, cx: 320.0, cy: 240.0 };

    fn gaussian(rng: &mut XorShift64) -> f64 {
        let u1 = rng.uniform().max(1e-300);
        let u2 = rng.uniform();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }

    /// Points in front of camera 1, projected by camera 1 and by `X2 = R X1 + t`; `noise`
    /// pixels of Gaussian noise, `outliers` of them replaced by random pixels in view 2.
    fn scene(
        r: &Rotation3<f64>,
        t: &Vector3<f64>,
        n: usize,
        noise: f64,
        outliers: f64,
        seed: u64,
    ) -> (Vec<Point2<f32>>, Vec<Point2<f32>>, Vec<bool>) {
        let mut rng = XorShift64::new(seed);
        let (mut a, mut b, mut truth) = (Vec::new(), Vec::new(), Vec::new());
        while a.len() < n {
            let x = Vector3::new(rng.uniform() * 4.0 - 2.0, rng.uniform() * 3.0 - 1.5, 3.0 + rng.uniform() * 5.0);
            let y = r * x + t;
            if y.z < 0.5 {
                continue;
            }
            let p = K.denormalize(Vector2::new(x.x / x.z, x.y / x.z));
            let q = K.denormalize(Vector2::new(y.x / y.z, y.y / y.z));
            let bad = rng.uniform() < outliers;
            let q = if bad { Point2::new(rng.uniform() * 640.0, rng.uniform() * 480.0) } else { q };
            a.push(Point2::new((p.x + noise * gaussian(&mut rng)) as f32, (p.y + noise * gaussian(&mut rng)) as f32));
            b.push(Point2::new((q.x + noise * gaussian(&mut rng)) as f32, (q.y + noise * gaussian(&mut rng)) as f32));
            truth.push(!bad);
        }
        (a, b, truth)
    }

    fn errors(pose: &RelativePose, r: &Rotation3<f64>, t: &Vector3<f64>) -> (f64, f64) {
        let rot = (pose.rotation.inverse() * r).angle().to_degrees();
        let dir = pose.translation.angle(&Unit::new_normalize(*t)).to_degrees();
        (rot, dir)
    }

    #[test]
    fn noise_free_eight_point_is_exact_and_the_pose_recovered() {
        let r = Rotation3::from_scaled_axis(Vector3::new(0.05, -0.1, 0.03));
        let t = Vector3::new(0.3, -0.1, 0.2);
        let (a, b, _) = scene(&r, &t, 30, 0.0, 0.0, 3);
        let x1: Vec<_> = a.iter().map(|p| K.normalize(*p)).collect();
        let x2: Vec<_> = b.iter().map(|p| K.normalize(*p)).collect();
        let e = essential_eight_point(&x1, &x2).unwrap();
        for (p, q) in x1.iter().zip(&x2) {
            // f32 pixels: residuals at the 1e-6 level.
            assert!(sampson_distance_sq(&e, p, q).sqrt() < 1e-5);
        }
        let (rr, tt, mask) = recover_pose(&e, &x1, &x2, &vec![true; x1.len()], 50.0).unwrap();
        assert!(mask.iter().all(|&m| m));
        assert!((rr.inverse() * r).angle() < 1e-4);
        assert!(tt.angle(&Unit::new_normalize(t)) < 1e-3);
    }

    #[test]
    fn ransac_with_noise_and_30_percent_outliers_meets_the_targets() {
        let cases = [
            (Vector3::new(0.05, -0.1, 0.03), Vector3::new(0.3, -0.1, 0.2)),
            (Vector3::new(-0.02, 0.15, -0.1), Vector3::new(-0.05, 0.02, 0.4)),
            (Vector3::new(0.2, 0.0, 0.05), Vector3::new(0.5, 0.3, -0.1)),
        ];
        let mut worst = (0.0f64, 0.0f64);
        for (case, (axis, t)) in cases.iter().enumerate() {
            for trial in 0..10u64 {
                let seed = 100 * trial + case as u64 + 10;
                let r = Rotation3::from_scaled_axis(*axis);
                let (a, b, truth) = scene(&r, t, 300, 0.5, 0.3, seed);
                let pose = estimate_relative_pose(&K, &a, &b, &RansacParams::default()).unwrap();
                let (rot, dir) = errors(&pose, &r, t);
                worst = (worst.0.max(rot), worst.1.max(dir));
                assert!(rot < 0.5, "case {case} seed {seed}: rotation error {rot} deg");
                assert!(dir < 2.0, "case {case} seed {seed}: translation direction error {dir} deg");
                check_pose(&pose, &truth, &a, &b, &r, t, seed);
            }
        }
        eprintln!("worst rotation error {:.3} deg, translation direction {:.3} deg", worst.0, worst.1);
    }

    fn check_pose(
        pose: &RelativePose,
        truth: &[bool],
        a: &[Point2<f32>],
        b: &[Point2<f32>],
        r: &Rotation3<f64>,
        t: &Vector3<f64>,
        seed: u64,
    ) {
        {
            // The mask keeps inliers and drops outliers (a few outliers fall on the epipolar line).
            let kept_outliers = pose.inliers.iter().zip(truth).filter(|(m, t)| **m && !**t).count();
            let kept_inliers = pose.inliers.iter().zip(truth).filter(|(m, t)| **m && **t).count();
            let inliers = truth.iter().filter(|&&t| t).count();
            assert!(kept_outliers * 20 <= inliers, "seed {seed}: {kept_outliers} outliers kept");
            assert!(kept_inliers * 10 >= inliers * 8, "seed {seed}: {kept_inliers} of {inliers} inliers kept");
            assert!(pose.iterations <= RansacParams::default().max_iterations);
            // First-order sigmas exist and are of the size of this noise.
            assert!(pose.direction_sigma_deg > 0.0 && pose.direction_sigma_deg < 5.0, "{}", pose.direction_sigma_deg);
            assert!(pose.rotation_sigma_deg > 0.0 && pose.rotation_sigma_deg < 1.0, "{}", pose.rotation_sigma_deg);
            // The same seed gives the same answer.
            let again = estimate_relative_pose(&K, a, b, &RansacParams::default()).unwrap();
            assert_eq!(&again, pose);
            // The second camera in the first one's frame: its centre is -R^T t.
            let iso = pose.second_in_first(t.norm());
            let centre = -(r.inverse() * t);
            assert!((iso.translation.vector - centre).norm() < 0.05 * t.norm(), "{iso} vs {centre}");
        }
    }

    #[test]
    fn bad_input_gives_typed_errors() {
        let r = Rotation3::identity();
        let t = Vector3::new(0.2, 0.0, 0.0);
        let (a, b, _) = scene(&r, &t, 20, 0.0, 0.0, 1);
        let p = RansacParams::default();
        assert!(matches!(estimate_relative_pose(&K, &a[..7], &b[..7], &p), Err(VoError::TooFewPoints { .. })));
        assert!(matches!(estimate_relative_pose(&K, &a, &b[..9], &p), Err(VoError::LengthMismatch { .. })));
        assert!(matches!(estimate_relative_pose(&K, &[], &[], &p), Err(VoError::TooFewPoints { .. })));
        let mut nan = a.clone();
        nan[3].x = f32::NAN;
        assert!(matches!(estimate_relative_pose(&K, &nan, &b, &p), Err(VoError::NonFinite(_))));
        let bad_k = Intrinsics { fx: 0.0, ..K };
        assert!(estimate_relative_pose(&bad_k, &a, &b, &p).is_err());
        assert!(estimate_relative_pose(&K, &a, &b, &RansacParams { confidence: 1.0, ..p }).is_err());
        // All points identical: degenerate, not a panic.
        let same = vec![Point2::new(10.0f32, 10.0); 12];
        assert!(estimate_relative_pose(&K, &same, &same, &p).is_err());
        // Adaptive: a clean scene stops long before the cap.
        let (a2, b2, _) = scene(&Rotation3::from_scaled_axis(Vector3::new(0.0, 0.1, 0.0)), &t, 100, 0.2, 0.0, 4);
        let clean = estimate_relative_pose(&K, &a2, &b2, &p).unwrap();
        assert!(clean.iterations < 20, "{} iterations", clean.iterations);
        assert_eq!(adaptive_iterations(1.0, 8, 0.999, 100), 1);
        assert_eq!(adaptive_iterations(0.0, 8, 0.999, 100), 100);
        assert!((100..130).contains(&adaptive_iterations(0.7, 8, 0.999, 10_000)));
    }
}
