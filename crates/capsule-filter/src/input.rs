//! The filters' domain inputs: magnetic fixes, visual-odometry increments, and the checks that
//! turn numbers from outside into them.

use capsule_geometry::Pose;
use capsule_magnetics::{Estimate, FitStatus};
use nalgebra::{Matrix2, Matrix3, Matrix5, Matrix6, SMatrix, Unit, UnitQuaternion, Vector3, Vector6};

use crate::error::{FilterError, Result};

/// Why a fit was flagged by the solver and yet is still worth weighing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FlagReason {
    /// The residual is above the solver's threshold (`HIGH_RESIDUAL` on the wire).
    HighResidual,
    /// Another pose explains the data about as well (`AMBIGUOUS`).
    Ambiguous,
    /// `J^T J` is nearly singular (reported `AMBIGUOUS` on the wire); the covariance says how much.
    IllConditioned,
    /// The solution is outside the workspace box (`OUT_OF_WORKSPACE`).
    OutOfWorkspace,
}

/// How far a fix can be trusted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FixQuality {
    /// Every solver test passed: the covariance is used as is.
    Ok,
    /// Flagged, used with its covariance inflated by [`crate::FilterConfig`]'s
    /// `flagged_sigma_scale` squared (1x by default: measured calibrated, crate README) and gated like any fix.
    Flagged(FlagReason),
}

/// A 5-DoF magnetic fix: the magnet's position and moment axis at one Hall sample.
///
/// The covariance is the solver's (`capsule_magnetics::Estimate::covariance`), order
/// `[x, y, z, a, b]`: the true axis is `axis + a t_a + b t_b` to first order with
/// `[t_a, t_b] = tangent_basis`, so `a`, `b` are radians.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MagneticFix {
    pub(crate) time_s: f64,
    pub(crate) position: Vector3<f64>,
    pub(crate) axis: Unit<Vector3<f64>>,
    pub(crate) tangent: [Vector3<f64>; 2],
    pub(crate) covariance: Matrix5<f64>,
    pub(crate) quality: FixQuality,
}

/// Relative tolerance on unit lengths and orthogonality of the tangent basis.
const UNIT_TOLERANCE: f64 = 1e-6;

/// `m` symmetrized, if it is finite and positive definite (Cholesky succeeds).
pub(crate) fn checked_spd<const N: usize>(m: &SMatrix<f64, N, N>, what: &'static str) -> Result<SMatrix<f64, N, N>> {
    if !m.iter().all(|v| v.is_finite()) {
        return Err(FilterError::NonFinite(what));
    }
    let s = (m + m.transpose()) * 0.5;
    let scale = s.diagonal().amax();
    if scale <= 0.0 || (m - m.transpose()).amax() > 1e-9 * scale {
        return Err(FilterError::NotPositiveDefinite(what));
    }
    if s.cholesky().is_none() {
        return Err(FilterError::NotPositiveDefinite(what));
    }
    Ok(s)
}

fn finite3(v: &Vector3<f64>, what: &'static str) -> Result<()> {
    if v.iter().all(|x| x.is_finite()) { Ok(()) } else { Err(FilterError::NonFinite(what)) }
}

pub(crate) fn unit_axis(v: &Vector3<f64>, what: &'static str) -> Result<Unit<Vector3<f64>>> {
    finite3(v, what)?;
    let n = v.norm();
    if n <= 1e-9 {
        return Err(FilterError::Degenerate(what));
    }
    Ok(Unit::new_unchecked(v / n))
}

pub(crate) fn finite_time(t: f64) -> Result<f64> {
    if t.is_finite() { Ok(t) } else { Err(FilterError::NonFinite("timestamp")) }
}

pub(crate) fn check_pose(pose: &Pose, what: &'static str) -> Result<()> {
    let q = pose.rotation.quaternion();
    let finite = pose.translation.vector.iter().chain(q.coords.iter()).all(|v| v.is_finite());
    if !finite {
        return Err(FilterError::NonFinite(what));
    }
    if (q.norm() - 1.0).abs() > 1e-6 {
        return Err(FilterError::Degenerate(what));
    }
    Ok(())
}

impl MagneticFix {
    /// Validates a fix: finite time and position; a non-zero axis (normalized here); a tangent
    /// basis orthonormal and orthogonal to the axis (within 1e-6); a finite, symmetric, positive
    /// definite covariance.
    pub fn new(
        time_s: f64,
        position: Vector3<f64>,
        axis: Vector3<f64>,
        tangent_basis: [Vector3<f64>; 2],
        covariance: Matrix5<f64>,
        quality: FixQuality,
    ) -> Result<Self> {
        let time_s = finite_time(time_s)?;
        finite3(&position, "fix position")?;
        let axis = unit_axis(&axis, "fix axis")?;
        let [ta, tb] = tangent_basis;
        finite3(&ta, "fix tangent basis")?;
        finite3(&tb, "fix tangent basis")?;
        let orthonormal = (ta.norm() - 1.0).abs() < UNIT_TOLERANCE
            && (tb.norm() - 1.0).abs() < UNIT_TOLERANCE
            && ta.dot(&tb).abs() < UNIT_TOLERANCE
            && ta.dot(&axis).abs() < UNIT_TOLERANCE
            && tb.dot(&axis).abs() < UNIT_TOLERANCE;
        if !orthonormal {
            return Err(FilterError::Degenerate("fix tangent basis"));
        }
        let covariance = checked_spd(&covariance, "fix covariance")?;
        Ok(Self { time_s, position, axis, tangent: tangent_basis, covariance, quality })
    }

    /// The fix of a solver estimate at `time_s`: `Ok` as is; `ResidualTooHigh`, `Ambiguous`,
    /// `IllConditioned` and `OutOfWorkspace` as [`FixQuality::Flagged`]; `Diverged` and
    /// `NoSignal` refused ([`FilterError::UnusableFit`]), as is any estimate without a finite
    /// positive-definite 5x5 (or larger, the strength's row dropped) covariance.
    pub fn from_estimate(time_s: f64, estimate: &Estimate) -> Result<Self> {
        let quality = match estimate.status {
            FitStatus::Ok => FixQuality::Ok,
            FitStatus::ResidualTooHigh => FixQuality::Flagged(FlagReason::HighResidual),
            FitStatus::Ambiguous => FixQuality::Flagged(FlagReason::Ambiguous),
            FitStatus::IllConditioned => FixQuality::Flagged(FlagReason::IllConditioned),
            FitStatus::OutOfWorkspace => FixQuality::Flagged(FlagReason::OutOfWorkspace),
            FitStatus::Diverged => return Err(FilterError::UnusableFit("the fit diverged")),
            FitStatus::NoSignal => return Err(FilterError::UnusableFit("no magnet signal")),
        };
        let c = &estimate.covariance;
        if c.nrows() < 5 || c.ncols() < 5 {
            return Err(FilterError::UnusableFit("the covariance is smaller than 5x5"));
        }
        let covariance = Matrix5::from_fn(|r, k| c[(r, k)]);
        Self::new(
            time_s,
            estimate.pose.position,
            estimate.pose.axis.into_inner(),
            estimate.tangent_basis,
            covariance,
            quality,
        )
    }

    /// Timestamp, seconds.
    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    /// Magnet position (m, world).
    pub fn position(&self) -> Vector3<f64> {
        self.position
    }

    /// Moment axis (world).
    pub fn axis(&self) -> Unit<Vector3<f64>> {
        self.axis
    }

    /// The tangent basis `[t_a, t_b]` of the covariance's axis part.
    pub fn tangent_basis(&self) -> [Vector3<f64>; 2] {
        self.tangent
    }

    /// Covariance `[x, y, z, a, b]` as given (not inflated).
    pub fn covariance(&self) -> Matrix5<f64> {
        self.covariance
    }

    /// Quality.
    pub fn quality(&self) -> FixQuality {
        self.quality
    }

    /// The covariance the filters use: inflated by `scale^2` when flagged.
    pub(crate) fn weighted_covariance(&self, flagged_sigma_scale: f64) -> Matrix5<f64> {
        match self.quality {
            FixQuality::Ok => self.covariance,
            FixQuality::Flagged(_) => self.covariance * (flagged_sigma_scale * flagged_sigma_scale),
        }
    }
}

/// A visual-odometry increment: the camera's motion between two keyframes,
/// `relative = T(t0)^-1 T(t1)` (camera at `t1` in the camera frame at `t0`).
///
/// Noise model (what [`crate::VisualMagneticEkf`] assumes): the measured translation is
/// `R(t0)^T (p(t1) - p(t0)) + n_t` and the measured rotation is
/// `R(t0)^T R(t1) Exp(n_r)` (right perturbation, like the EKF's state), with `[n_t; n_r]`
/// zero-mean with `covariance` (6x6, translation first, metres and radians).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VoIncrement {
    pub(crate) t0: f64,
    pub(crate) t1: f64,
    pub(crate) relative: Pose,
    pub(crate) covariance: Matrix6<f64>,
}

impl VoIncrement {
    /// Validates: finite times with `t0 < t1`, a finite pose with a unit quaternion, a finite
    /// symmetric positive-definite covariance.
    pub fn new(t0: f64, t1: f64, relative: Pose, covariance: Matrix6<f64>) -> Result<Self> {
        let (t0, t1) = (finite_time(t0)?, finite_time(t1)?);
        if t1 <= t0 {
            return Err(FilterError::OutOfOrder { now: t0, got: t1 });
        }
        check_pose(&relative, "increment pose")?;
        let covariance = checked_spd(&covariance, "increment covariance")?;
        Ok(Self { t0, t1, relative, covariance })
    }

    /// The same with a diagonal covariance from per-axis standard deviations (translation in
    /// metres, rotation in radians), each > 0.
    pub fn with_sigmas(t0: f64, t1: f64, relative: Pose, sigma_t: Vector3<f64>, sigma_r: Vector3<f64>) -> Result<Self> {
        let mut d = Vector6::zeros();
        for i in 0..3 {
            d[i] = sigma_t[i] * sigma_t[i];
            d[i + 3] = sigma_r[i] * sigma_r[i];
        }
        Self::new(t0, t1, relative, Matrix6::from_diagonal(&d))
    }

    /// Start time, seconds.
    pub fn t0(&self) -> f64 {
        self.t0
    }

    /// End time, seconds.
    pub fn t1(&self) -> f64 {
        self.t1
    }

    /// The measured relative pose.
    pub fn relative(&self) -> Pose {
        self.relative
    }

    /// Covariance, translation first.
    pub fn covariance(&self) -> Matrix6<f64> {
        self.covariance
    }
}

/// `[v]_x`, the cross-product matrix.
pub(crate) fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// The 2x2 map from coordinates in the basis `from` to coordinates in `to` (projection), as
/// used to carry an axis covariance between nearby tangent planes.
pub(crate) fn basis_change(to: &[Vector3<f64>; 2], from: &[Vector3<f64>; 2]) -> Matrix2<f64> {
    Matrix2::new(to[0].dot(&from[0]), to[0].dot(&from[1]), to[1].dot(&from[0]), to[1].dot(&from[1]))
}

/// A right-handed orthonormal tangent basis at `axis`, deterministic.
pub(crate) fn tangent_basis(axis: &Unit<Vector3<f64>>) -> [Vector3<f64>; 2] {
    let u = axis.into_inner();
    let helper = if u.x.abs() <= u.y.abs() && u.x.abs() <= u.z.abs() {
        Vector3::x()
    } else if u.y.abs() <= u.z.abs() {
        Vector3::y()
    } else {
        Vector3::z()
    };
    let ta = (helper - u * u.dot(&helper)).normalize();
    let tb = u.cross(&ta);
    [ta, tb]
}

/// The rotation that takes `from` to `to` along their great circle (identity if equal; for
/// opposite vectors a half turn about an axis orthogonal to `from`).
pub(crate) fn transport(from: &Unit<Vector3<f64>>, to: &Unit<Vector3<f64>>) -> UnitQuaternion<f64> {
    UnitQuaternion::rotation_between(from, to).unwrap_or_else(|| {
        let [ta, _] = tangent_basis(from);
        UnitQuaternion::from_axis_angle(&Unit::new_normalize(ta), std::f64::consts::PI)
    })
}
