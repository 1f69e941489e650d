//! Farneback dense optical flow (G. Farneback, "Two-Frame Motion Estimation Based on Polynomial
//! Expansion", SCIA 2003), with the parameters of OpenCV's `calcOpticalFlowFarneback` and the
//! same algorithmic choices, so that the same parameters give the same kind of flow:
//!
//! - **Pyramid.** The number of levels is cut so that the coarsest level is at least 32 pixels
//!   on each side. Level `k` (scale `s = pyr_scale^k`) is the full-resolution image smoothed by
//!   a Gaussian of `sigma = (1/s - 1) / 2` (kernel `round(5 sigma) | 1`, at least 3; at `k = 0`
//!   OpenCV's fixed 3-tap `[1/4, 1/2, 1/4]`), border [`Border::Reflect101`], then resized
//!   bilinearly to `round(s * size)`. Only the rows and columns that the resize reads are
//!   smoothed (same result, a fraction of the work).
//! - **Polynomial expansion** of each level, `f(x) ~ x^T A x + b^T x + c`, by a weighted least
//!   squares fit with a Gaussian applicability of `poly_sigma` over a `(2 poly_n + 1)^2`
//!   neighbourhood (so `poly_n` is a radius, as in OpenCV), computed by nine separable passes
//!   with replicated borders. As OpenCV does, the coupling term between the `x^2` and `y^2`
//!   coefficients of the inverse normal matrix is left out.
//! - **Displacement estimation.** Per pixel, `A = (A1 + A2(x + d)) / 2` and
//!   `db = (b1 - b2(x + d)) / 2 + A d` (second image sampled bilinearly at the current
//!   displacement; outside the image only the first image's terms are used); the five products
//!   of `A^T A` and `A^T db` are attenuated within 5 pixels of the border (OpenCV's weights),
//!   averaged over the window (`winsize` box, or a Gaussian of `sigma = 0.3 (winsize / 2)` with
//!   [`FarnebackParams::gaussian_window`]; replicated borders), and the 2x2 system is solved
//!   with `1e-3` added to its determinant. This is repeated `iterations` times per level, and
//!   the flow is upsampled bilinearly (times `1 / pyr_scale`) to initialise the next level.
//!
//! For keyframe selection, [`Farneback::prepare`] computes a frame's pyramid of polynomial
//! expansions once; [`Farneback::flow_prepared`] then reuses the reference keyframe's expansion
//! for every candidate frame (about 6 ms per 640x480 frame saved; the iterations dominate).

use crate::conv::{
    Border, box_sums_lazy, filter_cols, filter_cols_at, filter_rows, filter_rows_at, gaussian_kernel_opencv,
    linear_taps, resize_area, resize_bilinear,
};
use crate::error::{Result, VisionError, invalid};
use crate::flow::FlowField;
use crate::image::Plane;

/// OpenCV's minimum size of the coarsest pyramid level.
const MIN_LEVEL_SIZE: f64 = 32.0;
/// Width of the attenuated border in displacement estimation, and its weights.
const BORDER_WIDTH: usize = 5;
const BORDER_WEIGHTS: [f32; BORDER_WIDTH] = [0.14, 0.14, 0.4472, 0.4472, 0.4472];
/// Regularisation added to the determinant of the averaged 2x2 system (OpenCV's value; it
/// assumes intensities on the 0..255 scale).
const DET_EPSILON: f64 = 1e-3;

/// Parameters, with OpenCV's meanings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FarnebackParams {
    /// Scale between pyramid levels, in (0, 1); 0.5 is a classical pyramid.
    pub pyr_scale: f64,
    /// Number of pyramid levels above the full resolution (0 = single level); fewer are used if
    /// the coarsest level would be smaller than 32 pixels.
    pub levels: usize,
    /// Averaging window size (pixels).
    pub winsize: usize,
    /// Iterations at each pyramid level.
    pub iterations: usize,
    /// Radius of the polynomial-expansion neighbourhood: 5 or 7.
    pub poly_n: usize,
    /// Standard deviation of the expansion's Gaussian applicability (1.1 for `poly_n = 5`, 1.5
    /// for 7 are OpenCV's suggestions); 0 means `0.3 poly_n`.
    pub poly_sigma: f64,
    /// Gaussian instead of box window (`OPTFLOW_FARNEBACK_GAUSSIAN`).
    pub gaussian_window: bool,
}

impl FarnebackParams {
    /// `cv::FarnebackOpticalFlow::create()` defaults: levels 5, pyr_scale 0.5, winsize 13,
    /// iterations 10, poly_n 5, poly_sigma 1.1, box window.
    pub const OPENCV_DEFAULTS: FarnebackParams = FarnebackParams {
        pyr_scale: 0.5,
        levels: 5,
        winsize: 13,
        iterations: 10,
        poly_n: 5,
        poly_sigma: 1.1,
        gaussian_window: false,
    };

    /// The OpenCV tutorial's call: `(0.5, 3, 15, 3, 5, 1.2, 0)`.
    pub const TUTORIAL: FarnebackParams = FarnebackParams {
        pyr_scale: 0.5,
        levels: 3,
        winsize: 15,
        iterations: 3,
        poly_n: 5,
        poly_sigma: 1.2,
        gaussian_window: false,
    };

    /// Checks the ranges; every entry point calls it.
    pub fn validate(&self) -> Result<()> {
        if !(self.pyr_scale > 0.0 && self.pyr_scale < 1.0) {
            return Err(invalid("pyr_scale", format!("{} is not in (0, 1)", self.pyr_scale)));
        }
        if self.levels > 32 {
            return Err(invalid("levels", format!("{} is more than 32", self.levels)));
        }
        if self.winsize == 0 || self.winsize > 255 {
            return Err(invalid("winsize", format!("{} is not in 1..=255", self.winsize)));
        }
        if self.iterations == 0 || self.iterations > 1000 {
            return Err(invalid("iterations", format!("{} is not in 1..=1000", self.iterations)));
        }
        if self.poly_n != 5 && self.poly_n != 7 {
            return Err(invalid("poly_n", format!("{} is not 5 or 7", self.poly_n)));
        }
        if !(self.poly_sigma >= 0.0 && self.poly_sigma.is_finite() && self.poly_sigma < 100.0) {
            return Err(invalid("poly_sigma", format!("{} is not in [0, 100)", self.poly_sigma)));
        }
        Ok(())
    }
}

/// OpenCV's `OPTFLOW_USE_INITIAL_FLOW` flag bit.
pub const OPTFLOW_USE_INITIAL_FLOW: i32 = 4;
/// OpenCV's `OPTFLOW_FARNEBACK_GAUSSIAN` flag bit.
pub const OPTFLOW_FARNEBACK_GAUSSIAN: i32 = 256;

impl FarnebackParams {
    /// Parameters from OpenCV's positional arguments (`levels` as OpenCV counts them, the number
    /// of levels above full resolution; `flags` may hold [`OPTFLOW_FARNEBACK_GAUSSIAN`];
    /// [`OPTFLOW_USE_INITIAL_FLOW`] is expressed by passing an initial flow instead). Validated.
    pub fn from_opencv(
        pyr_scale: f64,
        levels: i32,
        winsize: i32,
        iterations: i32,
        poly_n: i32,
        poly_sigma: f64,
        flags: i32,
    ) -> Result<Self> {
        let count =
            |name: &'static str, v: i32| usize::try_from(v).map_err(|_| invalid(name, format!("{v} is negative")));
        if flags & !(OPTFLOW_USE_INITIAL_FLOW | OPTFLOW_FARNEBACK_GAUSSIAN) != 0 {
            return Err(invalid("flags", format!("{flags:#x} has unknown bits")));
        }
        let p = FarnebackParams {
            pyr_scale,
            levels: count("levels", levels)?,
            winsize: count("winsize", winsize)?,
            iterations: count("iterations", iterations)?,
            poly_n: count("poly_n", poly_n)?,
            poly_sigma,
            gaussian_window: flags & OPTFLOW_FARNEBACK_GAUSSIAN != 0,
        };
        p.validate()?;
        Ok(p)
    }
}

impl Default for FarnebackParams {
    fn default() -> Self {
        Self::OPENCV_DEFAULTS
    }
}

/// OpenCV's `cvRound` (round half to even).
fn cv_round(v: f64) -> usize {
    v.round_ties_even().max(0.0) as usize
}

/// One pyramid level of a prepared frame: the polynomial coefficients per pixel,
/// `[b_x, b_y, a_xx, a_yy]` interleaved and `a_xy` apart (four lanes interpolate as one SIMD
/// vector), where `f ~ a_xx x^2 + a_yy y^2 + a_xy x y + b_x x + b_y y + c`.
#[derive(Clone)]
struct PolyLevel {
    width: usize,
    height: usize,
    coeffs: Vec<[f32; 4]>,
    cross: Vec<f32>,
}

/// A frame's pyramid of polynomial expansions, reusable for several flows.
#[derive(Clone)]
pub struct PreparedFrame {
    width: usize,
    height: usize,
    params: FarnebackParams,
    /// Index 0 is full resolution.
    levels: Vec<PolyLevel>,
}

impl std::fmt::Debug for PreparedFrame {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PreparedFrame")
            .field("width", &self.width)
            .field("height", &self.height)
            .field("levels", &self.levels.len())
            .finish_non_exhaustive()
    }
}

impl PreparedFrame {
    /// Width of the full-resolution frame.
    pub fn width(&self) -> usize {
        self.width
    }
    /// Height of the full-resolution frame.
    pub fn height(&self) -> usize {
        self.height
    }
}

/// The expansion's 1-D kernels and the four entries of the inverse normal matrix it needs.
#[derive(Debug, Clone)]
struct PolyBasis {
    g: Vec<f32>,
    xg: Vec<f32>,
    xxg: Vec<f32>,
    ig11: f64,
    ig03: f64,
    ig33: f64,
    ig55: f64,
}

impl PolyBasis {
    fn new(n: usize, sigma: f64) -> Result<Self> {
        let sigma = if sigma < f64::from(f32::EPSILON) { n as f64 * 0.3 } else { sigma };
        let xs: Vec<f64> = (-(n as isize)..=n as isize).map(|x| x as f64).collect();
        let raw: Vec<f32> = xs.iter().map(|x| (-x * x / (2.0 * sigma * sigma)).exp() as f32).collect();
        let s: f64 = 1.0 / raw.iter().map(|&v| f64::from(v)).sum::<f64>();
        let g: Vec<f32> = raw.iter().map(|&v| (f64::from(v) * s) as f32).collect();
        let xg: Vec<f32> = g.iter().zip(&xs).map(|(&v, &x)| (x as f32) * v).collect();
        let xxg: Vec<f32> = g.iter().zip(&xs).map(|(&v, &x)| (x * x) as f32 * v).collect();
        // Normal matrix of the basis (1, x, y, x^2, y^2, xy) under the applicability g(x) g(y).
        let mut gm = [[0.0f64; 6]; 6];
        for (iy, &y) in xs.iter().enumerate() {
            for (ix, &x) in xs.iter().enumerate() {
                let w = f64::from(g[iy]) * f64::from(g[ix]);
                gm[0][0] += w;
                gm[1][1] += w * x * x;
                gm[3][3] += w * x * x * x * x;
                gm[5][5] += w * x * x * y * y;
            }
        }
        gm[2][2] = gm[1][1];
        gm[0][3] = gm[1][1];
        gm[0][4] = gm[1][1];
        gm[3][0] = gm[1][1];
        gm[4][0] = gm[1][1];
        gm[4][4] = gm[3][3];
        gm[3][4] = gm[5][5];
        gm[4][3] = gm[5][5];
        let inv = invert6(gm).ok_or_else(|| invalid("poly_sigma", "singular expansion basis"))?;
        Ok(Self { g, xg, xxg, ig11: inv[1][1], ig03: inv[0][3], ig33: inv[3][3], ig55: inv[5][5] })
    }
}

/// Gauss-Jordan inverse with partial pivoting of a small symmetric positive definite matrix.
fn invert6(m: [[f64; 6]; 6]) -> Option<[[f64; 6]; 6]> {
    let mut a = m;
    let mut inv = [[0.0f64; 6]; 6];
    for (i, row) in inv.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for c in 0..6 {
        let p = (c..6).max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs()))?;
        if a[p][c].abs() < 1e-300 {
            return None;
        }
        a.swap(c, p);
        inv.swap(c, p);
        let d = a[c][c];
        for k in 0..6 {
            a[c][k] /= d;
            inv[c][k] /= d;
        }
        for r in 0..6 {
            if r != c {
                let f = a[r][c];
                if f != 0.0 {
                    for k in 0..6 {
                        a[r][k] -= f * a[c][k];
                        inv[r][k] -= f * inv[c][k];
                    }
                }
            }
        }
    }
    Some(inv)
}

/// Polynomial expansion of one image (nine separable passes, replicated borders).
fn poly_expand(img: &Plane, basis: &PolyBasis) -> Result<PolyLevel> {
    let b = Border::Replicate;
    let v0 = filter_cols(img, &basis.g, b)?;
    let v1 = filter_cols(img, &basis.xg, b)?;
    let v2 = filter_cols(img, &basis.xxg, b)?;
    let b1 = filter_rows(&v0, &basis.g, b)?;
    let b2 = filter_rows(&v0, &basis.xg, b)?;
    let b4 = filter_rows(&v0, &basis.xxg, b)?;
    drop(v0);
    let b3 = filter_rows(&v1, &basis.g, b)?;
    let b6 = filter_rows(&v1, &basis.xg, b)?;
    drop(v1);
    let b5 = filter_rows(&v2, &basis.g, b)?;
    let (ig11, ig03, ig33, ig55) = (basis.ig11 as f32, basis.ig03 as f32, basis.ig33 as f32, basis.ig55 as f32);
    let coeffs = b1
        .data()
        .iter()
        .zip(b2.data())
        .zip(b3.data())
        .zip(b4.data())
        .zip(b5.data())
        .map(|((((&c1, &cx), &cy), &cxx), &cyy)| [cx * ig11, cy * ig11, c1 * ig03 + cxx * ig33, c1 * ig03 + cyy * ig33])
        .collect();
    let cross = b6.data().iter().map(|&cxy| cxy * ig55).collect();
    Ok(PolyLevel { width: img.width(), height: img.height(), coeffs, cross })
}

/// Gaussian smoothing of the full-resolution image followed by a bilinear resize, evaluating
/// the smoothing only where the resize samples it.
fn smooth_and_resize(img: &Plane, ksize: usize, sigma: f64, w: usize, h: usize) -> Result<Plane> {
    let k = gaussian_kernel_opencv(ksize, sigma)?;
    let border = Border::Reflect101;
    if (w, h) == (img.width(), img.height()) {
        let t = filter_rows(img, &k, border)?;
        return filter_cols(&t, &k, border);
    }
    let xt = linear_taps(img.width(), w);
    let yt = linear_taps(img.height(), h);
    let (cols, col_pos) = used_indices(img.width(), &xt);
    let (rows, row_pos) = used_indices(img.height(), &yt);
    let vert = filter_cols_at(img, &k, border, Some(&rows))?;
    let small = filter_rows_at(&vert, &k, border, &cols)?;
    let mut out = Plane::zeros_unchecked(w, h);
    for (dy, &(y0, y1, fy)) in yt.iter().enumerate() {
        let r0 = small.row(row_pos[y0]);
        let r1 = small.row(row_pos[y1]);
        for (o, &(x0, x1, fx)) in out.row_mut(dy).iter_mut().zip(&xt) {
            let (i0, i1) = (col_pos[x0], col_pos[x1]);
            let a = r0[i0] + fx * (r0[i1] - r0[i0]);
            let b = r1[i0] + fx * (r1[i1] - r1[i0]);
            *o = a + fy * (b - a);
        }
    }
    Ok(out)
}

/// The sorted source indices a set of linear taps reads, and each index's position in that list.
fn used_indices(n: usize, taps: &[(usize, usize, f32)]) -> (Vec<usize>, Vec<usize>) {
    let mut used = vec![false; n];
    for &(a, b, _) in taps {
        used[a] = true;
        used[b] = true;
    }
    let list: Vec<usize> = (0..n).filter(|&i| used[i]).collect();
    let mut pos = vec![0usize; n];
    for (p, &i) in list.iter().enumerate() {
        pos[i] = p;
    }
    (list, pos)
}

/// The Farneback estimator for one parameter set.
#[derive(Debug, Clone)]
pub struct Farneback {
    params: FarnebackParams,
    basis: PolyBasis,
}

/// Geometry of one pyramid level.
#[derive(Debug, Clone, Copy)]
struct LevelGeometry {
    scale: f64,
    width: usize,
    height: usize,
    smooth_sigma: f64,
    smooth_ksize: usize,
}

impl Farneback {
    /// Validates the parameters and precomputes the expansion basis.
    pub fn new(params: FarnebackParams) -> Result<Self> {
        params.validate()?;
        let basis = PolyBasis::new(params.poly_n, params.poly_sigma)?;
        Ok(Self { params, basis })
    }

    /// The parameters.
    pub fn params(&self) -> &FarnebackParams {
        &self.params
    }

    fn geometry(&self, width: usize, height: usize) -> Vec<LevelGeometry> {
        let p = &self.params;
        let mut levels = 0;
        let mut scale = 1.0f64;
        while levels < p.levels {
            scale *= p.pyr_scale;
            if (width as f64) * scale < MIN_LEVEL_SIZE || (height as f64) * scale < MIN_LEVEL_SIZE {
                break;
            }
            levels += 1;
        }
        (0..=levels)
            .map(|k| {
                let mut scale = 1.0f64;
                for _ in 0..k {
                    scale *= p.pyr_scale;
                }
                let sigma = (1.0 / scale - 1.0) * 0.5;
                let ksize = (cv_round(sigma * 5.0) | 1).max(3);
                LevelGeometry {
                    scale,
                    width: cv_round(width as f64 * scale).max(1),
                    height: cv_round(height as f64 * scale).max(1),
                    smooth_sigma: sigma,
                    smooth_ksize: ksize,
                }
            })
            .collect()
    }

    /// Builds a frame's pyramid of polynomial expansions (intensities on the 0..255 scale).
    pub fn prepare(&self, frame: &Plane) -> Result<PreparedFrame> {
        let geo = self.geometry(frame.width(), frame.height());
        let levels = geo
            .iter()
            .map(|g| {
                crate::budget::check()?;
                let img = smooth_and_resize(frame, g.smooth_ksize, g.smooth_sigma, g.width, g.height)?;
                poly_expand(&img, &self.basis)
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(PreparedFrame { width: frame.width(), height: frame.height(), params: self.params, levels })
    }

    /// Flow from `prev` to `next` (each pixel of `prev` maps to `p + flow(p)` in `next`).
    pub fn flow(&self, prev: &Plane, next: &Plane, initial: Option<&FlowField>) -> Result<FlowField> {
        same_size("next frame", next.width(), next.height(), prev.width(), prev.height())?;
        let a = self.prepare(prev)?;
        let b = self.prepare(next)?;
        self.flow_prepared(&a, &b, initial)
    }

    /// Flow between two prepared frames (both prepared by an estimator with the same
    /// parameters), optionally starting from `initial` (`OPTFLOW_USE_INITIAL_FLOW`: it is
    /// shrunk by area averaging to the coarsest level).
    pub fn flow_prepared(
        &self,
        prev: &PreparedFrame,
        next: &PreparedFrame,
        initial: Option<&FlowField>,
    ) -> Result<FlowField> {
        same_size("next frame", next.width, next.height, prev.width, prev.height)?;
        if prev.params != self.params || next.params != self.params {
            return Err(invalid("prepared frame", "prepared with other parameters"));
        }
        if let Some(f) = initial {
            same_size("initial flow", f.width(), f.height(), prev.width, prev.height)?;
        }
        let geo = self.geometry(prev.width, prev.height);
        if geo.len() != prev.levels.len() || geo.len() != next.levels.len() {
            return Err(invalid("prepared frame", "pyramid depth does not match"));
        }
        let mut flow: Option<(Plane, Plane)> = None;
        for (k, g) in geo.iter().enumerate().rev() {
            crate::budget::check()?;
            let (mut u, mut v) = match (flow.take(), initial) {
                (Some((pu, pv)), _) => {
                    let s = (1.0 / self.params.pyr_scale) as f32;
                    let mut u = resize_bilinear(&pu, g.width, g.height)?;
                    let mut v = resize_bilinear(&pv, g.width, g.height)?;
                    scale_in_place(&mut u, s);
                    scale_in_place(&mut v, s);
                    (u, v)
                }
                (None, Some(init)) => {
                    let (iu, iv) = init.to_planes();
                    let mut u = resize_area(&iu, g.width, g.height)?;
                    let mut v = resize_area(&iv, g.width, g.height)?;
                    scale_in_place(&mut u, g.scale as f32);
                    scale_in_place(&mut v, g.scale as f32);
                    (u, v)
                }
                (None, None) => (Plane::zeros_unchecked(g.width, g.height), Plane::zeros_unchecked(g.width, g.height)),
            };
            self.refine_level(&prev.levels[k], &next.levels[k], &mut u, &mut v)?;
            flow = Some((u, v));
        }
        let (u, v) = flow.ok_or_else(|| invalid("levels", "no pyramid level"))?;
        FlowField::from_planes(&u, &v)
    }

    fn refine_level(&self, r0: &PolyLevel, r1: &PolyLevel, u: &mut Plane, v: &mut Plane) -> Result<()> {
        let (w, h) = (r0.width, r0.height);
        let col_w = border_weights(w);
        let row_w = border_weights(h);
        let half = self.params.winsize / 2;
        let box_scale = 1.0 / (self.params.winsize * self.params.winsize) as f64;
        if self.params.gaussian_window {
            let k = window_kernel(half);
            let mut m = vec![[0.0f32; 5]; w * h];
            for _ in 0..self.params.iterations {
                crate::budget::check()?;
                for y in 0..h {
                    update_matrices_row(r0, r1, u, v, &col_w, row_w[y], y, &mut m[y * w..(y + 1) * w]);
                }
                // Deinterleave, smooth each product with the shared separable filter.
                let mut blurred = Vec::with_capacity(5);
                for c in 0..5 {
                    let plane = Plane::from_vec(w, h, m.iter().map(|p| p[c]).collect())?;
                    let t = filter_rows(&plane, &k, Border::Replicate)?;
                    blurred.push(filter_cols(&t, &k, Border::Replicate)?);
                }
                let (ud, vd) = (u.data_mut(), v.data_mut());
                for i in 0..w * h {
                    let g = [0, 1, 2, 3, 4].map(|c| f64::from(blurred[c].data()[i]));
                    let (a, b) = solve(g);
                    ud[i] = a;
                    vd[i] = b;
                }
            }
            return Ok(());
        }
        // Box window: each iteration is one streaming pass; the products are computed from the
        // previous flow row by row into a small ring and the new flow goes to a second buffer.
        let mut nu = Plane::zeros_unchecked(w, h);
        let mut nv = Plane::zeros_unchecked(w, h);
        for _ in 0..self.params.iterations {
            crate::budget::check()?;
            {
                let (ou, ov) = (&*u, &*v);
                let (ud, vd) = (nu.data_mut(), nv.data_mut());
                box_sums_lazy::<5>(
                    w,
                    h,
                    half,
                    |j, row| update_matrices_row(r0, r1, ou, ov, &col_w, row_w[j], j, row),
                    |y, sums| {
                        let (ur, vr) = (&mut ud[y * w..(y + 1) * w], &mut vd[y * w..(y + 1) * w]);
                        for ((uo, vo), s) in ur.iter_mut().zip(vr.iter_mut()).zip(sums) {
                            let (a, b) = solve([
                                s[0] * box_scale,
                                s[1] * box_scale,
                                s[2] * box_scale,
                                s[3] * box_scale,
                                s[4] * box_scale,
                            ]);
                            *uo = a;
                            *vo = b;
                        }
                    },
                )?;
            }
            std::mem::swap(u, &mut nu);
            std::mem::swap(v, &mut nv);
        }
        Ok(())
    }
}

#[inline]
fn flush_tiny(v: f64) -> f32 {
    if v.abs() < 1e-20 { 0.0 } else { v as f32 }
}

/// Solves the window-averaged system `[Gxx, Gxy, Gyy, hx, hy]` for the displacement.
#[inline]
fn solve(g: [f64; 5]) -> (f32, f32) {
    let [gxx, gxy, gyy, hx, hy] = g;
    let idet = 1.0 / (gxx * gyy - gxy * gxy + DET_EPSILON);
    let du = (gyy * hx - gxy * hy) * idet;
    let dv = (gxx * hy - gxy * hx) * idet;
    // In textureless areas the flow decays towards 0 by orders of magnitude per iteration and
    // would reach subnormal floats, which are two orders of magnitude slower to compute with;
    // below 1e-20 px it is 0.
    (flush_tiny(du), flush_tiny(dv))
}

/// OpenCV's Gaussian window: `2 m + 1` taps, `sigma = 0.3 m`, normalised.
fn window_kernel(m: usize) -> Vec<f32> {
    let sigma = m as f64 * 0.3;
    let mut k: Vec<f64> = (0..=2 * m)
        .map(|i| {
            let d = i as f64 - m as f64;
            if d == 0.0 { 1.0 } else { (-d * d / (2.0 * sigma * sigma)).exp() }
        })
        .collect();
    let s: f64 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= s);
    k.iter().map(|&v| v as f32).collect()
}

fn scale_in_place(p: &mut Plane, s: f32) {
    p.data_mut().iter_mut().for_each(|v| *v *= s);
}

fn same_size(what: &'static str, w: usize, h: usize, ew: usize, eh: usize) -> Result<()> {
    if (w, h) != (ew, eh) {
        return Err(VisionError::DimensionMismatch { what, a_width: w, a_height: h, b_width: ew, b_height: eh });
    }
    Ok(())
}

/// Per-index attenuation near both ends (1 inside).
fn border_weights(n: usize) -> Vec<f32> {
    (0..n)
        .map(|i| {
            let a = if i < BORDER_WIDTH { BORDER_WEIGHTS[i] } else { 1.0 };
            let b = if n - 1 - i < BORDER_WIDTH { BORDER_WEIGHTS[n - 1 - i] } else { 1.0 };
            a * b
        })
        .collect()
}

/// `floor` to `i32` without a libm call (baseline x86-64 has no rounding instruction);
/// saturates far outside any image, NaN gives 0 (then treated like any other position).
#[inline]
fn floor_i32(v: f32) -> i32 {
    let t = v as i32;
    if (t as f32) > v { t - 1 } else { t }
}

/// Builds row `y` of the five per-pixel products `[Gxx, Gxy, Gyy, hx, hy]` of `A^T A` and
/// `A^T db` for the current flow.
#[allow(clippy::too_many_arguments)]
fn update_matrices_row(
    r0: &PolyLevel,
    r1: &PolyLevel,
    u: &Plane,
    v: &Plane,
    col_w: &[f32],
    wy: f32,
    y: usize,
    out: &mut [[f32; 5]],
) {
    let (w, h) = (r0.width, r0.height);
    let c0 = &r0.coeffs[y * w..(y + 1) * w];
    let x0 = &r0.cross[y * w..(y + 1) * w];
    let (ur, vr) = (u.row(y), v.row(y));
    // Pass 1 (gathers): the second image's coefficients at the displaced positions, stored in
    // `out` for now. Outside, OpenCV uses only the first image's terms: that is b = 0 and
    // A = A1 for the second image's contribution, so pass 2 needs no branch.
    // Every slice re-cut to exactly `w` so that indexing by `x < w` needs no bounds checks
    // (long iterator zips compiled to slower code here).
    let (c0, x0, ur, vr, col_w, out) = (&c0[..w], &x0[..w], &ur[..w], &vr[..w], &col_w[..w], &mut out[..w]);
    for x in 0..w {
        let (p0, q0, dx, dy) = (c0[x], x0[x], ur[x], vr[x]);
        let sample = &mut out[x];
        let fx = x as f32 + dx;
        let fy = y as f32 + dy;
        let ix = floor_i32(fx);
        let iy = floor_i32(fy);
        // `0 <= ix < w - 1` and `0 <= iy < h - 1`: the 2x2 neighbourhood is inside.
        *sample = if (ix as u32) < (w - 1) as u32 && (iy as u32) < (h - 1) as u32 {
            let (ax, ay) = (fx - ix as f32, fy - iy as f32);
            let i = iy as usize * w + ix as usize;
            let (t0, t1) = (r1.coeffs[i], r1.coeffs[i + 1]);
            let (b0, b1) = (r1.coeffs[i + w], r1.coeffs[i + w + 1]);
            let mut s = [0.0f32; 4];
            for c in 0..4 {
                let t = t0[c] + ax * (t1[c] - t0[c]);
                let b = b0[c] + ax * (b1[c] - b0[c]);
                s[c] = t + ay * (b - t);
            }
            let cr = &r1.cross;
            let t = cr[i] + ax * (cr[i + 1] - cr[i]);
            let b = cr[i + w] + ax * (cr[i + w + 1] - cr[i + w]);
            [s[0], s[1], s[2], s[3], t + ay * (b - t)]
        } else {
            [0.0, 0.0, p0[2], p0[3], q0]
        };
    }
    // Pass 2 (branch-free arithmetic): the five products.
    for x in 0..w {
        let (p0, q0, dx, dy, wx) = (c0[x], x0[x], ur[x], vr[x], col_w[x]);
        let px = &mut out[x];
        let s = *px;
        let sc = wx * wy;
        let axx = (p0[2] + s[2]) * 0.5 * sc;
        let ayy = (p0[3] + s[3]) * 0.5 * sc;
        let axy = (q0 + s[4]) * 0.25 * sc;
        // db = (b1 - b2) / 2 + A d, with A and db both attenuated near the border.
        let bx = (p0[0] - s[0]) * 0.5 * sc + axx * dx + axy * dy;
        let by = (p0[1] - s[1]) * 0.5 * sc + axy * dx + ayy * dy;
        *px =
            [axx * axx + axy * axy, (axx + ayy) * axy, ayy * ayy + axy * axy, axx * bx + axy * by, axy * bx + ayy * by];
    }
}

/// One-shot flow with OpenCV's argument order:
/// `calcOpticalFlowFarneback(prev, next, flow, pyr_scale, levels, winsize, iterations, poly_n,
/// poly_sigma, flags)`; `initial` plays the role of `OPTFLOW_USE_INITIAL_FLOW`.
pub fn calc_optical_flow_farneback(
    prev: &Plane,
    next: &Plane,
    params: &FarnebackParams,
    initial: Option<&FlowField>,
) -> Result<FlowField> {
    Farneback::new(*params)?.flow(prev, next, initial)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn parameters_are_validated() {
        let mut p = FarnebackParams::OPENCV_DEFAULTS;
        assert!(Farneback::new(p).is_ok());
        p.poly_n = 6;
        assert!(Farneback::new(p).is_err());
        p = FarnebackParams::OPENCV_DEFAULTS;
        p.pyr_scale = 1.0;
        assert!(Farneback::new(p).is_err());
        p.pyr_scale = f64::NAN;
        assert!(Farneback::new(p).is_err());
    }

    #[test]
    fn opencv_positional_arguments() {
        let p = FarnebackParams::from_opencv(0.5, 5, 13, 10, 5, 1.1, 0).unwrap();
        assert_eq!(p, FarnebackParams::OPENCV_DEFAULTS);
        let g = FarnebackParams::from_opencv(0.5, 3, 15, 3, 5, 1.2, OPTFLOW_FARNEBACK_GAUSSIAN).unwrap();
        assert!(g.gaussian_window);
        assert!(FarnebackParams::from_opencv(0.5, -1, 13, 10, 5, 1.1, 0).is_err());
        assert!(FarnebackParams::from_opencv(0.5, 5, 13, 10, 5, 1.1, 1).is_err());
        assert!(FarnebackParams::from_opencv(0.5, 5, 13, 10, 6, 1.1, 0).is_err());
    }

    #[test]
    fn level_geometry_follows_opencv() {
        let f = Farneback::new(FarnebackParams::OPENCV_DEFAULTS).unwrap();
        let g = f.geometry(584, 388);
        // 584 x 388 -> levels 0..=3 (1/16 would be 24 pixels high).
        assert_eq!(g.len(), 4);
        assert_eq!((g[3].width, g[3].height), (73, 48)); // 48.5 rounds to even
        assert_eq!(g[3].smooth_ksize, 19);
        assert_eq!(g[0].smooth_ksize, 3);
        assert_eq!(f.geometry(640, 480).len(), 4);
    }

    #[test]
    fn tiny_and_mismatched_inputs_do_not_panic() {
        let f = Farneback::new(FarnebackParams::OPENCV_DEFAULTS).unwrap();
        let a = Plane::filled(1, 1, 3.0).unwrap();
        let flow = f.flow(&a, &a, None).unwrap();
        assert_eq!(flow.get(0, 0), Some((0.0, 0.0)));
        let b = Plane::filled(2, 1, 3.0).unwrap();
        assert!(f.flow(&a, &b, None).is_err());
        let c = Plane::filled(3, 7, 1.0).unwrap();
        assert!(f.flow(&c, &c, None).is_ok());
    }

    #[test]
    fn expansion_of_a_quadratic_is_exact_inside() {
        let basis = PolyBasis::new(5, 1.1).unwrap();
        // f = 0.5 x^2 + 0.25 y^2 + 0.1 x y + 2 x - 3 y + 7 around the centre pixel (20, 20).
        let (w, h) = (41, 41);
        let data = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32 - 20.0, (i / w) as f32 - 20.0);
                0.5 * x * x + 0.25 * y * y + 0.1 * x * y + 2.0 * x - 3.0 * y + 7.0
            })
            .collect();
        let img = Plane::from_vec(w, h, data).unwrap();
        let lvl = poly_expand(&img, &basis).unwrap();
        let q = lvl.coeffs[20 * w + 20];
        let c = [q[0], q[1], q[2], q[3], lvl.cross[20 * w + 20]];
        let expect = [2.0, -3.0, 0.5, 0.25, 0.1];
        for (a, b) in c.iter().zip(expect) {
            // The dropped x^2-y^2 coupling biases the quadratic terms slightly, as in OpenCV.
            assert!((a - b).abs() < 0.05 * b.abs().max(1.0), "{c:?}");
        }
    }
}
