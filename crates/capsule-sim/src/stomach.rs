//! Synthetic stomachs: a closed cavity (an ellipsoid deformed by gastric folds and bumps) with a
//! mucosa texture (albedo with colour variation, branching vessel networks, wet specular sheen).
//!
//! The cavity is star-shaped about its centre: in the stomach frame (world axes, origin at the
//! centre) the wall in unit direction `u` lies at distance `R(u) = r_e(u) * (1 + h(u))`, where
//! `r_e` is the ellipsoid's radius along `u` and `h` the fold/bump displacement. Surface maps
//! (displacement; albedo, specular and the wall's normal, derived from the displacement, packed
//! together) are stored as a cube map over directions from the centre: six faces of
//! `FACE x FACE` texels, the face chosen by the direction's largest component, so a lookup needs
//! one division and no trigonometry (the renderer does 2.4 per pixel on average). Lookups are
//! bilinear within a face and clamp at its edges.

use nalgebra::Vector3;

use crate::SimError;
use crate::noise::{LatticeCache, Rng, fbm_cached};

/// Texels along a cube-map face edge: 0.3 degrees per texel at a face centre, finer than a
/// pixel of the widest camera at the wall.
const FACE: usize = 384;
const MAP_TEXELS: usize = 6 * FACE * FACE;

/// Parameters of a stomach model.
#[derive(Debug, Clone, PartialEq)]
pub struct StomachSpec {
    pub id: u32,
    pub name: &'static str,
    /// Centre of the cavity in the world (sensor-array) frame, metres.
    pub centre_m: [f64; 3],
    /// Ellipsoid semi-axes along world x (long axis), y, z, metres.
    pub semi_axes_m: [f64; 3],
    /// Number of gastric folds (rugae) around the long axis, and their depth as a fraction of
    /// the radius.
    pub fold_count: u32,
    pub fold_depth: f64,
    /// Depth of irregular bumps, fraction of the radius.
    pub bump_depth: f64,
    /// Linear-light albedo of the mucosa, and the amplitude of its colour variation.
    pub mucosa_rgb: [f64; 3],
    pub mucosa_variation: f64,
    /// Vessel trees, their starting width (radians of arc on the unit sphere), contrast (0..1)
    /// and colour.
    pub vessel_trees: u32,
    pub vessel_width_rad: f64,
    pub vessel_contrast: f64,
    pub vessel_rgb: [f64; 3],
    /// Strength of the specular (wet) reflection relative to the diffuse.
    pub specular: f64,
}

/// The five built-in stomachs (ids 0-4), differing in size, shape, folds, colour and vessels.
pub const STOMACHS: [StomachSpec; 5] = [
    StomachSpec {
        id: 0,
        name: "pink-rugose",
        centre_m: [0.0, 0.0, 0.07],
        semi_axes_m: [0.065, 0.045, 0.038],
        fold_count: 9,
        fold_depth: 0.05,
        bump_depth: 0.02,
        mucosa_rgb: [0.72, 0.30, 0.26],
        mucosa_variation: 0.25,
        vessel_trees: 90,
        vessel_width_rad: 0.010,
        vessel_contrast: 0.65,
        vessel_rgb: [0.40, 0.05, 0.06],
        specular: 0.35,
    },
    StomachSpec {
        id: 1,
        name: "pale-smooth",
        centre_m: [0.004, -0.003, 0.068],
        semi_axes_m: [0.070, 0.042, 0.036],
        fold_count: 5,
        fold_depth: 0.025,
        bump_depth: 0.015,
        mucosa_rgb: [0.80, 0.45, 0.38],
        mucosa_variation: 0.18,
        vessel_trees: 110,
        vessel_width_rad: 0.008,
        vessel_contrast: 0.55,
        vessel_rgb: [0.50, 0.10, 0.12],
        specular: 0.45,
    },
    StomachSpec {
        id: 2,
        name: "red-inflamed",
        centre_m: [-0.003, 0.002, 0.072],
        semi_axes_m: [0.060, 0.046, 0.040],
        fold_count: 12,
        fold_depth: 0.06,
        bump_depth: 0.03,
        mucosa_rgb: [0.68, 0.20, 0.16],
        mucosa_variation: 0.30,
        vessel_trees: 80,
        vessel_width_rad: 0.013,
        vessel_contrast: 0.75,
        vessel_rgb: [0.30, 0.03, 0.04],
        specular: 0.30,
    },
    StomachSpec {
        id: 3,
        name: "orange-bile",
        centre_m: [0.002, 0.004, 0.069],
        semi_axes_m: [0.067, 0.040, 0.037],
        fold_count: 7,
        fold_depth: 0.04,
        bump_depth: 0.025,
        mucosa_rgb: [0.75, 0.38, 0.18],
        mucosa_variation: 0.28,
        vessel_trees: 100,
        vessel_width_rad: 0.009,
        vessel_contrast: 0.50,
        vessel_rgb: [0.42, 0.10, 0.05],
        specular: 0.40,
    },
    StomachSpec {
        id: 4,
        name: "dark-vascular",
        centre_m: [-0.002, -0.004, 0.071],
        semi_axes_m: [0.062, 0.044, 0.039],
        fold_count: 10,
        fold_depth: 0.045,
        bump_depth: 0.02,
        mucosa_rgb: [0.60, 0.26, 0.24],
        mucosa_variation: 0.22,
        vessel_trees: 150,
        vessel_width_rad: 0.011,
        vessel_contrast: 0.80,
        vessel_rgb: [0.28, 0.04, 0.07],
        specular: 0.30,
    },
];

impl StomachSpec {
    pub fn preset(id: u32) -> Result<&'static StomachSpec, SimError> {
        STOMACHS.get(id as usize).ok_or(SimError::UnknownStomach { id, count: STOMACHS.len() })
    }
}

/// A built stomach: its spec and precomputed surface maps.
#[derive(Debug, Clone)]
pub struct Stomach {
    spec: StomachSpec,
    centre: Vector3<f64>,
    inv_axes2: Vector3<f64>,
    /// `1 + h` per texel.
    radius_factor: Vec<f32>,
    /// Per texel: linear RGB albedo, specular weight and the wall's unit normal, packed so
    /// that a bilinear tap reads one 16-byte-aligned texel per corner.
    texels: Vec<Texel>,
}

/// One texel of the packed surface map in 16-bit fixed point: albedo (3) and specular weight
/// in units of 1/65535, the unit normal (3) in units of 1/32767, padding. (Half the memory of
/// floats, 14 MB a stomach, at the same rendering speed.)
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[repr(C, align(16))]
struct Texel([u16; 4], [i16; 4]);

impl Texel {
    fn new(albedo: [f32; 3], specular: f32, normal: [f32; 3]) -> Self {
        let unit = |v: f32| (v.clamp(0.0, 1.0) * 65535.0).round() as u16;
        let signed = |v: f32| (v.clamp(-1.0, 1.0) * 32767.0).round() as i16;
        Texel(
            [unit(albedo[0]), unit(albedo[1]), unit(albedo[2]), unit(specular)],
            [signed(normal[0]), signed(normal[1]), signed(normal[2]), 0],
        )
    }

    /// The eight values as floats, in the texel's units.
    #[inline(always)]
    fn raw(&self) -> [f32; 8] {
        let (a, n) = (self.0, self.1);
        [
            f32::from(a[0]),
            f32::from(a[1]),
            f32::from(a[2]),
            f32::from(a[3]),
            f32::from(n[0]),
            f32::from(n[1]),
            f32::from(n[2]),
            f32::from(n[3]),
        ]
    }
}

/// A surface point seen along a ray.
#[derive(Debug, Clone, Copy)]
pub struct Hit {
    /// Distance along the (unit) ray, metres.
    pub distance: f32,
    /// The point in the stomach frame, metres.
    pub point: [f32; 3],
    pub albedo: [f32; 3],
    pub specular: f32,
}

/// Face `f` (0..6: +x, -x, +y, -y, +z, -z) and face coordinates `(a, b)` in [-1, 1] to the
/// (unnormalized) direction they stand for.
fn face_direction(f: usize, a: f64, b: f64) -> Vector3<f64> {
    match f {
        0 => Vector3::new(1.0, a, b),
        1 => Vector3::new(-1.0, a, b),
        2 => Vector3::new(a, 1.0, b),
        3 => Vector3::new(a, -1.0, b),
        4 => Vector3::new(a, b, 1.0),
        _ => Vector3::new(a, b, -1.0),
    }
}

/// Unit direction of texel `k` of the cube map.
fn texel_direction(k: usize) -> Vector3<f64> {
    let f = k / (FACE * FACE);
    let (j, i) = ((k / FACE) % FACE, k % FACE);
    let a = 2.0 * (i as f64 + 0.5) / FACE as f64 - 1.0;
    let b = 2.0 * (j as f64 + 0.5) / FACE as f64 - 1.0;
    face_direction(f, a, b).normalize()
}

/// Cube-map face and fractional texel coordinates (x along the face's first free axis, y along
/// its second) of a non-zero direction `p`, normalized or not.
#[inline]
fn cube_coords(p: [f32; 3]) -> (usize, f32, f32) {
    let (ax, ay, az) = (p[0].abs(), p[1].abs(), p[2].abs());
    let (f, major, a, b) = if ax >= ay && ax >= az {
        (usize::from(p[0] < 0.0), ax, p[1], p[2])
    } else if ay >= az {
        (2 + usize::from(p[1] < 0.0), ay, p[0], p[2])
    } else {
        (4 + usize::from(p[2] < 0.0), az, p[0], p[1])
    };
    let scale = 0.5 * FACE as f32 / major;
    (f, a * scale + (0.5 * FACE as f32 - 0.5), b * scale + (0.5 * FACE as f32 - 0.5))
}

/// A bilinear cube-map tap: the top-left texel's index, the offsets of its right and lower
/// neighbours (0 at the face's last column or row: lookups clamp at face edges) and the
/// fractional position between them.
#[derive(Debug, Clone, Copy, Default)]
struct Tap {
    index: u32,
    right: u32,
    down: u32,
    fx: f32,
    fy: f32,
}

impl Tap {
    /// The tap at a non-zero direction `p` (normalized or not). Branch-free: the face is chosen
    /// with selects, so the compiler can keep neighbouring pixels' lookups in flight together.
    #[inline(always)]
    fn at(p: [f32; 3]) -> Self {
        let (ax, ay, az) = (p[0].abs(), p[1].abs(), p[2].abs());
        let x_major = ax >= ay && ax >= az;
        let y_major = !x_major && ay >= az;
        let major = if x_major {
            ax
        } else if y_major {
            ay
        } else {
            az
        };
        let a = if x_major { p[1] } else { p[0] };
        let b = if x_major || y_major { p[2] } else { p[1] };
        let negative = if x_major {
            p[0]
        } else if y_major {
            p[1]
        } else {
            p[2]
        } < 0.0;
        let face = if x_major {
            0
        } else if y_major {
            2
        } else {
            4
        } + u32::from(negative);
        let scale = 0.5 * FACE as f32 / major;
        let last = (FACE - 1) as f32;
        let x = (a * scale + (0.5 * FACE as f32 - 0.5)).clamp(0.0, last);
        let y = (b * scale + (0.5 * FACE as f32 - 0.5)).clamp(0.0, last);
        let (x0, y0) = (floor_small(x), floor_small(y));
        let last = (FACE - 1) as u32;
        Tap {
            index: face * (FACE * FACE) as u32 + y0 * FACE as u32 + x0,
            right: u32::from(x0 < last),
            down: if y0 < last { FACE as u32 } else { 0 },
            fx: x - x0 as f32,
            fy: y - y0 as f32,
        }
    }

    /// Bilinear interpolation of a scalar map.
    #[inline(always)]
    fn sample(&self, map: &[f32]) -> f32 {
        let i = self.index as usize;
        let (r, d) = (self.right as usize, self.down as usize);
        let top = map[i] + (map[i + r] - map[i]) * self.fx;
        let bottom = map[i + d] + (map[i + d + r] - map[i + d]) * self.fx;
        top + (bottom - top) * self.fy
    }

    /// Bilinear interpolation of the packed texels (the normal comes out unnormalized).
    #[inline(always)]
    fn sample_texel(&self, map: &[Texel]) -> [f32; 8] {
        let i = self.index as usize;
        let (r, d) = (self.right as usize, self.down as usize);
        let (a, b, c, e) = (map[i].raw(), map[i + r].raw(), map[i + d].raw(), map[i + d + r].raw());
        let mut out = [0f32; 8];
        for k in 0..8 {
            let top = a[k] + (b[k] - a[k]) * self.fx;
            let bottom = c[k] + (e[k] - c[k]) * self.fx;
            let scale = if k < 4 { 1.0 / 65535.0 } else { 1.0 / 32767.0 };
            out[k] = (top + (bottom - top) * self.fy) * scale;
        }
        out
    }
}

/// For `0 <= x < 2^22`: `floor(x)`, or `x - 1` when `x` is an integer (the bilinear weights
/// then put all of the weight on the right-hand texel, the same sample). Through the float
/// format's rounding rather than a conversion instruction: Rust's saturating `as` conversions do
/// not vectorize on baseline x86-64.
#[inline(always)]
pub(crate) fn floor_small(x: f32) -> u32 {
    ((x - 0.5).max(0.0) + 8_388_608.0).to_bits().wrapping_sub(0x4B00_0000)
}

/// One image row's wall points, structure of arrays; see [`Stomach::intersect_row`].
#[derive(Debug, Clone, Default)]
pub(crate) struct RowHits {
    /// Distance along the ray (0 where there is no hit).
    pub t: Vec<f32>,
    /// Albedo (3), specular weight (1) and wall normal (3, unnormalized), interpolated.
    pub surface: Vec<[f32; 8]>,
    scratch: RowScratch,
}

/// Per-pixel working arrays of [`Stomach::intersect_row`]: the map taps (structure of arrays),
/// the first step's values, and the pixels still searching after it.
#[derive(Debug, Clone, Default)]
struct RowScratch {
    index: Vec<u32>,
    right: Vec<u32>,
    down: Vec<u32>,
    fx: Vec<f32>,
    fy: Vec<f32>,
    /// |p|^2, |p|^2 / (p^T A p) and the radius factor at p.
    r2: Vec<f32>,
    q: Vec<f32>,
    g: Vec<f32>,
    searching: Vec<u32>,
    todo: Vec<u32>,
}

impl RowHits {
    pub fn resize(&mut self, n: usize) {
        self.t.resize(n, 0.0);
        self.surface.resize(n, [0.0; 8]);
        let s = &mut self.scratch;
        for v in [&mut s.index, &mut s.right, &mut s.down, &mut s.searching, &mut s.todo] {
            v.resize(n, 0);
        }
        for v in [&mut s.fx, &mut s.fy, &mut s.r2, &mut s.q, &mut s.g] {
            v.resize(n, 0.0);
        }
    }
}

impl Stomach {
    /// Builds the surface maps of `spec`, randomized by `seed` (vessel layout, noise phases).
    pub fn build(spec: &StomachSpec, seed: u64) -> Self {
        let mut rng = Rng::new(seed ^ (u64::from(spec.id) << 32));
        let noise_seed = rng.next_u64();
        let fold_phase = rng.range(0.0, std::f64::consts::TAU);
        let mut radius_factor = vec![0f32; MAP_TEXELS];
        let mut albedo = vec![[0f32; 3]; MAP_TEXELS];
        let mut specular = vec![0f32; MAP_TEXELS];
        // Texels are independent: the maps are filled in parallel chunks (the same values
        // whatever the number of threads). The vessels come after, from the sequential rng.
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).clamp(1, 8);
        let chunk = MAP_TEXELS.div_ceil(threads);
        std::thread::scope(|scope| {
            for (c, ((radius, albedo), specular)) in radius_factor
                .chunks_mut(chunk)
                .zip(albedo.chunks_mut(chunk))
                .zip(specular.chunks_mut(chunk))
                .enumerate()
            {
                scope.spawn(move || {
                    let mut caches = NoiseCaches::default();
                    for (i, ((radius, albedo), specular)) in
                        radius.iter_mut().zip(albedo.iter_mut()).zip(specular.iter_mut()).enumerate()
                    {
                        (*radius, *albedo, *specular) =
                            surface_texel(&mut caches, spec, noise_seed, fold_phase, c * chunk + i);
                    }
                });
            }
        });
        let coverage = vessel_coverage(spec, &mut rng);
        for (k, c) in coverage.iter().enumerate() {
            let w = (spec.vessel_contrast as f32 * c).min(1.0);
            for (a, v) in albedo[k].iter_mut().zip(spec.vessel_rgb) {
                *a = *a * (1.0 - w) + v as f32 * w;
            }
        }
        let a = Vector3::from(spec.semi_axes_m);
        let inv_axes2 = a.map(|x| 1.0 / (x * x));
        let normals = wall_normals(&radius_factor, &inv_axes2);
        let texels = (0..MAP_TEXELS)
            .map(|k| {
                let (a, n) = (albedo[k], normals[k]);
                Texel::new(a, specular[k], n)
            })
            .collect();
        Self { spec: spec.clone(), centre: Vector3::from(spec.centre_m), inv_axes2, radius_factor, texels }
    }

    pub fn spec(&self) -> &StomachSpec {
        &self.spec
    }

    /// Centre of the cavity, world frame, metres.
    pub fn centre(&self) -> Vector3<f64> {
        self.centre
    }

    /// Squared wall distance from the centre along the direction of `p` (any non-zero point,
    /// stomach frame), with the map tap used: `R^2 = |p|^2 (1 + h)^2 / (p^T A p)`, where
    /// `A = diag(1/a^2)`.
    #[inline(always)]
    fn wall_radius2(&self, p: [f32; 3]) -> (f32, Tap) {
        let pp = p[0] * p[0] + p[1] * p[1] + p[2] * p[2];
        let pap = p[0] * p[0] * self.inv_axes2.x as f32
            + p[1] * p[1] * self.inv_axes2.y as f32
            + p[2] * p[2] * self.inv_axes2.z as f32;
        let tap = Tap::at(p);
        let g = tap.sample(&self.radius_factor);
        (pp * g * g / pap, tap)
    }

    /// Wall distance from the centre along the direction of `p`.
    fn wall_radius(&self, p: [f32; 3]) -> f32 {
        self.wall_radius2(p).0.sqrt()
    }

    /// Distance from `p` (stomach frame) to the wall along the direction away from the centre,
    /// metres (negative outside): a clearance measure for trajectories.
    pub fn clearance(&self, p: &Vector3<f64>) -> f64 {
        let r = p.norm();
        if r < 1e-12 {
            return f64::from(self.wall_radius([1.0, 0.0, 0.0]));
        }
        f64::from(self.wall_radius([p.x as f32, p.y as f32, p.z as f32])) - r
    }

    /// The first wall point along the ray `origin + t dir` (stomach frame, `dir` unit), for an
    /// origin inside the cavity. `None` if the origin is outside.
    #[inline]
    pub fn intersect(&self, origin: [f32; 3], dir: [f32; 3]) -> Option<Hit> {
        self.intersect_from(origin, dir, None)
    }

    /// As [`Self::intersect`], starting the search at distance `guess` (for example the
    /// neighbouring pixel's hit), which saves iterations where the wall is smooth.
    #[inline]
    pub fn intersect_from(&self, origin: [f32; 3], dir: [f32; 3], guess: Option<f32>) -> Option<Hit> {
        let ia = self.inv_axes2_f32();
        let c = origin[0] * origin[0] * ia[0] + origin[1] * origin[1] * ia[1] + origin[2] * origin[2] * ia[2] - 1.0;
        if c >= 0.0 {
            return None;
        }
        let t = match guess {
            Some(g) if g > 0.0 => g,
            _ => ellipsoid_distance(ia, origin, dir),
        };
        let (t, p, tap) = self.solve(origin, dir, t);
        let s = tap.sample_texel(&self.texels);
        Some(Hit { distance: t, point: p, albedo: [s[0], s[1], s[2]], specular: s[3] })
    }

    fn inv_axes2_f32(&self) -> [f32; 3] {
        [self.inv_axes2.x as f32, self.inv_axes2.y as f32, self.inv_axes2.z as f32]
    }

    /// Whether `origin` (stomach frame) lies inside the base ellipsoid, where rays hit the wall.
    pub(crate) fn encloses(&self, origin: [f32; 3]) -> bool {
        let ia = self.inv_axes2_f32();
        origin[0] * origin[0] * ia[0] + origin[1] * origin[1] * ia[1] + origin[2] * origin[2] * ia[2] < 1.0
    }

    /// The displaced wall along `origin + t dir` from the start `t`, by a radial fixed point:
    /// with R the wall radius in the direction of the current point, the next t puts the point
    /// at distance R from the centre along the ray, t = -(o.d) + sqrt((o.d)^2 - |o|^2 + R^2).
    /// It converges fast because the displacement varies slowly across the wall. Returns the
    /// distance, the point and the map tap there.
    #[inline]
    fn solve(&self, origin: [f32; 3], dir: [f32; 3], t: f32) -> (f32, [f32; 3], Tap) {
        self.fixed_point(origin, dir, t, 1)
    }

    /// The fixed point from distance `t`, whose step there is the `first`-th of the ray's at
    /// most [`MAX_STEPS`].
    #[inline]
    fn fixed_point(&self, origin: [f32; 3], dir: [f32; 3], mut t: f32, first: usize) -> (f32, [f32; 3], Tap) {
        let od = origin[0] * dir[0] + origin[1] * dir[1] + origin[2] * dir[2];
        let oo = origin[0] * origin[0] + origin[1] * origin[1] + origin[2] * origin[2];
        let mut step = self.step(origin, dir, od, oo, t);
        for _ in first..MAX_STEPS {
            if step.converged {
                break;
            }
            t = step.next;
            step = self.step(origin, dir, od, oo, t);
        }
        (if step.converged { t } else { step.next }, step.point, step.tap)
    }

    /// One step of the fixed point at distance `t` (`od` = o.d, `oo` = |o|^2): the point, its
    /// map tap, whether the point lies on the wall, and the next distance. Branch-free.
    #[inline(always)]
    fn step(&self, origin: [f32; 3], dir: [f32; 3], od: f32, oo: f32, t: f32) -> Step {
        let p = [origin[0] + t * dir[0], origin[1] + t * dir[1], origin[2] + t * dir[2]];
        let r2 = p[0] * p[0] + p[1] * p[1] + p[2] * p[2];
        let (wall2, tap) = self.wall_radius2(p);
        // |r - R| < 20 um (a tenth of a texel at the wall), from the squares without a root:
        // |r^2 - R^2| = |r - R| (r + R) ~ 2 R |r - R|, so (r^2 - R^2)^2 < (4e-5)^2 R^2. (A point
        // at the centre, which has no direction, stops the iteration too.)
        let gap = r2 - wall2;
        let converged = gap * gap < 1.6e-9 * wall2 || r2 < 1e-18;
        let next = -od + (od * od - oo + wall2).max(0.0).sqrt();
        Step { point: p, tap, converged, next }
    }

    /// Intersects one row of rays (unit directions `dir`, stomach frame) from `origin`, which
    /// must be inside (see [`Self::encloses`]). The search starts from the row above's
    /// distances, extrapolated linearly from the two rows above when there are two (`above`,
    /// `above2`; without them, from the base ellipsoid), so the pixels of a row are independent
    /// of each other and their lookups overlap in the pipeline. Every pixel takes one step
    /// first (most converge there, 1.37 lookups per pixel on average); the others go on from a
    /// list, so the first pass has no data-dependent branch.
    pub(crate) fn intersect_row(
        &self,
        origin: [f32; 3],
        dir: [&[f32]; 3],
        above: Option<&[f32]>,
        above2: Option<&[f32]>,
        out: &mut RowHits,
    ) {
        let n = dir[0].len();
        out.resize(n);
        let ia = self.inv_axes2_f32();
        let oo = origin[0] * origin[0] + origin[1] * origin[1] + origin[2] * origin[2];
        let [dx, dy, dz] = dir;
        let (dx, dy, dz) = (&dx[..n], &dy[..n], &dz[..n]);
        let s = &mut out.scratch;
        let t = &mut out.t[..n];
        match (above, above2) {
            (Some(a), Some(b)) => {
                for ((t, &a), &b) in t.iter_mut().zip(&a[..n]).zip(&b[..n]) {
                    *t = 2.0 * a - b;
                }
            }
            (Some(a), None) => t.copy_from_slice(&a[..n]),
            _ => t.fill(0.0),
        }
        for (i, t) in t.iter_mut().enumerate() {
            if *t <= 0.0 {
                *t = ellipsoid_distance(ia, origin, [dx[i], dy[i], dz[i]]);
            }
        }
        // The first step of every pixel in passes the compiler can vectorize (no branches, no
        // lookups), with the map lookups in a scalar pass between them.
        let (index, right, down) = (&mut s.index[..n], &mut s.right[..n], &mut s.down[..n]);
        let (fx, fy, r2, q, g) = (&mut s.fx[..n], &mut s.fy[..n], &mut s.r2[..n], &mut s.q[..n], &mut s.g[..n]);
        for i in 0..n {
            let p = [origin[0] + t[i] * dx[i], origin[1] + t[i] * dy[i], origin[2] + t[i] * dz[i]];
            let pp = p[0] * p[0] + p[1] * p[1] + p[2] * p[2];
            let pap = p[0] * p[0] * ia[0] + p[1] * p[1] * ia[1] + p[2] * p[2] * ia[2];
            let tap = Tap::at(p);
            (index[i], right[i], down[i], fx[i], fy[i]) = (tap.index, tap.right, tap.down, tap.fx, tap.fy);
            r2[i] = pp;
            q[i] = pp / pap;
        }
        for i in 0..n {
            let tap = Tap { index: index[i], right: right[i], down: down[i], fx: fx[i], fy: fy[i] };
            g[i] = tap.sample(&self.radius_factor);
        }
        let searching = &mut s.searching[..n];
        for i in 0..n {
            let wall2 = q[i] * g[i] * g[i];
            let gap = r2[i] - wall2;
            let converged = gap * gap < 1.6e-9 * wall2 || r2[i] < 1e-18;
            let od = origin[0] * dx[i] + origin[1] * dy[i] + origin[2] * dz[i];
            let next = -od + (od * od - oo + wall2).max(0.0).sqrt();
            t[i] = if converged { t[i] } else { next };
            searching[i] = u32::from(!converged);
        }
        let list = &mut s.todo[..n];
        let mut todo = 0;
        for (i, &more) in searching.iter().enumerate() {
            list[todo] = i as u32;
            todo += more as usize;
        }
        for &i in &list[..todo] {
            let i = i as usize;
            let (ti, _, tap) = self.solve_more(origin, [dx[i], dy[i], dz[i]], t[i]);
            t[i] = ti;
            (index[i], right[i], down[i], fx[i], fy[i]) = (tap.index, tap.right, tap.down, tap.fx, tap.fy);
        }
        for (i, surface) in out.surface[..n].iter_mut().enumerate() {
            let tap = Tap { index: index[i], right: right[i], down: down[i], fx: fx[i], fy: fy[i] };
            *surface = tap.sample_texel(&self.texels);
        }
    }

    /// [`Self::solve`] for a ray whose first step did not converge, from its next distance.
    fn solve_more(&self, origin: [f32; 3], dir: [f32; 3], t: f32) -> (f32, [f32; 3], Tap) {
        self.fixed_point(origin, dir, t, 2)
    }
}

/// Most fixed-point steps per ray.
const MAX_STEPS: usize = 6;

/// One fixed-point step; see [`Stomach::step`].
#[derive(Debug, Clone, Copy)]
struct Step {
    point: [f32; 3],
    tap: Tap,
    converged: bool,
    next: f32,
}

/// Distance from `origin` (inside) along the unit `dir` to the ellipsoid `x^T diag(ia) x = 1`.
#[inline]
fn ellipsoid_distance(ia: [f32; 3], origin: [f32; 3], dir: [f32; 3]) -> f32 {
    // a t^2 + b t + c = 0, c < 0 inside.
    let a = dir[0] * dir[0] * ia[0] + dir[1] * dir[1] * ia[1] + dir[2] * dir[2] * ia[2];
    let b = 2.0 * (origin[0] * dir[0] * ia[0] + origin[1] * dir[1] * ia[1] + origin[2] * dir[2] * ia[2]);
    let c = origin[0] * origin[0] * ia[0] + origin[1] * origin[1] * ia[1] + origin[2] * origin[2] * ia[2] - 1.0;
    (-b + (b * b - 4.0 * a * c).max(0.0).sqrt()) / (2.0 * a)
}

/// Lattice caches of the seven noise layers of [`surface_texel`], three octaves each.
type NoiseCaches = [[LatticeCache; 3]; 7];

/// Wall radius factor `1 + h`, albedo (before vessels) and specular weight of texel `k`
/// (`caches`: the previous texel's lattice cells, for texels built in order).
fn surface_texel(
    caches: &mut NoiseCaches,
    spec: &StomachSpec,
    noise_seed: u64,
    fold_phase: f64,
    k: usize,
) -> (f32, [f32; 3], f32) {
    let mut fbm = |layer: usize, seed: u64, p: [f64; 3], f: f64, octaves: u32| {
        fbm_cached(&mut caches[layer], seed, p, f, octaves)
    };
    let u = texel_direction(k);
    let p = [u.x, u.y, u.z];
    let phi = u.z.atan2(u.y);
    // Folds: ridges along the long axis, meandering with low-frequency noise, fading
    // towards the poles where rugae converge.
    let warp = 0.8 * fbm(0, noise_seed ^ 1, p, 1.5, 2);
    let ridge = 0.5 + 0.5 * (f64::from(spec.fold_count) * phi + fold_phase + warp).sin();
    let pole_fade = 1.0 - u.x * u.x;
    let h = spec.fold_depth * (ridge * ridge - 0.33) * pole_fade + spec.bump_depth * fbm(1, noise_seed ^ 2, p, 4.0, 3);
    let radius = (1.0 + h) as f32;
    // Mucosa: large blotches plus fine mottling (the texture optical flow tracks).
    let blotch = fbm(2, noise_seed ^ 3, p, 3.0, 3);
    let mottle = fbm(3, noise_seed ^ 4, p, 40.0, 3);
    let hue = fbm(4, noise_seed ^ 5, p, 2.0, 2);
    let grain = fbm(5, noise_seed ^ 7, p, 150.0, 2);
    let shade = 1.0 + spec.mucosa_variation * (0.5 * blotch + 0.35 * mottle + 0.25 * grain) + 0.15 * ridge * pole_fade;
    let rgb = [
        spec.mucosa_rgb[0] * shade * (1.0 + 0.08 * hue),
        spec.mucosa_rgb[1] * shade * (1.0 - 0.10 * hue),
        spec.mucosa_rgb[2] * shade,
    ];
    let albedo = rgb.map(|c| c.clamp(0.0, 1.0) as f32);
    let specular = (spec.specular * (0.6 + 0.4 * fbm(6, noise_seed ^ 6, p, 8.0, 2))) as f32;
    (radius, albedo, specular)
}

/// Unit normals of the wall at every texel (any orientation, the same over a face), from
/// central differences of the wall points `u R(u)` of the neighbouring texels of the same face
/// (one-sided at face edges), with `R` as [`Stomach::wall_radius2`] computes it.
fn wall_normals(radius_factor: &[f32], inv_axes2: &Vector3<f64>) -> Vec<[f32; 3]> {
    // Single precision is plenty for differences of neighbouring points (and halves this
    // temporary, the largest of the build).
    let wall: Vec<Vector3<f32>> = (0..MAP_TEXELS)
        .map(|k| {
            let u = texel_direction(k);
            let uau = u.x * u.x * inv_axes2.x + u.y * u.y * inv_axes2.y + u.z * u.z * inv_axes2.z;
            (u * (f64::from(radius_factor[k]) / uau.sqrt())).cast::<f32>()
        })
        .collect();
    let mut normals = vec![[0f32; 3]; MAP_TEXELS];
    for (k, n) in normals.iter_mut().enumerate() {
        let base = k - k % (FACE * FACE);
        let (j, i) = ((k / FACE) % FACE, k % FACE);
        let at = |j: usize, i: usize| wall[base + j * FACE + i];
        let along = at(j, (i + 1).min(FACE - 1)) - at(j, i.saturating_sub(1));
        let across = at((j + 1).min(FACE - 1), i) - at(j.saturating_sub(1), i);
        let v = along.cross(&across).normalize();
        *n = [v.x, v.y, v.z];
    }
    normals
}

/// Rasterizes branching vessel trees into a coverage map in `[0, 1]`.
///
/// Each tree is a random walk on the unit sphere from a random root, turning smoothly, tapering,
/// and forking in two thinner branches now and then; each step splats a Gaussian profile of the
/// current width into the cube map (in texels of the local face, whose texels shrink in angle
/// away from the face centre).
fn vessel_coverage(spec: &StomachSpec, rng: &mut Rng) -> Vec<f32> {
    let mut coverage = vec![0f32; MAP_TEXELS];
    // Angular size of a texel at a face centre.
    let texel_rad = 2.0 / FACE as f64;
    let step = 0.6 * texel_rad * 2.0;
    struct Branch {
        pos: Vector3<f64>,
        heading: Vector3<f64>,
        width: f64,
        steps_left: u32,
    }
    let mut stack: Vec<Branch> = Vec::new();
    for _ in 0..spec.vessel_trees {
        let pos = Vector3::new(rng.normal(), rng.normal(), rng.normal()).normalize();
        let any = Vector3::new(rng.normal(), rng.normal(), rng.normal());
        let heading = (any - pos * any.dot(&pos)).normalize();
        let width = spec.vessel_width_rad * rng.range(0.6, 1.2);
        stack.push(Branch { pos, heading, width, steps_left: (rng.range(0.5, 1.2) / step) as u32 });
    }
    let min_width = 1.2 * texel_rad;
    let mut budget = 400_000u32;
    while let Some(mut b) = stack.pop() {
        let mut turn = 0.0f64;
        while b.steps_left > 0 && b.width >= min_width && budget > 0 {
            budget -= 1;
            b.steps_left -= 1;
            splat(&mut coverage, &b.pos, b.width, texel_rad);
            turn = 0.85 * turn + 0.15 * rng.normal() * 0.6;
            let side = b.pos.cross(&b.heading);
            b.heading = (b.heading + side * (turn * 0.18)).normalize();
            b.pos = (b.pos + b.heading * step).normalize();
            b.heading = (b.heading - b.pos * b.heading.dot(&b.pos)).normalize();
            b.width *= 0.9993;
            if rng.uniform() < 0.02 {
                let angle = rng.range(0.4, 0.9) * if rng.uniform() < 0.5 { 1.0 } else { -1.0 };
                let side = b.pos.cross(&b.heading);
                let heading = (b.heading * angle.cos() + side * angle.sin()).normalize();
                let width = b.width * rng.range(0.55, 0.8);
                stack.push(Branch { pos: b.pos, heading, width, steps_left: b.steps_left / 2 + 20 });
                b.width *= 0.85;
            }
        }
    }
    coverage
}

fn splat(coverage: &mut [f32], u: &Vector3<f64>, width: f64, texel_rad: f64) {
    let (f, cx, cy) = cube_coords([u.x as f32, u.y as f32, u.z as f32]);
    let (cx, cy) = (f64::from(cx), f64::from(cy));
    // Texels shrink in angle away from the face centre by about (1 + a^2 + b^2)^(-3/4).
    let (a, b) = ((cx + 0.5) / (0.5 * FACE as f64) - 1.0, (cy + 0.5) / (0.5 * FACE as f64) - 1.0);
    let local = texel_rad * (1.0 + a * a + b * b).powf(-0.75);
    let r = (width / local).clamp(0.5, 24.0);
    let (x0, x1) = ((cx - 2.0 * r).floor().max(0.0) as usize, ((cx + 2.0 * r).ceil() as usize).min(FACE - 1));
    let (y0, y1) = ((cy - 2.0 * r).floor().max(0.0) as usize, ((cy + 2.0 * r).ceil() as usize).min(FACE - 1));
    let base = f * FACE * FACE;
    for y in y0..=y1 {
        let dy = (y as f64 - cy) / r;
        for x in x0..=x1 {
            let dx = (x as f64 - cx) / r;
            let d2 = dx * dx + dy * dy;
            if d2 > 4.0 {
                continue;
            }
            // A vessel's cross-section: flat core, soft edge.
            let v = (-(d2 * d2)).exp() as f32;
            let k = base + y * FACE + x;
            if v > coverage[k] {
                coverage[k] = v;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn rays_from_inside_hit_the_wall() {
        let s = Stomach::build(StomachSpec::preset(0).unwrap(), 1);
        let o = [0.01f32, -0.005, 0.004];
        for k in 0..200 {
            let a = k as f32 * 0.7;
            let b = k as f32 * 0.31;
            let d = [a.cos() * b.sin(), a.sin() * b.sin(), b.cos()];
            let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            let d = [d[0] / n, d[1] / n, d[2] / n];
            let hit = s.intersect(o, d).unwrap();
            // The hit lies on the wall: |p| equals the wall radius there.
            let p = Vector3::new(hit.point[0] as f64, hit.point[1] as f64, hit.point[2] as f64);
            assert!(s.clearance(&p).abs() < 3e-5, "ray {k}: clearance {}", s.clearance(&p));
            assert!(hit.distance > 0.0 && hit.distance < 0.1);
        }
        assert!(s.intersect([0.5, 0.0, 0.0], [1.0, 0.0, 0.0]).is_none());
    }

    /// Rows of rays intersected together (first steps in batches, starts extrapolated from the
    /// rows above) land on the wall like single rays, with the same albedo and a unit normal.
    #[test]
    fn row_intersection_matches_single_rays() {
        let s = Stomach::build(StomachSpec::preset(2).unwrap(), 3);
        let o = [0.012f32, -0.004, 0.006];
        assert!(s.encloses(o));
        let (w, h) = (160, 24);
        let mut rows: Vec<RowHits> = Vec::new();
        for y in 0..h {
            let dirs: Vec<[f32; 3]> = (0..w)
                .map(|x| {
                    let d = [(x as f32 - 80.0) / 70.0, (y as f32 - 12.0) / 70.0 + 0.3, 1.0];
                    let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                    [d[0] / n, d[1] / n, d[2] / n]
                })
                .collect();
            let d: [Vec<f32>; 3] = std::array::from_fn(|c| dirs.iter().map(|d| d[c]).collect());
            let mut row = RowHits::default();
            let above = rows.last().map(|r| r.t.as_slice());
            let above2 = rows.len().checked_sub(2).map(|k| rows[k].t.as_slice());
            s.intersect_row(o, [&d[0], &d[1], &d[2]], above, above2, &mut row);
            for (x, dir) in dirs.iter().enumerate() {
                let t = row.t[x];
                let p = Vector3::new(
                    f64::from(o[0] + t * dir[0]),
                    f64::from(o[1] + t * dir[1]),
                    f64::from(o[2] + t * dir[2]),
                );
                assert!(s.clearance(&p).abs() < 3e-5, "row {y} pixel {x}: clearance {}", s.clearance(&p));
                let single = s.intersect(o, *dir).unwrap();
                assert!((single.distance - t).abs() < 2e-4, "row {y} pixel {x}: {} vs {t}", single.distance);
                let surface = row.surface[x];
                for (a, b) in surface.iter().zip(single.albedo) {
                    assert!((a - b).abs() < 0.05, "row {y} pixel {x}: albedo");
                }
                let n = (surface[4] * surface[4] + surface[5] * surface[5] + surface[6] * surface[6]).sqrt();
                assert!((0.9..=1.0001).contains(&n), "row {y} pixel {x}: normal length {n}");
            }
            rows.push(row);
        }
    }

    /// The normal map is perpendicular to the wall: along a short step on the wall from a
    /// texel's point, the wall point moves at right angles to the normal.
    #[test]
    fn normals_are_perpendicular_to_the_wall() {
        let s = Stomach::build(StomachSpec::preset(0).unwrap(), 1);
        let wall = |u: Vector3<f64>| {
            let p = [u.x as f32, u.y as f32, u.z as f32];
            u * f64::from(s.wall_radius(p))
        };
        for k in (0..MAP_TEXELS).step_by(9973) {
            let u = texel_direction(k);
            let t = s.texels[k].raw();
            let n = Vector3::new(f64::from(t[4]), f64::from(t[5]), f64::from(t[6])).normalize();
            let a = u.cross(&Vector3::new(0.3, 0.5, 0.8)).normalize();
            let b = u.cross(&a);
            for e in [a, b] {
                let step = wall((u + e * 0.01).normalize()) - wall((u - e * 0.01).normalize());
                assert!(step.normalize().dot(&n).abs() < 0.05, "texel {k}: {}", step.normalize().dot(&n));
            }
        }
    }

    #[test]
    fn stomachs_differ() {
        let a = Stomach::build(StomachSpec::preset(0).unwrap(), 1);
        let b = Stomach::build(StomachSpec::preset(1).unwrap(), 1);
        let c = Stomach::build(StomachSpec::preset(0).unwrap(), 2);
        assert_ne!(a.texels, b.texels);
        assert_ne!(a.texels, c.texels);
        let vessels = a.texels.iter().filter(|t| t.0[1] < (0.16 * 65535.0) as u16).count();
        assert!(vessels > 1000, "too few vessel texels: {vessels}");
        assert!(StomachSpec::preset(5).is_err());
    }
}
