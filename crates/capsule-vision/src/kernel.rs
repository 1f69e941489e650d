//! Gaussian kernels as OpenCV and scipy build them, for the separable passes of [`crate::conv`].

use crate::error::{Result, invalid};

/// OpenCV's `getGaussianKernel(ksize, sigma, CV_32F)`: for `sigma <= 0` and `ksize` 1, 3, 5 or 7
/// the fixed binomial-like tables, otherwise sampled and normalised with
/// `sigma = 0.3 ((ksize - 1) / 2 - 1) + 0.8` when `sigma <= 0`.
pub fn gaussian_kernel_opencv(ksize: usize, sigma: f64) -> Result<Vec<f32>> {
    if ksize == 0 || ksize.is_multiple_of(2) {
        return Err(invalid("ksize", format!("{ksize} is not odd")));
    }
    if sigma <= 0.0 {
        let table: Option<&[f32]> = match ksize {
            1 => Some(&[1.0]),
            3 => Some(&[0.25, 0.5, 0.25]),
            5 => Some(&[0.0625, 0.25, 0.375, 0.25, 0.0625]),
            7 => Some(&[0.03125, 0.109375, 0.21875, 0.28125, 0.21875, 0.109375, 0.03125]),
            _ => None,
        };
        if let Some(t) = table {
            return Ok(t.to_vec());
        }
    }
    let sigma = if sigma > 0.0 { sigma } else { ((ksize as f64 - 1.0) * 0.5 - 1.0) * 0.3 + 0.8 };
    let c = (ksize / 2) as f64;
    let scale = -0.5 / (sigma * sigma);
    let raw: Vec<f64> = (0..ksize).map(|i| ((i as f64 - c).powi(2) * scale).exp()).collect();
    let s: f64 = raw.iter().sum();
    Ok(raw.iter().map(|v| (v / s) as f32).collect())
}

/// scipy's `_gaussian_kernel1d(sigma, order, radius)` for order 0 or 1, already mirrored for
/// use as a correlation kernel here (scipy correlates with the reversed kernel). Order 1 is the
/// derivative `x / sigma^2 * g(x)` of the normalised Gaussian (positive for rising intensity).
pub fn gaussian_kernel_scipy(sigma: f64, order: u32, radius: usize) -> Result<Vec<f32>> {
    if !(sigma > 0.0 && sigma.is_finite()) {
        return Err(invalid("sigma", format!("{sigma} must be positive and finite")));
    }
    let s2 = sigma * sigma;
    let xs: Vec<f64> = (-(radius as isize)..=radius as isize).map(|x| x as f64).collect();
    let phi: Vec<f64> = xs.iter().map(|x| (-0.5 / s2 * x * x).exp()).collect();
    let sum: f64 = phi.iter().sum();
    match order {
        0 => Ok(phi.iter().map(|p| (p / sum) as f32).collect()),
        1 => Ok(xs.iter().zip(&phi).map(|(x, p)| (x / s2 * p / sum) as f32).collect()),
        _ => Err(invalid("order", "only orders 0 and 1 are supported")),
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn opencv_kernels() {
        assert_eq!(gaussian_kernel_opencv(3, 0.0).unwrap(), vec![0.25, 0.5, 0.25]);
        let k = gaussian_kernel_opencv(9, 1.5).unwrap();
        assert!((k.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert!(gaussian_kernel_opencv(4, 1.0).is_err());
        let d = gaussian_kernel_scipy(1.0, 1, 4).unwrap();
        assert!(d[5] > 0.0 && d[3] < 0.0 && d[4] == 0.0);
    }
}
