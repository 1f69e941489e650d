//! The renderer: what a capsule camera sees from a pose inside a stomach.
//!
//! Per pixel: the camera's viewing ray is cast into the cavity; the wall point's albedo,
//! specular weight and surface normal come from the stomach's maps. Light comes from an LED at
//! the lens, so irradiance falls with the square of the distance and the specular highlight sits
//! where the wall faces the camera:
//! `L = led * (30 mm / d)^2 * (albedo * cos + specular * cos^40) + 0.03 * albedo` (ambient
//! inter-reflection), then colour gains, vignetting, read and shot noise, gamma 2.2 and 8-bit
//! quantization. Noise is a hash of (seed, frame, pixel, channel): deterministic and
//! independent of threading.
//!
//! The image is rendered row by row, in structure-of-arrays passes the compiler vectorizes:
//! the rays of a row are independent (each starts its search from the two rows above), so
//! their map lookups overlap instead of waiting for the left neighbour.

use capsule_geometry::Pose;

use crate::SimError;
use crate::camera::{CameraSpec, CameraTables};
use crate::stomach::{RowHits, Stomach};

/// Distance at which the LED gain is specified, metres.
const LED_REFERENCE_DISTANCE_M: f32 = 0.03;
const AMBIENT: f32 = 0.03;

/// Renders frames of one camera.
#[derive(Debug, Clone)]
pub struct Renderer {
    camera: CameraSpec,
    /// Unit viewing rays (camera frame) as structure of arrays, and vignetting, per pixel.
    ray_x: Vec<f32>,
    ray_y: Vec<f32>,
    ray_z: Vec<f32>,
    vignetting: Vec<f32>,
}

/// One row's shading inputs and outputs, reused from row to row.
#[derive(Debug, Default)]
struct RowScratch {
    /// Linear values per channel, before noise.
    linear: [Vec<f32>; 3],
    /// Gamma-table indices per channel, after noise.
    codes: [Vec<u16>; 3],
}

impl Renderer {
    pub fn new(camera: &CameraSpec) -> Self {
        let tables = CameraTables::new(camera);
        Self {
            camera: camera.clone(),
            ray_x: tables.rays.iter().map(|r| r[0]).collect(),
            ray_y: tables.rays.iter().map(|r| r[1]).collect(),
            ray_z: tables.rays.iter().map(|r| r[2]).collect(),
            vignetting: tables.vignetting,
        }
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
        let inside = stomach.encloses(origin);

        // Row by row: intersect, then shade. The search of a row starts from the two rows
        // above (a ring of three).
        let mut rows: [RowHits; 3] = Default::default();
        let mut dir: [Vec<f32>; 3] = Default::default();
        let mut scratch = RowScratch::default();
        let mut out = vec![0u8; w * h * 3];
        for (y, out_row) in out.chunks_exact_mut(w * 3).enumerate() {
            self.rotate_row(y, &rm, &mut dir);
            let [r0, r1, r2] = &mut rows;
            let (row, above, above2) = match y % 3 {
                0 => (r0, &*r2, &*r1),
                1 => (r1, &*r0, &*r2),
                _ => (r2, &*r1, &*r0),
            };
            if inside {
                let above = (y > 0).then_some(above.t.as_slice());
                let above2 = (y > 1).then_some(above2.t.as_slice());
                stomach.intersect_row(origin, [&dir[0], &dir[1], &dir[2]], above, above2, row);
            } else {
                row.resize(w);
                row.t.fill(0.0);
                row.surface.fill([0.0; 8]);
            }
            self.shade_row(y, row, &dir, noise_key, &mut scratch, out_row);
        }
        out
    }

    /// Camera rays of row `y` rotated into the world (stomach) frame.
    fn rotate_row(&self, y: usize, rm: &[[f32; 3]; 3], d: &mut [Vec<f32>; 3]) {
        let w = self.camera.width as usize;
        let range = y * w..(y + 1) * w;
        let (rx, ry, rz) = (&self.ray_x[range.clone()], &self.ray_y[range.clone()], &self.ray_z[range]);
        for (c, dc) in d.iter_mut().enumerate() {
            dc.resize(w, 0.0);
            for (i, v) in dc.iter_mut().enumerate() {
                *v = rm[c][0] * rx[i] + rm[c][1] * ry[i] + rm[c][2] * rz[i];
            }
        }
    }

    /// Shading, camera response, noise and gamma for row `y` with wall points `row` seen along
    /// the (stomach-frame) rays `dir`.
    fn shade_row(
        &self,
        y: usize,
        row: &RowHits,
        dir: &[Vec<f32>; 3],
        noise_key: u64,
        scratch: &mut RowScratch,
        out: &mut [u8],
    ) {
        let w = self.camera.width as usize;
        let gains = self.camera.colour_gains.map(|g| g as f32);
        let led = self.camera.led_gain as f32;
        let (read, shot) = (self.camera.read_noise as f32, self.camera.shot_noise as f32);
        let vignetting = &self.vignetting[y * w..(y + 1) * w];
        for l in scratch.linear.iter_mut() {
            l.resize(w, 0.0);
        }
        let [lr, lg, lb] = &mut scratch.linear;
        let (lr, lg, lb) = (&mut lr[..w], &mut lg[..w], &mut lb[..w]);
        let (t, surface) = (&row.t[..w], &row.surface[..w]);
        let (dx, dy, dz) = (&dir[0][..w], &dir[1][..w], &dir[2][..w]);
        for x in 0..w {
            let [ar, ag, ab, specular, nx, ny, nz, _] = surface[x];
            let nn = nx * nx + ny * ny + nz * nz;
            let distance = t[x];
            let hit = nn > 0.0 && distance > 0.0;
            // The ray from the lens to the wall point is the viewing ray itself.
            let nd = (nx * dx[x] + ny * dy[x] + nz * dz[x]).abs();
            let cos = if hit { (nd / nn.sqrt()).min(1.0) } else { 0.0 };
            let q = LED_REFERENCE_DISTANCE_M / distance.max(1e-6);
            let falloff = if distance > 0.0 { led * q * q } else { 0.0 };
            // cos^40 by squaring.
            let c2 = cos * cos;
            let c8 = c2 * c2 * c2 * c2;
            let c32 = c8 * c8 * c8 * c8;
            let highlight = specular * c32 * c8;
            let vignette = vignetting[x];
            lr[x] = (falloff * (ar * cos + highlight) + AMBIENT * ar) * (gains[0] * vignette);
            lg[x] = (falloff * (ag * cos + highlight) + AMBIENT * ag) * (gains[1] * vignette);
            lb[x] = (falloff * (ab * cos + highlight) + AMBIENT * ab) * (gains[2] * vignette);
        }
        // Noise and quantization, one channel at a time so the loop vectorizes (the sample
        // counter of channel c at pixel x is 3 (row start + x) + c), then the gamma lookups.
        let key = noise_key_32(noise_key);
        let base = (y * w * 3) as u32;
        for (c, (l, codes)) in scratch.linear.iter().zip(scratch.codes.iter_mut()).enumerate() {
            codes.resize(w, 0);
            let counter0 = base + c as u32;
            for (x, (code, &linear)) in codes.iter_mut().zip(l.iter()).enumerate() {
                let sigma = read + shot * linear.max(0.0).sqrt();
                let g = pixel_noise(key, counter0 + 3 * x as u32);
                let v = (linear + sigma * g).clamp(0.0, 1.0);
                // Rounded to the nearest table entry through the float format (2^23 + v, for
                // 0 <= v <= 1): a saturating `as` conversion would not vectorize.
                let code_bits = (v * GAMMA_STEPS as f32 + 8_388_608.0).to_bits().wrapping_sub(0x4B00_0000);
                *code = code_bits.min(GAMMA_STEPS as u32) as u16;
            }
        }
        let gamma = gamma_table();
        let [r, g, b] = &scratch.codes;
        for (((px, &r), &g), &b) in out.chunks_exact_mut(3).zip(r.iter()).zip(g.iter()).zip(b.iter()) {
            px[0] = gamma[usize::from(r)];
            px[1] = gamma[usize::from(g)];
            px[2] = gamma[usize::from(b)];
        }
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

/// The frame's noise key folded to 32 bits.
fn noise_key_32(key: u64) -> u32 {
    let k = crate::noise::mix64(key);
    (k ^ (k >> 32)) as u32
}

/// Approximately standard normal sensor noise for sample `counter` (pixel * 3 + channel) of the
/// frame with 32-bit key `key`: a keyed 32-bit integer hash (lowbias32's constants), its four
/// bytes summed (Irwin-Hall of four uniforms) and rescaled. Tails stop at about 3.5 sigma.
#[inline(always)]
fn pixel_noise(key: u32, counter: u32) -> f32 {
    let mut x = counter.wrapping_mul(0x9E37_79B9) ^ key;
    x ^= x >> 16;
    x = x.wrapping_mul(0x7FEB_352D);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846C_A68B);
    x ^= x >> 16;
    let pairs = (x & 0x00FF_00FF) + ((x >> 8) & 0x00FF_00FF);
    let s = (pairs & 0xFFFF) + (pairs >> 16);
    // mean 4 * 127.5, variance 4 * (256^2 - 1) / 12
    (s as i32 - 510) as f32 * (1.0 / 147.800_54)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pixel_noise_is_standard_normal_and_uncorrelated() {
        let key = noise_key_32(0xF7A3E);
        let n = 300_000u32;
        let g: Vec<f64> = (0..n).map(|k| f64::from(pixel_noise(key, k))).collect();
        let mean = g.iter().sum::<f64>() / f64::from(n);
        let var = g.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / f64::from(n);
        assert!(mean.abs() < 0.01, "{mean}");
        assert!((var - 1.0).abs() < 0.02, "{var}");
        // Neighbouring channels (lag 1) and pixels (lag 3), and another frame's key.
        let corr = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>() / a.len() as f64;
        for lag in [1, 3, 640 * 3] {
            let c = corr(&g[lag..], &g[..g.len() - lag]);
            assert!(c.abs() < 0.01, "lag {lag}: {c}");
        }
        let other: Vec<f64> = (0..n).map(|k| f64::from(pixel_noise(noise_key_32(0xF7A3F), k))).collect();
        assert!(corr(&g, &other).abs() < 0.01);
    }
}
