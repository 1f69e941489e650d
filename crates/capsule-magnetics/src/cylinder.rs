//! Exact field of a uniformly, axially magnetized cylinder, and its analytic Jacobian.
//!
//! **Field.** A cylinder of radius `a` and length `2b`, magnetization `M` along its axis `u`
//! (moment `m = M V u`, `V = pi a^2 2b`), centred at `p`. In its own cylindrical coordinates
//! `(rho, z)` (`z` along `u`), Derby and Olbert (2010, "Cylindrical magnets and ideal solenoids",
//! Am. J. Phys. 78, 229, eqs. 2-4) give the field through Bulirsch's generalized complete
//! elliptic integral
//!
//! ```text
//! C(kc, p, c, s) = int_0^{pi/2} (c cos^2 f + s sin^2 f) / ((cos^2 f + p sin^2 f) sqrt(cos^2 f + kc^2 sin^2 f)) df
//! z± = z ± b,  a± = a/sqrt(z±^2 + (rho + a)^2),  b± = z±/sqrt(z±^2 + (rho + a)^2),  g = (a - rho)/(a + rho),
//! k± = sqrt((z±^2 + (a - rho)^2) / (z±^2 + (a + rho)^2)),  B0 = mu0 M / pi
//! B_rho = B0 [a+ C(k+, 1, 1, -1) - a- C(k-, 1, 1, -1)]
//! B_z   = B0 a/(a + rho) [b+ C(k+, g^2, 1, g) - b- C(k-, g^2, 1, g)]
//! ```
//!
//! `C` is evaluated by Bulirsch's (1969) `cel` iteration (an arithmetic-geometric-mean scheme,
//! quadratically convergent; written here from the published algorithm).
//!
//! **Derivatives.** The cylinder is equivalent to a solenoid sheet of current density `M` (A/m)
//! on its side, so `B(rho, z) = M int_{-b}^{b} B_loop(rho, z - z') dz'` with `B_loop` the field of
//! a unit-current circular loop of radius `a`, and therefore
//! `dB/dz = M [B_loop(rho, z + b) - B_loop(rho, z - b)]` in closed form (complete elliptic
//! integrals `K` and `E`, e.g. Simpson et al. 2001, NASA/TM-2013-217919). Outside the current
//! sheet `curl B = 0` gives `dB_z/drho = dB_rho/dz`, and `div B = 0` gives
//! `dB_rho/drho = -B_rho/rho - dB_z/dz`: all four partials without differentiating `C`. The 3-D
//! Jacobian with respect to the position follows by the chain rule through `rho`, `z` and the
//! radial unit vector; the one with respect to the axis from rotation equivariance,
//! `B(R r; R u) = R B(r; u)`, which gives `dB/du t = (J_r [r]x - [B]x) [u]x t` for a tangent `t`.
//!
//! The far field is the point dipole's (checked in the tests); at distance `d` the relative
//! difference is of order `(a/d)^2 |b^2 - 3a^2/4| / a^2` (the octupole), zero for a length to
//! diameter ratio of `sqrt(3)/2`.

use std::f64::consts::{FRAC_PI_2, PI};

use nalgebra::{Matrix3, Rotation3, SMatrix, Vector3};

use crate::dipole::{DipoleJacobian, MU0, axis_from_angles};

/// Relative tolerance of the `cel` iteration's convergence test; the error after the test
/// passes is of the order of its square (quadratic convergence).
const CEL_TOLERANCE: f64 = 1e-9;

/// Safety cap on `cel` iterations (convergence takes 4-6 for moduli of interest).
const CEL_MAX_ITERATIONS: usize = 60;

/// Bulirsch's generalized complete elliptic integral `C(kc, p, c, s)` (see the module
/// documentation). `K(k) = C(kc, 1, 1, 1)`, `E(k) = C(kc, 1, 1, kc^2)` with `kc = sqrt(1 - k^2)`.
///
/// NaN for `kc == 0` (the integral diverges) or non-finite input.
pub fn cel(kc: f64, p: f64, c: f64, s: f64) -> f64 {
    if kc == 0.0 || !(kc.is_finite() && p.is_finite() && c.is_finite() && s.is_finite()) {
        return f64::NAN;
    }
    let mut k = kc.abs();
    let mut pp;
    let mut cc = c;
    let mut ss;
    let mut em = 1.0;
    if p > 0.0 {
        pp = p.sqrt();
        ss = s / pp;
    } else {
        let mut f = kc * kc;
        let mut q = 1.0 - f;
        let g = 1.0 - p;
        f -= p;
        q *= s - c * p;
        pp = (f / g).sqrt();
        cc = (c - s) / g;
        ss = -q / (g * g * pp) + cc * pp;
    }
    let mut f = cc;
    cc += ss / pp;
    let mut g = k / pp;
    ss = 2.0 * (ss + f * g);
    pp += g;
    g = em;
    em += k;
    let mut kk = k;
    let mut iterations = 0;
    while (g - k).abs() > g * CEL_TOLERANCE && iterations < CEL_MAX_ITERATIONS {
        k = 2.0 * kk.sqrt();
        kk = k * em;
        f = cc;
        cc += ss / pp;
        g = kk / pp;
        ss = 2.0 * (ss + f * g);
        pp += g;
        g = em;
        em += k;
        iterations += 1;
    }
    FRAC_PI_2 * (ss + cc * em) / (em * (em + pp))
}

/// `(B_rho, B_z)` per unit magnetization times `mu0` (i.e. for `mu0 M = 1 T`) of a cylinder of
/// radius `a` and half-length `b` at `(rho, z)` in its own frame.
fn field_rz(a: f64, b: f64, rho: f64, z: f64) -> (f64, f64) {
    let b0 = 1.0 / PI;
    let apr = a + rho;
    let amr = a - rho;
    let gamma = amr / apr;
    let term = |zz: f64| {
        let q = zz * zz + apr * apr;
        let inv = 1.0 / q.sqrt();
        let alpha = a * inv;
        let beta = zz * inv;
        let kc = ((zz * zz + amr * amr) / q).sqrt();
        let br = alpha * cel(kc, 1.0, 1.0, -1.0);
        let bz = beta * cel(kc, gamma * gamma, 1.0, gamma);
        (br, bz)
    };
    let (rp, zp) = term(z + b);
    let (rm, zm) = term(z - b);
    (b0 * (rp - rm), b0 * a / apr * (zp - zm))
}

/// Field `(B_rho, B_z)` of a unit-current loop of radius `a` times `1/mu0` at `(rho, zeta)`
/// relative to its centre (its axis along `z`).
fn loop_rz(a: f64, rho: f64, zeta: f64) -> (f64, f64) {
    let q = (a + rho) * (a + rho) + zeta * zeta;
    let d2 = (a - rho) * (a - rho) + zeta * zeta;
    let m = 4.0 * a * rho / q;
    let k = 1.0 / (2.0 * PI * q.sqrt());
    if m < 1e-7 {
        // Near the axis: B_z exact on axis, B_rho to first order in rho (the closed form
        // cancels catastrophically there).
        let r2 = a * a + zeta * zeta;
        let bz = 0.5 * a * a / (r2 * r2.sqrt());
        let br = 0.75 * a * a * zeta * rho / (r2 * r2 * r2.sqrt());
        return (br, bz);
    }
    let kc = (d2 / q).sqrt();
    let kk = cel(kc, 1.0, 1.0, 1.0);
    let ee = cel(kc, 1.0, 1.0, kc * kc);
    let bz = k * (kk + (a * a - rho * rho - zeta * zeta) / d2 * ee);
    let br = k * zeta / rho * (-kk + (a * a + rho * rho + zeta * zeta) / d2 * ee);
    (br, bz)
}

/// A cylinder's field and derivatives in its own frame, for `mu0 M = 1 T`: `(B_rho, B_z,
/// B_rho / rho, dB_rho/drho, dB_rho/dz (= dB_z/drho), dB_z/dz)`. `B_rho / rho` is returned
/// separately because it stays finite on the axis.
fn local(a: f64, b: f64, rho: f64, z: f64) -> [f64; 6] {
    let (brho, bz) = field_rz(a, b, rho, z);
    let (rp, zp) = loop_rz(a, rho, z + b);
    let (rm, zm) = loop_rz(a, rho, z - b);
    let d_rho_dz = rp - rm;
    let d_z_dz = zp - zm;
    let brho_over_rho = if rho > 1e-9 * a { brho / rho } else { -0.5 * d_z_dz };
    let d_rho_drho = -brho_over_rho - d_z_dz;
    [brho, bz, brho_over_rho, d_rho_drho, d_rho_dz, d_z_dz]
}

/// A unit vector orthogonal to `u` (for the radial direction on the axis, where any will do).
fn any_orthogonal(u: &Vector3<f64>) -> Vector3<f64> {
    let helper = if u.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
    (helper - u * u.dot(&helper)).normalize()
}

/// Field and `dB/dr` (`r = point - centre`) of a cylinder with axis `u` (unit) and `mu0 M = 1`.
fn field_and_dr(a: f64, b: f64, u: &Vector3<f64>, r: &Vector3<f64>) -> (Vector3<f64>, Matrix3<f64>) {
    let z = u.dot(r);
    let radial = r - u * z;
    let rho = radial.norm();
    let rho_hat = if rho > 1e-9 * a { radial / rho } else { any_orthogonal(u) };
    let [brho, bz, brho_over_rho, d_rho_drho, d_rho_dz, d_z_dz] = local(a, b, rho, z);
    let field = rho_hat * brho + u * bz;
    let projector = Matrix3::identity() - u * u.transpose();
    let d_r = rho_hat * (rho_hat.transpose() * d_rho_drho + u.transpose() * d_rho_dz)
        + (projector - rho_hat * rho_hat.transpose()) * brho_over_rho
        + u * (rho_hat.transpose() * d_rho_dz + u.transpose() * d_z_dz);
    (field, d_r)
}

/// Magnetization times `mu0` (T) of a cylinder of `radius` and `length` with moment strength
/// `strength` (A*m^2): `mu0 |m| / V`.
fn mu0_magnetization(strength: f64, radius: f64, length: f64) -> f64 {
    MU0 * strength / (PI * radius * radius * length)
}

/// Field (T) at `point` of an axially magnetized cylinder of `radius` and `length` (m) centred
/// at `centre`, whose moment is `moment` (A*m^2, along the cylinder's axis).
///
/// NaN for a zero moment direction or on the cylinder's rim; inside the magnet the value is
/// the field `B` there.
pub fn cylinder_field(
    centre: &Vector3<f64>,
    moment: &Vector3<f64>,
    point: &Vector3<f64>,
    radius: f64,
    length: f64,
) -> Vector3<f64> {
    let strength = moment.norm();
    if strength == 0.0 {
        return Vector3::zeros();
    }
    let u = moment / strength;
    let r = point - centre;
    let z = u.dot(&r);
    let radial = r - u * z;
    let rho = radial.norm();
    let rho_hat = if rho > 1e-9 * radius { radial / rho } else { any_orthogonal(&u) };
    let (brho, bz) = field_rz(radius, 0.5 * length, rho, z);
    (rho_hat * brho + u * bz) * mu0_magnetization(strength, radius, length)
}

/// Field and its analytic derivatives with respect to the centre and the moment vector, as
/// [`crate::dipole::dipole_field_and_jacobian`] for the point dipole. Unlike the dipole's,
/// `d_moment` is not symmetric and `field == d_moment * moment` holds only because the field
/// is homogeneous of degree one in the strength.
pub fn cylinder_field_and_jacobian(
    centre: &Vector3<f64>,
    moment: &Vector3<f64>,
    point: &Vector3<f64>,
    radius: f64,
    length: f64,
) -> DipoleJacobian {
    let strength = moment.norm();
    let u = if strength > 0.0 { moment / strength } else { Vector3::z() };
    let r = point - centre;
    let (unit_field, unit_dr) = field_and_dr(radius, 0.5 * length, &u, &r);
    let scale = mu0_magnetization(strength, radius, length);
    let field = unit_field * scale;
    let d_r = unit_dr * scale;
    // Per unit strength: d/dm = (B/s) u^T + (1/s) (J_r [r]x - [B]x) [u]x.
    let per_strength = mu0_magnetization(1.0, radius, length);
    let d_axis = (unit_dr * r.cross_matrix() - unit_field.cross_matrix()) * u.cross_matrix();
    let d_moment = (unit_field * u.transpose() + d_axis) * per_strength;
    DipoleJacobian { field, d_position: -d_r, d_moment }
}

/// Field and Jacobian with respect to the pose parameters `[x, y, z, theta, phi, strength]`,
/// as [`crate::dipole::dipole_field_and_pose_jacobian`], for the cylinder.
#[allow(clippy::too_many_arguments)]
pub fn cylinder_field_and_pose_jacobian(
    point: &Vector3<f64>,
    position: &Vector3<f64>,
    chart: &Rotation3<f64>,
    theta: f64,
    phi: f64,
    strength: f64,
    radius: f64,
    length: f64,
) -> (Vector3<f64>, SMatrix<f64, 3, 6>) {
    let (u, du_dt, du_df) = axis_from_angles(chart, theta, phi);
    let r = point - position;
    let (unit_field, unit_dr) = field_and_dr(radius, 0.5 * length, &u, &r);
    let per_strength = mu0_magnetization(1.0, radius, length);
    let scale = per_strength * strength;
    let d_axis = (unit_dr * r.cross_matrix() - unit_field.cross_matrix()) * u.cross_matrix() * scale;
    let mut out = SMatrix::<f64, 3, 6>::zeros();
    out.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-unit_dr * scale));
    out.set_column(3, &(d_axis * du_dt));
    out.set_column(4, &(d_axis * du_df));
    out.set_column(5, &(unit_field * per_strength));
    (unit_field * scale, out)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::dipole::{chart_centred_on, dipole_field, dipole_field_and_jacobian, dipole_field_and_pose_jacobian};
    use nalgebra::Unit;

    /// `C` by composite Simpson quadrature (the integrand is smooth for kc, p > 0).
    fn cel_quadrature(kc: f64, p: f64, c: f64, s: f64) -> f64 {
        let n = 20_000;
        let h = FRAC_PI_2 / n as f64;
        let f = |x: f64| {
            let (sn, cs) = x.sin_cos();
            let (c2, s2) = (cs * cs, sn * sn);
            (c * c2 + s * s2) / ((c2 + p * s2) * (c2 + kc * kc * s2).sqrt())
        };
        let mut sum = f(0.0) + f(FRAC_PI_2);
        for i in 1..n {
            sum += f(i as f64 * h) * if i % 2 == 1 { 4.0 } else { 2.0 };
        }
        sum * h / 3.0
    }

    #[test]
    fn cel_matches_quadrature_and_known_values() {
        assert!((cel(1.0, 1.0, 1.0, 1.0) - FRAC_PI_2).abs() < 1e-14);
        // K(k^2 = 0.5) = 1.854074677301372.
        assert!((cel(0.5f64.sqrt(), 1.0, 1.0, 1.0) - 1.854_074_677_301_372).abs() < 1e-13);
        // E(k^2 = 0.5) = 1.350643881047675.
        assert!((cel(0.5f64.sqrt(), 1.0, 1.0, 0.5) - 1.350_643_881_047_675).abs() < 1e-13);
        for &(kc, p, c, s) in &[
            (0.3, 1.0, 1.0, -1.0),
            (0.05, 1.0, 1.0, -1.0),
            (0.8, 0.25, 1.0, 0.5),
            (0.4, 0.04, 1.0, -0.2),
            (0.9, 0.81, 1.0, -0.9),
            (0.02, 0.6, 1.0, 0.77),
        ] {
            let want = cel_quadrature(kc, p, c, s);
            let got = cel(kc, p, c, s);
            assert!((got - want).abs() < 1e-10 * want.abs().max(1.0), "cel({kc},{p},{c},{s}) = {got}, want {want}");
        }
        assert!(cel(0.0, 1.0, 1.0, 1.0).is_nan());
        assert!(cel(f64::NAN, 1.0, 1.0, 1.0).is_nan());
    }

    #[test]
    fn on_axis_field_is_the_closed_form() {
        // B_z(z) = (mu0 M / 2) [(z + b)/sqrt((z + b)^2 + a^2) - (z - b)/sqrt((z - b)^2 + a^2)].
        let (a, len) = (0.003, 0.006);
        let b = len / 2.0;
        let strength = 0.178;
        let mu0m = mu0_magnetization(strength, a, len);
        for z in [0.004, 0.01, 0.03, -0.02] {
            let want = 0.5
                * mu0m
                * ((z + b) / ((z + b) * (z + b) + a * a).sqrt() - (z - b) / ((z - b).powi(2) + a * a).sqrt());
            let got = cylinder_field(&Vector3::zeros(), &(Vector3::z() * strength), &Vector3::new(0.0, 0.0, z), a, len);
            assert!((got.z - want).abs() < 1e-12 * want.abs(), "z {z}: {} vs {want}", got.z);
            assert!(got.x.abs() < 1e-15 && got.y.abs() < 1e-15);
            // Just off the axis too (the radial formula is continuous there).
            let near =
                cylinder_field(&Vector3::zeros(), &(Vector3::z() * strength), &Vector3::new(1e-7, 0.0, z), a, len);
            assert!((near.z - want).abs() < 1e-6 * want.abs());
        }
    }

    #[test]
    fn far_field_is_the_dipole() {
        let (a, len) = (0.003, 0.006);
        let centre = Vector3::new(0.01, -0.02, 0.05);
        let m = Vector3::new(0.05, -0.1, 0.13);
        for (dir, d) in [
            (Vector3::new(1.0, 0.3, -0.4), 0.1),
            (Vector3::new(-0.2, 0.5, 0.7), 0.3),
            (Vector3::new(0.0, 0.0, -1.0), 0.2),
        ] {
            let point = centre + dir.normalize() * d;
            let cyl = cylinder_field(&centre, &m, &point, a, len);
            let dip = dipole_field(&centre, &m, &point);
            let rel = (cyl - dip).norm() / dip.norm();
            // Octupole: relative size (a/d)^2 |b^2/a^2 - 3/4| with b = a: 0.25 (a/d)^2.
            assert!(rel < 2.0 * (a / d).powi(2), "d {d}: relative difference {rel}");
            let jc = cylinder_field_and_jacobian(&centre, &m, &point, a, len);
            let jd = dipole_field_and_jacobian(&centre, &m, &point);
            assert!((jc.d_position - jd.d_position).norm() < 4.0 * (a / d).powi(2) * jd.d_position.norm());
            assert!((jc.d_moment - jd.d_moment).norm() < 4.0 * (a / d).powi(2) * jd.d_moment.norm());
        }
        // Near the field, a long magnet differs from the dipole by far more.
        let point = centre + Vector3::new(0.0, 0.0, 0.012);
        let cyl = cylinder_field(&centre, &(Vector3::z() * 0.1), &point, 0.002, 0.012);
        let dip = dipole_field(&centre, &(Vector3::z() * 0.1), &point);
        assert!((cyl - dip).norm() > 0.1 * dip.norm());
    }

    fn numeric(f: impl Fn(&Vector3<f64>) -> Vector3<f64>, x: &Vector3<f64>, h: f64) -> Matrix3<f64> {
        let mut out = Matrix3::zeros();
        for j in 0..3 {
            let mut dx = Vector3::zeros();
            dx[j] = h;
            out.set_column(j, &((f(&(x + dx)) - f(&(x - dx))) / (2.0 * h)));
        }
        out
    }

    #[test]
    fn jacobian_matches_central_differences() {
        let (a, len) = (0.0025, 0.008);
        let m = Vector3::new(0.03, -0.08, 0.12);
        let point = Vector3::new(-0.01, 0.02, 0.0);
        // Positions near and far, above a sensor, and one straight above it (on the axis).
        let centres = [
            Vector3::new(0.0, 0.0, 0.02),
            Vector3::new(0.01, -0.02, 0.05),
            Vector3::new(-0.01, 0.02, 0.012),
            point + m.normalize() * -0.03,
            Vector3::new(0.004, 0.018, 0.006),
        ];
        for centre in centres {
            let jac = cylinder_field_and_jacobian(&centre, &m, &point, a, len);
            let num_p = numeric(|c| cylinder_field(c, &m, &point, a, len), &centre, 1e-7);
            let rel = (jac.d_position - num_p).norm() / num_p.norm();
            assert!(rel < 1e-6, "centre {centre:?}: position relative error {rel}");
            let num_m = numeric(|mm| cylinder_field(&centre, mm, &point, a, len), &m, 1e-7);
            let rel = (jac.d_moment - num_m).norm() / num_m.norm();
            assert!(rel < 1e-6, "centre {centre:?}: moment relative error {rel}");
            assert!((jac.d_moment * m - jac.field).norm() < 1e-12 * jac.field.norm());
            // curl B = 0: dB/dr symmetric.
            assert!((jac.d_position - jac.d_position.transpose()).norm() < 1e-9 * num_p.norm());
            // div B = 0.
            assert!(jac.d_position.trace().abs() < 1e-9 * num_p.norm());
        }
    }

    #[test]
    fn pose_jacobian_matches_central_differences_and_the_dipole_far_away() {
        let (a, len) = (0.003, 0.006);
        let axis = Unit::new_normalize(Vector3::new(0.3, -0.6, 0.7));
        let chart = chart_centred_on(&axis);
        let point = Vector3::new(0.02, -0.01, 0.0);
        let x0 = [0.005, 0.01, 0.04, FRAC_PI_2 + 0.1, -0.2, 0.2];
        let eval = |x: &[f64; 6]| {
            cylinder_field_and_pose_jacobian(&point, &Vector3::new(x[0], x[1], x[2]), &chart, x[3], x[4], x[5], a, len)
        };
        let (_, jac) = eval(&x0);
        for j in 0..6 {
            let h = if j < 3 { 1e-7 } else { 1e-6 };
            let (mut xp, mut xm) = (x0, x0);
            xp[j] += h;
            xm[j] -= h;
            let col = (eval(&xp).0 - eval(&xm).0) / (2.0 * h);
            let rel = (jac.column(j) - col).norm() / col.norm();
            assert!(rel < 1e-6, "column {j}: relative error {rel}");
        }
        // Far away, the dipole's pose Jacobian.
        let far = [0.0, 0.0, 0.4, x0[3], x0[4], x0[5]];
        let (b, jc) = eval(&far);
        let (bd, jd) =
            dipole_field_and_pose_jacobian(&point, &Vector3::new(0.0, 0.0, 0.4), &chart, far[3], far[4], far[5]);
        assert!((b - bd).norm() < 1e-3 * bd.norm());
        assert!((jc - jd).norm() < 1e-3 * jd.norm());
    }

    #[test]
    fn zero_moment_is_zero_field() {
        let b = cylinder_field(&Vector3::zeros(), &Vector3::zeros(), &Vector3::x(), 0.003, 0.006);
        assert_eq!(b, Vector3::zeros());
    }
}
