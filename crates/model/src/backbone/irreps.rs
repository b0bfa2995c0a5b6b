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
//! - `z_ρ[p, i, m] = (U_ρ L_{w_m} F[p])_i`: sums of the gathered features `F` ([`IrrepPart`]'s terms);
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
//! Inference ([`convolve`]) and training ([`conv`], with its backward) both run here for more
//! than a few input channels; the expanded weight `W_g` (`super::host::convolve_expanded`, and
//! the composed burn ops of `KpConvInterSo3::forward`) is the definition the tests compare with.

use std::sync::OnceLock;

use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;

use burn::prelude::*;
use faer::{MatMut, MatRef};

use super::geometry::ConvGeometry;
use super::host::{CHUNK_FLOATS, Chunk, TransposedNeighbors, query_gather, scatter};
use super::tables::{NUM_ANCHORS, NUM_KERNEL_POINTS, WeightRows, e2pn};
use crate::backward::{FusedOp, apply};
use crate::host::{HostView, from_host, matmul_views, zeroed};

/// Number of irreducible parts of the anchor representation (A1, E, T1).
pub const NUM_PARTS: usize = 3;
/// Largest transformed weight (floats) applied per tile of queries in one rayon task; larger
/// ones run per chunk of queries with parallel GEMMs (as [`super::host::convolve`]).
const TILED_WEIGHT_FLOATS: usize = 1 << 18;
/// Floats of irrep features per tile of queries (512 KiB).
const TILE_FLOATS: usize = 1 << 17;
/// A candidate row whose map keeps less than this norm after projecting out the chosen ones
/// depends on them.
const INDEPENDENCE_TOLERANCE: f64 = 1e-9;
/// Length of the gathered features of one query and channel: `(k, a)` pairs.
const PAIRS: usize = NUM_KERNEL_POINTS * NUM_ANCHORS;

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
    terms: Vec<Vec<(usize, f32)>>,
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
    combine: Vec<Vec<(usize, usize, f32)>>,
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

/// Adds to `basis` the Gram–Schmidt residual of `v` if it is independent of `basis`; returns
/// whether it was.
fn extend_orthonormal(basis: &mut Vec<Vec<f64>>, mut v: Vec<f64>) -> bool {
    for b in basis.iter() {
        let dot: f64 = b.iter().zip(&v).map(|(x, y)| x * y).sum();
        v.iter_mut().zip(b).for_each(|(x, y)| *x -= dot * y);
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
            let flat = |w: usize| -> Vec<f64> { u.iter().flat_map(|ui| map(w, ui)).collect() };
            let mut chosen = Vec::new();
            let mut orthonormal = Vec::new();
            for w in 0..rows.num_rows {
                if extend_orthonormal(&mut orthonormal, flat(w)) {
                    chosen.push(w);
                }
            }
            // T_ρ[:, w]: least squares of flat(w) in the chosen maps (exact by Schur's lemma).
            let n = chosen.len();
            let basis: Vec<Vec<f64>> = chosen.iter().map(|&w| flat(w)).collect();
            let dot = |x: &[f64], y: &[f64]| -> f64 { x.iter().zip(y).map(|(a, b)| a * b).sum() };
            let gram = DMatrix::from_fn(n, n, |i, j| dot(&basis[i], &basis[j]));
            let inverse = gram.try_inverse().expect("independent basis maps");
            let mut transform = vec![0.0; n * rows.num_rows];
            for w in 0..rows.num_rows {
                let target = flat(w);
                let rhs = DVector::from_fn(n, |i, _| dot(&basis[i], &target));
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

/// Per-thread buffers of one query's gather.
struct GatherScratch {
    gathered: Vec<f32>,
    nonzero: Vec<(usize, usize, f32)>,
}

impl GatherScratch {
    fn new(cin: usize, geometry: &ConvGeometry) -> Self {
        Self {
            gathered: vec![0.0; PAIRS * cin],
            nonzero: vec![(0, 0, 0.0); NUM_KERNEL_POINTS * geometry.num_neighbors],
        }
    }
}

/// The irrep features `z_ρ[p]` (`(dim ρ, n_ρ · Cin)` per part) of query `p`.
fn query_features(
    z: [&mut [f32]; NUM_PARTS],
    p: usize,
    x: &[f32],
    cin: usize,
    geometry: &ConvGeometry,
    basis: &IrrepBasis,
    scratch: &mut GatherScratch,
) {
    let GatherScratch { gathered, nonzero } = scratch;
    query_gather(gathered, p, x, cin, geometry, nonzero);
    for (z, part) in z.into_iter().zip(&basis.parts) {
        for (zim, terms) in z.chunks_exact_mut(cin).zip(&part.terms) {
            zim.fill(0.0);
            for &(ka, c) in terms {
                zim.iter_mut()
                    .zip(&gathered[ka * cin..(ka + 1) * cin])
                    .for_each(|(o, &v)| *o += c * v);
            }
        }
    }
}

/// Buffers of one block of queries: the features `z_ρ` and the products `y_ρ` per part.
struct Block {
    z: [Vec<f32>; NUM_PARTS],
    y: [Vec<f32>; NUM_PARTS],
}

impl Block {
    fn new(queries: usize, cin: usize, cout: usize, basis: &IrrepBasis) -> Self {
        let widths = basis
            .parts
            .each_ref()
            .map(|p| p.dim * p.multiplicity() * cin);
        Self {
            z: widths.map(|w| vec![0.0; queries * w]),
            y: basis
                .parts
                .each_ref()
                .map(|p| vec![0.0; queries * p.dim * cout]),
        }
    }
}

/// The convolution of the queries `first..first + count` into `out` (`(count, 6, Cout)`):
/// features, one GEMM per part, the change back to anchors; `parallel` spreads each step over
/// the rayon pool (inside a rayon task pass `false`).
fn convolve_block(
    out: &mut [f32],
    first: usize,
    block: &mut Block,
    scratch: &mut GatherScratch,
    input: &Input<'_>,
    parallel: bool,
) {
    let Input {
        cin,
        cout,
        theta,
        basis,
        ..
    } = *input;
    let count = out.len() / (NUM_ANCHORS * cout);
    let widths = feature_widths(basis, cin);
    block_features(&mut block.z, first, count, scratch, input, parallel);
    for (q, part) in basis.parts.iter().enumerate() {
        let m = count * part.dim;
        crate::host::gemm(
            &mut block.y[q][..m * cout],
            &block.z[q][..count * widths[q]],
            &theta[q],
            [m, part.multiplicity() * cin, cout],
            false,
            parallel,
        );
    }
    let y = &block.y;
    let combine = |(p, out): (usize, &mut [f32])| {
        for (r, row) in out.chunks_exact_mut(cout).enumerate() {
            row.fill(0.0);
            for &(q, i, c) in &basis.combine[r] {
                let at = (p * basis.parts[q].dim + i) * cout;
                row.iter_mut()
                    .zip(&y[q][at..at + cout])
                    .for_each(|(o, &v)| *o += c * v);
            }
        }
    };
    if parallel {
        out.par_chunks_exact_mut(NUM_ANCHORS * cout)
            .enumerate()
            .for_each(combine);
    } else {
        out.chunks_exact_mut(NUM_ANCHORS * cout)
            .enumerate()
            .for_each(combine);
    }
}

/// Floats of each part's features per query: `dim ρ · n_ρ · Cin`.
fn feature_widths(basis: &IrrepBasis, cin: usize) -> [usize; NUM_PARTS] {
    basis
        .parts
        .each_ref()
        .map(|p| p.dim * p.multiplicity() * cin)
}

/// The irrep features of the queries `first..first + count` into `z` (per part
/// `(count · dim ρ, n_ρ · Cin)`); `parallel` as in [`convolve_block`].
fn block_features(
    z: &mut [Vec<f32>; NUM_PARTS],
    first: usize,
    count: usize,
    scratch: &mut GatherScratch,
    input: &Input<'_>,
    parallel: bool,
) {
    let Input {
        x,
        cin,
        geometry,
        basis,
        ..
    } = *input;
    let widths = feature_widths(basis, cin);
    let [za, ze, zt] = z;
    let (za, ze, zt) = (
        &mut za[..count * widths[0]],
        &mut ze[..count * widths[1]],
        &mut zt[..count * widths[2]],
    );
    if parallel {
        za.par_chunks_exact_mut(widths[0])
            .zip(ze.par_chunks_exact_mut(widths[1]))
            .zip(zt.par_chunks_exact_mut(widths[2]))
            .enumerate()
            .for_each_init(
                || GatherScratch::new(cin, geometry),
                |s, (i, ((a, e), t))| {
                    query_features([a, e, t], first + i, x, cin, geometry, basis, s);
                },
            );
    } else {
        let rows = za
            .chunks_exact_mut(widths[0])
            .zip(ze.chunks_exact_mut(widths[1]))
            .zip(zt.chunks_exact_mut(widths[2]));
        for (i, ((a, e), t)) in rows.enumerate() {
            query_features([a, e, t], first + i, x, cin, geometry, basis, scratch);
        }
    }
}

/// What every block of [`convolve`] reads.
#[derive(Clone, Copy)]
struct Input<'a> {
    x: &'a [f32],
    cin: usize,
    cout: usize,
    theta: &'a [Vec<f32>; NUM_PARTS],
    geometry: &'a ConvGeometry,
    basis: &'a IrrepBasis,
}

/// The convolution in the irrep basis (module docs), for `Cin` input channels:
/// the weight transformed once ([`IrrepBasis::weights`]); a small one applied per tile of
/// `queries_per_block` queries in one rayon task each, a large one per chunk of that many queries
/// with parallel steps. The same map as the expanded weight `W_g`.
///
/// # Shapes
/// - `x`: `(S, 6, Cin)`, `weight`: `(num_rows · Cin, Cout)`, both row-major;
/// - returns `(P, 6, Cout)` row-major.
pub fn convolve_with(
    x: &[f32],
    cin: usize,
    weight: &[f32],
    geometry: &ConvGeometry,
    basis: &IrrepBasis,
    queries_per_block: usize,
    tiled: bool,
) -> Vec<f32> {
    let cout = weight.len() / (basis.num_rows * cin);
    let theta = crate::profile::span("irrep weights", || basis.weights(weight, cin));
    let input = Input {
        x,
        cin,
        cout,
        theta: &theta,
        geometry,
        basis,
    };
    let mut out = crate::host::zeroed(geometry.num_queries * NUM_ANCHORS * cout);
    let per_block = queries_per_block.max(1);
    let block_len = per_block * NUM_ANCHORS * cout;
    if tiled {
        out.par_chunks_mut(block_len).enumerate().for_each_init(
            || {
                let block = Block::new(per_block, cin, cout, basis);
                (block, GatherScratch::new(cin, geometry))
            },
            |(block, scratch), (tile, out)| {
                convolve_block(out, tile * per_block, block, scratch, &input, false);
            },
        );
    } else {
        let mut block = Block::new(per_block.min(geometry.num_queries.max(1)), cin, cout, basis);
        let mut scratch = GatherScratch::new(cin, geometry);
        for (chunk, out) in out.chunks_mut(block_len).enumerate() {
            convolve_block(
                out,
                chunk * per_block,
                &mut block,
                &mut scratch,
                &input,
                true,
            );
        }
    }
    out
}

/// [`convolve_with`] with the block sizes of the fused path: tiles that stay in cache for a
/// weight of up to 256 Ki floats, chunks of bounded memory above.
///
/// # Shapes
/// As [`convolve_with`], with `weight` `(num_rows · Cin, Cout)`.
pub fn convolve(
    x: &[f32],
    cin: usize,
    weight: &[f32],
    geometry: &ConvGeometry,
    basis: &IrrepBasis,
) -> Vec<f32> {
    let width = basis.feature_width() * cin;
    if crate::profile::enabled() {
        count_arithmetic(cin, weight.len() / (basis.num_rows * cin), geometry, basis);
    }
    if weight.len() <= TILED_WEIGHT_FLOATS {
        convolve_with(x, cin, weight, geometry, basis, TILE_FLOATS / width, true)
    } else {
        let per_chunk = (CHUNK_FLOATS / width).clamp(1, geometry.num_queries.max(1));
        convolve_with(x, cin, weight, geometry, basis, per_chunk, false)
    }
}

/// Counts the arithmetic of [`convolve`] in the open profile span: the gather, the feature sums
/// (a multiply-add per term and input channel), the GEMM of each part, the change back to the
/// anchors and the weight transform.
fn count_arithmetic(cin: usize, cout: usize, geometry: &ConvGeometry, basis: &IrrepBasis) {
    let nonzero = geometry.influence.iter().filter(|&&w| w != 0.0).count();
    let p = geometry.num_queries;
    let gather = 2.0 * nonzero as f64 * (NUM_ANCHORS * cin) as f64;
    let terms: usize = basis
        .parts
        .iter()
        .map(|part| part.terms.iter().map(Vec::len).sum::<usize>())
        .sum();
    let combine: usize = basis.combine.iter().map(Vec::len).sum();
    let mut flops = gather + 2.0 * (terms * p * cin + combine * p * cout) as f64;
    for part in &basis.parts {
        let n = part.multiplicity();
        crate::profile::gemm([p * part.dim, n * cin, cout], true, 1);
        flops += 2.0 * (n * basis.num_rows * cin * cout) as f64;
    }
    crate::profile::flops(flops);
}

/// The convolution in the irrep basis as a training op ([`conv`]). Backward, per chunk of
/// queries: `dy_ρ = U_ρ dOut`; `dθ_ρ += z_ρᵀ dy_ρ` (the features recomputed, not stored);
/// `dz_ρ = dy_ρ θ_ρᵀ`, then `dF` by the transpose of the feature terms, scattered onto the
/// support rows ([`scatter`]); finally `dW = Tᵀ dθ`.
#[derive(Debug)]
pub(super) struct IrrepConvOp {
    pub(super) cin: usize,
    pub(super) basis: &'static IrrepBasis,
    pub(super) geometry: ConvGeometry,
}

impl FusedOp<2> for IrrepConvOp {
    /// `(x, weight)`.
    type Saved = (Tensor<2>, Tensor<2>);

    fn forward(&self, [x, weight]: [Tensor<2>; 2]) -> (Tensor<2>, Self::Saved) {
        let device = x.device();
        let out = convolve(
            HostView::new(&x).values(),
            self.cin,
            HostView::new(&weight).values(),
            &self.geometry,
            self.basis,
        );
        let width = NUM_ANCHORS * weight.dims()[1];
        let out = from_host(out, [self.geometry.num_queries, width], &device);
        (out, (x, weight))
    }

    fn backward(
        self,
        (x, weight): Self::Saved,
        grad: Tensor<2>,
        wanted: [bool; 2],
    ) -> [Option<Tensor<2>>; 2] {
        let device = grad.device();
        let (x_dims, w_dims) = (x.dims(), weight.dims());
        let per_chunk = (CHUNK_FLOATS / (self.basis.feature_width() * self.cin))
            .clamp(1, self.geometry.num_queries.max(1));
        let (dx, dw) = convolve_backward(
            HostView::new(&grad).values(),
            HostView::new(&x).values(),
            HostView::new(&weight).values(),
            &self,
            wanted,
            per_chunk,
        );
        [
            dx.map(|dx| from_host(dx, x_dims, &device)),
            dw.map(|dw| from_host(dw, w_dims, &device)),
        ]
    }
}

/// The gradients `(dx, dW)` of [`convolve`] (each only when wanted) from `grad = dOut`,
/// `per_chunk` queries at a time (`dx` does not depend on it).
///
/// # Shapes
/// - `grad`: `(P, 6, Cout)`, `x`: `(S, 6, Cin)`, `weight`: `(num_rows · Cin, Cout)`, all
///   row-major;
/// - returns `dx` shaped as `x`, `dW` as `weight`.
pub(super) fn convolve_backward(
    grad: &[f32],
    x: &[f32],
    weight: &[f32],
    op: &IrrepConvOp,
    [want_x, want_w]: [bool; 2],
    per_chunk: usize,
) -> (Option<Vec<f32>>, Option<Vec<f32>>) {
    let IrrepConvOp {
        cin,
        basis,
        geometry,
    } = op;
    let (cin, basis) = (*cin, *basis);
    let cout = weight.len() / (basis.num_rows * cin);
    let theta = basis.weights(weight, cin);
    let input = Input {
        x,
        cin,
        cout,
        theta: &theta,
        geometry,
        basis,
    };
    let depths = basis.parts.each_ref().map(|p| p.multiplicity() * cin);
    let mut d_theta = want_w.then(|| depths.map(|d| vec![0.0f32; d * cout]));
    let mut dx = want_x.then(|| zeroed(x.len()));
    let transposed = want_x.then(|| TransposedNeighbors::new(geometry));
    let mut cursors = transposed
        .as_ref()
        .map(|t| t.offsets[..geometry.num_support].to_vec());
    let mut block = Block::new(per_chunk, cin, cout, basis);
    let mut d_gathered = if want_x {
        zeroed(per_chunk * PAIRS * cin)
    } else {
        Vec::new()
    };
    let mut scratch = GatherScratch::new(cin, geometry);
    for start in (0..geometry.num_queries).step_by(per_chunk) {
        let count = per_chunk.min(geometry.num_queries - start);
        let g = &grad[start * NUM_ANCHORS * cout..][..count * NUM_ANCHORS * cout];
        part_gradients(&mut block.y, g, count, cout, basis);
        if let Some(d_theta) = &mut d_theta {
            block_features(&mut block.z, start, count, &mut scratch, &input, true);
            for (q, part) in basis.parts.iter().enumerate() {
                let m = count * part.dim;
                matmul_views(
                    MatMut::from_row_major_slice_mut(&mut d_theta[q], depths[q], cout),
                    MatRef::from_row_major_slice(&block.z[q][..m * depths[q]], m, depths[q])
                        .transpose(),
                    MatRef::from_row_major_slice(&block.y[q][..m * cout], m, cout),
                    true,
                    true,
                );
            }
        }
        if let (Some(dx), Some(transposed), Some(cursors)) = (&mut dx, &transposed, &mut cursors) {
            for (q, part) in basis.parts.iter().enumerate() {
                let m = count * part.dim;
                matmul_views(
                    MatMut::from_row_major_slice_mut(
                        &mut block.z[q][..m * depths[q]],
                        m,
                        depths[q],
                    ),
                    MatRef::from_row_major_slice(&block.y[q][..m * cout], m, cout),
                    MatRef::from_row_major_slice(&theta[q], depths[q], cout).transpose(),
                    false,
                    true,
                );
            }
            let d_gathered = &mut d_gathered[..count * PAIRS * cin];
            unfold_features(d_gathered, &block.z, cin, basis);
            let chunk = Chunk {
                start,
                end: start + count,
                d_gathered,
            };
            scatter(dx, &chunk, cin, geometry, transposed, cursors);
        }
    }
    let dw = d_theta.map(|d| basis.weight_gradient(&d, cin, cout));
    (dx, dw)
}

/// `dy_ρ[p, i] = Σ_r U_ρ[i, r] dOut[p, r]` (the transpose of the change back to the anchors)
/// for `count` queries, in parallel.
///
/// # Shapes
/// `grad`: `(count, 6, Cout)`; `dy`: per part `(count · dim ρ, Cout)` (a prefix).
fn part_gradients(
    dy: &mut [Vec<f32>; NUM_PARTS],
    grad: &[f32],
    count: usize,
    cout: usize,
    basis: &IrrepBasis,
) {
    for (dy, part) in dy.iter_mut().zip(&basis.parts) {
        dy[..count * part.dim * cout]
            .par_chunks_exact_mut(part.dim * cout)
            .zip(grad.par_chunks_exact(NUM_ANCHORS * cout))
            .for_each(|(dy, g)| {
                for (row, ui) in dy.chunks_exact_mut(cout).zip(&part.u) {
                    row.fill(0.0);
                    for (gr, &c) in g.chunks_exact(cout).zip(ui) {
                        if c.abs() > INDEPENDENCE_TOLERANCE {
                            let c = c as f32;
                            row.iter_mut().zip(gr).for_each(|(o, &v)| *o += c * v);
                        }
                    }
                }
            });
    }
}

/// The transpose of the feature terms: `dF[p, k·6 + a] = Σ c · dz_ρ[p, i, m]` over the terms
/// `(k·6 + a, c)` of every `(ρ, i, m)`, per query in parallel.
///
/// # Shapes
/// `d_gathered`: `(count, 15 · 6 · Cin)`; `dz`: per part `(count · dim ρ, n_ρ · Cin)` (a prefix).
fn unfold_features(
    d_gathered: &mut [f32],
    dz: &[Vec<f32>; NUM_PARTS],
    cin: usize,
    basis: &IrrepBasis,
) {
    let widths = feature_widths(basis, cin);
    d_gathered
        .par_chunks_exact_mut(PAIRS * cin)
        .enumerate()
        .for_each(|(p, df)| {
            df.fill(0.0);
            for (q, part) in basis.parts.iter().enumerate() {
                let dzp = &dz[q][p * widths[q]..(p + 1) * widths[q]];
                for (dzim, terms) in dzp.chunks_exact(cin).zip(&part.terms) {
                    for &(ka, c) in terms {
                        df[ka * cin..(ka + 1) * cin]
                            .iter_mut()
                            .zip(dzim)
                            .for_each(|(o, &v)| *o += c * v);
                    }
                }
            }
        });
}

/// The convolution in the irrep basis as a training op (callers check
/// [`crate::host::trainable`]); the same map and gradients as the composed ops.
///
/// # Shapes
/// - `x`: `(S, 6, Cin)`; `weight`: the parameter as `(num_rows · Cin, Cout)`;
/// - returns `(P, 6, Cout)`.
pub(super) fn conv(
    x: Tensor<3>,
    weight: Tensor<2>,
    basis: &'static IrrepBasis,
    geometry: &ConvGeometry,
) -> Tensor<3> {
    let [s, a, cin] = x.dims();
    let op = IrrepConvOp {
        cin,
        basis,
        geometry: geometry.clone(),
    };
    let out = apply(op, [x.reshape([s, a * cin]), weight]);
    let [p, width] = out.dims();
    out.reshape([p, NUM_ANCHORS, width / NUM_ANCHORS])
}

#[cfg(test)]
mod tests {
    use burn::tensor::Device;

    use super::super::host::convolve_expanded;
    use super::*;

    #[test]
    fn anchor_parts_are_orthonormal_and_invariant_under_all_24_rotations() {
        let parts = anchor_parts();
        let rows: Vec<&[f64; NUM_ANCHORS]> = parts.iter().flatten().collect();
        for (i, u) in rows.iter().enumerate() {
            for (j, v) in rows.iter().enumerate() {
                let dot: f64 = u.iter().zip(v.iter()).map(|(a, b)| a * b).sum();
                assert!(
                    (dot - f64::from(u8::from(i == j))).abs() < 1e-12,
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
                    let inside: f64 = part
                        .iter()
                        .map(|v| {
                            v.iter()
                                .zip(&moved)
                                .map(|(a, b)| a * b)
                                .sum::<f64>()
                                .powi(2)
                        })
                        .sum();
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

    #[test]
    fn irrep_convolution_equals_the_expanded_weight_tiled_and_chunked() {
        let (points, neighbors) = crate::test_util::tiny_cloud(30);
        let geometry = ConvGeometry::new(&points, &points, &neighbors, 0.06, 0.05, &Device::flex())
            .expect("geometry");
        let (cin, cout) = (5usize, 7usize);
        for (rows, basis) in [
            (WeightRows::equivariant(), equivariant_basis()),
            (WeightRows::reference(), reference_basis()),
        ] {
            let draws =
                crate::test_util::uniform_values(30 * 6 * cin + rows.num_rows * cin * cout, 77);
            let (x, w) = draws.split_at(30 * 6 * cin);
            let x: Vec<f32> = x.iter().map(|&v| v as f32).collect();
            let w: Vec<f32> = w.iter().map(|&v| v as f32).collect();
            // W_g[(k, a, c), (r, d)] = W[w(r, k, a), c, d]: the definition of the tying.
            let mut expanded = vec![0.0f32; PAIRS * cin * NUM_ANCHORS * cout];
            for (ka, r, c, d) in (0..PAIRS).flat_map(|ka| {
                (0..NUM_ANCHORS).flat_map(move |r| {
                    (0..cin).flat_map(move |c| (0..cout).map(move |d| (ka, r, c, d)))
                })
            }) {
                let row = rows.row(r, ka / NUM_ANCHORS, ka % NUM_ANCHORS);
                expanded[(ka * cin + c) * NUM_ANCHORS * cout + r * cout + d] =
                    w[(row * cin + c) * cout + d];
            }
            let expected = convolve_expanded(&x, cin, &expanded, &geometry, 4);
            let scale = expected.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            assert!(scale > 0.1, "a non-trivial output");
            for (per_block, tiled) in [(7, true), (11, false), (30, false)] {
                let got = convolve_with(&x, cin, &w, &geometry, basis, per_block, tiled);
                crate::test_util::assert_close_slice(
                    &got,
                    &expected,
                    1e-5 * f64::from(scale),
                    1e-5,
                    &format!(
                        "{} rows, {per_block} per block, tiled {tiled}",
                        rows.num_rows
                    ),
                );
            }
        }
    }
}
