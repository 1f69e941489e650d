//! The renderer: what a capsule camera sees from a pose inside a stomach.
//!
//! Per pixel: the camera's viewing ray is cast into the cavity; the wall point's albedo and
//! specular weight come from the stomach's maps; the surface normal comes from the neighbouring
//! pixels' wall points. Light comes from an LED at the lens, so irradiance falls with the square
//! of the distance and the specular highlight sits where the wall faces the camera:
//! `L = led * (30 mm / d)^2 * (albedo * cos + specular * cos^40) + 0.03 * albedo` (ambient
//! inter-reflection), then colour gains, vignetting, read and shot noise, gamma 2.2 and 8-bit
//! quantization. Noise is a hash of (seed, frame, pixel, channel): deterministic and
//! independent of threading.

use capsule_geometry::Pose;

use crate::SimError;
use crate::camera::{CameraSpec, CameraTables};
use crate::noise::{gaussian, mix64};
use crate::stomach::Stomach;

/// Distance at which the LED gain is specified, metres.
const LED_REFERENCE_DISTANCE_M: f32 = 0.03;
const SPECULAR_EXPONENT: i32 = 40;
const AMBIENT: f32 = 0.03;

/// Renders frames of one camera.
#[derive(Debug, Clone)]
pub struct Renderer {
    camera: CameraSpec,
    tables: CameraTables,
}

impl Renderer {
    pub fn new(camera: &CameraSpec) -> Self {
        Self { camera: camera.clone(), tables: CameraTables::new(camera) }
    }

    pub fn camera(&self) -> &CameraSpec {
        &self.camera
    }

    /// Renders the view from `camera_pose` (camera -> world) as packed RGB8, row-major.
    /// `noise_key` selects the sensor-noise realization (e.g. a hash of seed and frame index).
    pub fn render(&self, stomach: &Stomach, camera_pose: &Pose, noise_key: u64) -> Vec<u8> {
        let (w, h) = (self.camera.width as usize, self.camera.height as usize);
        let r = camera_pose.rotation.to_rotation_matrix();
        let m = r.matrix();
        let rm: [[f32; 3]; 3] = [
            [m[(0, 0)] as f32, m[(0, 1)] as f32, m[(0, 2)] as f32],
            [m[(1, 0)] as f32, m[(1, 1)] as f32, m[(1, 2)] as f32],
            [m[(2, 0)] as f32, m[(2, 1)] as f32, m[(2, 2)] as f32],
        ];
        let o = camera_pose.translation.vector - stomach.centre();
        let origin = [o.x as f32, o.y as f32, o.z as f32];

        // Pass 1: wall points.
        let mut points = vec![[0f32; 3]; w * h];
        let mut surface = vec![([0f32; 3], 0f32, 0f32); w * h];
        let mut guess = None;
        for (k, ray) in self.tables.rays.iter().enumerate() {
            if k % w == 0 {
                guess = None;
            }
            let d = [
                rm[0][0] * ray[0] + rm[0][1] * ray[1] + rm[0][2] * ray[2],
                rm[1][0] * ray[0] + rm[1][1] * ray[1] + rm[1][2] * ray[2],
                rm[2][0] * ray[0] + rm[2][1] * ray[1] + rm[2][2] * ray[2],
            ];
            guess = stomach.intersect_from(origin, d, guess).map(|hit| {
                points[k] = hit.point;
                surface[k] = (hit.albedo, hit.specular, hit.distance);
                hit.distance
            });
        }

        // Pass 2: normals from neighbours, shading, camera response.
        let gains = self.camera.colour_gains.map(|g| g as f32);
        let led = self.camera.led_gain as f32;
        let (read, shot) = (self.camera.read_noise as f32, self.camera.shot_noise as f32);
        let gamma = gamma_table();
        let mut out = vec![0u8; w * h * 3];
        for y in 0..h {
            let (ya, yb) = (y.saturating_sub(1), (y + 1).min(h - 1));
            for x in 0..w {
                let k = y * w + x;
                let (albedo, specular, distance) = surface[k];
                let (xa, xb) = (x.saturating_sub(1), (x + 1).min(w - 1));
                let dx = sub(points[y * w + xb], points[y * w + xa]);
                let dy = sub(points[yb * w + x], points[ya * w + x]);
                let n = cross(dx, dy);
                let n_len = dot(n, n).sqrt();
                let cos = if n_len > 0.0 && distance > 0.0 {
                    let ray = sub(points[k], origin);
                    (dot(n, ray).abs() / (n_len * distance)).min(1.0)
                } else {
                    0.0
                };
                let falloff = if distance > 0.0 {
                    let q = LED_REFERENCE_DISTANCE_M / distance;
                    led * q * q
                } else {
                    0.0
                };
                let highlight = specular * cos.powi(SPECULAR_EXPONENT);
                let vignette = self.tables.vignetting[k];
                let noise = mix64(noise_key ^ (k as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
                for c in 0..3 {
                    let linear = (falloff * (albedo[c] * cos + highlight) + AMBIENT * albedo[c]) * gains[c] * vignette;
                    let sigma = read + shot * linear.max(0.0).sqrt();
                    let g = gaussian(if c == 0 { noise } else { mix64(noise ^ c as u64) });
                    let v = (linear + sigma * g).clamp(0.0, 1.0);
                    out[k * 3 + c] = gamma[(v * GAMMA_STEPS as f32) as usize];
                }
            }
        }
        out
    }

    /// JPEG-encodes an RGB8 frame at the camera's quality (baseline, 4:2:0 chroma subsampling,
    /// as capsule cameras' firmware encoders do).
    pub fn encode_jpeg(&self, rgb: &[u8]) -> Result<Vec<u8>, SimError> {
        let (w, h) = (
            u16::try_from(self.camera.width).map_err(|_| SimError::Encode("width above 65535".into()))?,
            u16::try_from(self.camera.height).map_err(|_| SimError::Encode("height above 65535".into()))?,
        );
        let mut buf = Vec::with_capacity(rgb.len() / 8);
        let mut encoder = jpeg_encoder::Encoder::new(&mut buf, self.camera.jpeg_quality);
        encoder.set_sampling_factor(jpeg_encoder::SamplingFactor::F_2_2);
        encoder.encode(rgb, w, h, jpeg_encoder::ColorType::Rgb).map_err(|e| SimError::Encode(e.to_string()))?;
        Ok(buf)
    }
}

/// Resolution of the gamma table over linear [0, 1]: fine enough that every 8-bit output level
/// above 0 is reachable (the steepest step, near black, is 1/255^2.2 of full scale... coarser
/// tables lose the darkest levels, which only the deepest shadows use).
const GAMMA_STEPS: usize = 16384;

/// Linear light in [0, 1] to 8-bit sRGB-like gamma 2.2 codes, tabulated.
fn gamma_table() -> &'static [u8; GAMMA_STEPS + 1] {
    static TABLE: std::sync::OnceLock<[u8; GAMMA_STEPS + 1]> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        let mut t = [0u8; GAMMA_STEPS + 1];
        for (i, v) in t.iter_mut().enumerate() {
            *v = ((i as f64 / GAMMA_STEPS as f64).powf(1.0 / 2.2) * 255.0 + 0.5) as u8;
        }
        t
    })
}

#[inline]
fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline]
fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline]
fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}
