//! The one separable-filter engine that Frangi, Farneback and the pyramid code share: borders,
//! row and column passes, box sums. Kernel construction is [`crate::kernel`]'s and resizing
//! [`crate::resize`]'s (re-exported here for existing callers).
//!
//! Kernels are applied as **correlation**: `out[x] = sum_j k[j] * in[x + j - r]` with
//! `r = k.len() / 2` (odd lengths only). For symmetric kernels this is the same as convolution;
//! for odd (derivative) kernels the caller builds the kernel already mirrored, as scipy does.
//!
//! Both passes are written as row-wise multiply-adds (`out_row += k_j * shifted_row`), which
//! the compiler vectorises, touch memory row by row (cache friendly), allocate one scratch row
//! per call (never per pixel), and fold symmetric and antisymmetric kernels so that each pair
//! of taps costs one multiply.
//!
//! Borders ([`Border`]) follow OpenCV's names; scipy's `mode` names map as: `reflect` =
//! [`Border::Reflect`], `mirror` = [`Border::Reflect101`], `nearest` = [`Border::Replicate`],
//! `wrap` = [`Border::Wrap`], `constant` = [`Border::Constant`]. OpenCV's `GaussianBlur` and
//! Farneback pyramid smoothing use `Reflect101` (OpenCV's `BORDER_DEFAULT`); Farneback's
//! polynomial expansion and window averaging use `Replicate` (as OpenCV's implementation does);
//! scikit-image's Frangi default `mode='reflect'` is `Reflect`.

use crate::error::{Result, invalid};
use crate::image::Plane;
pub use crate::kernel::{gaussian_kernel_opencv, gaussian_kernel_scipy};
pub(crate) use crate::resize::linear_taps;
pub use crate::resize::{resize_area, resize_bilinear};

/// How values outside the image are made up.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Border {
    /// `gfedcb|abcdefgh|gfedcba`: OpenCV `BORDER_REFLECT_101` (its default), scipy `mirror`.
    Reflect101,
    /// `fedcba|abcdefgh|hgfedcb`: OpenCV `BORDER_REFLECT`, scipy/scikit-image `reflect`.
    Reflect,
    /// `aaaaaa|abcdefgh|hhhhhhh`: OpenCV `BORDER_REPLICATE`, scipy `nearest`.
    Replicate,
    /// `cdefgh|abcdefgh|abcdefg`: OpenCV `BORDER_WRAP`, scipy `wrap`.
    Wrap,
    /// A constant outside value: OpenCV `BORDER_CONSTANT`, scipy `constant` with `cval`.
    Constant(f32),
}

/// Maps a possibly out-of-range index `i` onto `0..n` (`n > 0`); `None` means "use the
/// constant". Works for any distance outside the image (reflections repeat periodically).
#[inline]
pub fn border_index(i: isize, n: usize, border: Border) -> Option<usize> {
    let ni = n as isize;
    if (0..ni).contains(&i) {
        return Some(i as usize);
    }
    match border {
        Border::Constant(_) => None,
        Border::Replicate => Some(i.clamp(0, ni - 1) as usize),
        Border::Wrap => Some(i.rem_euclid(ni) as usize),
        Border::Reflect => {
            let p = 2 * ni;
            let m = i.rem_euclid(p);
            Some(if m < ni { m } else { p - 1 - m } as usize)
        }
        Border::Reflect101 => {
            if ni == 1 {
                return Some(0);
            }
            let p = 2 * (ni - 1);
            let m = i.rem_euclid(p);
            Some(if m < ni { m } else { p - m } as usize)
        }
    }
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Symmetry {
    Even,
    Odd,
    General,
}

fn symmetry(k: &[f32]) -> Symmetry {
    let n = k.len();
    if (0..n / 2).all(|i| k[i] == k[n - 1 - i]) {
        Symmetry::Even
    } else if (0..n / 2).all(|i| k[i] == -k[n - 1 - i]) && k[n / 2] == 0.0 {
        Symmetry::Odd
    } else {
        Symmetry::General
    }
}

fn check_kernel(k: &[f32]) -> Result<()> {
    if k.is_empty() || k.len().is_multiple_of(2) {
        return Err(invalid("kernel", format!("length {} is not odd", k.len())));
    }
    Ok(())
}

/// Fills `ext` (length `n + 2r`) with `src` extended by `r` values on each side.
fn extend_into(src: &[f32], r: usize, border: Border, ext: &mut [f32]) {
    let n = src.len();
    ext[r..r + n].copy_from_slice(src);
    for i in 0..r {
        let left = i as isize - r as isize;
        let right = (n + i) as isize;
        ext[i] = border_index(left, n, border).map_or(constant(border), |j| src[j]);
        ext[r + n + i] = border_index(right, n, border).map_or(constant(border), |j| src[j]);
    }
}

fn constant(border: Border) -> f32 {
    match border {
        Border::Constant(c) => c,
        _ => 0.0,
    }
}

/// Outputs computed per block, accumulated in registers over all taps before one store.
const BLOCK: usize = 16;

/// `out[i] = k[r] * centre[i] + sum_{j=1..=r} k[r + j] * (hi_j[i] +- lo_j[i])` for a symmetric
/// (`+`) or antisymmetric (`-`) kernel, where `pair(j)` gives `(hi_j, lo_j)`, each at least
/// `out.len()` long. Blocks of [`BLOCK`] outputs stay in registers across the taps.
#[inline]
fn folded<'a>(centre: &[f32], k: &[f32], odd: bool, pair: impl Fn(usize) -> (&'a [f32], &'a [f32]), out: &mut [f32]) {
    let n = out.len();
    let r = k.len() / 2;
    let k0 = k[r];
    let mut x = 0;
    while x + BLOCK <= n {
        let mut acc = [0.0f32; BLOCK];
        for (a, &c) in acc.iter_mut().zip(&centre[x..x + BLOCK]) {
            *a = k0 * c;
        }
        for j in 1..=r {
            let kj = k[r + j];
            let (hi, lo) = pair(j);
            let (hi, lo) = (&hi[x..x + BLOCK], &lo[x..x + BLOCK]);
            if odd {
                for ((a, &p), &q) in acc.iter_mut().zip(hi).zip(lo) {
                    *a += kj * (p - q);
                }
            } else {
                for ((a, &p), &q) in acc.iter_mut().zip(hi).zip(lo) {
                    *a += kj * (p + q);
                }
            }
        }
        out[x..x + BLOCK].copy_from_slice(&acc);
        x += BLOCK;
    }
    if x < n {
        let tail = &mut out[x..];
        for (o, &c) in tail.iter_mut().zip(&centre[x..]) {
            *o = k0 * c;
        }
        for j in 1..=r {
            let kj = k[r + j];
            let (hi, lo) = pair(j);
            for ((o, &p), &q) in tail.iter_mut().zip(&hi[x..]).zip(&lo[x..]) {
                *o += if odd { kj * (p - q) } else { kj * (p + q) };
            }
        }
    }
}

/// `out = sum_j k[j] * ext[j..j + out.len()]`, folded by symmetry. `ext.len() >= out.len() + k.len() - 1`.
#[inline]
fn correlate_line(ext: &[f32], k: &[f32], sym: Symmetry, out: &mut [f32]) {
    let n = out.len();
    let r = k.len() / 2;
    let centre = &ext[r..r + n];
    match sym {
        Symmetry::Even | Symmetry::Odd => {
            folded(centre, k, sym == Symmetry::Odd, |j| (&ext[r + j..r + j + n], &ext[r - j..r - j + n]), out);
        }
        Symmetry::General => {
            for (o, &c) in out.iter_mut().zip(centre) {
                *o = k[r] * c;
            }
            for (j, &kj) in k.iter().enumerate() {
                if j == r || kj == 0.0 {
                    continue;
                }
                for (o, &a) in out.iter_mut().zip(&ext[j..j + n]) {
                    *o += kj * a;
                }
            }
        }
    }
}

/// Filters every row of `src` with `kernel` (horizontal pass).
pub fn filter_rows(src: &Plane, kernel: &[f32], border: Border) -> Result<Plane> {
    let mut dst = Plane::zeros_unchecked(src.width(), src.height());
    filter_rows_into(src, kernel, border, &mut dst)?;
    Ok(dst)
}

/// [`filter_rows`] into an existing plane (reshaped if its size differs), so that repeated
/// passes reuse memory.
pub fn filter_rows_into(src: &Plane, kernel: &[f32], border: Border, dst: &mut Plane) -> Result<()> {
    check_kernel(kernel)?;
    let (w, h) = (src.width(), src.height());
    if (dst.width(), dst.height()) != (w, h) {
        *dst = Plane::zeros_unchecked(w, h);
    }
    let r = kernel.len() / 2;
    let sym = symmetry(kernel);
    let mut ext = vec![0.0f32; w + 2 * r];
    for y in 0..h {
        extend_into(src.row(y), r, border, &mut ext);
        correlate_line(&ext, kernel, sym, dst.row_mut(y));
    }
    Ok(())
}

/// [`filter_cols`] into an existing plane (reshaped if its size differs).
pub fn filter_cols_into(src: &Plane, kernel: &[f32], border: Border, dst: &mut Plane) -> Result<()> {
    if (dst.width(), dst.height()) != (src.width(), src.height()) {
        *dst = Plane::zeros_unchecked(src.width(), src.height());
    }
    filter_cols_impl(src, kernel, border, None, dst)
}

/// Filters every column of `src` with `kernel` (vertical pass), computing only the output rows
/// listed in `rows` (all rows when `None`). The result has `rows.len()` rows.
pub fn filter_cols_at(src: &Plane, kernel: &[f32], border: Border, rows: Option<&[usize]>) -> Result<Plane> {
    let n = rows.map_or(src.height(), <[usize]>::len);
    if n == 0 {
        return Err(invalid("rows", "empty or outside the image"));
    }
    let mut dst = Plane::zeros_unchecked(src.width(), n);
    filter_cols_impl(src, kernel, border, rows, &mut dst)?;
    Ok(dst)
}

/// The vertical pass; `dst` has `src.width()` columns and one row per output row.
fn filter_cols_impl(
    src: &Plane,
    kernel: &[f32],
    border: Border,
    rows: Option<&[usize]>,
    dst: &mut Plane,
) -> Result<()> {
    check_kernel(kernel)?;
    let (w, h) = (src.width(), src.height());
    let all: Vec<usize>;
    let rows = match rows {
        Some(r) => r,
        None => {
            all = (0..h).collect();
            &all
        }
    };
    if rows.is_empty() || rows.iter().any(|&y| y >= h) {
        return Err(invalid("rows", "empty or outside the image"));
    }
    let r = kernel.len() / 2;
    let sym = symmetry(kernel);
    let const_row = vec![constant(border); w];
    if (dst.width(), dst.height()) != (w, rows.len()) {
        return Err(invalid("dst", "does not match the output size"));
    }
    let src_row = |i: isize| -> &[f32] {
        match border_index(i, h, border) {
            Some(j) => src.row(j),
            None => &const_row,
        }
    };
    // The source rows of the taps, resolved once per output row (not per block).
    let mut pairs: Vec<(&[f32], &[f32])> = Vec::with_capacity(r + 1);
    for (oy, &y) in rows.iter().enumerate() {
        let out = dst.row_mut(oy);
        let y = y as isize;
        match sym {
            Symmetry::Even | Symmetry::Odd => {
                pairs.clear();
                pairs.push((&const_row, &const_row)); // index 0 is unused
                for j in 1..=r as isize {
                    pairs.push((src_row(y + j), src_row(y - j)));
                }
                folded(src.row(y as usize), kernel, sym == Symmetry::Odd, |j| pairs[j], out);
            }
            Symmetry::General => {
                for (o, &c) in out.iter_mut().zip(src.row(y as usize)) {
                    *o = kernel[r] * c;
                }
                for (j, &kj) in kernel.iter().enumerate() {
                    if j == r || kj == 0.0 {
                        continue;
                    }
                    let s = src_row(y + j as isize - r as isize);
                    for (o, &a) in out.iter_mut().zip(s) {
                        *o += kj * a;
                    }
                }
            }
        }
    }
    Ok(())
}

/// Filters every column of `src` with `kernel` (vertical pass).
pub fn filter_cols(src: &Plane, kernel: &[f32], border: Border) -> Result<Plane> {
    filter_cols_at(src, kernel, border, None)
}

/// Filters the rows of `src` horizontally, computing only the output columns in `cols`
/// (a dot product per output; used when a resize keeps few columns).
pub fn filter_rows_at(src: &Plane, kernel: &[f32], border: Border, cols: &[usize]) -> Result<Plane> {
    check_kernel(kernel)?;
    let (w, h) = (src.width(), src.height());
    if cols.is_empty() || cols.iter().any(|&x| x >= w) {
        return Err(invalid("cols", "empty or outside the image"));
    }
    let r = kernel.len() / 2;
    let mut dst = Plane::zeros_unchecked(cols.len(), h);
    let mut ext = vec![0.0f32; w + 2 * r];
    for y in 0..h {
        extend_into(src.row(y), r, border, &mut ext);
        let out = dst.row_mut(y);
        for (o, &x) in out.iter_mut().zip(cols) {
            *o = ext[x..x + kernel.len()].iter().zip(kernel).map(|(a, k)| a * k).sum();
        }
    }
    Ok(dst)
}

/// Separable filter: `kx` along rows (x), then `ky` along columns (y), same border for both.
pub fn separable(src: &Plane, kx: &[f32], ky: &[f32], border: Border) -> Result<Plane> {
    let t = filter_rows(src, kx, border)?;
    filter_cols(&t, ky, border)
}

/// Sum over a `(2 r + 1)` box along rows then columns, by running sums in `f64` (cost independent
/// of `r`). Equal to [`separable`] with a kernel of ones, up to rounding, except that
/// [`Border::Constant`] pads the image itself (outside pixels are `c`), not each pass.
pub fn box_sum(src: &Plane, r: usize, border: Border) -> Plane {
    let (w, h) = (src.width(), src.height());
    let mut tmp = Plane::zeros_unchecked(w, h);
    let mut ext = vec![0.0f32; w + 2 * r];
    for y in 0..h {
        extend_into(src.row(y), r, border, &mut ext);
        let out = tmp.row_mut(y);
        let mut acc: f64 = ext[..2 * r].iter().map(|&v| f64::from(v)).sum();
        for (x, o) in out.iter_mut().enumerate() {
            acc += f64::from(ext[x + 2 * r]);
            *o = acc as f32;
            acc -= f64::from(ext[x]);
        }
    }
    let mut dst = Plane::zeros_unchecked(w, h);
    // A row outside the image is all `c`: its horizontal window sums are `(2 r + 1) c`.
    let const_row = vec![constant(border) * (2 * r + 1) as f32; w];
    let row_of = |i: isize| -> &[f32] {
        match border_index(i, h, border) {
            Some(j) => tmp.row(j),
            None => &const_row,
        }
    };
    let mut acc = vec![0.0f64; w];
    for j in -(r as isize)..(r as isize) {
        for (a, &v) in acc.iter_mut().zip(row_of(j)) {
            *a += f64::from(v);
        }
    }
    for y in 0..h as isize {
        let add = row_of(y + r as isize);
        let sub = row_of(y - r as isize);
        let out = dst.row_mut(y as usize);
        for (((o, a), &p), &m) in out.iter_mut().zip(acc.iter_mut()).zip(add).zip(sub) {
            *a += f64::from(p);
            *o = *a as f32;
            *a -= f64::from(m);
        }
    }
    dst
}

/// Streaming box sums over `(2 r + 1)^2` windows of an interleaved `C`-channel image: calls
/// `emit(y, sums)` for every output row `y` in order, `sums[x][c]` being the window sum of
/// channel `c` around `(x, y)`. Running sums in `f64` (vertical sums updated row by row, then a
/// running horizontal sum), so the cost does not depend on `r` and no output image is stored.
pub fn box_sums_streaming<const C: usize>(
    src: &[[f32; C]],
    width: usize,
    height: usize,
    r: usize,
    border: Border,
    mut emit: impl FnMut(usize, &[[f64; C]]),
) -> Result<()> {
    let n = crate::image::checked_area(width, height)?;
    if src.len() != n {
        return Err(invalid("src", format!("{} pixels for {width}x{height}", src.len())));
    }
    let c = f64::from(constant(border));
    let row =
        |i: isize| -> Option<&[[f32; C]]> { border_index(i, height, border).map(|j| &src[j * width..(j + 1) * width]) };
    let mut vsum = vec![[0.0f64; C]; width];
    let mut ext = vec![[0.0f64; C]; width + 2 * r];
    let mut out = vec![[0.0f64; C]; width];
    for j in -(r as isize)..=(r as isize) {
        accumulate(&mut vsum, row(j), c, 1.0);
    }
    for y in 0..height {
        if y > 0 {
            let y = y as isize;
            accumulate(&mut vsum, row(y + r as isize), c, 1.0);
            accumulate(&mut vsum, row(y - r as isize - 1), c, -1.0);
        }
        for (i, e) in ext.iter_mut().enumerate() {
            *e = match border_index(i as isize - r as isize, width, border) {
                Some(x) => vsum[x],
                None => [c * (2 * r + 1) as f64; C],
            };
        }
        running_window_sums(&ext, r, &mut out);
        emit(y, &out);
    }
    Ok(())
}

/// Like [`box_sums_streaming`] with [`Border::Replicate`], but the input rows are produced on
/// demand by `fill_row(j, row)`, called once per row in increasing `j`, and held in a ring of
/// `2 r + 2` rows: the image itself is never stored (Farneback computes its per-pixel products
/// this way, so they stay in cache). `emit(y, sums)` is called for every output row in order,
/// after every row up to `min(y + r, height - 1)` has been filled and never before row
/// `y + r` is needed.
pub fn box_sums_lazy<const C: usize>(
    width: usize,
    height: usize,
    r: usize,
    mut fill_row: impl FnMut(usize, &mut [[f32; C]]),
    mut emit: impl FnMut(usize, &[[f64; C]]),
) -> Result<()> {
    crate::image::checked_area(width, height)?;
    let slots = 2 * r + 2;
    let mut ring = vec![[0.0f32; C]; slots * width];
    let mut filled = 0usize; // rows 0..filled have been produced
    let mut vsum = vec![[0.0f64; C]; width];
    let mut ext = vec![[0.0f64; C]; width + 2 * r];
    let mut out = vec![[0.0f64; C]; width];
    let last = height - 1;
    // Makes sure row `j` (already clamped) is in the ring, then returns its slot.
    let mut fetch = |j: usize, ring: &mut Vec<[f32; C]>| -> usize {
        while filled <= j {
            let slot = filled % slots;
            fill_row(filled, &mut ring[slot * width..(slot + 1) * width]);
            filled += 1;
        }
        j % slots
    };
    let clamp = |i: isize| -> usize { i.clamp(0, last as isize) as usize };
    for j in -(r as isize)..=(r as isize) {
        let slot = fetch(clamp(j), &mut ring);
        accumulate(&mut vsum, Some(&ring[slot * width..(slot + 1) * width]), 0.0, 1.0);
    }
    for y in 0..height {
        if y > 0 {
            let yi = y as isize;
            let add = fetch(clamp(yi + r as isize), &mut ring);
            // The row leaving the window was filled at most 2r + 1 rows ago: still in the ring.
            let sub = clamp(yi - r as isize - 1) % slots;
            let (a, b) = (add * width, sub * width);
            // Entering minus leaving row in f32 (as OpenCV does), accumulated in f64.
            let (pa, pb) = (ring[a..a + width].as_flattened(), ring[b..b + width].as_flattened());
            for ((sm, &p), &q) in vsum.as_flattened_mut().iter_mut().zip(pa).zip(pb) {
                *sm += f64::from(p - q);
            }
        }
        ext[r..r + width].copy_from_slice(&vsum);
        for i in 0..r {
            ext[i] = vsum[0];
            ext[r + width + i] = vsum[width - 1];
        }
        running_window_sums(&ext, r, &mut out);
        emit(y, &out);
    }
    Ok(())
}

/// `out[x] = sum(ext[x..=x + 2 r])` per channel, as a running sum whose dependency chain is
/// one addition per pixel (the entering-minus-leaving difference is independent of it).
#[inline]
fn running_window_sums<const C: usize>(ext: &[[f64; C]], r: usize, out: &mut [[f64; C]]) {
    let mut acc = [0.0f64; C];
    for e in &ext[..=2 * r] {
        for (a, v) in acc.iter_mut().zip(e) {
            *a += v;
        }
    }
    let Some((first, rest)) = out.split_first_mut() else {
        return;
    };
    *first = acc;
    for ((o, add), sub) in rest.iter_mut().zip(&ext[2 * r + 1..]).zip(ext) {
        for k in 0..C {
            acc[k] += add[k] - sub[k];
        }
        *o = acc;
    }
}

#[inline]
fn accumulate<const C: usize>(sum: &mut [[f64; C]], row: Option<&[[f32; C]]>, c: f64, sign: f64) {
    match row {
        Some(row) => {
            for (s, p) in sum.iter_mut().zip(row) {
                for k in 0..C {
                    s[k] += sign * f64::from(p[k]);
                }
            }
        }
        None => {
            for s in sum.iter_mut() {
                for v in s.iter_mut() {
                    *v += sign * c;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn reference(src: &Plane, kx: &[f32], ky: &[f32], border: Border) -> Plane {
        let (w, h) = (src.width(), src.height());
        let (rx, ry) = (kx.len() / 2, ky.len() / 2);
        let at = |x: isize, y: isize| -> f32 {
            match (border_index(x, w, border), border_index(y, h, border)) {
                (Some(x), Some(y)) => src.get(x, y).unwrap(),
                _ => constant(border),
            }
        };
        let mut out = Plane::zeros_unchecked(w, h);
        for y in 0..h {
            for x in 0..w {
                let mut s = 0.0f64;
                for (j, &b) in ky.iter().enumerate() {
                    // Row pass first, then columns: the border applies to the intermediate.
                    let yy = border_index(y as isize + j as isize - ry as isize, h, border);
                    let row_val: f64 = match yy {
                        Some(yy) => kx
                            .iter()
                            .enumerate()
                            .map(|(i, &a)| {
                                f64::from(a) * f64::from(at(x as isize + i as isize - rx as isize, yy as isize))
                            })
                            .sum(),
                        None => f64::from(constant(border)),
                    };
                    s += f64::from(b) * row_val;
                }
                out.data_mut()[y * w + x] = s as f32;
            }
        }
        out
    }

    fn test_plane(w: usize, h: usize) -> Plane {
        let data = (0..w * h).map(|i| ((i * 37 + 11) % 97) as f32 * 0.5 - 10.0).collect();
        Plane::from_vec(w, h, data).unwrap()
    }

    #[test]
    fn border_indices() {
        let n = 4;
        let map = |b| (-6..10).map(|i| border_index(i, n, b)).collect::<Vec<_>>();
        let s = |v: &[usize]| v.iter().map(|&i| Some(i)).collect::<Vec<_>>();
        assert_eq!(map(Border::Reflect101), s(&[0, 1, 2, 3, 2, 1, 0, 1, 2, 3, 2, 1, 0, 1, 2, 3]));
        assert_eq!(map(Border::Reflect), s(&[2, 3, 3, 2, 1, 0, 0, 1, 2, 3, 3, 2, 1, 0, 0, 1]));
        assert_eq!(map(Border::Replicate), s(&[0, 0, 0, 0, 0, 0, 0, 1, 2, 3, 3, 3, 3, 3, 3, 3]));
        assert_eq!(map(Border::Wrap), s(&[2, 3, 0, 1, 2, 3, 0, 1, 2, 3, 0, 1, 2, 3, 0, 1]));
        assert_eq!(border_index(-1, 1, Border::Reflect101), Some(0));
        assert_eq!(border_index(-1, 3, Border::Constant(1.0)), None);
    }

    #[test]
    fn separable_matches_reference_for_all_borders() {
        let src = test_plane(7, 5);
        let kernels: [&[f32]; 4] =
            [&[0.25, 0.5, 0.25], &[-0.5, 0.0, 0.5], &[0.1, 0.2, 0.3, 0.2, 0.1, 0.05, 0.05, 0.2, 0.1, 0.3, 0.3], &[1.0]];
        for border in [Border::Reflect101, Border::Reflect, Border::Replicate, Border::Wrap, Border::Constant(3.0)] {
            for kx in kernels {
                for ky in kernels {
                    let fast = separable(&src, kx, ky, border).unwrap();
                    let slow = reference(&src, kx, ky, border);
                    for (a, b) in fast.data().iter().zip(slow.data()) {
                        assert!((a - b).abs() < 1e-3, "{border:?} {a} {b}");
                    }
                }
            }
        }
    }

    #[test]
    fn sampled_passes_match_full_passes() {
        let src = test_plane(9, 8);
        let k = gaussian_kernel_opencv(5, 1.3).unwrap();
        let full = filter_cols(&src, &k, Border::Reflect101).unwrap();
        let rows = [0usize, 3, 7];
        let part = filter_cols_at(&src, &k, Border::Reflect101, Some(&rows)).unwrap();
        for (i, &y) in rows.iter().enumerate() {
            assert_eq!(part.row(i), full.row(y));
        }
        let full = filter_rows(&src, &k, Border::Reflect101).unwrap();
        let cols = [0usize, 4, 8];
        let part = filter_rows_at(&src, &k, Border::Reflect101, &cols).unwrap();
        for y in 0..8 {
            for (i, &x) in cols.iter().enumerate() {
                assert!((part.get(i, y).unwrap() - full.get(x, y).unwrap()).abs() < 1e-4);
            }
        }
    }

    #[test]
    fn box_sum_matches_ones_kernel() {
        let src = test_plane(10, 6);
        for border in [Border::Replicate, Border::Reflect101, Border::Wrap] {
            let ones = [1.0f32; 7];
            let a = box_sum(&src, 3, border);
            let b = separable(&src, &ones, &ones, border).unwrap();
            for (x, y) in a.data().iter().zip(b.data()) {
                assert!((x - y).abs() < 1e-3);
            }
        }
    }

    #[test]
    fn streaming_box_matches_box_sum() {
        let a = test_plane(11, 7);
        let b = a.scaled(-0.5);
        let inter: Vec<[f32; 2]> = a.data().iter().zip(b.data()).map(|(&x, &y)| [x, y]).collect();
        for border in [Border::Replicate, Border::Reflect, Border::Constant(2.0)] {
            for r in [0usize, 1, 3, 6] {
                let (ea, eb) = (box_sum(&a, r, border), box_sum(&b, r, border));
                box_sums_streaming(&inter, 11, 7, r, border, |y, sums| {
                    for (x, s) in sums.iter().enumerate() {
                        assert!((s[0] as f32 - ea.get(x, y).unwrap()).abs() < 1e-3);
                        assert!((s[1] as f32 - eb.get(x, y).unwrap()).abs() < 1e-3);
                    }
                })
                .unwrap();
            }
        }
        assert!(box_sums_streaming(&inter, 10, 7, 1, Border::Replicate, |_, _| {}).is_err());
    }

    #[test]
    fn lazy_box_matches_box_sum() {
        for (w, h) in [(11usize, 7usize), (1, 1), (3, 20)] {
            let a = test_plane(w, h);
            for r in [0usize, 1, 3, 6] {
                let expect = box_sum(&a, r, Border::Replicate);
                let mut next = 0;
                box_sums_lazy::<1>(
                    w,
                    h,
                    r,
                    |j, row| {
                        assert_eq!(j, next);
                        next += 1;
                        for (o, &v) in row.iter_mut().zip(a.row(j)) {
                            *o = [v];
                        }
                    },
                    |y, sums| {
                        for (x, s) in sums.iter().enumerate() {
                            assert!((s[0] as f32 - expect.get(x, y).unwrap()).abs() < 1e-3);
                        }
                    },
                )
                .unwrap();
                assert_eq!(next, h);
            }
        }
    }
}
