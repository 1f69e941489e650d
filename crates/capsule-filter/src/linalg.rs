//! The shared measurement update: Mahalanobis gate, Joseph form, symmetrization and an SPD check,
//! on static matrices (no allocation).

use nalgebra::{SMatrix, SVector};

use crate::error::{FilterError, Result};

/// The outcome of a gated update before it is applied.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Gated<const N: usize> {
    /// Accepted: the error-state correction, the updated covariance, the squared Mahalanobis
    /// distance of the innovation.
    Accepted { dx: SVector<f64, N>, p: SMatrix<f64, N, N>, d2: f64 },
    /// The innovation's squared Mahalanobis distance exceeded the gate.
    Rejected { d2: f64 },
}

/// One Kalman update of an error state with covariance `p`, measurement Jacobian `h`, noise
/// `r` and innovation `y` (measured minus predicted), gated at `gate` (squared Mahalanobis
/// distance; `f64::INFINITY` disables). Joseph form, then symmetrized; a result that is not
/// finite or not positive definite is an error (the caller keeps its state).
pub(crate) fn gated_update<const N: usize, const M: usize>(
    p: &SMatrix<f64, N, N>,
    h: &SMatrix<f64, M, N>,
    r: &SMatrix<f64, M, M>,
    y: &SVector<f64, M>,
    gate: f64,
    what: &'static str,
) -> Result<Gated<N>> {
    constrained_update(p, h, r, y, gate, what, |_| {})
}

/// [`gated_update`] with the gain passed through `constrain` before it is applied (for example
/// to keep a measurement from correcting a direction it cannot observe). The Joseph form keeps
/// the covariance that of the estimate for any gain, so the result stays consistent.
pub(crate) fn constrained_update<const N: usize, const M: usize>(
    p: &SMatrix<f64, N, N>,
    h: &SMatrix<f64, M, N>,
    r: &SMatrix<f64, M, M>,
    y: &SVector<f64, M>,
    gate: f64,
    what: &'static str,
    constrain: impl Fn(&mut SMatrix<f64, N, M>),
) -> Result<Gated<N>> {
    let ph_t = p * h.transpose();
    let s = h * ph_t + r;
    let s = (s + s.transpose()) * 0.5;
    let chol = s.cholesky().ok_or(FilterError::Numerical(what))?;
    let s_inv_y = chol.solve(y);
    let d2 = y.dot(&s_inv_y);
    if !d2.is_finite() {
        return Err(FilterError::Numerical(what));
    }
    if d2 > gate {
        return Ok(Gated::Rejected { d2 });
    }
    // K = P H^T S^-1, computed as (S^-1 H P)^T since S and P are symmetric.
    let mut k: SMatrix<f64, N, M> = chol.solve(&ph_t.transpose()).transpose();
    constrain(&mut k);
    let dx = k * y;
    let i_kh = SMatrix::<f64, N, N>::identity() - k * h;
    let p_new = i_kh * p * i_kh.transpose() + k * r * k.transpose();
    let p_new = (p_new + p_new.transpose()) * 0.5;
    if !(dx.iter().all(|v| v.is_finite()) && is_spd(&p_new)) {
        return Err(FilterError::Numerical(what));
    }
    Ok(Gated::Accepted { dx, p: p_new, d2 })
}

/// Finite, symmetric by construction, positive diagonal and a Cholesky factorization.
pub(crate) fn is_spd<const N: usize>(p: &SMatrix<f64, N, N>) -> bool {
    p.iter().all(|v| v.is_finite()) && p.diagonal().iter().all(|&d| d > 0.0) && p.cholesky().is_some()
}

/// The upper quantiles of the chi-square distribution used by the gates (probability 0.999).
pub mod chi2_999 {
    /// 3 degrees of freedom.
    pub const DOF3: f64 = 16.266;
    /// 5 degrees of freedom (a magnetic fix).
    pub const DOF5: f64 = 20.515;
    /// 6 degrees of freedom (a visual-odometry increment).
    pub const DOF6: f64 = 22.458;
}
