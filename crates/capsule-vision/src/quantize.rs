//! Quantisation of the flow for the network (the paper's section 2.2) and reduction to the
//! network's input resolution.
//!
//! The paper quantises each component over a range from 0 to the image diagonal `d` (800 px at
//! 640x480) with 1024 intervals and concatenates the quantised x and y values per pixel. Flow
//! components are signed, so here the range is **offset by the diagonal**: a component `c` is
//! mapped from `[-d, d]` onto the 1024 intervals,
//!
//! `q = clamp(floor((c + d) / (2 d) * 1024), 0, 1023)`,
//!
//! so zero motion is bin 512, each bin is `2 d / 1024` pixels wide (1.5625 px at 640x480), and
//! components beyond `+-d` (impossible inside the image) saturate. [`dequantize`] returns bin
//! centres. The output is interleaved `[q_x, q_y]` per pixel, row-major.
//!
//! Reduction ([`reduce_flow`]) averages the flow over areas (OpenCV `INTER_AREA`) before
//! quantising; vectors stay in full-resolution pixels, so the range stays the original
//! diagonal whatever the network's input size.

use crate::conv::resize_area;
use crate::error::{Result, invalid};
use crate::flow::FlowField;

/// The paper's number of intervals.
pub const DEFAULT_BINS: u32 = 1024;

/// Quantisation settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QuantizeParams {
    /// Number of intervals over `[-range, range]` (2..=65536).
    pub bins: u32,
    /// Half-range `d` in pixels; `None` = the diagonal of the flow's own image.
    pub range: Option<f64>,
    /// Network input size `(width, height)` to reduce to first; `None` keeps the flow's size.
    pub output_size: Option<(usize, usize)>,
}

impl Default for QuantizeParams {
    fn default() -> Self {
        Self { bins: DEFAULT_BINS, range: None, output_size: None }
    }
}

/// Quantised flow: `[q_x, q_y]` per pixel, row-major, each in `0..bins`.
#[derive(Clone, PartialEq)]
pub struct QuantizedFlow {
    width: usize,
    height: usize,
    bins: u32,
    range: f64,
    data: Vec<u16>,
}

impl std::fmt::Debug for QuantizedFlow {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("QuantizedFlow")
            .field("width", &self.width)
            .field("height", &self.height)
            .field("bins", &self.bins)
            .field("range", &self.range)
            .finish_non_exhaustive()
    }
}

impl QuantizedFlow {
    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }
    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }
    /// Number of intervals.
    pub fn bins(&self) -> u32 {
        self.bins
    }
    /// Half-range `d` used (pixels).
    pub fn range(&self) -> f64 {
        self.range
    }
    /// Interleaved `[q_x, q_y]` values.
    pub fn as_slice(&self) -> &[u16] {
        &self.data
    }
    /// `[q_x, q_y]` at (x, y).
    pub fn get(&self, x: usize, y: usize) -> Option<[u16; 2]> {
        (x < self.width && y < self.height).then(|| {
            let i = 2 * (y * self.width + x);
            [self.data[i], self.data[i + 1]]
        })
    }
}

/// Bin of one component (see the module documentation).
#[inline]
pub fn quantize_component(c: f32, range: f64, bins: u32) -> u16 {
    let t = (f64::from(c) + range) / (2.0 * range) * f64::from(bins);
    // NaN maps to the zero-motion bin rather than to 0.
    let t = if t.is_nan() { f64::from(bins / 2) } else { t };
    t.floor().clamp(0.0, f64::from(bins - 1)) as u16
}

/// Centre of bin `q` in pixels.
pub fn dequantize(q: u16, range: f64, bins: u32) -> f64 {
    (f64::from(q) + 0.5) / f64::from(bins) * 2.0 * range - range
}

/// Area-averaged reduction of a flow field to `width x height` (vectors not rescaled).
pub fn reduce_flow(flow: &FlowField, width: usize, height: usize) -> Result<FlowField> {
    if (width, height) == (flow.width(), flow.height()) {
        return Ok(flow.clone());
    }
    let (u, v) = flow.to_planes();
    FlowField::from_planes(&resize_area(&u, width, height)?, &resize_area(&v, width, height)?)
}

/// Reduces (if asked) and quantises a flow field.
pub fn quantize_flow(flow: &FlowField, params: &QuantizeParams) -> Result<QuantizedFlow> {
    if !(2..=65536).contains(&params.bins) {
        return Err(invalid("bins", format!("{} is not in 2..=65536", params.bins)));
    }
    let range = match params.range {
        Some(r) if r > 0.0 && r.is_finite() => r,
        Some(r) => return Err(invalid("range", format!("{r} must be positive and finite"))),
        None => (flow.width() as f64).hypot(flow.height() as f64),
    };
    let reduced;
    let flow = match params.output_size {
        Some((w, h)) => {
            reduced = reduce_flow(flow, w, h)?;
            &reduced
        }
        None => flow,
    };
    let data = flow.as_interleaved().iter().map(|&c| quantize_component(c, range, params.bins)).collect();
    Ok(QuantizedFlow { width: flow.width(), height: flow.height(), bins: params.bins, range, data })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn mapping_of_signed_components() {
        let d = 800.0; // 640 x 480
        assert_eq!(quantize_component(0.0, d, 1024), 512);
        assert_eq!(quantize_component(-800.0, d, 1024), 0);
        assert_eq!(quantize_component(799.9, d, 1024), 1023);
        assert_eq!(quantize_component(1e6, d, 1024), 1023);
        assert_eq!(quantize_component(-1e6, d, 1024), 0);
        assert_eq!(quantize_component(f32::NAN, d, 1024), 512);
        assert_eq!(quantize_component(1.5625, d, 1024), 513);
        assert_eq!(quantize_component(-0.01, d, 1024), 511);
        for q in [0u16, 100, 512, 1023] {
            let c = dequantize(q, d, 1024);
            assert_eq!(quantize_component(c as f32, d, 1024), q);
        }
    }

    #[test]
    fn quantise_and_reduce() {
        let (w, h) = (640, 480);
        let mut uv = vec![0.0f32; 2 * w * h];
        for p in uv.chunks_exact_mut(2) {
            p[0] = 20.0;
            p[1] = -10.0;
        }
        let f = FlowField::from_interleaved(w, h, uv).unwrap();
        let q = quantize_flow(&f, &QuantizeParams::default()).unwrap();
        assert_eq!(q.range(), 800.0);
        assert_eq!(q.get(0, 0).unwrap(), [524, 505]);
        let params = QuantizeParams { output_size: Some((160, 120)), ..QuantizeParams::default() };
        let q = quantize_flow(&f, &params).unwrap();
        assert_eq!((q.width(), q.height(), q.as_slice().len()), (160, 120, 160 * 120 * 2));
        assert_eq!(q.get(159, 119).unwrap(), [524, 505]);
        let bad = QuantizeParams { bins: 1, ..QuantizeParams::default() };
        assert!(quantize_flow(&f, &bad).is_err());
        let bad = QuantizeParams { output_size: Some((0, 3)), ..QuantizeParams::default() };
        assert!(quantize_flow(&f, &bad).is_err());
    }

    proptest::proptest! {
        #[test]
        fn bins_are_in_range_and_monotone(a in -2000.0f32..2000.0, b in -2000.0f32..2000.0) {
            let (qa, qb) = (quantize_component(a, 800.0, 1024), quantize_component(b, 800.0, 1024));
            proptest::prop_assert!(qa < 1024 && qb < 1024);
            if a <= b { proptest::prop_assert!(qa <= qb); }
        }
    }
}
