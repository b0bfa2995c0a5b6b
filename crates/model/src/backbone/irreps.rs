//! The E2PN convolution in the irreducible basis of the anchors: the same map with 60 instead of
//! 162 GEMM rows per query and input channel for the `Equivariant` tying (against the weight-row
//! sums), 98 instead of 216 for the `Reference` one.
//!
//! # Why it is the same map
//!
//! For fixed channels (c, d) the `Equivariant` convolution is a linear map
//! `L = Σ_w W[w] L_w: R^(15·6) → R^6` (`L_w` the 0/1 map of weight row w, see `tables`) that
//! commutes with the 24 rotations. The permutation representation of the octahedral group on the
//! 6 anchors splits into the irreducible parts A1 ⊕ E ⊕ T1 (dimensions 1, 2, 3: the constants,
//! the rest, and the coordinate functions of the anchors), the row blocks `U_ρ` of an orthonormal
//! `U`. By Schur's lemma (all three are of real type, each occurs once), the maps `V → ρ` that
//! commute with the group form a space of dimension `n_ρ` (its multiplicity in the input), so
//! `U_ρ L = Σ_m θ_ρ[m] B_ρm` with the same coefficients for every row of ρ. The basis here is
//! `B_ρm = U_ρ L_{w_m}` for `n_ρ` independent rows `w_m`, and `θ_ρ = T_ρ W` with the fixed
//! `(n_ρ, 27)` transform `T_ρ` that writes every `U_ρ L_w` in it. So
//!
//! - `z_ρ[p, i, m] = (U_ρ L_{w_m} F[p])_i`: sums of the gathered features `F` (the terms of [`IrrepPart`]);
//! - `y_ρ = z_ρ · θ_ρ`: one GEMM per part, `(P · dim ρ, n_ρ · Cin) × (n_ρ · Cin, Cout)`;
//! - `out[p] = Σ_ρ U_ρ^T y_ρ[p]`.
//!
//! With `(n_A1, n_E, n_T1) = (6, 9, 12)`, the GEMM has `1·6 + 2·9 + 3·12 = 60` rows of depth
//! `Cin` per query against `6 · 27 = 162` for the weight-row sums `G[r, w] = Σ_{w(r,k,a) = w} F[k, a]`
//! (the previous fused path) and `6 · 90` for `W_g`: 2.7× and 9× fewer multiply-adds.
//!
//! The construction never uses the symmetry beyond choosing the `w_m`: the change of basis is
//! exact for any tying whose row maps `U_ρ L_w` it reconstructs ([`IrrepBasis::reconstruction_error`]).
//! The `Reference` tying is not steerable, so no Schur bound holds, but its 36 row maps still
//! span only `(16, 17, 16)` dimensions in the three parts: 98 rows against `6 · 36 = 216`.
//!
//! The kernels that run the convolution in this basis, for inference and training, are in
//! `irrep_conv`.

use std::sync::OnceLock;

use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;

use super::tables::{NUM_ANCHORS, NUM_KERNEL_POINTS, WeightRows, e2pn};

/// Number of irreducible parts of the anchor representation (A1, E, T1).
pub const NUM_PARTS: usize = 3;
/// A candidate row whose map keeps less than this norm after projecting out the chosen ones
/// depends on them.
pub(super) const INDEPENDENCE_TOLERANCE: f64 = 1e-9;
/// Length of the gathered features of one query and channel: `(k, a)` pairs.
pub(super) const PAIRS: usize = NUM_KERNEL_POINTS * NUM_ANCHORS;

/// One irreducible part ρ of [`IrrepBasis`].
#[derive(Debug, Clone)]
pub struct IrrepPart {
    /// `dim ρ`.
    pub dim: usize,
    /// The rows of `U` that span it (orthonormal, over the 6 anchors).
    pub u: Vec<[f64; NUM_ANCHORS]>,
    /// The weight rows `w_m` of its basis maps `U_ρ L_{w_m}` (`n_ρ` of them).
    pub rows: Vec<usize>,
    /// `T_ρ`, `(n_ρ, num_rows)` row-major: `θ_ρ[m] = Σ_w T_ρ[m, w] W[w]`.
    pub transform: Vec<f64>,
    /// For each `(i, m)` (row-major): the terms `(k · 6 + a, coefficient)` of `z_ρ[i, m]`.
    pub(super) terms: Vec<Vec<(usize, f32)>>,
}

impl IrrepPart {
    /// Multiplicity `n_ρ`.
    pub fn multiplicity(&self) -> usize {
        self.rows.len()
    }
}

/// The change of basis of the `Equivariant` convolution (module docs).
#[derive(Debug, Clone)]
pub struct IrrepBasis {
    /// A1, E, T1.
    pub parts: [IrrepPart; NUM_PARTS],
    /// Weight rows of the tying (27).
    pub num_rows: usize,
    /// `out[r] = Σ coefficient · y_part[i]` for each output anchor r: (part, i, coefficient).
    pub(super) combine: Vec<Vec<(usize, usize, f32)>>,
}

/// The basis of [`WeightRows::equivariant`], built once per process.
pub fn equivariant_basis() -> &'static IrrepBasis {
    static BASIS: OnceLock<IrrepBasis> = OnceLock::new();
    BASIS.get_or_init(|| IrrepBasis::new(&WeightRows::equivariant()))
}

/// The basis of [`WeightRows::reference`], built once per process.
pub fn reference_basis() -> &'static IrrepBasis {
    static BASIS: OnceLock<IrrepBasis> = OnceLock::new();
    BASIS.get_or_init(|| IrrepBasis::new(&WeightRows::reference()))
}

fn dot(x: &[f64], y: &[f64]) -> f64 {
    x.iter().zip(y).map(|(a, b)| a * b).sum()
}

/// Adds to `basis` the Gram–Schmidt residual of `v` if it is independent of `basis`; returns
/// whether it was.
fn extend_orthonormal(basis: &mut Vec<Vec<f64>>, mut v: Vec<f64>) -> bool {
    for b in basis.iter() {
        let along = dot(b, &v);
        v.iter_mut().zip(b).for_each(|(x, y)| *x -= along * y);
    }
    let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
    if norm < INDEPENDENCE_TOLERANCE {
        return false;
    }
    basis.push(v.into_iter().map(|x| x / norm).collect());
    true
}

/// The rows of `U`: A1 (the constant), T1 (the anchors' coordinates), E (the rest), each
/// orthonormal; every one an invariant subspace of the anchor permutations.
fn anchor_parts() -> [Vec<[f64; NUM_ANCHORS]>; NUM_PARTS] {
    let anchors = &e2pn().group.anchors;
    let mut basis = Vec::new();
    extend_orthonormal(&mut basis, vec![1.0; NUM_ANCHORS]);
    for j in 0..3 {
        extend_orthonormal(&mut basis, anchors.iter().map(|v| v[j]).collect());
    }
    for a in 0..NUM_ANCHORS {
        let mut e = vec![0.0; NUM_ANCHORS];
        e[a] = 1.0;
        extend_orthonormal(&mut basis, e);
    }
    assert_eq!(basis.len(), NUM_ANCHORS, "the anchors span R^3");
    let row = |k: usize| -> [f64; NUM_ANCHORS] { std::array::from_fn(|a| basis[k][a]) };
    [
        vec![row(0)],
        vec![row(4), row(5)],
        vec![row(1), row(2), row(3)],
    ]
}

impl IrrepBasis {
    /// The basis for a tying `rows`. The change of basis is exact for any tying; only a steerable
    /// one (the `Equivariant` tying) has the small multiplicities that save work.
    pub fn new(rows: &WeightRows) -> Self {
        let map = |w: usize, u: &[f64; NUM_ANCHORS]| row_map(rows, w, u);
        let parts = anchor_parts().map(|u| {
            // U_ρ L_w of every row w, its rows of U one after the other.
            let flat: Vec<Vec<f64>> = (0..rows.num_rows)
                .map(|w| u.iter().flat_map(|ui| map(w, ui)).collect())
                .collect();
            let mut orthonormal = Vec::new();
            let chosen: Vec<usize> = (0..rows.num_rows)
                .filter(|&w| extend_orthonormal(&mut orthonormal, flat[w].clone()))
                .collect();
            // T_ρ[:, w]: least squares of flat[w] in the chosen maps (exact by Schur's lemma).
            let n = chosen.len();
            let basis: Vec<&[f64]> = chosen.iter().map(|&w| flat[w].as_slice()).collect();
            let gram = DMatrix::from_fn(n, n, |i, j| dot(basis[i], basis[j]));
            let inverse = gram.try_inverse().expect("independent basis maps");
            let mut transform = vec![0.0; n * rows.num_rows];
            for (w, target) in flat.iter().enumerate() {
                let rhs = DVector::from_fn(n, |i, _| dot(basis[i], target));
                let t = &inverse * rhs;
                for m in 0..n {
                    transform[m * rows.num_rows + w] = t[m];
                }
            }
            let terms = u
                .iter()
                .flat_map(|ui| chosen.iter().map(move |&w| (ui, w)))
                .map(|(ui, w)| {
                    map(w, ui)
                        .into_iter()
                        .enumerate()
                        .filter(|(_, c)| c.abs() > INDEPENDENCE_TOLERANCE)
                        .map(|(ka, c)| (ka, c as f32))
                        .collect()
                })
                .collect();
            IrrepPart {
                dim: u.len(),
                u,
                rows: chosen,
                transform,
                terms,
            }
        });
        let combine = (0..NUM_ANCHORS)
            .map(|r| {
                let mut row = Vec::new();
                for (q, part) in parts.iter().enumerate() {
                    for (i, ui) in part.u.iter().enumerate() {
                        if ui[r].abs() > INDEPENDENCE_TOLERANCE {
                            row.push((q, i, ui[r] as f32));
                        }
                    }
                }
                row
            })
            .collect();
        Self {
            parts,
            num_rows: rows.num_rows,
            combine,
        }
    }

    /// The largest deviation of `U_ρ L_w` from `Σ_m T_ρ[m, w] U_ρ L_{w_m}` over every part, row
    /// of the part, weight row and entry, for the tying `rows` the basis was built from: 0 up to
    /// rounding when the reduction is exact.
    pub fn reconstruction_error(&self, rows: &WeightRows) -> f64 {
        let mut worst = 0.0f64;
        for part in &self.parts {
            for ui in &part.u {
                let basis: Vec<Vec<f64>> =
                    part.rows.iter().map(|&wm| row_map(rows, wm, ui)).collect();
                for w in 0..self.num_rows {
                    for (ka, direct) in row_map(rows, w, ui).into_iter().enumerate() {
                        let through: f64 = (0..part.multiplicity())
                            .map(|m| part.transform[m * self.num_rows + w] * basis[m][ka])
                            .sum();
                        worst = worst.max((direct - through).abs());
                    }
                }
            }
        }
        worst
    }

    /// `θ_ρ = T_ρ W` for a `(num_rows · Cin, Cout)` weight, in `f64` then rounded.
    ///
    /// # Shapes
    /// - `weight`: `(num_rows · Cin, Cout)` row-major;
    /// - returns per part `(n_ρ · Cin, Cout)` row-major.
    pub fn weights(&self, weight: &[f32], cin: usize) -> [Vec<f32>; NUM_PARTS] {
        let block = weight.len() / self.num_rows;
        debug_assert_eq!(block % cin, 0);
        self.parts.each_ref().map(|part| {
            let mut out = vec![0.0f32; part.multiplicity() * block];
            out.par_chunks_mut(block).enumerate().for_each(|(m, out)| {
                let t = &part.transform[m * self.num_rows..(m + 1) * self.num_rows];
                weighted_sum(out, t.iter().copied().zip(weight.chunks_exact(block)));
            });
            out
        })
    }

    /// `dW = Σ_ρ T_ρᵀ dθ_ρ`, the transpose of [`Self::weights`], in `f64` then rounded.
    ///
    /// # Shapes
    /// - `d_theta`: per part `(n_ρ · Cin, Cout)` row-major;
    /// - returns `(num_rows · Cin, Cout)` row-major.
    pub fn weight_gradient(
        &self,
        d_theta: &[Vec<f32>; NUM_PARTS],
        cin: usize,
        cout: usize,
    ) -> Vec<f32> {
        let block = cin * cout;
        let mut out = vec![0.0f32; self.num_rows * block];
        out.par_chunks_mut(block).enumerate().for_each(|(w, out)| {
            let terms = self.parts.iter().zip(d_theta).flat_map(|(part, d)| {
                let t = part.transform.iter().skip(w).step_by(self.num_rows);
                t.copied().zip(d.chunks_exact(block))
            });
            weighted_sum(out, terms);
        });
        out
    }

    /// Floats of irrep features per query and input channel (`Σ_ρ dim ρ · n_ρ`, 60).
    pub fn feature_width(&self) -> usize {
        self.parts.iter().map(|p| p.dim * p.multiplicity()).sum()
    }
}

/// `out = Σ c · src` over the terms whose `c` is not zero, summed in `f64`, then rounded.
fn weighted_sum<'a>(out: &mut [f32], terms: impl Iterator<Item = (f64, &'a [f32])>) {
    let mut sum = vec![0.0f64; out.len()];
    for (c, src) in terms.filter(|(c, _)| c.abs() > INDEPENDENCE_TOLERANCE) {
        sum.iter_mut()
            .zip(src)
            .for_each(|(s, &v)| *s += c * f64::from(v));
    }
    out.iter_mut().zip(&sum).for_each(|(o, &s)| *o = s as f32);
}

/// `U_ρ L_w` for one row `u` of `U`: `v[k · 6 + a] = Σ_r u[r] [w(r, k, a) = w]`.
fn row_map(rows: &WeightRows, w: usize, u: &[f64; NUM_ANCHORS]) -> Vec<f64> {
    (0..PAIRS)
        .map(|ka| {
            let (k, a) = (ka / NUM_ANCHORS, ka % NUM_ANCHORS);
            (0..NUM_ANCHORS)
                .filter(|&r| rows.row(r, k, a) == w)
                .map(|r| u[r])
                .sum()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn anchor_parts_are_orthonormal_and_invariant_under_all_24_rotations() {
        let parts = anchor_parts();
        let rows: Vec<&[f64; NUM_ANCHORS]> = parts.iter().flatten().collect();
        for (i, u) in rows.iter().enumerate() {
            for (j, v) in rows.iter().enumerate() {
                assert!(
                    (dot(*u, *v) - f64::from(u8::from(i == j))).abs() < 1e-12,
                    "rows {i}, {j}"
                );
            }
        }
        let group = &e2pn().group;
        for g in 0..group.num_rotations() {
            let perm = group.anchor_permutation(g);
            for part in &parts {
                for u in part {
                    // The permuted row (P(g) u)[g·a] = u[a] stays in the part's span.
                    let mut moved = [0.0; NUM_ANCHORS];
                    for (a, &ga) in perm.iter().enumerate() {
                        moved[ga] = u[a];
                    }
                    let inside: f64 = part.iter().map(|v| dot(v, &moved).powi(2)).sum();
                    assert!((inside - 1.0).abs() < 1e-12, "rotation {g}");
                }
            }
        }
    }

    #[test]
    fn the_equivariant_tying_reduces_exactly_with_multiplicities_6_9_12() {
        let rows = WeightRows::equivariant();
        let basis = IrrepBasis::new(&rows);
        let dims: Vec<usize> = basis.parts.iter().map(|p| p.dim).collect();
        let mult: Vec<usize> = basis.parts.iter().map(IrrepPart::multiplicity).collect();
        assert_eq!(dims, [1, 2, 3]);
        assert_eq!(mult, [6, 9, 12]);
        assert_eq!(basis.feature_width(), 60);
        assert!(basis.reconstruction_error(&rows) < 1e-12);
    }

    #[test]
    fn the_reference_tying_reduces_too_with_multiplicities_16_17_16() {
        // Not steerable, so no Schur bound; its row maps still overlap in every part: 98 feature
        // rows instead of the 6 · 36 of its weight-row sums.
        let rows = WeightRows::reference();
        let basis = IrrepBasis::new(&rows);
        assert!(basis.reconstruction_error(&rows) < 1e-12);
        let mult: Vec<usize> = basis.parts.iter().map(IrrepPart::multiplicity).collect();
        assert_eq!((mult, basis.feature_width()), (vec![16, 17, 16], 98));
        let terms: Vec<usize> = [WeightRows::equivariant(), rows]
            .iter()
            .map(|r| {
                IrrepBasis::new(r)
                    .parts
                    .iter()
                    .flat_map(|p| &p.terms)
                    .map(Vec::len)
                    .sum()
            })
            .collect();
        assert_eq!(terms, [594, 728]);
    }
}
