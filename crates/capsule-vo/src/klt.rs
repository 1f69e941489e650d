//! Pyramidal Lucas-Kanade in Bouguet's formulation, as OpenCV's `calcOpticalFlowPyrLK`
//! (J.-Y. Bouguet, *Pyramidal implementation of the Lucas Kanade feature tracker*, 2000).
//!
//! What is reproduced from OpenCV: the pyramid (`pyrDown`: 5-tap binomial, reflect-101, sizes
//! `(w + 1) / 2`, levels added while the next is larger than the window), Scharr derivatives
//! per level, images sampled beyond their border by reflect-101 and derivatives as zero,
//! bilinear sampling, the window's spatial gradient matrix computed once per point and level,
//! the iteration (at most `max_iterations`, stop when the step is below `epsilon` or when two
//! steps oscillate, then half a step back), the minimum-eigenvalue test on the gradient matrix
//! in OpenCV's fixed-point scale (`minEigThreshold`), the bounds tests and the error: the mean
//! absolute intensity difference over the window at level 0. What differs: arithmetic is `f32`
//! throughout where OpenCV uses 14-bit weights and 5 fractional bits on 8-bit images; set
//! [`LkParams::round_levels`] to round the pyramid's levels to integers as OpenCV's 8-bit
//! `pyrDown` does.
//!
//! Speed: the pyramids (images padded so that windows are read without bounds tests; the
//! derivatives computed on a level's first use as the previous image) are built once per
//! image, rebuilt in place for the next one, and serve as the previous and as the next image;
//! the previous window (intensity and gradients) is sampled once per point and level into
//! scratch buffers owned by the [`LkTracker`], and the iteration's inner loop runs over rows
//! padded to 8 lanes. Nothing is allocated per pixel or per point.

use std::sync::{Mutex, OnceLock};

use capsule_vision::Plane;
use nalgebra::Point2;

use crate::corners::reflect101;
use crate::error::{Result, VoError};

/// Lanes of the inner loop: window rows are padded to a multiple of this.
const LANES: usize = 8;

/// OpenCV's fixed-point scale of the gradient matrix: Scharr derivatives are 32 times the
/// gradient and the matrix is multiplied by 2^-20, so OpenCV's matrix is ours / 1024.
const CV_MATRIX_SCALE: f64 = 1.0 / 1024.0;

/// The parameters of the tracker (OpenCV's names and defaults).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LkParams {
    /// Window width, pixels (OpenCV `winSize`, default 21).
    pub win_width: usize,
    /// Window height, pixels (default 21).
    pub win_height: usize,
    /// Highest pyramid level, 0 = no pyramid (default 3); fewer are used if the image is small.
    pub max_level: usize,
    /// Iterations per level at most (`criteria.maxCount`, default 30).
    pub max_iterations: usize,
    /// Stop when the step is at most this, pixels (`criteria.epsilon`, default 0.01).
    pub epsilon: f32,
    /// Points whose gradient matrix has a smaller minimum eigenvalue (OpenCV's scale: divided
    /// by the window area) are lost (default 1e-4).
    pub min_eig_threshold: f32,
    /// Forward-backward check: a point is kept if tracking it back lands within this many
    /// pixels of where it started (default 1.0).
    pub fb_threshold: f32,
    /// Round every pyramid level above 0 to integers, as OpenCV's `pyrDown` does on 8-bit
    /// images (default false).
    pub round_levels: bool,
    /// Compensate an affine brightness change between the two windows (not in OpenCV): the
    /// mismatch is taken between the zero-mean windows, the new one scaled to the old one's
    /// contrast. For a light source that moves with the camera (a capsule's LEDs), where a
    /// patch brightens as the camera approaches it (default false: OpenCV's behaviour).
    pub gain_bias: bool,
}

impl Default for LkParams {
    fn default() -> Self {
        Self {
            win_width: 21,
            win_height: 21,
            max_level: 3,
            max_iterations: 30,
            epsilon: 0.01,
            min_eig_threshold: 1e-4,
            fb_threshold: 1.0,
            round_levels: false,
            gain_bias: false,
        }
    }
}

impl LkParams {
    /// Checks the ranges (OpenCV's: window sides > 2, iterations clamped to 100, epsilon to 10).
    pub fn validate(&self) -> Result<()> {
        let bad = |name: &'static str, reason: String| Err(VoError::InvalidParameter { name, reason });
        if !(3..=255).contains(&self.win_width) {
            return bad("win_width", format!("{} is not in 3..=255", self.win_width));
        }
        if !(3..=255).contains(&self.win_height) {
            return bad("win_height", format!("{} is not in 3..=255", self.win_height));
        }
        if self.max_level > 16 {
            return bad("max_level", format!("{} is above 16", self.max_level));
        }
        if !(1..=100).contains(&self.max_iterations) {
            return bad("max_iterations", format!("{} is not in 1..=100", self.max_iterations));
        }
        if !(self.epsilon.is_finite() && (0.0..=10.0).contains(&self.epsilon)) {
            return bad("epsilon", format!("{} is not in [0, 10]", self.epsilon));
        }
        if !(self.min_eig_threshold.is_finite() && self.min_eig_threshold >= 0.0) {
            return bad("min_eig_threshold", format!("{} is not a finite value >= 0", self.min_eig_threshold));
        }
        if self.fb_threshold.is_nan() || self.fb_threshold <= 0.0 {
            return bad("fb_threshold", format!("{} is not > 0", self.fb_threshold));
        }
        Ok(())
    }

    fn lane_width(&self) -> usize {
        self.win_width.div_ceil(LANES) * LANES
    }

    /// Border every level is padded with: windows starting anywhere the bounds tests accept
    /// are read (lane-padded, plus the bilinear neighbour) inside the buffer.
    fn pad(&self) -> usize {
        self.lane_width().max(self.win_height) + 2
    }
}

/// One pyramid level: the image (reflect-101 border), each `(width + 2 pad) x (height + 2 pad)`,
/// row stride `width + 2 pad`, and its Scharr derivatives (zero border), computed the first
/// time the level serves as the previous image (a frame tracked into but never from costs
/// none), into the buffers of the frame this level held before when the size is unchanged.
struct Level {
    width: usize,
    height: usize,
    stride: usize,
    pad: usize,
    image: Vec<f32>,
    derivs: OnceLock<Derivs>,
    spare: Mutex<Option<Derivs>>,
}

/// Scharr derivatives of a level, padded like it (zero border).
#[derive(Clone)]
struct Derivs {
    dx: Vec<f32>,
    dy: Vec<f32>,
}

impl Clone for Level {
    fn clone(&self) -> Self {
        Self {
            width: self.width,
            height: self.height,
            stride: self.stride,
            pad: self.pad,
            image: self.image.clone(),
            derivs: self.derivs.clone(),
            spare: Mutex::new(None),
        }
    }
}

impl Level {
    fn empty() -> Self {
        Self {
            width: 0,
            height: 0,
            stride: 0,
            pad: 0,
            image: Vec::new(),
            derivs: OnceLock::new(),
            spare: Mutex::new(None),
        }
    }

    /// The derivatives, computed on first use.
    fn derivs(&self) -> &Derivs {
        self.derivs.get_or_init(|| {
            let n = self.image.len();
            let reuse = self.spare.lock().ok().and_then(|mut g| g.take()).filter(|d| d.dx.len() == n);
            let mut d = reuse.unwrap_or_else(|| Derivs { dx: vec![0f32; n], dy: vec![0f32; n] });
            scharr(&self.image, self.width, self.height, self.pad, &mut d);
            d
        })
    }
}

/// Scharr derivatives (divided by 32: the gradient) of a padded level's interior, reflect-101
/// inside the stencil as OpenCV's `calcSharrDeriv` (the padded rows above and below are the
/// reflected ones already).
fn scharr(image: &[f32], w: usize, h: usize, pad: usize, out: &mut Derivs) {
    let stride = w + 2 * pad;
    let mut smooth = vec![0f32; w];
    let mut diff = vec![0f32; w];
    const S: f32 = 1.0 / 32.0;
    let row = |y: usize| &image[y * stride + pad..][..w];
    for y in 0..h {
        let (r0, r1, r2) = (row(y + pad - 1), row(y + pad), row(y + pad + 1));
        for (((o, &a), &b), &c) in smooth.iter_mut().zip(r0).zip(r1).zip(r2) {
            *o = 3.0 * (a + c) + 10.0 * b;
        }
        for ((o, &a), &c) in diff.iter_mut().zip(r0).zip(r2) {
            *o = c - a;
        }
        let o = (y + pad) * stride + pad;
        let (drow, erow) = (&mut out.dx[o..][..w], &mut out.dy[o..][..w]);
        if w >= 3 {
            for (((d, &a), &b), ((e, &p), (&q, &r))) in drow[1..w - 1]
                .iter_mut()
                .zip(&smooth[..w - 2])
                .zip(&smooth[2..])
                .zip(erow[1..w - 1].iter_mut().zip(&diff[..w - 2]).zip(diff[1..w - 1].iter().zip(&diff[2..])))
            {
                *d = (b - a) * S;
                *e = (3.0 * (p + r) + 10.0 * q) * S;
            }
        }
        for x in [0, w - 1] {
            let (a, b) = (reflect101(x as isize - 1, w), reflect101(x as isize + 1, w));
            drow[x] = (smooth[b] - smooth[a]) * S;
            erow[x] = (3.0 * (diff[a] + diff[b]) + 10.0 * diff[x]) * S;
        }
    }
}

impl Level {
    /// Buffer index of the padded pixel `(x, y)`, which the caller's bounds tests keep inside.
    fn index(&self, x: isize, y: isize) -> usize {
        ((y + self.pad as isize) * self.stride as isize + x + self.pad as isize) as usize
    }
}

/// An image pyramid with derivatives, for [`LkTracker::track`]; built once per frame, it
/// serves as the previous and as the next image.
#[derive(Clone)]
pub struct Pyramid {
    levels: Vec<Level>,
    params_key: (usize, usize, usize, bool),
    /// The unpadded levels above 0 and the downsampling's intermediate, kept for reuse.
    down: Vec<Vec<f32>>,
    tmp: Vec<f32>,
}

impl std::fmt::Debug for Pyramid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Pyramid")
            .field("levels", &self.levels.iter().map(|l| (l.width, l.height)).collect::<Vec<_>>())
            .finish_non_exhaustive()
    }
}

/// OpenCV's `pyrDown`: `[1 4 6 4 1] / 16` both ways, reflect-101, `((w + 1) / 2, (h + 1) / 2)`.
fn pyr_down(src: &[f32], w: usize, h: usize, round: bool, tmp: &mut Vec<f32>, dst: &mut Vec<f32>) -> (usize, usize) {
    let (w2, h2) = (w.div_ceil(2), h.div_ceil(2));
    // Horizontal pass on every source row, at the destination's columns.
    let cols: Vec<[usize; 5]> = (0..w2)
        .map(|x| {
            let c = 2 * x as isize;
            [reflect101(c - 2, w), reflect101(c - 1, w), reflect101(c, w), reflect101(c + 1, w), reflect101(c + 2, w)]
        })
        .collect();
    // Destination columns whose 5 taps are all inside: x in 1..interior_end.
    let interior_end = if w >= 3 { (w - 3) / 2 + 1 } else { 0 };
    tmp.resize(w2 * h, 0.0);
    for y in 0..h {
        let s = &src[y * w..][..w];
        let t = &mut tmp[y * w2..][..w2];
        for (x, c) in cols.iter().enumerate() {
            if x == 0 || x >= interior_end {
                t[x] = s[c[0]] + 4.0 * s[c[1]] + 6.0 * s[c[2]] + 4.0 * s[c[3]] + s[c[4]];
            }
        }
        if interior_end > 1 {
            for (o, q) in t[1..interior_end].iter_mut().zip(s.windows(5).step_by(2)) {
                *o = q[0] + 4.0 * (q[1] + q[3]) + 6.0 * q[2] + q[4];
            }
        }
    }
    dst.resize(w2 * h2, 0.0);
    for y in 0..h2 {
        let r = 2 * y as isize;
        let rows =
            [reflect101(r - 2, h), reflect101(r - 1, h), reflect101(r, h), reflect101(r + 1, h), reflect101(r + 2, h)];
        let t = |k: usize| &tmp[rows[k] * w2..][..w2];
        let (t0, t1, t2, t3, t4) = (t(0), t(1), t(2), t(3), t(4));
        let d = &mut dst[y * w2..][..w2];
        for ((o, (&a, &b)), ((&c, &e), &f)) in d.iter_mut().zip(t0.iter().zip(t1)).zip(t2.iter().zip(t3).zip(t4)) {
            *o = (a + f + 4.0 * (b + e) + 6.0 * c) * (1.0 / 256.0);
        }
        if round {
            for o in d.iter_mut() {
                *o = (*o + 0.5).floor();
            }
        }
    }
    (w2, h2)
}

/// A padded level from an unpadded image.
#[cfg(test)]
fn make_level(src: &[f32], w: usize, h: usize, pad: usize) -> Level {
    let mut level = Level::empty();
    make_level_into(src, w, h, pad, &mut level);
    level
}

/// [`make_level`] into `level`'s buffers (no allocation when the size is unchanged; the
/// previous derivatives become the spare buffers of the next).
fn make_level_into(src: &[f32], w: usize, h: usize, pad: usize, level: &mut Level) {
    let stride = w + 2 * pad;
    let rows = h + 2 * pad;
    if (level.width, level.height, level.pad) != (w, h, pad) {
        *level = Level::empty();
        (level.width, level.height, level.stride, level.pad) = (w, h, stride, pad);
        level.image = vec![0f32; stride * rows];
    } else if let Some(d) = level.derivs.take()
        && let Ok(spare) = level.spare.get_mut()
    {
        *spare = Some(d);
    }
    let image = &mut level.image;
    // Border columns reflected (the interior is a straight copy), then border rows copied.
    let left: Vec<usize> = (0..pad).map(|x| reflect101(x as isize - pad as isize, w)).collect();
    let right: Vec<usize> = (0..pad).map(|x| reflect101((w + x) as isize, w)).collect();
    for y in 0..h {
        let s = &src[y * w..][..w];
        let row = &mut image[(y + pad) * stride..][..stride];
        row[pad..pad + w].copy_from_slice(s);
        for (o, &x) in row[..pad].iter_mut().zip(&left) {
            *o = s[x];
        }
        for (o, &x) in row[pad + w..].iter_mut().zip(&right) {
            *o = s[x];
        }
    }
    for yy in (0..pad).chain(pad + h..rows) {
        let from = reflect101(yy as isize - pad as isize, h) + pad;
        image.copy_within(from * stride..(from + 1) * stride, yy * stride);
    }
}

/// `out[c] = w00 r0[c] + w01 r0[c + 1] + w10 r1[c] + w11 r1[c + 1]` (rows of `out.len() + 1`).
#[inline]
fn bilinear_row(r0: &[f32], r1: &[f32], w: [f32; 4], out: &mut [f32]) {
    let n = out.len();
    let (a, b, c, d) = (&r0[..n], &r0[1..=n], &r1[..n], &r1[1..=n]);
    for ((o, (&p, &q)), (&r, &t)) in out.iter_mut().zip(a.iter().zip(b)).zip(c.iter().zip(d)) {
        *o = w[0] * p + w[1] * q + w[2] * r + w[3] * t;
    }
}

fn weights(a: f32, b: f32) -> [f32; 4] {
    [(1.0 - a) * (1.0 - b), a * (1.0 - b), (1.0 - a) * b, a * b]
}

/// True if no value is NaN or infinite (`v * 0` is 0 for finite values, NaN otherwise; lanes
/// so that the loop vectorizes).
fn all_finite(data: &[f32]) -> bool {
    let mut acc = [0f32; LANES];
    let chunks = data.chunks_exact(LANES);
    let rest = chunks.remainder();
    for c in chunks {
        for l in 0..LANES {
            acc[l] += c[l] * 0.0;
        }
    }
    acc.iter().chain(rest).all(|v| (v * 0.0) == 0.0)
}

impl Pyramid {
    /// Builds the pyramid of `image` for trackers with `params` (window size, levels).
    pub fn new(image: &Plane, params: &LkParams) -> Result<Self> {
        let mut p = Self { levels: Vec::new(), params_key: Self::key(params), down: Vec::new(), tmp: Vec::new() };
        p.rebuild(image, params)?;
        Ok(p)
    }

    /// Rebuilds the pyramid for another image in place, reusing the buffers (no allocation
    /// when the image size and the parameters are unchanged): a sequence can recycle the
    /// pyramid of the frame it no longer needs.
    pub fn rebuild(&mut self, image: &Plane, params: &LkParams) -> Result<()> {
        params.validate()?;
        if !all_finite(image.data()) {
            return Err(VoError::NonFinite("image"));
        }
        self.params_key = Self::key(params);
        let pad = params.pad();
        let (mut w, mut h) = (image.width(), image.height());
        let mut count = 1;
        for _ in 0..params.max_level {
            (w, h) = (w.div_ceil(2), h.div_ceil(2));
            // OpenCV stops when the next level would not exceed the window.
            if w <= params.win_width || h <= params.win_height {
                break;
            }
            count += 1;
        }
        self.levels.resize_with(count, Level::empty);
        self.down.resize_with(count - 1, Vec::new);
        let (mut w, mut h) = (image.width(), image.height());
        make_level_into(image.data(), w, h, pad, &mut self.levels[0]);
        for k in 1..count {
            let (done, rest) = self.down.split_at_mut(k - 1);
            let src: &[f32] = if k == 1 { image.data() } else { &done[k - 2] };
            let (nw, nh) = pyr_down(src, w, h, params.round_levels, &mut self.tmp, &mut rest[0]);
            make_level_into(&rest[0], nw, nh, pad, &mut self.levels[k]);
            (w, h) = (nw, nh);
        }
        Ok(())
    }

    fn key(p: &LkParams) -> (usize, usize, usize, bool) {
        (p.win_width, p.win_height, p.max_level, p.round_levels)
    }

    /// Width and height of level 0.
    pub fn size(&self) -> (usize, usize) {
        (self.levels[0].width, self.levels[0].height)
    }

    /// Number of levels (1 + the highest level used).
    pub fn level_count(&self) -> usize {
        self.levels.len()
    }
}

/// Why a point was (not) tracked.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum TrackStatus {
    /// Tracked (and, with the check, confirmed by the backward track).
    Tracked,
    /// The window left the image (OpenCV's bounds tests).
    OutOfImage,
    /// The window's gradient matrix is (near) singular: too little texture.
    LowTexture,
    /// The input point is NaN or infinite.
    NonFinite,
    /// Tracked forward, but tracking back did not return within `fb_threshold`.
    ForwardBackward,
}

/// One point's result.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Track {
    /// The point in the next image (where the iteration ended, also when lost).
    pub point: Point2<f32>,
    /// Whether it was tracked.
    pub status: TrackStatus,
    /// Mean absolute intensity difference over the window at level 0 (OpenCV's `err`);
    /// NaN when the point was lost before it could be computed.
    pub error: f32,
    /// Distance between the start and the backward track's end, pixels; NaN without the
    /// forward-backward check or when a track was lost.
    pub fb_distance: f32,
}

impl Track {
    /// True if tracked.
    pub fn ok(&self) -> bool {
        self.status == TrackStatus::Tracked
    }
}

/// The tracker: parameters and the window buffers it reuses across points and calls.
#[derive(Debug, Clone)]
pub struct LkTracker {
    params: LkParams,
    lane_width: usize,
    win_i: Vec<f32>,
    win_dx: Vec<f32>,
    win_dy: Vec<f32>,
    win_j: Vec<f32>,
    /// Mean and standard deviation of the previous window (for `gain_bias`).
    i_stats: (f32, f32),
}

impl LkTracker {
    /// A tracker with checked parameters.
    pub fn new(params: LkParams) -> Result<Self> {
        params.validate()?;
        let lane_width = params.lane_width();
        let n = lane_width * params.win_height;
        Ok(Self {
            params,
            lane_width,
            win_i: vec![0.0; n],
            win_dx: vec![0.0; n],
            win_dy: vec![0.0; n],
            win_j: vec![0.0; n],
            i_stats: (0.0, 1.0),
        })
    }

    /// The parameters.
    pub fn params(&self) -> &LkParams {
        &self.params
    }

    /// Builds a pyramid for this tracker's parameters.
    pub fn pyramid(&self, image: &Plane) -> Result<Pyramid> {
        Pyramid::new(image, &self.params)
    }

    fn check(&self, prev: &Pyramid, next: &Pyramid) -> Result<()> {
        let key = Pyramid::key(&self.params);
        if prev.params_key != key || next.params_key != key {
            return Err(VoError::InvalidParameter {
                name: "pyramid",
                reason: "built with other window or level parameters than the tracker's".into(),
            });
        }
        let (a, b) = (prev.size(), next.size());
        if a != b {
            return Err(VoError::SizeMismatch { a_width: a.0, a_height: a.1, b_width: b.0, b_height: b.1 });
        }
        Ok(())
    }

    /// Tracks `points` from `prev` to `next` (OpenCV's `calcOpticalFlowPyrLK` without flags;
    /// with `initial`, its `OPTFLOW_USE_INITIAL_FLOW`). One result per point, in order; an
    /// empty input gives an empty output.
    pub fn track(
        &mut self,
        prev: &Pyramid,
        next: &Pyramid,
        points: &[Point2<f32>],
        initial: Option<&[Point2<f32>]>,
    ) -> Result<Vec<Track>> {
        self.check(prev, next)?;
        if let Some(init) = initial
            && init.len() != points.len()
        {
            return Err(VoError::LengthMismatch { what: "points and initial guesses", a: points.len(), b: init.len() });
        }
        let levels = prev.levels.len().min(next.levels.len());
        // Points are tracked in raster order of 8-row bands (results go back to the caller's
        // order): consecutive windows then share cache lines, which matters more than the
        // arithmetic once the level-0 buffers exceed the cache (detectors return points by
        // strength, scattered over the image).
        let mut order: Vec<usize> = (0..points.len()).collect();
        let key = |p: &Point2<f32>| {
            if p.x.is_finite() && p.y.is_finite() { ((p.y / 8.0).floor() as i64, p.x as i64) } else { (i64::MAX, 0) }
        };
        order.sort_by_key(|&i| key(&points[i]));
        let mut out = vec![
            Track {
                point: Point2::origin(),
                status: TrackStatus::NonFinite,
                error: f32::NAN,
                fb_distance: f32::NAN
            };
            points.len()
        ];
        for i in order {
            out[i] = self.track_point(prev, next, levels, points[i], initial.map(|g| g[i]));
        }
        Ok(out)
    }

    /// Tracks forward, then each tracked point back from where it landed (no initial guess);
    /// a point is [`TrackStatus::Tracked`] only if it comes back within `fb_threshold`.
    pub fn track_checked(&mut self, prev: &Pyramid, next: &Pyramid, points: &[Point2<f32>]) -> Result<Vec<Track>> {
        let mut forward = self.track(prev, next, points, None)?;
        let levels = prev.levels.len().min(next.levels.len());
        let threshold = self.params.fb_threshold;
        let mut order: Vec<usize> = (0..points.len()).filter(|&i| forward[i].ok()).collect();
        order.sort_by_key(|&i| ((forward[i].point.y / 8.0).floor() as i64, forward[i].point.x as i64));
        for i in order {
            let (t, p) = (&mut forward[i], &points[i]);
            let back = self.track_point(next, prev, levels, t.point, None);
            if !back.ok() {
                t.status = TrackStatus::ForwardBackward;
                continue;
            }
            t.fb_distance = (back.point - p).norm();
            if t.fb_distance.is_nan() || t.fb_distance > threshold {
                t.status = TrackStatus::ForwardBackward;
            }
        }
        Ok(forward)
    }

    fn track_point(
        &mut self,
        prev: &Pyramid,
        next: &Pyramid,
        levels: usize,
        point: Point2<f32>,
        initial: Option<Point2<f32>>,
    ) -> Track {
        let lost = |point, status| Track { point, status, error: f32::NAN, fb_distance: f32::NAN };
        if !(point.x.is_finite() && point.y.is_finite())
            || initial.is_some_and(|g| !(g.x.is_finite() && g.y.is_finite()))
        {
            return lost(point, TrackStatus::NonFinite);
        }
        let p = self.params;
        let (ww, wh) = (p.win_width, p.win_height);
        let half = Point2::new((ww as f32 - 1.0) * 0.5, (wh as f32 - 1.0) * 0.5).coords;
        let area = (ww * wh) as f64;
        let eps2 = p.epsilon * p.epsilon;
        let top = levels - 1;
        let mut next_pt = Point2::origin();
        let mut status = TrackStatus::Tracked;
        for level in (0..levels).rev() {
            let scale = 1.0 / (1u32 << level) as f32;
            let prev_pt = point * scale;
            next_pt = if level == top {
                initial.map_or(prev_pt, |g| g * scale)
            } else {
                // The previous (coarser) level's result.
                next_pt * 2.0
            };
            let li = &prev.levels[level];
            let lj = &next.levels[level];
            // The previous window, sampled once for the level.
            let start = prev_pt - half;
            let (ix, iy) = (start.x.floor(), start.y.floor());
            if ix < -(ww as f32) || ix >= li.width as f32 || iy < -(wh as f32) || iy >= li.height as f32 {
                if level == 0 {
                    status = TrackStatus::OutOfImage;
                }
                continue;
            }
            let wts = weights(start.x - ix, start.y - iy);
            let base = li.index(ix as isize, iy as isize);
            let lw = self.lane_width;
            let d = li.derivs();
            for r in 0..wh {
                let o = base + r * li.stride;
                let o1 = o + li.stride;
                let out = r * lw..(r + 1) * lw;
                bilinear_row(&li.image[o..=o + lw], &li.image[o1..=o1 + lw], wts, &mut self.win_i[out.clone()]);
                bilinear_row(&d.dx[o..=o + lw], &d.dx[o1..=o1 + lw], wts, &mut self.win_dx[out.clone()]);
                bilinear_row(&d.dy[o..=o + lw], &d.dy[o1..=o1 + lw], wts, &mut self.win_dy[out]);
                // The lane padding contributes nothing.
                for c in r * lw + ww..(r + 1) * lw {
                    self.win_i[c] = 0.0;
                    self.win_dx[c] = 0.0;
                    self.win_dy[c] = 0.0;
                }
            }
            let (mut s11, mut s12, mut s22) = ([0f32; LANES], [0f32; LANES], [0f32; LANES]);
            for (gx, gy) in self.win_dx.chunks_exact(LANES).zip(self.win_dy.chunks_exact(LANES)) {
                for l in 0..LANES {
                    s11[l] += gx[l] * gx[l];
                    s12[l] += gx[l] * gy[l];
                    s22[l] += gy[l] * gy[l];
                }
            }
            let sum = |v: [f32; LANES]| v.iter().map(|&x| f64::from(x)).sum::<f64>();
            let (a11, a12, a22) = (sum(s11), sum(s12), sum(s22));
            if p.gain_bias {
                // The padding columns are zero: sums over the whole buffer are the window's.
                let n = area;
                let m = self.win_i.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
                let q = self.win_i.iter().map(|&v| f64::from(v) * f64::from(v)).sum::<f64>() / n;
                self.i_stats = (m as f32, (q - m * m).max(0.0).sqrt() as f32);
            }
            let det = a11 * a22 - a12 * a12;
            let min_eig = (a22 + a11 - ((a11 - a22) * (a11 - a22) + 4.0 * a12 * a12).sqrt()) / (2.0 * area);
            if min_eig * CV_MATRIX_SCALE < f64::from(p.min_eig_threshold)
                || det * CV_MATRIX_SCALE * CV_MATRIX_SCALE < f64::from(f32::EPSILON)
            {
                if level == 0 {
                    status = TrackStatus::LowTexture;
                }
                continue;
            }
            let inv = 1.0 / det;
            let mut pos = next_pt - half;
            let mut prev_delta = nalgebra::Vector2::<f32>::zeros();
            for j in 0..p.max_iterations {
                let (jx, jy) = (pos.x.floor(), pos.y.floor());
                if jx < -(ww as f32) || jx >= lj.width as f32 || jy < -(wh as f32) || jy >= lj.height as f32 {
                    if level == 0 {
                        status = TrackStatus::OutOfImage;
                    }
                    break;
                }
                let (b1, b2) = self.mismatch(lj, jx as isize, jy as isize, pos.x - jx, pos.y - jy);
                let delta =
                    nalgebra::Vector2::new(((a12 * b2 - a22 * b1) * inv) as f32, ((a12 * b1 - a11 * b2) * inv) as f32);
                pos += delta;
                next_pt = pos + half;
                if delta.norm_squared() <= eps2 {
                    break;
                }
                if j > 0 && (delta.x + prev_delta.x).abs() < 0.01 && (delta.y + prev_delta.y).abs() < 0.01 {
                    next_pt -= delta * 0.5;
                    break;
                }
                prev_delta = delta;
            }
        }
        if status != TrackStatus::Tracked {
            return lost(next_pt, status);
        }
        let start = next_pt - half;
        let lj = &next.levels[0];
        let (jx, jy) = (start.x.floor(), start.y.floor());
        if jx < -(ww as f32) || jx >= lj.width as f32 || jy < -(wh as f32) || jy >= lj.height as f32 {
            return lost(next_pt, TrackStatus::OutOfImage);
        }
        let error = self.window_error(lj, jx as isize, jy as isize, start.x - jx, start.y - jy);
        Track { point: next_pt, status, error, fb_distance: f32::NAN }
    }

    /// `sum (J - I) grad I` over the window at the sub-pixel position `(jx + a, jy + b)`.
    fn mismatch(&mut self, lj: &Level, jx: isize, jy: isize, a: f32, b: f32) -> (f64, f64) {
        let wts = weights(a, b);
        let lw = self.lane_width;
        let base = lj.index(jx, jy);
        for r in 0..self.params.win_height {
            let o = base + r * lj.stride;
            let o1 = o + lj.stride;
            bilinear_row(&lj.image[o..=o + lw], &lj.image[o1..=o1 + lw], wts, &mut self.win_j[r * lw..(r + 1) * lw]);
        }
        // Brightness model: J ~ gain (I - mean_I) + mean_J, or J ~ I.
        let (gain, offset) = if self.params.gain_bias {
            let (ww, wh) = (self.params.win_width, self.params.win_height);
            let (mut s1, mut s2) = (0f64, 0f64);
            for r in 0..wh {
                for &v in &self.win_j[r * lw..r * lw + ww] {
                    s1 += f64::from(v);
                    s2 += f64::from(v) * f64::from(v);
                }
            }
            let n = (ww * wh) as f64;
            let (mj, vj) = (s1 / n, (s2 / n - (s1 / n) * (s1 / n)).max(0.0));
            let (mi, si) = self.i_stats;
            let g = if vj.sqrt() > 1e-3 && si > 1e-3 { f64::from(si) / vj.sqrt() } else { 1.0 };
            // d = g (J - mj) - (I - mi) = g J - I + (mi - g mj)
            (g as f32, (f64::from(mi) - g * mj) as f32)
        } else {
            (1.0, 0.0)
        };
        let mut acc1 = [0f32; LANES];
        let mut acc2 = [0f32; LANES];
        for (((j, i), gx), gy) in self
            .win_j
            .chunks_exact(LANES)
            .zip(self.win_i.chunks_exact(LANES))
            .zip(self.win_dx.chunks_exact(LANES))
            .zip(self.win_dy.chunks_exact(LANES))
        {
            if self.params.gain_bias {
                for l in 0..LANES {
                    let d = gain * j[l] - i[l] + offset;
                    acc1[l] += d * gx[l];
                    acc2[l] += d * gy[l];
                }
            } else {
                for l in 0..LANES {
                    let d = j[l] - i[l];
                    acc1[l] += d * gx[l];
                    acc2[l] += d * gy[l];
                }
            }
        }
        (acc1.iter().map(|&v| f64::from(v)).sum(), acc2.iter().map(|&v| f64::from(v)).sum())
    }

    /// Mean `|J - I|` over the window (its real width, not the lane padding).
    fn window_error(&self, lj: &Level, jx: isize, jy: isize, a: f32, b: f32) -> f32 {
        let [w00, w01, w10, w11] = weights(a, b);
        let (ww, wh, lw) = (self.params.win_width, self.params.win_height, self.lane_width);
        let base = lj.index(jx, jy);
        let mut sum = 0f64;
        for r in 0..wh {
            let o = base + r * lj.stride;
            let row0 = &lj.image[o..o + ww + 1];
            let row1 = &lj.image[o + lj.stride..o + lj.stride + ww + 1];
            let wi = &self.win_i[r * lw..r * lw + ww];
            let s: f32 = (0..ww)
                .map(|c| (w00 * row0[c] + w01 * row0[c + 1] + w10 * row1[c] + w11 * row1[c + 1] - wi[c]).abs())
                .sum();
            sum += f64::from(s);
        }
        (sum / (ww * wh) as f64) as f32
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// A smooth textured image: sums of sines, evaluated at `(x - dx, y - dy)` so that the
    /// content moves by `(dx, dy)`.
    fn texture(w: usize, h: usize, dx: f32, dy: f32) -> Plane {
        let mut d = Vec::with_capacity(w * h);
        for y in 0..h {
            for x in 0..w {
                let (u, v) = (x as f32 - dx, y as f32 - dy);
                let s = (u * 0.21).sin() * (v * 0.17).cos()
                    + 0.6 * (u * 0.05 + v * 0.09).sin()
                    + 0.4 * ((u - v) * 0.13).cos();
                d.push(128.0 + 50.0 * s);
            }
        }
        Plane::from_vec(w, h, d).unwrap()
    }

    fn grid_points(w: usize, h: usize, step: usize, margin: usize) -> Vec<Point2<f32>> {
        let mut v = Vec::new();
        for y in (margin..h - margin).step_by(step) {
            for x in (margin..w - margin).step_by(step) {
                v.push(Point2::new(x as f32, y as f32));
            }
        }
        v
    }

    #[test]
    fn pyramid_levels_follow_opencv_sizes() {
        let p = Pyramid::new(&texture(584, 388, 0.0, 0.0), &LkParams::default()).unwrap();
        let sizes: Vec<_> = p.levels.iter().map(|l| (l.width, l.height)).collect();
        assert_eq!(sizes, vec![(584, 388), (292, 194), (146, 97), (73, 49)]);
        // The next level must be larger than the window: 60x50 -> 30x25 yes, -> 15x13 no.
        let p = Pyramid::new(&texture(60, 50, 0.0, 0.0), &LkParams::default()).unwrap();
        assert_eq!(p.level_count(), 2);
        // Rebuilding in place gives what a fresh build gives, also across sizes.
        let params = LkParams::default();
        let mut q = Pyramid::new(&texture(200, 150, 3.0, 1.0), &params).unwrap();
        for (w, h) in [(584, 388), (200, 150)] {
            let img = texture(w, h, 0.5, 0.25);
            q.rebuild(&img, &params).unwrap();
            let fresh = Pyramid::new(&img, &params).unwrap();
            assert_eq!(q.level_count(), fresh.level_count());
            for (a, b) in q.levels.iter().zip(&fresh.levels) {
                let (da, db) = (a.derivs(), b.derivs());
                assert!(a.image == b.image && da.dx == db.dx && da.dy == db.dy);
            }
        }
        // Tiny images still give a level 0.
        let p = Pyramid::new(&Plane::filled(1, 1, 3.0).unwrap(), &LkParams::default()).unwrap();
        assert_eq!(p.level_count(), 1);
    }

    #[test]
    fn pyr_down_of_a_constant_is_the_constant_and_rounds_when_asked() {
        let (mut tmp, mut d, mut r) = (Vec::new(), Vec::new(), Vec::new());
        let (w, h) = pyr_down(&[7.0; 35], 7, 5, false, &mut tmp, &mut d);
        assert_eq!((w, h), (4, 3));
        assert!(d.iter().all(|&v| (v - 7.0).abs() < 1e-5));
        let src: Vec<f32> = (0..64).map(|i| (i % 8) as f32 * 1.3).collect();
        pyr_down(&src, 8, 8, true, &mut tmp, &mut r);
        assert!(r.iter().all(|v| v.fract() == 0.0), "{r:?}");
    }

    #[test]
    fn scharr_derivatives_of_a_ramp_are_its_slope() {
        let (w, h) = (12, 9);
        let ramp: Vec<f32> = (0..w * h).map(|i| 2.0 * (i % w) as f32 + 0.5 * (i / w) as f32).collect();
        let l = make_level(&ramp, w, h, 4);
        let i = l.index(5, 4);
        let d = l.derivs();
        assert!((d.dx[i] - 2.0).abs() < 1e-5 && (d.dy[i] - 0.5).abs() < 1e-5, "{} {}", d.dx[i], d.dy[i]);
        // Outside the image the derivatives are zero and the image reflects.
        assert_eq!(d.dx[l.index(-1, 4)], 0.0);
        assert_eq!(l.image[l.index(-1, 4)], ramp[4 * w + 1]);
    }

    #[test]
    fn recovers_known_subpixel_and_large_shifts() {
        let (w, h) = (160, 120);
        let prev = texture(w, h, 0.0, 0.0);
        let mut tracker = LkTracker::new(LkParams::default()).unwrap();
        let pp = tracker.pyramid(&prev).unwrap();
        for (dx, dy) in [(0.3f32, -0.45f32), (2.7, 1.2), (9.5, -7.25)] {
            let next = texture(w, h, dx, dy);
            let pn = tracker.pyramid(&next).unwrap();
            let pts = grid_points(w, h, 12, 24);
            let tracks = tracker.track_checked(&pp, &pn, &pts).unwrap();
            let mut errs: Vec<f32> = tracks
                .iter()
                .zip(&pts)
                .filter(|(t, _)| t.ok())
                .map(|(t, p)| ((t.point.x - p.x - dx).powi(2) + (t.point.y - p.y - dy).powi(2)).sqrt())
                .collect();
            assert!(errs.len() * 10 >= pts.len() * 9, "{} of {} tracked for ({dx}, {dy})", errs.len(), pts.len());
            errs.sort_by(f32::total_cmp);
            let median = errs[errs.len() / 2];
            assert!(median < 0.02, "median end-point error {median} for ({dx}, {dy})");
            assert!(tracks.iter().filter(|t| t.ok()).all(|t| t.error < 2.0 && t.fb_distance < 1.0));
        }
    }

    #[test]
    fn gain_bias_tracks_through_a_brightness_change_that_biases_plain_lk() {
        let (w, h) = (160, 120);
        let prev = texture(w, h, 0.0, 0.0);
        let moved = texture(w, h, 1.3, -0.7);
        let pts = grid_points(w, h, 16, 24);
        // The next frame moved by (1.3, -0.7) and lit 40 % brighter, uniformly or with a ramp
        // across the image (not affine within a window).
        let median_error = |ramp: f32, gain_bias: bool| {
            let lit: Vec<f32> =
                moved.data().iter().enumerate().map(|(i, &v)| v * (1.4 + ramp * (i % w) as f32) - 30.0).collect();
            let next = Plane::from_vec(w, h, lit).unwrap();
            let mut t = LkTracker::new(LkParams { gain_bias, ..Default::default() }).unwrap();
            let (a, b) = (t.pyramid(&prev).unwrap(), t.pyramid(&next).unwrap());
            let r = t.track(&a, &b, &pts, None).unwrap();
            let mut e: Vec<f32> = r
                .iter()
                .zip(&pts)
                .filter(|(t, _)| t.ok())
                .map(|(t, p)| ((t.point.x - p.x - 1.3).powi(2) + (t.point.y - p.y + 0.7).powi(2)).sqrt())
                .collect();
            assert!(e.len() * 10 >= pts.len() * 9);
            e.sort_by(f32::total_cmp);
            e[e.len() / 2]
        };
        // Measured: plain 2.18 px, compensated 0.098 px with the ramp.
        let (plain, uniform, ramp) = (median_error(0.002, false), median_error(0.0, true), median_error(0.002, true));
        assert!(uniform < 0.02, "uniform gain: {uniform}");
        assert!(ramp < 0.15 && plain > 10.0 * ramp, "ramp: plain {plain}, compensated {ramp}");
    }

    #[test]
    fn flat_images_lose_points_and_bad_input_is_typed() {
        let flat = Plane::filled(80, 60, 100.0).unwrap();
        let mut tracker = LkTracker::new(LkParams::default()).unwrap();
        let p = tracker.pyramid(&flat).unwrap();
        let t = tracker.track(&p, &p, &[Point2::new(40.0, 30.0)], None).unwrap();
        assert_eq!(t[0].status, TrackStatus::LowTexture);
        // Far outside, NaN, empty.
        let tex = tracker.pyramid(&texture(80, 60, 0.0, 0.0)).unwrap();
        let t = tracker
            .track(&tex, &tex, &[Point2::new(-500.0, 10.0), Point2::new(f32::NAN, 1.0), Point2::new(40.0, 30.0)], None)
            .unwrap();
        assert_eq!(t[0].status, TrackStatus::OutOfImage);
        assert_eq!(t[1].status, TrackStatus::NonFinite);
        assert_eq!(t[2].status, TrackStatus::Tracked);
        assert!((t[2].point - Point2::new(40.0, 30.0)).norm() < 1e-3);
        assert!(tracker.track(&tex, &tex, &[], None).unwrap().is_empty());
        // Images smaller than the window, points anywhere: results, not panics.
        for (w, h) in [(1, 1), (2, 2), (3, 30), (40, 4)] {
            let img = texture(w, h, 0.0, 0.0);
            let p = tracker.pyramid(&img).unwrap();
            let pts = [Point2::new(0.0, 0.0), Point2::new(w as f32 - 0.5, h as f32 - 0.5), Point2::new(1e9, -1e9)];
            let t = tracker.track_checked(&p, &p, &pts).unwrap();
            assert_eq!(t.len(), 3);
            assert_eq!(t[2].status, TrackStatus::OutOfImage);
        }
        // Mismatched sizes, initial guesses or parameters.
        let other = tracker.pyramid(&texture(81, 60, 0.0, 0.0)).unwrap();
        assert!(matches!(tracker.track(&tex, &other, &[], None), Err(VoError::SizeMismatch { .. })));
        assert!(tracker.track(&tex, &tex, &[Point2::new(1.0, 1.0)], Some(&[])).is_err());
        let small = Pyramid::new(&texture(80, 60, 0.0, 0.0), &LkParams { win_width: 9, ..Default::default() }).unwrap();
        assert!(tracker.track(&small, &tex, &[], None).is_err());
        assert!(LkTracker::new(LkParams { win_width: 2, ..Default::default() }).is_err());
        assert!(LkTracker::new(LkParams { fb_threshold: f32::NAN, ..Default::default() }).is_err());
        let mut nan = texture(10, 10, 0.0, 0.0);
        nan.data_mut()[3] = f32::INFINITY;
        assert!(tracker.pyramid(&nan).is_err());
    }

    #[test]
    fn forward_backward_check_rejects_an_occluded_point() {
        // Around the first point the next image is flat (the view occluded by a smooth
        // surface): the forward track ends somewhere, the backward one cannot start there.
        let (w, h) = (120, 100);
        let prev = texture(w, h, 0.0, 0.0);
        let mut next = texture(w, h, 1.0, 0.5);
        for y in 20..80 {
            for x in 30..90 {
                next.data_mut()[y * w + x] = 90.0;
            }
        }
        let mut tracker = LkTracker::new(LkParams { max_level: 0, ..Default::default() }).unwrap();
        let (pp, pn) = (tracker.pyramid(&prev).unwrap(), tracker.pyramid(&next).unwrap());
        let pts = [Point2::new(60.0, 50.0), Point2::new(105.0, 88.0)];
        let t = tracker.track_checked(&pp, &pn, &pts).unwrap();
        assert_eq!(t[0].status, TrackStatus::ForwardBackward, "{:?}", t[0]);
        assert_eq!(t[1].status, TrackStatus::Tracked, "{:?}", t[1]);
        assert!((t[1].point - Point2::new(106.0, 88.5)).norm() < 0.05, "{:?}", t[1]);
        // The same data with a threshold below the backward track's distance.
        let mut strict = LkTracker::new(LkParams { max_level: 0, fb_threshold: 1e-7, ..Default::default() }).unwrap();
        let t = strict.track_checked(&pp, &pn, &pts[1..]).unwrap();
        assert!(t[0].status == TrackStatus::ForwardBackward || t[0].fb_distance <= 1e-7, "{:?}", t[0]);
    }
}
