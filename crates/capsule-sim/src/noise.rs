//! Deterministic hashing, value noise on the sphere and cheap per-pixel Gaussian noise.
//!
//! Everything random in a simulation derives from a seed through these functions, so the same
//! seed gives the same session byte for byte, whatever the number of threads.

/// SplitMix64's finalizer: a fast, well-mixed 64-bit hash.
#[inline]
pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Hash of a seed and a few integers.
#[inline]
pub fn hash(seed: u64, a: u64, b: u64, c: u64) -> u64 {
    mix64(seed ^ mix64(a.wrapping_add(0x9E37_79B9_7F4A_7C15) ^ mix64(b ^ mix64(c.wrapping_mul(0x2545_F491_4F6C_DD1D)))))
}

/// Uniform in `[0, 1)` from a hash.
#[inline]
pub fn unit(h: u64) -> f64 {
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Approximately standard normal from one hash: the sum of four 16-bit uniforms (Irwin-Hall,
/// variance 1/3 each), rescaled. Tails stop at about 3.5 sigma, which is what sensor noise needs.
#[inline]
pub fn gaussian(h: u64) -> f32 {
    let s = (h & 0xFFFF) + ((h >> 16) & 0xFFFF) + ((h >> 32) & 0xFFFF) + (h >> 48);
    // mean 4 * 32767.5, variance 4 * (65536^2 - 1) / 12
    ((s as f32) - 131_070.0) * (1.0 / 37_837.2)
}

/// A small seeded generator for sequential draws (scene construction).
#[derive(Debug, Clone)]
pub struct Rng {
    state: u64,
}

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self { state: mix64(seed ^ 0x5EED_CAB5_u64) }
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        mix64(self.state)
    }

    pub fn uniform(&mut self) -> f64 {
        unit(self.next_u64())
    }

    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
}

/// Smooth 3-D value noise in `[-1, 1]`: hashed lattice values, trilinear with a smoothstep fade.
#[cfg(test)]
pub fn value_noise(seed: u64, x: f64, y: f64, z: f64) -> f64 {
    value_noise_cached(&mut LatticeCache::default(), seed, x, y, z)
}

/// The lattice values of the cell a value-noise layer was last evaluated in. Neighbouring
/// points (texels of a map row) mostly fall in the same cell at low frequencies, so they reuse
/// its eight hashes; the values are the same as without the cache.
#[derive(Debug, Clone, Default)]
pub struct LatticeCache {
    cell: Option<(u64, i64, i64, i64)>,
    values: [f64; 8],
}

/// [`value_noise`] reusing `cache`'s lattice values when `(x, y, z)` is in the same cell.
pub fn value_noise_cached(cache: &mut LatticeCache, seed: u64, x: f64, y: f64, z: f64) -> f64 {
    let (xi, yi, zi) = (floor(x), floor(y), floor(z));
    let (fx, fy, fz) = (x - xi as f64, y - yi as f64, z - zi as f64);
    let fade = |t: f64| t * t * (3.0 - 2.0 * t);
    let (u, v, w) = (fade(fx), fade(fy), fade(fz));
    if cache.cell != Some((seed, xi, yi, zi)) {
        // The eight corners' `hash(seed, x, y, z)`, sharing the inner stages of the nested
        // hash between corners (22 mixes instead of 32; the same values).
        let mz = [zi, zi + 1].map(|z| mix64((z as u64).wrapping_mul(0x2545_F491_4F6C_DD1D)));
        let myz = [yi, yi + 1].map(|y| mz.map(|m| mix64(y as u64 ^ m)));
        let lattice = |dx: usize, dy: usize, dz: usize| {
            let a = (xi + dx as i64) as u64;
            2.0 * unit(mix64(seed ^ mix64(a.wrapping_add(0x9E37_79B9_7F4A_7C15) ^ myz[dy][dz]))) - 1.0
        };
        // Index dx + 2 dy + 4 dz.
        cache.values = [
            lattice(0, 0, 0),
            lattice(1, 0, 0),
            lattice(0, 1, 0),
            lattice(1, 1, 0),
            lattice(0, 0, 1),
            lattice(1, 0, 1),
            lattice(0, 1, 1),
            lattice(1, 1, 1),
        ];
        cache.cell = Some((seed, xi, yi, zi));
    }
    let l = &cache.values;
    let lerp = |a: f64, b: f64, t: f64| a + (b - a) * t;
    let x00 = lerp(l[0], l[1], u);
    let x10 = lerp(l[2], l[3], u);
    let x01 = lerp(l[4], l[5], u);
    let x11 = lerp(l[6], l[7], u);
    lerp(lerp(x00, x10, v), lerp(x01, x11, v), w)
}

/// `x.floor()` as an integer, exact for |x| < 2^63, without a libm call (baseline x86-64 has no
/// rounding instruction).
#[inline]
fn floor(x: f64) -> i64 {
    let i = x as i64;
    if (i as f64) > x { i - 1 } else { i }
}

/// Fractal sum of `octaves` value-noise layers (each twice the frequency, half the amplitude),
/// normalized to about `[-1, 1]`.
#[cfg(test)]
pub fn fbm(seed: u64, p: [f64; 3], base_frequency: f64, octaves: u32) -> f64 {
    let mut caches = vec![LatticeCache::default(); octaves as usize];
    fbm_cached(&mut caches, seed, p, base_frequency, octaves)
}

/// [`fbm`] with one [`LatticeCache`] per octave (`caches` holds at least `octaves`).
pub fn fbm_cached(caches: &mut [LatticeCache], seed: u64, p: [f64; 3], base_frequency: f64, octaves: u32) -> f64 {
    let (mut sum, mut amp, mut norm, mut f) = (0.0, 1.0, 0.0, base_frequency);
    for (o, cache) in caches.iter_mut().enumerate().take(octaves as usize) {
        sum += amp * value_noise_cached(cache, seed.wrapping_add(o as u64 * 7919), p[0] * f, p[1] * f, p[2] * f);
        norm += amp;
        amp *= 0.5;
        f *= 2.0;
    }
    sum / norm
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaussian_has_unit_variance() {
        let n = 200_000;
        let (mut s, mut s2) = (0.0f64, 0.0f64);
        for i in 0..n {
            let g = gaussian(hash(1, i, 2, 3)) as f64;
            s += g;
            s2 += g * g;
        }
        let mean = s / n as f64;
        let var = s2 / n as f64 - mean * mean;
        assert!(mean.abs() < 0.01, "{mean}");
        assert!((var - 1.0).abs() < 0.02, "{var}");
    }

    /// The shared-stage lattice hashing gives exactly the plain formulation's values.
    #[test]
    fn value_noise_matches_the_plain_formulation() {
        let plain = |seed: u64, x: f64, y: f64, z: f64| {
            let (xi, yi, zi) = (x.floor(), y.floor(), z.floor());
            let (fx, fy, fz) = (x - xi, y - yi, z - zi);
            let fade = |t: f64| t * t * (3.0 - 2.0 * t);
            let (u, v, w) = (fade(fx), fade(fy), fade(fz));
            let (xi, yi, zi) = (xi as i64, yi as i64, zi as i64);
            let lattice = |dx: i64, dy: i64, dz: i64| {
                2.0 * unit(hash(seed, (xi + dx) as u64, (yi + dy) as u64, (zi + dz) as u64)) - 1.0
            };
            let lerp = |a: f64, b: f64, t: f64| a + (b - a) * t;
            let x00 = lerp(lattice(0, 0, 0), lattice(1, 0, 0), u);
            let x10 = lerp(lattice(0, 1, 0), lattice(1, 1, 0), u);
            let x01 = lerp(lattice(0, 0, 1), lattice(1, 0, 1), u);
            let x11 = lerp(lattice(0, 1, 1), lattice(1, 1, 1), u);
            lerp(lerp(x00, x10, v), lerp(x01, x11, v), w)
        };
        let mut rng = Rng::new(5);
        for _ in 0..20_000 {
            let p = [rng.range(-300.0, 300.0), rng.range(-300.0, 300.0), rng.range(-3.0, 3.0)];
            let seed = rng.next_u64();
            assert_eq!(value_noise(seed, p[0], p[1], p[2]).to_bits(), plain(seed, p[0], p[1], p[2]).to_bits());
        }
        for x in [-2.0, -1.0, -0.0, 0.0, 1.0, 2.5, -2.5] {
            assert_eq!(value_noise(9, x, x, x).to_bits(), plain(9, x, x, x).to_bits());
        }
    }

    /// Reusing lattice values along a path gives exactly the values computed afresh.
    #[test]
    fn cached_fbm_matches_fbm() {
        let mut caches = vec![LatticeCache::default(); 3];
        for k in 0..5000 {
            let a = k as f64 * 0.0007;
            let p = [a.cos() * 0.8, a.sin() * 0.6, 0.1 + 0.3 * (3.0 * a).sin()];
            for (seed, f) in [(3, 1.5), (9, 40.0), (3, 150.0)] {
                let fresh = fbm(seed, p, f, 3);
                assert_eq!(fbm_cached(&mut caches, seed, p, f, 3).to_bits(), fresh.to_bits());
            }
        }
    }

    #[test]
    fn value_noise_is_bounded_and_continuous() {
        let mut prev = value_noise(3, 0.0, 0.5, 0.25);
        for i in 1..1000 {
            let x = i as f64 * 0.001;
            let v = value_noise(3, x, 0.5, 0.25);
            assert!((-1.0..=1.0).contains(&v));
            assert!((v - prev).abs() < 0.01);
            prev = v;
        }
    }
}
