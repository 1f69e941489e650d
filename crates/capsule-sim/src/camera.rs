//! Capsule camera models: pinhole intrinsics with Brown-Conrady distortion (OpenCV's model),
//! vignetting, an LED at the lens, sensor noise, colour response and JPEG compression.
//!
//! Intrinsics are those of the distorted image, as a calibration would give them: a camera
//! point `(X, Y, Z)` (camera frame: +z forward, +x right, +y down) projects to normalized
//! `(x, y) = (X/Z, Y/Z)`, is distorted to
//! `x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)`,
//! `y_d = y (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y^2) + 2 p2 x y`, and lands at pixel
//! `(fx x_d + cx, fy y_d + cy)` (pixel centres at integer coordinates).

use nalgebra::{Matrix2, Vector2};

use crate::SimError;

/// Parameters of a camera model.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraSpec {
    pub id: u32,
    pub name: &'static str,
    pub width: u32,
    pub height: u32,
    /// Focal lengths and principal point, pixels.
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
    pub k3: f64,
    /// Relative brightness loss at the image corner (0: none).
    pub vignetting: f64,
    /// LED intensity: the radiance of a white, head-on wall at 30 mm, before exposure (a gain).
    pub led_gain: f64,
    /// Read noise and shot-noise coefficient, in units of full scale.
    pub read_noise: f64,
    pub shot_noise: f64,
    /// Colour response: per-channel gains applied to linear light.
    pub colour_gains: [f64; 3],
    /// JPEG quality, 1-100.
    pub jpeg_quality: u8,
    /// Frame rate, frames per second.
    pub frame_rate_hz: f64,
}

/// The four built-in cameras (ids 0-3), all 640x480 RGB at 30 fps. Horizontal fields of view
/// (from the intrinsics): wide-barrel about 117 degrees, standard about 114 (less barrel
/// distortion), fisheye-noisy the widest, narrow-clean about 90.
pub const CAMERAS: [CameraSpec; 4] = [
    CameraSpec {
        id: 0,
        name: "wide-barrel",
        width: 640,
        height: 480,
        fx: 260.0,
        fy: 260.0,
        cx: 319.5,
        cy: 239.5,
        k1: -0.28,
        k2: 0.07,
        p1: 0.0005,
        p2: -0.0003,
        k3: 0.0,
        vignetting: 0.35,
        led_gain: 0.9,
        read_noise: 0.010,
        shot_noise: 0.012,
        colour_gains: [1.0, 0.95, 0.90],
        jpeg_quality: 85,
        frame_rate_hz: 30.0,
    },
    CameraSpec {
        id: 1,
        name: "standard",
        width: 640,
        height: 480,
        fx: 300.0,
        fy: 301.5,
        cx: 322.0,
        cy: 237.0,
        k1: -0.20,
        k2: 0.03,
        p1: 0.0,
        p2: 0.0,
        k3: 0.0,
        vignetting: 0.25,
        led_gain: 1.0,
        read_noise: 0.006,
        shot_noise: 0.008,
        colour_gains: [1.05, 1.0, 0.92],
        jpeg_quality: 90,
        frame_rate_hz: 30.0,
    },
    CameraSpec {
        id: 2,
        name: "fisheye-noisy",
        width: 640,
        height: 480,
        fx: 220.0,
        fy: 220.0,
        cx: 318.0,
        cy: 242.0,
        k1: -0.32,
        k2: 0.09,
        p1: 0.001,
        p2: -0.0008,
        k3: 0.0,
        vignetting: 0.5,
        led_gain: 0.8,
        read_noise: 0.018,
        shot_noise: 0.02,
        colour_gains: [0.98, 1.0, 0.95],
        jpeg_quality: 75,
        frame_rate_hz: 30.0,
    },
    CameraSpec {
        id: 3,
        name: "narrow-clean",
        width: 640,
        height: 480,
        fx: 360.0,
        fy: 360.0,
        cx: 319.5,
        cy: 239.5,
        k1: -0.12,
        k2: 0.01,
        p1: 0.0,
        p2: 0.0,
        k3: 0.0,
        vignetting: 0.15,
        led_gain: 1.1,
        read_noise: 0.004,
        shot_noise: 0.005,
        colour_gains: [0.95, 1.0, 1.05],
        jpeg_quality: 92,
        frame_rate_hz: 30.0,
    },
];

impl CameraSpec {
    pub fn preset(id: u32) -> Result<&'static CameraSpec, SimError> {
        CAMERAS.get(id as usize).ok_or(SimError::UnknownCamera { id, count: CAMERAS.len() })
    }

    /// Distorts normalized undistorted coordinates.
    pub fn distort(&self, p: Vector2<f64>) -> Vector2<f64> {
        let (x, y) = (p.x, p.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        Vector2::new(
            x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x),
            y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y,
        )
    }

    /// Jacobian of [`Self::distort`].
    fn distort_jacobian(&self, p: Vector2<f64>) -> Matrix2<f64> {
        let (x, y) = (p.x, p.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        let dradial = self.k1 + r2 * (2.0 * self.k2 + 3.0 * self.k3 * r2); // d radial / d r2
        Matrix2::new(
            radial + 2.0 * x * x * dradial + 2.0 * self.p1 * y + 6.0 * self.p2 * x,
            2.0 * x * y * dradial + 2.0 * self.p1 * x + 2.0 * self.p2 * y,
            2.0 * x * y * dradial + 2.0 * self.p1 * x + 2.0 * self.p2 * y,
            radial + 2.0 * y * y * dradial + 6.0 * self.p1 * y + 2.0 * self.p2 * x,
        )
    }

    /// Inverts [`Self::distort`] by Newton's method from the distorted point.
    pub fn undistort(&self, d: Vector2<f64>) -> Vector2<f64> {
        let mut p = d;
        for _ in 0..20 {
            let residual = self.distort(p) - d;
            if residual.norm() < 1e-13 {
                break;
            }
            let Some(inv) = self.distort_jacobian(p).try_inverse() else { break };
            p -= inv * residual;
        }
        p
    }

    /// Projects a camera-frame point to pixel coordinates (`None` behind the camera).
    pub fn project(&self, x: f64, y: f64, z: f64) -> Option<(f64, f64)> {
        if z <= 0.0 {
            return None;
        }
        let d = self.distort(Vector2::new(x / z, y / z));
        Some((self.fx * d.x + self.cx, self.fy * d.y + self.cy))
    }
}

/// Per-pixel tables of a camera: the unit viewing ray and the vignetting factor.
#[derive(Debug, Clone)]
pub struct CameraTables {
    pub rays: Vec<[f32; 3]>,
    pub vignetting: Vec<f32>,
}

impl CameraTables {
    pub fn new(spec: &CameraSpec) -> Self {
        let (w, h) = (spec.width as usize, spec.height as usize);
        let mut rays = Vec::with_capacity(w * h);
        let mut vignetting = Vec::with_capacity(w * h);
        let half_diag = (spec.cx.max(w as f64 - spec.cx).powi(2) + spec.cy.max(h as f64 - spec.cy).powi(2)).sqrt();
        for v in 0..h {
            for u in 0..w {
                let d = Vector2::new((u as f64 - spec.cx) / spec.fx, (v as f64 - spec.cy) / spec.fy);
                let p = spec.undistort(d);
                let n = (p.x * p.x + p.y * p.y + 1.0).sqrt();
                rays.push([(p.x / n) as f32, (p.y / n) as f32, (1.0 / n) as f32]);
                let rho2 = ((u as f64 - spec.cx).powi(2) + (v as f64 - spec.cy).powi(2)) / (half_diag * half_diag);
                vignetting.push((1.0 - spec.vignetting * rho2 * (0.5 + 0.5 * rho2)) as f32);
            }
        }
        Self { rays, vignetting }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn rays_reproject_onto_their_pixels() {
        for spec in &CAMERAS {
            let tables = CameraTables::new(spec);
            let w = spec.width as usize;
            for &(u, v) in &[(0usize, 0usize), (639, 479), (320, 240), (10, 470), (600, 20)] {
                let r = tables.rays[v * w + u];
                let (pu, pv) = spec.project(r[0] as f64, r[1] as f64, r[2] as f64).unwrap();
                assert!(
                    (pu - u as f64).abs() < 1e-3 && (pv - v as f64).abs() < 1e-3,
                    "{} ({u},{v}) -> ({pu},{pv})",
                    spec.name
                );
            }
        }
    }

    #[test]
    fn wide_cameras_see_more() {
        let fov = |s: &CameraSpec| {
            let p = s.undistort(Vector2::new(-s.cx / s.fx, 0.0));
            2.0 * p.x.abs().atan().to_degrees()
        };
        let wide = fov(&CAMERAS[0]);
        let narrow = fov(&CAMERAS[3]);
        assert!(wide > 100.0 && narrow < wide, "wide {wide}, narrow {narrow}");
    }
}
