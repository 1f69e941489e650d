//! Point-dipole field, its analytic Jacobian, and the two-angle axis parametrization.
//!
//! With `r = point - magnet_position`, `d = |r|` and `r^ = r / d`,
//!
//! ```text
//! B(r) = mu0 / (4 pi) * (3 (m . r^) r^ - m) / d^3
//! ```
//!
//! SI units throughout: metres, A*m^2, tesla. The constant is CODATA 2022's `mu0`
//! (1.25663706127e-6 N/A^2, `scipy.constants.mu_0`), the value magpylib 6.3 uses: with it the
//! golden fixtures agree to ~1e-15, with the pre-2019 `4 pi 1e-7` only to ~1.3e-10.

use nalgebra::{Matrix3, Rotation3, SMatrix, Unit, Vector3};

/// Vacuum permeability (CODATA 2022, N/A^2), as used by magpylib 6.3.
pub const MU0: f64 = 1.256_637_061_27e-6;

/// `mu0 / (4 pi)` in T*m/A.
pub const MU0_OVER_4PI: f64 = MU0 / (4.0 * std::f64::consts::PI);

/// The field and its derivatives at one point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DipoleJacobian {
    /// Field at the point (T).
    pub field: Vector3<f64>,
    /// `dB/dp`: derivative with respect to the magnet's position (T/m). Symmetric.
    pub d_position: Matrix3<f64>,
    /// `dB/dm`: derivative with respect to the moment vector (T/(A*m^2)). Symmetric; the field is
    /// linear in the moment, so `field == d_moment * moment`.
    pub d_moment: Matrix3<f64>,
}

/// The 3x3 matrix `G(r)` with `B = G(r) m`: `mu0/(4 pi) (3 r^ r^T - I) / |r|^3`.
///
/// Non-finite when `point == magnet_position`.
#[inline]
pub fn dipole_matrix(magnet_position: &Vector3<f64>, point: &Vector3<f64>) -> Matrix3<f64> {
    let r = point - magnet_position;
    let d2 = r.norm_squared();
    let d = d2.sqrt();
    let inv_d3 = 1.0 / (d2 * d);
    let inv_d5 = inv_d3 / d2;
    (r * r.transpose() * (3.0 * inv_d5) - Matrix3::identity() * inv_d3) * MU0_OVER_4PI
}

/// Field (T) at `point` of a point dipole with `moment` (A*m^2) at `magnet_position` (m).
///
/// Non-finite when `point == magnet_position` (the model's singularity).
#[inline]
pub fn dipole_field(magnet_position: &Vector3<f64>, moment: &Vector3<f64>, point: &Vector3<f64>) -> Vector3<f64> {
    let r = point - magnet_position;
    let d2 = r.norm_squared();
    let d = d2.sqrt();
    let inv_d3 = 1.0 / (d2 * d);
    let inv_d5 = inv_d3 / d2;
    (r * (3.0 * moment.dot(&r) * inv_d5) - moment * inv_d3) * MU0_OVER_4PI
}

/// Field and its analytic derivatives with respect to the magnet's position and moment.
///
/// With `r = point - p`:
/// `dB_i/dr_j = 3k/d^5 (r_i m_j + m_i r_j + (m.r) delta_ij - 5 (m.r) r_i r_j / d^2)`, and
/// `dB/dp = -dB/dr`.
pub fn dipole_field_and_jacobian(
    magnet_position: &Vector3<f64>,
    moment: &Vector3<f64>,
    point: &Vector3<f64>,
) -> DipoleJacobian {
    let r = point - magnet_position;
    let d2 = r.norm_squared();
    let d = d2.sqrt();
    let inv_d3 = 1.0 / (d2 * d);
    let inv_d5 = inv_d3 / d2;
    let mr = moment.dot(&r);
    let k = MU0_OVER_4PI;
    let field = (r * (3.0 * mr * inv_d5) - moment * inv_d3) * k;
    let rm = r * moment.transpose();
    let d_r =
        (rm + rm.transpose() + Matrix3::identity() * mr - r * r.transpose() * (5.0 * mr / d2)) * (3.0 * k * inv_d5);
    let d_moment = (r * r.transpose() * (3.0 * inv_d5) - Matrix3::identity() * inv_d3) * k;
    DipoleJacobian { field, d_position: -d_r, d_moment }
}

/// Unit axis from spherical angles in a reference frame `chart` (a rotation taking chart
/// coordinates to world coordinates): `u = chart * (sin t cos f, sin t sin f, cos t)`.
///
/// Returns `(u, du/dt, du/df)`. The parametrization is singular at `t = 0, pi` (the chart's
/// poles), so the solver centres the chart on the current estimate at `t = pi/2, f = 0` where
/// `du/dt` and `du/df` are orthonormal, and the poles are 90 degrees away.
pub fn axis_from_angles(chart: &Rotation3<f64>, theta: f64, phi: f64) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
    let (st, ct) = theta.sin_cos();
    let (sf, cf) = phi.sin_cos();
    let u = Vector3::new(st * cf, st * sf, ct);
    let du_dt = Vector3::new(ct * cf, ct * sf, -st);
    let du_df = Vector3::new(-st * sf, st * cf, 0.0);
    (chart * u, chart * du_dt, chart * du_df)
}

/// A chart whose point `(theta, phi) = (pi/2, 0)` is `axis`: a rotation taking chart `+x` to
/// `axis`. The chart's `+y` and `+z` complete a right-handed frame chosen deterministically.
pub fn chart_centred_on(axis: &Unit<Vector3<f64>>) -> Rotation3<f64> {
    let e0 = axis.into_inner();
    // Pick the world axis least aligned with `e0` to build a well-conditioned frame.
    let helper = if e0.x.abs() <= e0.y.abs() && e0.x.abs() <= e0.z.abs() {
        Vector3::x()
    } else if e0.y.abs() <= e0.z.abs() {
        Vector3::y()
    } else {
        Vector3::z()
    };
    let e1 = (helper - e0 * e0.dot(&helper)).normalize();
    let e2 = e0.cross(&e1);
    Rotation3::from_basis_unchecked(&[e0, e1, e2])
}

/// Field and Jacobian with respect to the pose parameters
/// `[x, y, z, theta, phi, strength]` (m, m, m, rad, rad, A*m^2) of a dipole whose moment is
/// `strength * axis_from_angles(chart, theta, phi)`.
pub fn dipole_field_and_pose_jacobian(
    point: &Vector3<f64>,
    position: &Vector3<f64>,
    chart: &Rotation3<f64>,
    theta: f64,
    phi: f64,
    strength: f64,
) -> (Vector3<f64>, SMatrix<f64, 3, 6>) {
    let (u, du_dt, du_df) = axis_from_angles(chart, theta, phi);
    let jac = dipole_field_and_jacobian(position, &(u * strength), point);
    let mut out = SMatrix::<f64, 3, 6>::zeros();
    out.fixed_view_mut::<3, 3>(0, 0).copy_from(&jac.d_position);
    out.set_column(3, &(jac.d_moment * du_dt * strength));
    out.set_column(4, &(jac.d_moment * du_df * strength));
    out.set_column(5, &(jac.d_moment * u));
    (jac.field, out)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn numeric_position_jacobian(p: &Vector3<f64>, m: &Vector3<f64>, s: &Vector3<f64>) -> Matrix3<f64> {
        let h = 1e-7;
        let mut out = Matrix3::zeros();
        for j in 0..3 {
            let mut dp = Vector3::zeros();
            dp[j] = h;
            let col = (dipole_field(&(p + dp), m, s) - dipole_field(&(p - dp), m, s)) / (2.0 * h);
            out.set_column(j, &col);
        }
        out
    }

    #[test]
    fn on_axis_field_is_2k_m_over_d3() {
        let b = dipole_field(&Vector3::zeros(), &Vector3::new(0.0, 0.0, 1.0), &Vector3::new(0.0, 0.0, 0.1));
        assert!((b.z - 2.0 * MU0_OVER_4PI / 1e-3).abs() < 1e-15);
        assert!(b.x.abs() < 1e-20 && b.y.abs() < 1e-20);
    }

    #[test]
    fn position_jacobian_matches_central_differences() {
        let p = Vector3::new(0.01, -0.02, 0.05);
        let m = Vector3::new(0.1, -0.2, 0.3);
        let s = Vector3::new(-0.03, 0.04, 0.0);
        let jac = dipole_field_and_jacobian(&p, &m, &s);
        let num = numeric_position_jacobian(&p, &m, &s);
        let rel = (jac.d_position - num).norm() / num.norm();
        assert!(rel < 1e-6, "relative error {rel}");
        assert!((jac.d_position - jac.d_position.transpose()).norm() < 1e-12 * num.norm());
        assert!((jac.d_moment * m - jac.field).norm() < 1e-12 * jac.field.norm());
    }

    #[test]
    fn chart_centre_is_the_axis() {
        let axis = Unit::new_normalize(Vector3::new(0.3, -0.5, 0.8));
        let chart = chart_centred_on(&axis);
        let (u, dt, df) = axis_from_angles(&chart, std::f64::consts::FRAC_PI_2, 0.0);
        assert!((u - axis.into_inner()).norm() < 1e-12);
        assert!(dt.dot(&u).abs() < 1e-12 && df.dot(&u).abs() < 1e-12 && dt.dot(&df).abs() < 1e-12);
        assert!((dt.norm() - 1.0).abs() < 1e-12 && (df.norm() - 1.0).abs() < 1e-12);
    }
}
