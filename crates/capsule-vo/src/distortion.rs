//! Brown-Conrady lens distortion (radial `k1, k2, k3`, tangential `p1, p2`, OpenCV's order and
//! convention) and its inverse, to undistort tracked pixels before the epipolar geometry.
//!
//! On normalized coordinates `x = (u - cx) / fx`, `y = (v - cy) / fy` with `r^2 = x^2 + y^2`:
//! `x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)` and
//! `y_d = y (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y^2) + 2 p2 x y`. The inverse has no
//! closed form; [`BrownConrady::undistort`] runs Newton's method with the analytic Jacobian
//! from the distorted point.

use nalgebra::{Matrix2, Point2, Vector2};

use crate::epipolar::Intrinsics;
use crate::error::{Result, VoError};
use crate::vo::Undistort;

/// Distortion coefficients (dimensionless), as a session's camera description carries them.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct BrownConrady {
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
    pub k3: f64,
}

impl BrownConrady {
    /// Checks the coefficients are finite.
    pub fn validate(&self) -> Result<()> {
        if [self.k1, self.k2, self.p1, self.p2, self.k3].iter().all(|v| v.is_finite()) {
            Ok(())
        } else {
            Err(VoError::InvalidParameter { name: "distortion", reason: format!("{self:?}: not finite") })
        }
    }

    /// Whether every coefficient is zero (a pinhole camera).
    pub fn is_zero(&self) -> bool {
        [self.k1, self.k2, self.p1, self.p2, self.k3].iter().all(|v| *v == 0.0)
    }

    /// Distorts a normalized point.
    pub fn distort(&self, p: Vector2<f64>) -> Vector2<f64> {
        let (x, y) = (p.x, p.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        Vector2::new(
            x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x),
            y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y,
        )
    }

    /// The Jacobian of [`Self::distort`] at a normalized point.
    pub fn jacobian(&self, p: Vector2<f64>) -> Matrix2<f64> {
        let (x, y) = (p.x, p.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        // d radial / d (r^2); d (r^2) / dx = 2x.
        let d_radial = self.k1 + r2 * (2.0 * self.k2 + 3.0 * self.k3 * r2);
        let cross = 2.0 * x * y * d_radial + 2.0 * self.p1 * x + 2.0 * self.p2 * y;
        Matrix2::new(
            radial + 2.0 * x * x * d_radial + 2.0 * self.p1 * y + 6.0 * self.p2 * x,
            cross,
            cross,
            radial + 2.0 * y * y * d_radial + 6.0 * self.p1 * y + 2.0 * self.p2 * x,
        )
    }

    /// The normalized point that [`Self::distort`] maps to `d`: Newton's method from `d`, at
    /// most 20 steps, stopping below 1e-12. Where the model folds over (a singular Jacobian,
    /// far outside any lens' field of view) the last iterate is returned.
    pub fn undistort(&self, d: Vector2<f64>) -> Vector2<f64> {
        let mut p = d;
        for _ in 0..20 {
            let residual = self.distort(p) - d;
            if residual.norm() < 1e-12 {
                break;
            }
            let Some(inverse) = self.jacobian(p).try_inverse() else { break };
            let next = p - inverse * residual;
            if !(next.x.is_finite() && next.y.is_finite()) {
                break;
            }
            p = next;
        }
        p
    }

    /// The pixel map a [`crate::GeometricVo`] applies to its tracks
    /// ([`crate::GeometricVo::with_undistortion`]): distorted pixel to undistorted pixel under
    /// `k`. `None` for a pinhole camera (nothing to undo).
    pub fn undistorter(&self, k: Intrinsics) -> Result<Option<Undistort>> {
        self.validate()?;
        k.validate()?;
        if self.is_zero() {
            return Ok(None);
        }
        let model = *self;
        Ok(Some(Box::new(move |p: Point2<f32>| {
            let u = model.undistort(k.normalize(p));
            let q = k.denormalize(u);
            Point2::new(q.x as f32, q.y as f32)
        })))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    const LENS: BrownConrady = BrownConrady { k1: -0.28, k2: 0.09, p1: 0.001, p2: -0.0015, k3: -0.01 };

    #[test]
    fn undistort_inverts_distort_over_the_field_of_view() {
        for i in -10..=10 {
            for j in -10..=10 {
                let p = Vector2::new(f64::from(i) * 0.06, f64::from(j) * 0.06);
                let back = LENS.undistort(LENS.distort(p));
                assert!((back - p).norm() < 1e-10, "{p:?} -> {back:?}");
            }
        }
    }

    #[test]
    fn the_jacobian_is_the_derivative() {
        let p = Vector2::new(0.31, -0.22);
        let j = LENS.jacobian(p);
        let h = 1e-6;
        for c in 0..2 {
            let mut e = Vector2::zeros();
            e[c] = h;
            let numeric = (LENS.distort(p + e) - LENS.distort(p - e)) / (2.0 * h);
            assert!((numeric - j.column(c)).norm() < 1e-7, "column {c}: {numeric:?} vs {:?}", j.column(c));
        }
    }

    #[test]
    fn pinhole_has_no_undistorter_and_bad_values_are_refused() {
        let k = Intrinsics { fx: 300.0, fy: 300.0, cx: 320.0, cy: 240.0 };
        assert!(BrownConrady::default().undistorter(k).unwrap().is_none());
        let f = LENS.undistorter(k).unwrap().unwrap();
        // The image centre stays; a corner moves outwards (barrel distortion undone).
        let c = f(Point2::new(320.0, 240.0));
        assert!((c.x - 320.0).abs() < 1e-3 && (c.y - 240.0).abs() < 1e-3);
        let corner = f(Point2::new(600.0, 460.0));
        assert!(corner.x > 600.0 && corner.y > 460.0, "{corner:?}");
        assert!(BrownConrady { k1: f64::NAN, ..LENS }.undistorter(k).is_err());
    }
}
