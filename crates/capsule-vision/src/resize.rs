//! Resizing planes with OpenCV's geometry: bilinear (`INTER_LINEAR`) and area averaging
//! (`INTER_AREA`).

use crate::error::Result;
use crate::image::Plane;

/// Bilinear resize with OpenCV's `INTER_LINEAR` geometry: pixel centres aligned
/// (`sx = (dx + 0.5) * src_w / dst_w - 0.5`), samples clamped at the borders.
pub fn resize_bilinear(src: &Plane, dst_w: usize, dst_h: usize) -> Result<Plane> {
    crate::image::checked_area(dst_w, dst_h)?;
    let (sw, sh) = (src.width(), src.height());
    if sw == dst_w && sh == dst_h {
        return Ok(src.clone());
    }
    let xs = linear_taps(sw, dst_w);
    let ys = linear_taps(sh, dst_h);
    let mut dst = Plane::zeros_unchecked(dst_w, dst_h);
    let mut tmp = vec![0.0f32; dst_w];
    let mut tmp2 = vec![0.0f32; dst_w];
    for (dy, &(y0, y1, fy)) in ys.iter().enumerate() {
        horizontal_linear(src.row(y0), &xs, &mut tmp);
        horizontal_linear(src.row(y1), &xs, &mut tmp2);
        for ((o, &a), &b) in dst.row_mut(dy).iter_mut().zip(&tmp).zip(&tmp2) {
            *o = a + fy * (b - a);
        }
    }
    Ok(dst)
}

#[inline]
fn horizontal_linear(row: &[f32], xs: &[(usize, usize, f32)], out: &mut [f32]) {
    for (o, &(x0, x1, fx)) in out.iter_mut().zip(xs) {
        let a = row[x0];
        *o = a + fx * (row[x1] - a);
    }
}

/// Source index pairs and weights of OpenCV's linear interpolation from `n_src` to `n_dst`.
pub(crate) fn linear_taps(n_src: usize, n_dst: usize) -> Vec<(usize, usize, f32)> {
    let scale = n_src as f64 / n_dst as f64;
    (0..n_dst)
        .map(|d| {
            let f = ((d as f64 + 0.5) * scale - 0.5) as f32;
            let s = f.floor();
            let mut frac = f - s;
            let mut s0 = s as isize;
            if s0 < 0 {
                s0 = 0;
                frac = 0.0;
            }
            if s0 >= n_src as isize - 1 {
                s0 = n_src as isize - 1;
                frac = 0.0;
            }
            let s0 = s0 as usize;
            (s0, (s0 + 1).min(n_src - 1), frac)
        })
        .collect()
}

/// Area-averaging resize (OpenCV `INTER_AREA` for shrinking: every destination pixel is the
/// mean of the source area it covers, with fractional weights at its edges); for enlarging it
/// falls back to [`resize_bilinear`], as OpenCV does.
pub fn resize_area(src: &Plane, dst_w: usize, dst_h: usize) -> Result<Plane> {
    crate::image::checked_area(dst_w, dst_h)?;
    let (sw, sh) = (src.width(), src.height());
    if dst_w > sw || dst_h > sh {
        return resize_bilinear(src, dst_w, dst_h);
    }
    let xw = area_weights(sw, dst_w);
    let yw = area_weights(sh, dst_h);
    let mut tmp = Plane::zeros_unchecked(dst_w, sh);
    for y in 0..sh {
        let row = src.row(y);
        for (o, taps) in tmp.row_mut(y).iter_mut().zip(&xw) {
            *o = taps.iter().map(|&(i, wgt)| row[i] * wgt).sum();
        }
    }
    let mut dst = Plane::zeros_unchecked(dst_w, dst_h);
    for (dy, taps) in yw.iter().enumerate() {
        let out = dst.row_mut(dy);
        for &(i, wgt) in taps {
            for (o, &v) in out.iter_mut().zip(tmp.row(i)) {
                *o += wgt * v;
            }
        }
    }
    Ok(dst)
}

fn area_weights(n_src: usize, n_dst: usize) -> Vec<Vec<(usize, f32)>> {
    let scale = n_src as f64 / n_dst as f64;
    (0..n_dst)
        .map(|d| {
            let (a, b) = (d as f64 * scale, ((d + 1) as f64 * scale).min(n_src as f64));
            let mut taps = Vec::new();
            let mut i = a.floor() as usize;
            while (i as f64) < b && i < n_src {
                let lo = a.max(i as f64);
                let hi = b.min(i as f64 + 1.0);
                if hi > lo {
                    taps.push((i, ((hi - lo) / scale) as f32));
                }
                i += 1;
            }
            taps
        })
        .collect()
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn test_plane(w: usize, h: usize) -> Plane {
        let data = (0..w * h).map(|i| ((i * 37 + 11) % 97) as f32 * 0.5 - 10.0).collect();
        Plane::from_vec(w, h, data).unwrap()
    }

    #[test]
    fn resizes() {
        let src = test_plane(8, 6);
        let same = resize_bilinear(&src, 8, 6).unwrap();
        assert_eq!(same, src);
        let half = resize_bilinear(&src, 4, 3).unwrap();
        // Exact halving samples at the middle of each 2x2 block.
        let expect =
            (src.get(0, 0).unwrap() + src.get(1, 0).unwrap() + src.get(0, 1).unwrap() + src.get(1, 1).unwrap()) / 4.0;
        assert!((half.get(0, 0).unwrap() - expect).abs() < 1e-4);
        let area = resize_area(&src, 4, 3).unwrap();
        assert!((area.get(0, 0).unwrap() - expect).abs() < 1e-4);
        let area = resize_area(&src, 3, 2).unwrap();
        let mean_src: f32 = src.data().iter().sum::<f32>() / 48.0;
        let mean_dst: f32 = area.data().iter().sum::<f32>() / 6.0;
        assert!((mean_src - mean_dst).abs() < 1e-3);
        assert!(resize_bilinear(&src, 0, 3).is_err());
    }
}
