//! Second-order directional differentiation on a planar grid.
//!
//! In the source-free region around the array every Cartesian component `B_k` of the field is
//! harmonic (`div B = 0`, `curl B = 0` give `laplacian B_k = 0`). On a grid lying in the plane
//! spanned by its axes `x, y` with normal `n`, the second derivative along the normal therefore
//! follows from in-plane data alone:
//!
//! ```text
//! d^2 B_k / dn^2 = -(d^2 B_k / dx^2 + d^2 B_k / dy^2)
//! ```
//!
//! **Scheme.** For each grid node and each measured component (all nodes share the same
//! measuring directions, so each component is a sampled harmonic function), the in-plane
//! Laplacian is the standard 5-point stencil, second-order accurate:
//!
//! ```text
//! D(i,j) = -[(f(i-1,j) - 2 f(i,j) + f(i+1,j)) / hx^2 + (f(i,j-1) - 2 f(i,j) + f(i,j+1)) / hy^2]
//! ```
//!
//! in T/m^2. **Edges** ([`EdgeHandling`]): `InteriorOnly` keeps the `(nx-2)(ny-2)` nodes with
//! all four neighbours; `Shifted` keeps every node and, along a direction where the node has only
//! one neighbour, uses the three-point second difference centred on the adjacent interior node
//! (first-order accurate at the edge). Both annihilate any field that is affine in the plane
//! (a uniform background, a uniform gradient) and the harmonic quadratics `xy`, `x^2 - y^2`;
//! more generally the stencil's gain on a spatial frequency `w` grows like `w^2`, so smooth
//! residuals (the remainder of a far coil's field after subtraction) are strongly attenuated.
//! On an 8 x 8 grid, `Shifted` gives 64 outputs of rank 59, `InteriorOnly` 36 of rank 36.
//!
//! The operator is linear, so the solver differentiates the model's predicted readings with the
//! very same stencil: discretization error cancels between data and model, and only the
//! rejection property matters. The price is noise: the stencil's gain on white noise is
//! `sqrt(20)/h^2` (equal pitches) while a dipole at height `z` gains only about `12/z^2`, so at
//! `z >> h` plain differentiation loses signal-to-noise, and its output is spatially correlated.
//!
//! **Whitened variant** ([`SecondDerivative::whitened`]): the outputs multiplied by
//! `(K K^T)^(-1/2)` (on the range of `K`). White channel noise stays white at unit gain, and
//! the null space (uniform and gradient fields, `xy`, `x^2 - y^2`) is still rejected exactly, but
//! other smooth fields are weighted as in raw fitting. Measured on the simulated 8 x 8 array with
//! actuators on (`tests/simulated.rs`), it is the most accurate of the three models.

use nalgebra::DMatrix;

use crate::error::{Error, Result};

/// Grid metadata kept by an array built from a [`crate::GridSpec`]: what the operators need
/// (defined here so that `diff` does not import `layout`, which builds on it).
#[derive(Debug, Clone, PartialEq)]
pub struct GridInfo {
    /// Nodes along x.
    pub nx: usize,
    /// Nodes along y.
    pub ny: usize,
    /// Spacing along x (m).
    pub pitch_x: f64,
    /// Spacing along y (m).
    pub pitch_y: f64,
    /// Channels per node.
    pub channels_per_node: usize,
}

/// How nodes without four neighbours are treated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum EdgeHandling {
    /// Drop edge nodes: `(nx-2)(ny-2)` outputs per component.
    InteriorOnly,
    /// Keep every node; one-sided directions use the stencil of the adjacent interior node.
    #[default]
    Shifted,
}

/// A sparse linear operator from channel readings to differentiated features.
#[derive(Debug, Clone, PartialEq)]
pub struct SecondDerivative {
    inputs: usize,
    row_start: Vec<usize>,
    index: Vec<usize>,
    coeff: Vec<f64>,
}

impl SecondDerivative {
    /// Builds the operator for `grid` (needs at least 3 x 3 nodes).
    pub fn new(grid: &GridInfo, edges: EdgeHandling) -> Result<Self> {
        if grid.nx < 3 || grid.ny < 3 {
            return Err(Error::InvalidGrid(format!(
                "differentiation needs at least 3 x 3 nodes, got {} x {}",
                grid.nx, grid.ny
            )));
        }
        let cpn = grid.channels_per_node;
        let (ax, ay) = (1.0 / (grid.pitch_x * grid.pitch_x), 1.0 / (grid.pitch_y * grid.pitch_y));
        let channel = |i: usize, j: usize, k: usize| (j * grid.nx + i) * cpn + k;
        let mut op = Self { inputs: grid.nx * grid.ny * cpn, row_start: vec![0], index: Vec::new(), coeff: Vec::new() };
        let interior = |i: usize, n: usize| i > 0 && i + 1 < n;
        for k in 0..cpn {
            for j in 0..grid.ny {
                for i in 0..grid.nx {
                    if edges == EdgeHandling::InteriorOnly && !(interior(i, grid.nx) && interior(j, grid.ny)) {
                        continue;
                    }
                    // Centre of each one-dimensional stencil, clamped to the interior.
                    let ci = i.clamp(1, grid.nx - 2);
                    let cj = j.clamp(1, grid.ny - 2);
                    let mut terms: Vec<(usize, f64)> = vec![
                        (channel(ci - 1, j, k), -ax),
                        (channel(ci, j, k), 2.0 * ax),
                        (channel(ci + 1, j, k), -ax),
                        (channel(i, cj - 1, k), -ay),
                        (channel(i, cj, k), 2.0 * ay),
                        (channel(i, cj + 1, k), -ay),
                    ];
                    terms.sort_by_key(|t| t.0);
                    // Merge duplicate indices (the centre node appears in both stencils).
                    let mut merged: Vec<(usize, f64)> = Vec::with_capacity(5);
                    for (idx, c) in terms {
                        match merged.last_mut() {
                            Some(last) if last.0 == idx => last.1 += c,
                            _ => merged.push((idx, c)),
                        }
                    }
                    for (idx, c) in merged {
                        op.index.push(idx);
                        op.coeff.push(c);
                    }
                    op.row_start.push(op.index.len());
                }
            }
        }
        Ok(op)
    }

    /// The whitened operator `P = Lambda^-1/2 U^T K`, where `K K^T = U Lambda U^T` keeps the
    /// eigenvalues above `1e-9` of the largest: the stencil's outputs decorrelated, so white
    /// channel noise stays white with unit gain. Still annihilates the affine and bilinear
    /// fields (`P` has `K`'s null space), but no longer de-emphasises other smooth fields: it sits
    /// between raw fitting and plain differentiation. `None` if the eigen-solver fails.
    pub fn whitened(&self) -> Option<Self> {
        let (m, n) = (self.outputs(), self.inputs);
        let mut k = DMatrix::<f64>::zeros(m, n);
        for r in 0..m {
            for (c, v) in self.row(r) {
                k[(r, c)] += v;
            }
        }
        let kkt = &k * k.transpose();
        let eigen = kkt.try_symmetric_eigen(1e-15, 10_000)?;
        let max = eigen.eigenvalues.max();
        if !(max.is_finite() && max > 0.0) {
            return None;
        }
        let mut op = Self { inputs: n, row_start: vec![0], index: Vec::new(), coeff: Vec::new() };
        for (e, &lambda) in eigen.eigenvalues.iter().enumerate() {
            if lambda <= 1e-9 * max {
                continue;
            }
            let row = eigen.eigenvectors.column(e).transpose() * &k / lambda.sqrt();
            for (c, &v) in row.iter().enumerate() {
                if v != 0.0 {
                    op.index.push(c);
                    op.coeff.push(v);
                }
            }
            op.row_start.push(op.index.len());
        }
        Some(op)
    }

    /// Number of channel readings the operator takes.
    pub fn inputs(&self) -> usize {
        self.inputs
    }

    /// Number of differentiated outputs.
    pub fn outputs(&self) -> usize {
        self.row_start.len() - 1
    }

    /// The `(channel, coefficient)` terms of output `row`.
    pub fn row(&self, row: usize) -> impl Iterator<Item = (usize, f64)> + '_ {
        let range = self.row_start[row]..self.row_start[row + 1];
        self.index[range.clone()].iter().copied().zip(self.coeff[range].iter().copied())
    }

    /// Root-mean-square over outputs of each row's coefficient norm: the factor by which white
    /// channel noise of unit variance is scaled, on average.
    pub fn noise_gain(&self) -> f64 {
        let n = self.outputs().max(1) as f64;
        let total: f64 = self.coeff.iter().map(|c| c * c).sum();
        (total / n).sqrt()
    }

    /// Applies the operator: `out[r] = sum_c K[r, c] x[c]`. Returns `None` on a length mismatch.
    pub fn apply(&self, x: &[f64]) -> Option<Vec<f64>> {
        if x.len() != self.inputs {
            return None;
        }
        Some((0..self.outputs()).map(|r| self.row(r).map(|(c, k)| k * x[c]).sum()).collect())
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn grid(nx: usize, ny: usize) -> GridInfo {
        GridInfo { nx, ny, pitch_x: 0.01, pitch_y: 0.02, channels_per_node: 1 }
    }

    #[test]
    fn annihilates_affine_and_bilinear_fields_and_differentiates_quadratics() {
        for edges in [EdgeHandling::InteriorOnly, EdgeHandling::Shifted] {
            let g = grid(5, 4);
            let op = SecondDerivative::new(&g, edges).unwrap();
            let field = |f: &dyn Fn(f64, f64) -> f64| -> Vec<f64> {
                let mut v = Vec::new();
                for j in 0..g.ny {
                    for i in 0..g.nx {
                        v.push(f(i as f64 * g.pitch_x, j as f64 * g.pitch_y));
                    }
                }
                v
            };
            let affine = field(&|x, y| 3.0 + 2.0 * x - 5.0 * y + 7.0 * x * y);
            assert!(op.apply(&affine).unwrap().iter().all(|d| d.abs() < 1e-9));
            // f = x^2 - 2 y^2: laplacian = 2 - 4 = -2, so D = +2 everywhere (exact for quadratics).
            let quad = field(&|x, y| x * x - 2.0 * y * y);
            assert!(op.apply(&quad).unwrap().iter().all(|d| (d - 2.0).abs() < 1e-9));
            let expected = match edges {
                EdgeHandling::InteriorOnly => 3 * 2,
                EdgeHandling::Shifted => 20,
            };
            assert_eq!(op.outputs(), expected);
        }
    }

    #[test]
    fn whitened_operator_has_unit_noise_gain_and_keeps_the_null_space() {
        let g = grid(8, 8);
        for edges in [EdgeHandling::InteriorOnly, EdgeHandling::Shifted] {
            let op = SecondDerivative::new(&g, edges).unwrap();
            let w = op.whitened().unwrap();
            assert!((w.noise_gain() - 1.0).abs() < 1e-9);
            let affine: Vec<f64> = (0..64).map(|i| 1.0 + (i % 8) as f64 - 2.0 * (i / 8) as f64).collect();
            assert!(w.apply(&affine).unwrap().iter().all(|v| v.abs() < 1e-6));
            // Shifted: null space {1, x, y, xy, x^2 - y^2}; interior-only: 64 - 28 boundary nodes.
            let expected = if edges == EdgeHandling::Shifted { 59 } else { 36 };
            assert_eq!(w.outputs(), expected, "{edges:?}");
        }
    }

    #[test]
    fn small_grids_are_rejected() {
        assert!(SecondDerivative::new(&grid(2, 8), EdgeHandling::Shifted).is_err());
        let op = SecondDerivative::new(&grid(3, 3), EdgeHandling::Shifted).unwrap();
        assert!(op.apply(&[0.0; 4]).is_none());
    }
}
