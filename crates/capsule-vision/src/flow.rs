//! Dense flow fields, Middlebury `.flo` reading and writing, and end-point error.
//!
//! `.flo` layout (Baker et al., IJCV 2011): the float32 tag 202021.25 (`"PIEH"`), int32 width,
//! int32 height, then `width * height` (u, v) float32 pairs, row-major, all little-endian.
//! Components above 1e9 in magnitude mean "unknown".

use crate::error::{Result, VisionError};
use crate::image::{Plane, checked_area};

/// The `.flo` magic number.
pub const FLO_TAG: f32 = 202_021.25;
/// Ground-truth components at or above this magnitude are "unknown" in Middlebury files.
pub const UNKNOWN_FLOW_THRESHOLD: f32 = 1e9;

/// A dense displacement field: for every pixel of the first image, where it moved to in the
/// second, `(u, v)` in pixels (x right, y down). Stored interleaved, row-major.
#[derive(Clone, PartialEq)]
pub struct FlowField {
    width: usize,
    height: usize,
    uv: Vec<f32>,
}

impl std::fmt::Debug for FlowField {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FlowField").field("width", &self.width).field("height", &self.height).finish_non_exhaustive()
    }
}

impl FlowField {
    /// A zero field.
    pub fn zeros(width: usize, height: usize) -> Result<Self> {
        let n = checked_area(width, height)?;
        Ok(Self { width, height, uv: vec![0.0; 2 * n] })
    }

    /// Wraps interleaved `(u, v)` values (`uv.len() == 2 * width * height`).
    pub fn from_interleaved(width: usize, height: usize, uv: Vec<f32>) -> Result<Self> {
        let n = checked_area(width, height)?;
        if uv.len() != 2 * n {
            return Err(VisionError::SizeMismatch {
                format: "flow (u, v) values",
                width,
                height,
                expected: 2 * n,
                actual: uv.len(),
            });
        }
        Ok(Self { width, height, uv })
    }

    /// Builds a field from separate u and v planes of the same size.
    pub fn from_planes(u: &Plane, v: &Plane) -> Result<Self> {
        if (u.width(), u.height()) != (v.width(), v.height()) {
            return Err(VisionError::DimensionMismatch {
                what: "v plane",
                a_width: v.width(),
                a_height: v.height(),
                b_width: u.width(),
                b_height: u.height(),
            });
        }
        let uv = u.data().iter().zip(v.data()).flat_map(|(&a, &b)| [a, b]).collect();
        Ok(Self { width: u.width(), height: u.height(), uv })
    }

    /// Splits into u and v planes.
    pub fn to_planes(&self) -> (Plane, Plane) {
        let mut u = Plane::zeros_unchecked(self.width, self.height);
        let mut v = Plane::zeros_unchecked(self.width, self.height);
        for ((p, a), b) in self.uv.chunks_exact(2).zip(u.data_mut().iter_mut()).zip(v.data_mut().iter_mut()) {
            *a = p[0];
            *b = p[1];
        }
        (u, v)
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Interleaved `(u, v)` values, row-major.
    pub fn as_interleaved(&self) -> &[f32] {
        &self.uv
    }

    /// `(u, v)` at pixel (x, y), or `None` outside.
    pub fn get(&self, x: usize, y: usize) -> Option<(f32, f32)> {
        (x < self.width && y < self.height).then(|| {
            let i = 2 * (y * self.width + x);
            (self.uv[i], self.uv[i + 1])
        })
    }

    /// Multiplies every displacement by `s` (e.g. back to full-resolution pixels after a flow
    /// computed on reduced frames).
    pub fn scale_vectors(&mut self, s: f32) {
        for v in &mut self.uv {
            *v *= s;
        }
    }

    /// Mean of `sqrt(u^2 + v^2)` over all pixels (the paper's normalised cumulative magnitude).
    pub fn mean_magnitude(&self) -> f64 {
        let s: f64 = self.uv.chunks_exact(2).map(|p| f64::from(p[0]).hypot(f64::from(p[1]))).sum();
        s / (self.width * self.height) as f64
    }

    /// Serialises to Middlebury `.flo` bytes.
    pub fn to_flo_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(12 + 4 * self.uv.len());
        out.extend_from_slice(&FLO_TAG.to_le_bytes());
        // Sizes come from a validated field; `.flo` stores them as i32.
        out.extend_from_slice(&(self.width as i32).to_le_bytes());
        out.extend_from_slice(&(self.height as i32).to_le_bytes());
        for v in &self.uv {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out
    }

    /// Parses Middlebury `.flo` bytes.
    pub fn from_flo_bytes(bytes: &[u8]) -> Result<Self> {
        let bad = |reason: String| VisionError::Format { format: ".flo", reason };
        if bytes.len() < 12 {
            return Err(bad(format!("{} bytes is shorter than the header", bytes.len())));
        }
        let word = |i: usize| [bytes[i], bytes[i + 1], bytes[i + 2], bytes[i + 3]];
        let tag = f32::from_le_bytes(word(0));
        if tag != FLO_TAG {
            return Err(bad(format!("tag {tag} is not {FLO_TAG}")));
        }
        let w = i32::from_le_bytes(word(4));
        let h = i32::from_le_bytes(word(8));
        if w <= 0 || h <= 0 {
            return Err(bad(format!("size {w}x{h} is not positive")));
        }
        let (w, h) = (w as usize, h as usize);
        let n = checked_area(w, h)?;
        let expected =
            n.checked_mul(8).and_then(|b| b.checked_add(12)).ok_or(VisionError::TooLarge { width: w, height: h })?;
        if bytes.len() != expected {
            return Err(bad(format!("{w}x{h} needs {expected} bytes, got {}", bytes.len())));
        }
        let uv = bytes[12..].chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        Ok(Self { width: w, height: h, uv })
    }

    /// Reads a `.flo` file.
    pub fn read_flo(path: impl AsRef<std::path::Path>) -> Result<Self> {
        Self::from_flo_bytes(&std::fs::read(path)?)
    }

    /// Writes a `.flo` file.
    pub fn write_flo(&self, path: impl AsRef<std::path::Path>) -> Result<()> {
        std::fs::write(path, self.to_flo_bytes())?;
        Ok(())
    }
}

/// Mean end-point error `|flow - truth|` over the pixels whose truth is known (both components
/// below [`UNKNOWN_FLOW_THRESHOLD`] in magnitude and finite), with the number of such pixels.
pub fn mean_endpoint_error(flow: &FlowField, truth: &FlowField) -> Result<(f64, usize)> {
    if (flow.width, flow.height) != (truth.width, truth.height) {
        return Err(VisionError::DimensionMismatch {
            what: "flow",
            a_width: flow.width,
            a_height: flow.height,
            b_width: truth.width,
            b_height: truth.height,
        });
    }
    let mut sum = 0.0f64;
    let mut n = 0usize;
    for (f, t) in flow.uv.chunks_exact(2).zip(truth.uv.chunks_exact(2)) {
        let known = t.iter().all(|v| v.is_finite() && v.abs() < UNKNOWN_FLOW_THRESHOLD);
        if known {
            sum += f64::from(f[0] - t[0]).hypot(f64::from(f[1] - t[1]));
            n += 1;
        }
    }
    if n == 0 {
        return Err(crate::error::invalid("truth", "no pixel has a known flow"));
    }
    Ok((sum / n as f64, n))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn flo_round_trip_and_errors() {
        let f = FlowField::from_interleaved(3, 2, (0..12).map(|i| i as f32 - 5.5).collect()).unwrap();
        let b = f.to_flo_bytes();
        assert_eq!(b.len(), 12 + 48);
        assert_eq!(&b[..4], b"PIEH");
        assert_eq!(FlowField::from_flo_bytes(&b).unwrap(), f);
        assert!(FlowField::from_flo_bytes(&b[..20]).is_err());
        assert!(FlowField::from_flo_bytes(&b[..8]).is_err());
        let mut bad = b.clone();
        bad[0] = 0;
        assert!(FlowField::from_flo_bytes(&bad).is_err());
        let mut neg = b.clone();
        neg[4..8].copy_from_slice(&(-3i32).to_le_bytes());
        assert!(FlowField::from_flo_bytes(&neg).is_err());
        let mut huge = b;
        huge[4..8].copy_from_slice(&i32::MAX.to_le_bytes());
        huge[8..12].copy_from_slice(&i32::MAX.to_le_bytes());
        assert!(FlowField::from_flo_bytes(&huge).is_err());
    }

    #[test]
    fn epe_skips_unknown() {
        let t = FlowField::from_interleaved(2, 1, vec![1.0, 0.0, 1e10, 0.0]).unwrap();
        let f = FlowField::from_interleaved(2, 1, vec![4.0, 4.0, 0.0, 0.0]).unwrap();
        let (e, n) = mean_endpoint_error(&f, &t).unwrap();
        assert_eq!(n, 1);
        assert!((e - 5.0).abs() < 1e-12);
        assert!((f.mean_magnitude() - 2.0 * 2f64.sqrt() * 2.0 / 2.0).abs() < 1e-6);
    }

    proptest::proptest! {
        #[test]
        fn flo_parser_never_panics(bytes in proptest::collection::vec(proptest::num::u8::ANY, 0..128)) {
            let _ = FlowField::from_flo_bytes(&bytes);
        }
    }
}
