//! Shi-Tomasi corners ("good features to track"), step for step as OpenCV's
//! `goodFeaturesToTrack` with `useHarrisDetector = false`: the minimum eigenvalue of the
//! gradient covariance (3x3 Sobel, unnormalized box sum over `block_size`, reflect-101
//! borders), values below `quality_level * max` zeroed, 3x3 local maxima (the border rows and
//! columns excluded), strongest first, then a greedy minimum-distance filter on a grid.

use capsule_vision::Plane;
use nalgebra::Point2;

use crate::error::{Result, VoError};

/// The parameters of [`good_features_to_track`] (OpenCV's names).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CornerParams {
    /// At most this many corners, strongest first (0: no limit).
    pub max_corners: usize,
    /// Corners weaker than `quality_level` times the strongest are dropped, in (0, 1].
    pub quality_level: f32,
    /// Minimum Euclidean distance between returned corners, pixels (< 1: no filter).
    pub min_distance: f32,
    /// Side of the box the gradient covariance is summed over (OpenCV's default 3).
    pub block_size: usize,
}

impl Default for CornerParams {
    fn default() -> Self {
        Self { max_corners: 1000, quality_level: 0.01, min_distance: 7.0, block_size: 3 }
    }
}

impl CornerParams {
    /// Checks the ranges.
    pub fn validate(&self) -> Result<()> {
        if !(self.quality_level > 0.0 && self.quality_level <= 1.0) {
            return Err(VoError::InvalidParameter {
                name: "quality_level",
                reason: format!("{} is not in (0, 1]", self.quality_level),
            });
        }
        if !(self.min_distance.is_finite() && self.min_distance >= 0.0) || self.min_distance > 1e6 {
            return Err(VoError::InvalidParameter {
                name: "min_distance",
                reason: format!("{} is not a finite distance in [0, 1e6]", self.min_distance),
            });
        }
        if self.block_size == 0 || self.block_size > 255 {
            return Err(VoError::InvalidParameter {
                name: "block_size",
                reason: format!("{} is not in 1..=255", self.block_size),
            });
        }
        Ok(())
    }
}

/// Index of `i` in `0..n` under OpenCV's BORDER_REFLECT_101 (`gfedcb|abcdefgh|gfedcba`),
/// for any offset; `n == 1` gives 0.
pub(crate) fn reflect101(i: isize, n: usize) -> usize {
    if n <= 1 {
        return 0;
    }
    let n = n as isize;
    let period = 2 * (n - 1);
    let mut k = i.rem_euclid(period);
    if k >= n {
        k = period - k;
    }
    k as usize
}

/// The minimum eigenvalue of the gradient covariance at every pixel, as OpenCV's
/// `cornerMinEigenVal(src, block_size, ksize = 3)` on a float image: Sobel derivatives scaled
/// by `1 / (4 block_size)`, products summed over the block, `(a + c) - sqrt((a - c)^2 + b^2)`
/// with `a`, `c` the halved diagonal. Row-major, `width * height` values.
pub fn min_eigen_map(image: &Plane, block_size: usize) -> Result<Vec<f32>> {
    if block_size == 0 || block_size > 255 {
        return Err(VoError::InvalidParameter {
            name: "block_size",
            reason: format!("{block_size} is not in 1..=255"),
        });
    }
    let (w, h) = (image.width(), image.height());
    let src = image.data();
    let scale = 1.0 / (4.0 * block_size as f32);
    // Column offsets of the 3-tap kernels, reflected once per image (not per pixel).
    let xm: Vec<usize> = (0..w).map(|x| reflect101(x as isize - 1, w)).collect();
    let xp: Vec<usize> = (0..w).map(|x| reflect101(x as isize + 1, w)).collect();
    // Products dx^2, dx dy, dy^2 per pixel.
    let n = w * h;
    let mut cxx = vec![0f32; n];
    let mut cxy = vec![0f32; n];
    let mut cyy = vec![0f32; n];
    for y in 0..h {
        let r0 = &src[reflect101(y as isize - 1, h) * w..][..w];
        let r1 = &src[y * w..][..w];
        let r2 = &src[reflect101(y as isize + 1, h) * w..][..w];
        let (oxx, oxy, oyy) = (&mut cxx[y * w..][..w], &mut cxy[y * w..][..w], &mut cyy[y * w..][..w]);
        let mut put = |x: usize, dx: f32, dy: f32| {
            let (dx, dy) = (dx * scale, dy * scale);
            oxx[x] = dx * dx;
            oxy[x] = dx * dy;
            oyy[x] = dy * dy;
        };
        // Sobel x: [-1 0 1] across, [1 2 1] down; Sobel y: the transpose.
        let sobel = |x: usize, a: usize, b: usize| {
            let dx = (r0[b] - r0[a]) + 2.0 * (r1[b] - r1[a]) + (r2[b] - r2[a]);
            let dy = (r2[a] + 2.0 * r2[x] + r2[b]) - (r0[a] + 2.0 * r0[x] + r0[b]);
            (dx, dy)
        };
        for x in [0, w - 1] {
            let (dx, dy) = sobel(x, xm[x], xp[x]);
            put(x, dx, dy);
        }
        if w >= 3 {
            // The interior without index tables, so that the loop vectorizes.
            let n = w - 2;
            let (a0, b0, c0) = (&r0[..n], &r0[1..=n], &r0[2..]);
            let (a1, c1) = (&r1[..n], &r1[2..]);
            let (a2, b2, c2) = (&r2[..n], &r2[1..=n], &r2[2..]);
            let (oxx, oxy, oyy) = (&mut cxx[y * w + 1..][..n], &mut cxy[y * w + 1..][..n], &mut cyy[y * w + 1..][..n]);
            for i in 0..n {
                let dx = ((c0[i] - a0[i]) + 2.0 * (c1[i] - a1[i]) + (c2[i] - a2[i])) * scale;
                let dy = ((a2[i] + 2.0 * b2[i] + c2[i]) - (a0[i] + 2.0 * b0[i] + c0[i])) * scale;
                oxx[i] = dx * dx;
                oxy[i] = dx * dy;
                oyy[i] = dy * dy;
            }
        }
    }
    let sxx = box_sum(&cxx, w, h, block_size);
    let sxy = box_sum(&cxy, w, h, block_size);
    let syy = box_sum(&cyy, w, h, block_size);
    Ok(sxx
        .iter()
        .zip(&sxy)
        .zip(&syy)
        .map(|((&xx, &xy), &yy)| {
            let a = xx * 0.5;
            let c = yy * 0.5;
            (a + c) - ((a - c) * (a - c) + xy * xy).sqrt()
        })
        .collect())
}

/// Unnormalized box sum of side `k`, anchor `k / 2`, reflect-101 borders (OpenCV's
/// `boxFilter(normalize = false)`): rows then columns.
fn box_sum(src: &[f32], w: usize, h: usize, k: usize) -> Vec<f32> {
    let anchor = (k / 2) as isize;
    let mut rows = vec![0f32; w * h];
    // Columns whose k taps are all inside, x in [anchor, w - k + anchor]: plain sums of
    // shifted slices; the others through reflect-101.
    let inner = if w >= k { anchor as usize..(w - k + anchor as usize + 1) } else { 0..0 };
    for y in 0..h {
        let s = &src[y * w..][..w];
        let d = &mut rows[y * w..][..w];
        for x in (0..w).filter(|x| !inner.contains(x)) {
            d[x] = (0..k).map(|j| s[reflect101(x as isize + j as isize - anchor, w)]).sum();
        }
        if !inner.is_empty() {
            let out = &mut d[inner.clone()];
            let m = out.len();
            for j in 0..k {
                for (o, &v) in out.iter_mut().zip(&s[j..j + m]) {
                    *o += v;
                }
            }
        }
    }
    let mut out = vec![0f32; w * h];
    for y in 0..h {
        let d = &mut out[y * w..][..w];
        for j in 0..k {
            let yy = reflect101(y as isize + j as isize - anchor, h);
            for (o, &v) in d.iter_mut().zip(&rows[yy * w..][..w]) {
                *o += v;
            }
        }
    }
    out
}

/// Shi-Tomasi corners of `image` (see the module documentation), strongest first, at integer
/// pixel positions as OpenCV returns them. A flat image gives no corners.
pub fn good_features_to_track(image: &Plane, params: &CornerParams) -> Result<Vec<Point2<f32>>> {
    good_features_to_track_excluding(image, params, &[])
}

/// As [`good_features_to_track`], but corners closer than `min_distance` to any of `existing`
/// (points already tracked) are dropped too, and `max_corners` counts only the new ones.
pub fn good_features_to_track_excluding(
    image: &Plane,
    params: &CornerParams,
    existing: &[Point2<f32>],
) -> Result<Vec<Point2<f32>>> {
    params.validate()?;
    let (w, h) = (image.width(), image.height());
    if w < 3 || h < 3 {
        return Ok(Vec::new());
    }
    let mut eig = min_eigen_map(image, params.block_size)?;
    let max = eig.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if !max.is_finite() {
        return Err(VoError::NonFinite("image"));
    }
    let threshold = max * params.quality_level;
    for v in eig.iter_mut() {
        // THRESH_TOZERO: kept only if strictly above.
        if *v <= threshold {
            *v = 0.0;
        }
    }
    // 3x3 local maxima of the thresholded map (OpenCV's dilate compares against the map's
    // maximum over the window; the border rows and columns are never candidates).
    let mut candidates: Vec<(f32, usize)> = Vec::new();
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let i = y * w + x;
            let v = eig[i];
            if v == 0.0 {
                continue;
            }
            let mut m = v;
            for yy in y - 1..=y + 1 {
                for &u in &eig[yy * w + x - 1..=yy * w + x + 1] {
                    m = m.max(u);
                }
            }
            if v == m {
                candidates.push((v, i));
            }
        }
    }
    // Strongest first; ties as OpenCV's `greaterThanPtr`: the later pixel in memory first.
    candidates.sort_unstable_by(|a, b| b.0.total_cmp(&a.0).then(b.1.cmp(&a.1)));

    let limit = if params.max_corners == 0 { usize::MAX } else { params.max_corners };
    let mut out = Vec::new();
    if params.min_distance < 1.0 {
        out.extend(candidates.iter().take(limit).map(|&(_, i)| Point2::new((i % w) as f32, (i / w) as f32)));
        return Ok(out);
    }
    let cell = params.min_distance.round().max(1.0) as usize;
    let gw = w.div_ceil(cell);
    let gh = h.div_ceil(cell);
    let mut grid: Vec<Vec<Point2<f32>>> = vec![Vec::new(); gw * gh];
    let d2 = params.min_distance * params.min_distance;
    for p in existing {
        if p.x.is_finite() && p.y.is_finite() && p.x >= 0.0 && p.y >= 0.0 && p.x < w as f32 && p.y < h as f32 {
            let (cx, cy) = ((p.x as usize / cell).min(gw - 1), (p.y as usize / cell).min(gh - 1));
            grid[cy * gw + cx].push(*p);
        }
    }
    for &(_, i) in &candidates {
        if out.len() >= limit {
            break;
        }
        let (x, y) = (i % w, i / w);
        let (cx, cy) = (x / cell, y / cell);
        let (fx, fy) = (x as f32, y as f32);
        let mut good = true;
        'cells: for gy in cy.saturating_sub(1)..=(cy + 1).min(gh - 1) {
            for gx in cx.saturating_sub(1)..=(cx + 1).min(gw - 1) {
                for q in &grid[gy * gw + gx] {
                    let (dx, dy) = (fx - q.x, fy - q.y);
                    if dx * dx + dy * dy < d2 {
                        good = false;
                        break 'cells;
                    }
                }
            }
        }
        if good {
            let p = Point2::new(fx, fy);
            grid[cy * gw + cx].push(p);
            out.push(p);
        }
    }
    Ok(out)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// A dark image with bright axis-aligned squares: their corners are the only corners.
    fn squares(w: usize, h: usize, boxes: &[(usize, usize, usize)]) -> Plane {
        let mut d = vec![20f32; w * h];
        for &(x0, y0, s) in boxes {
            for y in y0..y0 + s {
                for x in x0..x0 + s {
                    d[y * w + x] = 220.0;
                }
            }
        }
        Plane::from_vec(w, h, d).unwrap()
    }

    #[test]
    fn reflect101_matches_opencv() {
        let n = 5;
        let got: Vec<usize> = (-6..11).map(|i| reflect101(i, n)).collect();
        // OpenCV: gfedcb|abcdefgh|gfedcba, repeated.
        assert_eq!(got, vec![2, 3, 4, 3, 2, 1, 0, 1, 2, 3, 4, 3, 2, 1, 0, 1, 2]);
        assert_eq!(reflect101(-3, 1), 0);
    }

    #[test]
    fn finds_the_four_corners_of_a_square_and_nothing_else() {
        let img = squares(64, 48, &[(20, 12, 20)]);
        let c = good_features_to_track(&img, &CornerParams { min_distance: 5.0, ..Default::default() }).unwrap();
        assert_eq!(c.len(), 4, "{c:?}");
        for (cx, cy) in [(20.0, 12.0), (39.0, 12.0), (20.0, 31.0), (39.0, 31.0)] {
            let near = c.iter().any(|p| (p.x - cx).abs() <= 1.0 && (p.y - cy).abs() <= 1.0);
            assert!(near, "no corner near ({cx}, {cy}): {c:?}");
        }
    }

    #[test]
    fn max_corners_min_distance_and_exclusion() {
        let img = squares(120, 80, &[(10, 10, 10), (50, 10, 10), (90, 40, 15)]);
        let all = good_features_to_track(&img, &CornerParams { min_distance: 3.0, ..Default::default() }).unwrap();
        assert_eq!(all.len(), 12, "{all:?}");
        let two = good_features_to_track(&img, &CornerParams { max_corners: 2, ..Default::default() }).unwrap();
        assert_eq!(two, all[..2].to_vec());
        // A minimum distance larger than the small squares keeps one corner of each of them.
        let far = good_features_to_track(&img, &CornerParams { min_distance: 14.0, ..Default::default() }).unwrap();
        assert!(far.len() < all.len() && far.len() >= 3, "{far:?}");
        for (i, a) in far.iter().enumerate() {
            for b in &far[i + 1..] {
                assert!((a - b).norm() >= 14.0, "{a} {b}");
            }
        }
        // Excluding the first square's corners.
        let ex = good_features_to_track_excluding(
            &img,
            &CornerParams { min_distance: 3.0, ..Default::default() },
            &[Point2::new(10.0, 10.0), Point2::new(19.0, 10.0), Point2::new(10.0, 19.0), Point2::new(19.0, 19.0)],
        )
        .unwrap();
        assert_eq!(ex.len(), 8, "{ex:?}");
        assert!(ex.iter().all(|p| p.x > 30.0), "{ex:?}");
    }

    #[test]
    fn degenerate_images_and_parameters_give_no_panic() {
        for (w, h) in [(1, 1), (2, 7), (3, 3), (1, 100)] {
            let img = Plane::filled(w, h, 5.0).unwrap();
            assert!(good_features_to_track(&img, &CornerParams::default()).unwrap().is_empty());
        }
        let img = squares(30, 30, &[(5, 5, 10)]);
        assert!(good_features_to_track(&img, &CornerParams { quality_level: 0.0, ..Default::default() }).is_err());
        assert!(good_features_to_track(&img, &CornerParams { block_size: 0, ..Default::default() }).is_err());
        assert!(good_features_to_track(&img, &CornerParams { min_distance: f32::NAN, ..Default::default() }).is_err());
        // Block sizes larger than the image reflect as often as needed.
        assert!(min_eigen_map(&Plane::filled(2, 2, 1.0).unwrap(), 9).is_ok());
        let mut nan = img.clone();
        nan.data_mut()[40] = f32::NAN;
        assert!(good_features_to_track(&nan, &CornerParams::default()).is_ok());
        let all_nan = Plane::filled(8, 8, f32::NAN).unwrap();
        assert!(good_features_to_track(&all_nan, &CornerParams::default()).is_err());
    }

    #[test]
    fn min_eigen_of_a_ramp_is_zero_and_of_a_corner_positive() {
        // A linear ramp has a rank-1 covariance: min eigenvalue 0 (away from the border).
        let (w, h) = (16, 16);
        let ramp = Plane::from_vec(w, h, (0..w * h).map(|i| (i % w) as f32 * 3.0).collect()).unwrap();
        let e = min_eigen_map(&ramp, 3).unwrap();
        assert!(e[8 * w + 8].abs() < 1e-4, "{}", e[8 * w + 8]);
        let sq = squares(16, 16, &[(8, 8, 8)]);
        let e = min_eigen_map(&sq, 3).unwrap();
        assert!(e[8 * w + 8] > 100.0, "{}", e[8 * w + 8]);
    }
}
