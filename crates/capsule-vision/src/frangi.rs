//! Multi-scale Frangi vesselness (Frangi et al., MICCAI 1998) reproducing
//! `skimage.filters.frangi` (scikit-image 0.26) for 2-D images, and the vessel enhancement of
//! the fusion paper (its Fig. 2) built on it.
//!
//! Per scale `sigma`, as scikit-image does:
//! - **Hessian by Gaussian derivatives**: two successive first-order Gaussian-derivative
//!   filters of `sigma / sqrt(2)` each (`hessian_matrix(..., use_gaussian_derivatives=True)`),
//!   i.e. `H_rr = d_r(d_r(I))`, `H_rc = d_c(d_r(I))`, `H_cc = d_c(d_c(I))`, where `d_a` is the
//!   derivative of a Gaussian along axis `a` with plain Gaussian smoothing along the other; the
//!   border mode applies at every pass (scipy `gaussian_filter`). No `sigma^2` normalisation
//!   (scikit-image's Frangi has none; its `sato` filter does).
//! - scipy's kernel radius is `int(truncate * sigma / sqrt 2 + 0.5)` with `truncate = 100` when
//!   `sigma <= 1`, else 8; taps below about `1e-8` of the kernel's peak are dropped here (a deliberate
//!   departure, below f32 resolution, that saves up to 15x on `sigma = 1`).
//! - **Eigenvalues** `(H_rr + H_cc) / 2 +- sqrt(H_rc^2 + ((H_rr - H_cc) / 2)^2)` ordered by
//!   magnitude, `|l1| <= |l2|`; `l2` clipped to at least `1e-10` (so a wrong-polarity `l2` gives
//!   zero response); `R_b = |l1| / l2`, `S = sqrt(l1^2 + l2^2)`.
//! - **Response** `exp(-R_b^2 / (2 beta^2)) * (1 - exp(-S^2 / (2 gamma^2)))` (the plate term is
//!   1 in 2-D), maximum over the scales (starting from 0).
//! - `gamma = None` is resolved **once**, from the first sigma in the given order, as half the
//!   maximum of `S` over the image (1 if that is 0), and kept for the other sigmas.
//! - `black_ridges = false` negates the image first.
//!
//! Arithmetic is `f32` (scikit-image uses `float64` for `uint8 / 255` input); the tests bound the
//! difference to the golden maps.

use crate::conv::{Border, filter_cols_into, filter_rows_into, gaussian_kernel_scipy, resize_bilinear};
use crate::error::{Result, invalid};
use crate::image::Plane;

/// Parameters of [`frangi`], with `skimage.filters.frangi`'s names and defaults except `sigmas`
/// (scikit-image's default is `range(1, 10, 2)`; the pipeline uses 1-4).
#[derive(Debug, Clone, PartialEq)]
pub struct FrangiParams {
    /// Scales (pixels), applied in this order (the order matters for `gamma = None`).
    pub sigmas: Vec<f64>,
    /// Plate sensitivity (no effect in 2-D, kept for parity with scikit-image).
    pub alpha: f64,
    /// Blob sensitivity.
    pub beta: f64,
    /// Structure sensitivity; `None` = half the maximum Hessian norm at the first scale.
    pub gamma: Option<f64>,
    /// Detect dark ridges on a bright background (true) or bright ridges (false).
    pub black_ridges: bool,
    /// Border handling; scikit-image's default `mode='reflect'` is [`Border::Reflect`].
    pub border: Border,
    /// Speed-up beyond scikit-image: scales `sigma >= this` are computed on the image halved by
    /// 2x2 averaging (Hessian at `sqrt(sigma^2 - 1/4) / 2` there, divided by 4; their maximum
    /// response interpolated back bilinearly). An approximation, bounded against the goldens in
    /// the tests; `None` (the default) reproduces scikit-image.
    pub downsample_from: Option<f64>,
}

impl Default for FrangiParams {
    fn default() -> Self {
        Self {
            sigmas: vec![1.0, 2.0, 3.0, 4.0],
            alpha: 0.5,
            beta: 0.5,
            gamma: None,
            black_ridges: true,
            border: Border::Reflect,
            downsample_from: None,
        }
    }
}

impl FrangiParams {
    /// Checks the ranges.
    pub fn validate(&self) -> Result<()> {
        if self.sigmas.is_empty() || self.sigmas.len() > 64 {
            return Err(invalid("sigmas", "must list 1 to 64 scales"));
        }
        if let Some(s) = self.sigmas.iter().find(|s| !(**s > 0.0 && **s <= 256.0)) {
            return Err(invalid("sigmas", format!("{s} is not in (0, 256]")));
        }
        for (name, v) in [("alpha", self.alpha), ("beta", self.beta)] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(invalid(name, format!("{v} must be positive and finite")));
            }
        }
        if let Some(g) = self.gamma
            && !(g > 0.0 && g.is_finite())
        {
            return Err(invalid("gamma", format!("{g} must be positive and finite")));
        }
        Ok(())
    }
}

/// scipy's Gaussian kernel of the given order for `sigma / sqrt 2`, negligible taps trimmed.
fn half_sigma_kernel(sigma: f64, order: u32) -> Result<Vec<f32>> {
    let s = sigma / std::f64::consts::SQRT_2;
    let truncate = if sigma > 1.0 { 8.0 } else { 100.0 };
    let radius = (truncate * s + 0.5) as usize;
    // Beyond x = s * sqrt(2 ln 1e8) the Gaussian is below 1e-8 of its peak, under f32's
    // resolution of the sums (the derivative's extra factor x / s^2 is covered by one more tap).
    let keep = ((s * (2.0 * 1e8f64.ln()).sqrt()).ceil() as usize + 1).min(radius);
    let full = gaussian_kernel_scipy(s, order, radius)?;
    Ok(full[radius - keep..=radius + keep].to_vec())
}

/// The three Hessian planes `(H_rr, H_rc, H_cc)` at one scale (rows = y, columns = x).
pub fn hessian(image: &Plane, sigma: f64, border: Border) -> Result<[Plane; 3]> {
    let g = half_sigma_kernel(sigma, 0)?;
    let d = half_sigma_kernel(sigma, 1)?;
    let (w, h) = (image.width(), image.height());
    let plane = || Plane::zeros_unchecked(w, h);
    // scipy order: axis 0 (rows, y: a column pass here) then axis 1 (x: a row pass). Passes
    // along different axes commute, so the x pass runs first where that shares work. Two
    // scratch planes are reused for every intermediate.
    let (mut t, mut grad_r, mut grad_c) = (plane(), plane(), plane());
    filter_rows_into(image, &g, border, &mut t)?;
    filter_cols_into(&t, &d, border, &mut grad_r)?;
    filter_rows_into(image, &d, border, &mut t)?;
    filter_cols_into(&t, &g, border, &mut grad_c)?;
    let (mut h_rr, mut h_rc) = (plane(), plane());
    filter_rows_into(&grad_r, &g, border, &mut t)?;
    filter_cols_into(&t, &d, border, &mut h_rr)?;
    filter_rows_into(&grad_r, &d, border, &mut t)?;
    filter_cols_into(&t, &g, border, &mut h_rc)?;
    filter_rows_into(&grad_c, &d, border, &mut t)?;
    // `grad_r` is no longer needed: it receives H_cc.
    filter_cols_into(&t, &g, border, &mut grad_r)?;
    Ok([h_rr, h_rc, grad_r])
}

/// Frangi vesselness of `image` (any scale; scikit-image is usually given `uint8 / 255`).
/// Output values are in [0, 1]. One thread; see [`frangi_parallel`].
pub fn frangi(image: &Plane, params: &FrangiParams) -> Result<Plane> {
    frangi_parallel(image, params, 1)
}

/// Ordered eigenvalues of one scale (`|l1| <= |l2|`), at full or half resolution, and the
/// maximum of `l1^2 + l2^2`.
struct Eigen {
    l1: Vec<f32>,
    l2: Vec<f32>,
    s2_max: f32,
    half: bool,
}

/// Eigenvalues of the Hessian of `img` at `sigma`; on the half-resolution image `small` (if
/// given) the Hessian is taken at `sqrt(sigma^2 - 1/4) / 2` (2x2 averaging already has variance
/// 1/4 px^2 per axis) and divided by 4 (second derivatives at half the sampling rate).
fn eigen_planes(img: &Plane, small: Option<&Plane>, sigma: f64, border: Border) -> Result<Eigen> {
    let (src, s, scale) = match small {
        Some(p) => (p, (sigma * sigma - 0.25).max(1e-6).sqrt() / 2.0, 0.25f32),
        None => (img, sigma, 1.0f32),
    };
    let [hrr, hrc, hcc] = hessian(src, s, border)?;
    let n = src.data().len();
    let (mut l1s, mut l2s) = (vec![0.0f32; n], vec![0.0f32; n]);
    for ((((l1o, l2o), &a), &b), &c) in
        l1s.iter_mut().zip(l2s.iter_mut()).zip(hrr.data()).zip(hrc.data()).zip(hcc.data())
    {
        let (a, b, c) = (a * scale, b * scale, c * scale);
        let mean = 0.5 * (a + c);
        let half_diff = 0.5 * (a - c);
        let root = (b * b + half_diff * half_diff).sqrt();
        let (e0, e1) = (mean + root, mean - root);
        let swap = e0.abs() > e1.abs();
        *l1o = if swap { e1 } else { e0 };
        *l2o = if swap { e0 } else { e1 };
    }
    let s2_max = l1s.iter().zip(&l2s).map(|(a, b)| a * a + b * b).fold(0.0f32, f32::max);
    Ok(Eigen { l1: l1s, l2: l2s, s2_max, half: small.is_some() })
}

/// 2x2 block averages (`floor(w / 2) x floor(h / 2)`; an odd last row or column is dropped,
/// which shifts nothing: block `i` is centred on full-resolution `2 i + 0.5`).
fn halve(img: &Plane) -> Plane {
    let (w, h) = (img.width() / 2, img.height() / 2);
    let mut out = Plane::zeros_unchecked(w, h);
    for y in 0..h {
        let (r0, r1) = (img.row(2 * y), img.row(2 * y + 1));
        for (x, o) in out.row_mut(y).iter_mut().enumerate() {
            *o = 0.25 * (r0[2 * x] + r0[2 * x + 1] + r1[2 * x] + r1[2 * x + 1]);
        }
    }
    out
}

/// `out = max(out, response(l1, l2))` elementwise.
fn max_response(out: &mut [f32], l1s: &[f32], l2s: &[f32], inv_2beta2: f32, inv_2gamma2: f32) {
    for ((o, &l1), &l2) in out.iter_mut().zip(l1s).zip(l2s) {
        let l2c = l2.max(1e-10);
        let rb = l1.abs() / l2c;
        let s2 = l1 * l1 + l2 * l2;
        let blob = exp_neg(rb * rb * inv_2beta2);
        let structure = 1.0 - exp_neg(s2 * inv_2gamma2);
        // `f32::max` ignores a NaN (only possible from NaN input), keeping the maximum defined.
        *o = o.max(blob * structure);
    }
}

fn resolve_gamma(gamma: Option<f64>, first_s2_max: f32) -> f64 {
    gamma.unwrap_or_else(|| {
        let g = f64::from(first_s2_max.sqrt()) / 2.0;
        if g == 0.0 { 1.0 } else { g }
    })
}

/// [`frangi`] on up to `threads` threads (scales are shared out, largest first, then the
/// response is computed by bands of rows). Same result as one thread, bit for bit.
///
/// With [`FrangiParams::downsample_from`], the scales at or above it are computed on the image
/// halved by 2x2 averaging, their responses maximised there and the maximum interpolated
/// bilinearly to full resolution before the maximum with the full-resolution scales.
pub fn frangi_parallel(image: &Plane, params: &FrangiParams, threads: usize) -> Result<Plane> {
    params.validate()?;
    let negated;
    let img = if params.black_ridges {
        image
    } else {
        negated = image.scaled(-1.0);
        &negated
    };
    let (w, h) = (img.width(), img.height());
    let inv_2beta2 = (1.0 / (2.0 * params.beta * params.beta)) as f32;
    let threads = threads.clamp(1, params.sigmas.len());
    let is_half = |sigma: f64| params.downsample_from.is_some_and(|f| sigma >= f) && w >= 4 && h >= 4;
    let small = params.sigmas.iter().any(|&s| is_half(s)).then(|| halve(img));
    let task = |i: usize| -> Result<Eigen> {
        let sigma = params.sigmas[i];
        eigen_planes(img, small.as_ref().filter(|_| is_half(sigma)), sigma, params.border)
    };
    // Phase 1: eigenvalues of every scale, the costliest first when threads share them out.
    let eigen: Vec<Eigen> = if threads == 1 {
        (0..params.sigmas.len()).map(task).collect::<Result<_>>()?
    } else {
        let mut order: Vec<usize> = (0..params.sigmas.len()).collect();
        order.sort_by(|&a, &b| {
            let cost = |i: usize| params.sigmas[i] / if is_half(params.sigmas[i]) { 8.0 } else { 1.0 };
            cost(b).total_cmp(&cost(a))
        });
        let next = std::sync::atomic::AtomicUsize::new(0);
        type Done = Vec<(usize, Result<Eigen>)>;
        let joined: Vec<std::thread::Result<Done>> = std::thread::scope(|s| {
            let handles: Vec<_> = (0..threads)
                .map(|_| {
                    s.spawn(|| {
                        let mut done = Vec::new();
                        loop {
                            let k = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                            let Some(&i) = order.get(k) else { break };
                            done.push((i, task(i)));
                        }
                        done
                    })
                })
                .collect();
            handles.into_iter().map(|t| t.join()).collect()
        });
        let mut slots: Vec<Option<Eigen>> = (0..params.sigmas.len()).map(|_| None).collect();
        for part in joined {
            for (i, r) in part.map_err(|_| invalid("frangi", "a worker thread panicked"))? {
                slots[i] = Some(r?);
            }
        }
        slots
            .into_iter()
            .map(|e| e.ok_or_else(|| invalid("frangi", "a scale was not computed")))
            .collect::<Result<_>>()?
    };
    // gamma = None: half the largest Hessian norm of the first scale in the given order.
    let g = resolve_gamma(params.gamma, eigen[0].s2_max);
    let inv_2gamma2 = (1.0 / (2.0 * g * g)) as f32;
    // Phase 2: responses, maximised over the full-resolution scales by bands of rows.
    let mut out = Plane::zeros_unchecked(w, h);
    let band = h.div_ceil(threads) * w;
    let full: Vec<&Eigen> = eigen.iter().filter(|e| !e.half).collect();
    std::thread::scope(|s| {
        let mut chunks = out.data_mut().chunks_mut(band).enumerate();
        let first = chunks.next();
        for (b, chunk) in chunks {
            let full = &full;
            s.spawn(move || {
                let range = b * band..b * band + chunk.len();
                for e in full {
                    max_response(chunk, &e.l1[range.clone()], &e.l2[range.clone()], inv_2beta2, inv_2gamma2);
                }
            });
        }
        // The calling thread takes the first band.
        if let Some((_, chunk)) = first {
            for e in &full {
                max_response(chunk, &e.l1[..chunk.len()], &e.l2[..chunk.len()], inv_2beta2, inv_2gamma2);
            }
        }
    });
    if let Some(small) = &small {
        let mut coarse = Plane::zeros_unchecked(small.width(), small.height());
        for e in eigen.iter().filter(|e| e.half) {
            max_response(coarse.data_mut(), &e.l1, &e.l2, inv_2beta2, inv_2gamma2);
        }
        let up = resize_bilinear(&coarse, w, h)?;
        for (o, &v) in out.data_mut().iter_mut().zip(up.data()) {
            *o = o.max(v);
        }
    }
    Ok(out)
}

/// `exp(-t)` for `t >= 0` (NaN and negative `t` are treated as 0), branch-free so that the
/// response loop vectorises: `2^(-t log2 e)` split into an integer power of two built from the
/// exponent bits and a degree-6 polynomial of the remainder. Relative error below 1e-6
/// (checked against `f32::exp` in the tests); underflows to 0 beyond `t = 87`.
#[inline]
fn exp_neg(t: f32) -> f32 {
    // The 1.5 * 2^23 trick rounds to an integer and leaves it in the low mantissa bits, so
    // the power of two is built with integer lane operations (no float-to-int conversion,
    // which would not vectorise with Rust's saturating semantics).
    const MAGIC: f32 = 12_582_912.0;
    let t = t.clamp(0.0, 87.0);
    let t = if t.is_nan() { 0.0 } else { t }; // clamp keeps NaN
    let z = -t * std::f32::consts::LOG2_E; // in [-125.6, 0]
    let r = z + MAGIC;
    let n = r - MAGIC; // z rounded to an integer (as f32)
    let n_int = (r.to_bits() as i32).wrapping_sub(MAGIC.to_bits() as i32); // same, as i32
    // x = -t - n ln 2 in [-ln2 / 2, ln2 / 2], with ln 2 split (Cody-Waite) so that the
    // reduction stays exact in f32; then e^x by its Taylor series to degree 6.
    let x = (-t - n * 0.693_359_4) - n * -2.121_944_4e-4;
    let p = 1.0 + x * (1.0 + x * (0.5 + x * (1.0 / 6.0 + x * (1.0 / 24.0 + x * (1.0 / 120.0 + x * (1.0 / 720.0))))));
    // n >= -126 here, so the biased exponent n + 127 is a normal one.
    let scale = f32::from_bits(((n_int + 127) as u32) << 23);
    if t >= 87.0 { 0.0 } else { p * scale }
}

/// Vessel enhancement (the paper's Fig. 2): vessels are darkened in proportion to their
/// vesselness, so that the flow sees their texture on otherwise homogeneous tissue. The default
/// is sigmas 1-4, dark ridges, `strength` 0.5, scales >= 2 at half resolution.
#[derive(Debug, Clone, PartialEq)]
pub struct EnhanceParams {
    /// Frangi parameters (dark ridges by default: blood vessels are darker than the mucosa).
    pub frangi: FrangiParams,
    /// `k` in the formula of [`enhance_vessels`]; 0 leaves the frame unchanged.
    pub strength: f32,
    /// Threads for the Frangi filter ([`frangi_parallel`]); 1 = the calling thread only.
    pub threads: usize,
}

impl Default for EnhanceParams {
    fn default() -> Self {
        // Scales 2-4 at half resolution: about 2.5x faster; the approximation (mean |diff|
        // < 1.5e-3 against scikit-image, see the tests) is far below what blending can show.
        Self {
            frangi: FrangiParams { downsample_from: Some(2.0), ..FrangiParams::default() },
            strength: 0.5,
            threads: 1,
        }
    }
}

/// Enhanced frame `E = clamp(I - k * 255 * V / max(V), 0, 255)` for dark ridges
/// (`I + k * 255 * V / max(V)` for bright ridges), where `I` is the grey frame on the 0..255
/// scale, `V` its Frangi vesselness computed on `I / 255` (as scikit-image would be called) and
/// `k = strength`. If `V` is 0 everywhere the frame is returned unchanged. Returns `(E, V)`.
pub fn enhance_vessels(gray: &Plane, params: &EnhanceParams) -> Result<(Plane, Plane)> {
    if !(params.strength >= 0.0 && params.strength.is_finite()) {
        return Err(invalid("strength", format!("{} must be >= 0", params.strength)));
    }
    let v = frangi_parallel(&gray.scaled(1.0 / 255.0), &params.frangi, params.threads)?;
    let vmax = v.data().iter().copied().fold(0.0f32, f32::max);
    let mut out = gray.clone();
    if vmax > 0.0 {
        let sign = if params.frangi.black_ridges { -1.0 } else { 1.0 };
        let k = sign * params.strength * 255.0 / vmax;
        for (o, &vv) in out.data_mut().iter_mut().zip(v.data()) {
            *o = (*o + k * vv).clamp(0.0, 255.0);
        }
    }
    Ok((out, v))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use std::ops::Neg;

    fn dark_line(w: usize, h: usize) -> Plane {
        let data = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32, (i / w) as f32);
                let d = (x - (w / 2) as f32).abs();
                // Depth varies slowly along the line, so that no eigenvalue is exactly 0 (with
                // l1 == 0 exactly, scikit-image's R_b = 0 / 1e-10 = 0 answers either polarity).
                let depth = 0.6 * (1.0 + 0.1 * (y / 5.0).sin());
                1.0 - depth * (-d * d / 4.0).exp()
            })
            .collect();
        Plane::from_vec(w, h, data).unwrap()
    }

    #[test]
    fn dark_line_responds_on_its_centre_only_for_black_ridges() {
        let img = dark_line(41, 30);
        let v = frangi(&img, &FrangiParams::default()).unwrap();
        let centre = v.get(20, 15).unwrap();
        assert!(centre > 0.5, "{centre}");
        assert!(v.get(2, 15).unwrap() < 0.01 * centre);
        let bright = FrangiParams { black_ridges: false, ..FrangiParams::default() };
        let vb = frangi(&img, &bright).unwrap();
        assert!(vb.get(20, 15).unwrap() < 1e-6);
        let (e, _) = enhance_vessels(&img.scaled(255.0), &EnhanceParams::default()).unwrap();
        assert!(e.get(20, 15).unwrap() < img.get(20, 15).unwrap() * 255.0 - 50.0);
        assert!((e.get(2, 15).unwrap() - img.get(2, 15).unwrap() * 255.0).abs() < 2.0);
    }

    #[test]
    fn flat_and_tiny_images_are_fine() {
        let flat = Plane::filled(5, 3, 0.5).unwrap();
        let v = frangi(&flat, &FrangiParams::default()).unwrap();
        assert!(v.data().iter().all(|&x| x == 0.0));
        let one = Plane::filled(1, 1, 0.5).unwrap();
        assert!(frangi(&one, &FrangiParams::default()).is_ok());
        let bad = FrangiParams { sigmas: vec![], ..FrangiParams::default() };
        assert!(frangi(&flat, &bad).is_err());
        let bad = FrangiParams { sigmas: vec![f64::NAN], ..FrangiParams::default() };
        assert!(frangi(&flat, &bad).is_err());
    }

    #[test]
    fn parallel_equals_sequential() {
        let img = dark_line(37, 23);
        for gamma in [None, Some(0.05)] {
            let p = FrangiParams { sigmas: vec![2.0, 1.0, 3.0], gamma, ..FrangiParams::default() };
            let one = frangi(&img, &p).unwrap();
            for t in [2, 3, 8] {
                assert_eq!(frangi_parallel(&img, &p, t).unwrap(), one);
            }
        }
    }

    #[test]
    fn fast_exp_is_accurate() {
        let mut worst = 0.0f64;
        for i in 0..200_000 {
            let t = i as f32 * 90.0 / 200_000.0;
            let e = f64::from(t).neg().exp();
            let got = f64::from(exp_neg(t));
            if e > 1e-37 {
                worst = worst.max((got - e).abs() / e);
            }
        }
        assert!(worst < 1e-6, "{worst}");
        assert_eq!(exp_neg(f32::NAN), 1.0);
        assert_eq!(exp_neg(f32::INFINITY), 0.0);
        assert_eq!(exp_neg(0.0), 1.0);
    }

    #[test]
    fn trimmed_kernels_keep_the_mass() {
        for sigma in [0.5, 1.0, 2.0, 4.0] {
            let k = half_sigma_kernel(sigma, 0).unwrap();
            assert!((k.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        }
    }
}
