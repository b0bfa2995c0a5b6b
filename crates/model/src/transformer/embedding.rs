//! The geometric structure embedding (reference §4.2, official `GeometricStructureEmbedding`):
//! the GeoTransformer distance/angle embedding and, for SE3ET-E, the degree ≤ 1 equivariant
//! pairwise embedding.
//!
//! ```text
//! d_idx[n,m]   = |p_n − p_m| / σ_d
//! a_idx[n,m,j] = ∠(p_knn(n,j) − p_n, p_m − p_n) · 180 / (σ_a π)    knn(n) = angle_k nearest, self excluded
//! E[n,m]       = proj_d(emb(d_idx)) + max_j proj_a(emb(a_idx[·,·,j]))      emb: interleaved sin/cos
//! EQ[a,n,m]    = [Y0, S_aᵀ Y1(p_n − p_m)]                                  e3nn 'integral', (x, y, z)
//! ```
//!
//! The indices are computed on the host in f64 (the official code computes them without
//! gradients too); the diagonal distance is an exact 0 (the official float32 `x² − 2xy + y²`
//! leaves the square root of rounding noise there, ~1e-3).

use crate::layers::linear;
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Int, Tensor, TensorData};
use rayon::prelude::*;

use super::{AngleReduction, FrozenTable};
use crate::ModelError;

/// `Y_0` of e3nn's 'integral' normalisation, `1 / (2√π)`.
const Y0: f64 = 0.282_094_791_773_878_1;
/// The factor of `Y_1 = √(3 / 4π) · unit(x)`.
const Y1_FACTOR: f64 = 0.488_602_511_902_919_9;
/// Floats per embedding chunk (about 32 MB), bounding the `(rows, N, k, d)` angle embeddings.
const CHUNK_FLOATS: usize = 8 << 20;
/// Most rows of an interpolation table (2 × 16 MB at d = 256); beyond, the embedding is exact.
const MAX_TABLE_ROWS: usize = 1 << 14;

/// Settings of [`GeometricStructureEmbedding`] (a subset of [`super::TransformerConfig`]).
#[derive(Debug, Clone, PartialEq)]
pub struct EmbeddingConfig {
    /// Width `d` (even).
    pub hidden_dim: usize,
    /// Distance temperature, metres.
    pub sigma_d: f64,
    /// Angle temperature, degrees.
    pub sigma_a: f64,
    /// Neighbours of the angular embedding.
    pub angle_k: usize,
    /// Reduction over the `angle_k` angle embeddings.
    pub reduction_a: AngleReduction,
    /// Degrees `l < n_level_equiv` of the equivariant embedding (0: none; at most 2).
    pub n_level_equiv: usize,
    /// Step (in angle-index units, i.e. multiples of `sigma_a`) of the table from which
    /// `proj_a(emb(a))` is Hermite-interpolated; 0 computes it exactly for every triplet.
    /// The angle index is bounded (`[0, 180/σ_a]`), so one small table serves both clouds.
    pub angle_table_step: f64,
    /// Step (in distance-index units, multiples of `sigma_d`) of the table of
    /// `proj_d(emb(d))`, which spans `[0, max d]` of each cloud (exact beyond `MAX_TABLE_ROWS`
    /// rows); 0 computes it exactly per pair.
    pub distance_table_step: f64,
}

impl EmbeddingConfig {
    /// Width `e = Σ_{l < n_level_equiv} (2l + 1)` of the equivariant embedding.
    pub fn d_equiv_embed(&self) -> usize {
        self.n_level_equiv * self.n_level_equiv
    }

    /// Builds the embedding with random projections.
    pub fn init(
        &self,
        sections: Vec<[[f64; 3]; 3]>,
        device: &Device,
    ) -> GeometricStructureEmbedding {
        let d = self.hidden_dim;
        GeometricStructureEmbedding {
            proj_d: LinearConfig::new(d, d).init(device),
            proj_a: LinearConfig::new(d, d).init(device),
            config: self.clone(),
            sections,
        }
    }
}

/// The outputs of [`GeometricStructureEmbedding::forward`].
#[derive(Debug, Clone)]
pub struct GeometricEmbeddings {
    /// `E (N, N, d)`.
    pub embeddings: Tensor<3>,
    /// `EQ (A, N, N, e)` when `n_level_equiv > 0`.
    pub equivariant: Option<Tensor<4>>,
}

/// The geometric structure embedding module (parameters `proj_d`, `proj_a`).
#[derive(Module, Debug)]
pub struct GeometricStructureEmbedding {
    /// Projection of the distance embedding `d → d`.
    pub proj_d: Linear,
    /// Projection of the angle embeddings `d → d`.
    pub proj_a: Linear,
    #[module(skip)]
    config: EmbeddingConfig,
    #[module(skip)]
    sections: Vec<[[f64; 3]; 3]>,
}

/// The frequencies `div[i] = exp(2i · (−ln 10000 / d))`, `i < d/2` (official `div_term`).
pub fn div_term(d: usize) -> Vec<f64> {
    (0..d / 2)
        .map(|i| ((2 * i) as f64 * (-(10000f64.ln()) / d as f64)).exp())
        .collect()
}

/// The distance and angle indices of the embedding.
///
/// # Shapes
/// - `points`: `N` points
/// - output: `d_idx` row-major `(N, N)` and `a_idx` row-major `(N, N, angle_k)`
///
/// # Errors
/// [`ModelError::InvalidInput`] if a coordinate is not finite or `N < angle_k + 1`.
pub fn embedding_indices(
    points: &[[f32; 3]],
    sigma_d: f64,
    sigma_a_deg: f64,
    angle_k: usize,
) -> Result<(Vec<f32>, Vec<f32>), ModelError> {
    validate_points(points, angle_k)?;
    let n = points.len();
    let p: Vec<[f64; 3]> = points.iter().map(|q| q.map(f64::from)).collect();
    let sub = |a: &[f64; 3], b: &[f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let norm = |v: &[f64; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    let factor_a = 180.0 / (sigma_a_deg * std::f64::consts::PI);
    let mut d_idx = vec![0.0f32; n * n];
    let mut a_idx = vec![0.0f32; n * n * angle_k];
    d_idx
        .par_chunks_mut(n)
        .zip(a_idx.par_chunks_mut(n * angle_k))
        .enumerate()
        .for_each(|(i, (d_row, a_row))| {
            let row: Vec<f64> = p.iter().map(|pj| norm(&sub(pj, &p[i]))).collect();
            d_row
                .iter_mut()
                .zip(&row)
                .for_each(|(o, &d)| *o = (d / sigma_d) as f32);
            // k nearest neighbours, self excluded, ties by index.
            let mut order: Vec<usize> = (0..n).filter(|&j| j != i).collect();
            order.sort_by(|&a, &b| row[a].total_cmp(&row[b]).then(a.cmp(&b)));
            let ref_vectors: Vec<[f64; 3]> = order[..angle_k]
                .iter()
                .map(|&j| sub(&p[j], &p[i]))
                .collect();
            for (pm, out) in p.iter().zip(a_row.chunks_exact_mut(angle_k)) {
                let anchor = sub(pm, &p[i]);
                for (r, o) in ref_vectors.iter().zip(out) {
                    let cross = [
                        r[1] * anchor[2] - r[2] * anchor[1],
                        r[2] * anchor[0] - r[0] * anchor[2],
                        r[0] * anchor[1] - r[1] * anchor[0],
                    ];
                    // Summed from +0 like torch.sum, so that m = n (anchor = 0) gives
                    // atan2(0, +0) = 0 rather than π from a −0 dot product.
                    let dot = (0..3).fold(0.0, |acc, i| acc + r[i] * anchor[i]);
                    *o = (norm(&cross).atan2(dot) * factor_a) as f32;
                }
            }
        });
    Ok((d_idx, a_idx))
}

fn validate_points(points: &[[f32; 3]], angle_k: usize) -> Result<(), ModelError> {
    if points.len() < angle_k + 1 {
        return Err(ModelError::InvalidInput(format!(
            "the transformer needs at least angle_k + 1 = {} superpoints per cloud, got {}",
            angle_k + 1,
            points.len()
        )));
    }
    if let Some(index) = points.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
        return Err(ModelError::InvalidInput(format!(
            "superpoint {index} has a non-finite coordinate {:?}",
            points[index]
        )));
    }
    Ok(())
}

/// The equivariant embedding `EQ[a, n, m] = [Y0, S_aᵀ Y1(p_n − p_m)]`, the first
/// `(n_level_equiv)²` channels; a zero difference gives `(Y0, 0, 0, 0)`.
///
/// # Shapes
/// - output: row-major `(A, N, N, e)`, `e = n_level_equiv²`
pub fn equivariant_embedding(
    points: &[[f32; 3]],
    sections: &[[[f64; 3]; 3]],
    n_level_equiv: usize,
) -> Vec<f32> {
    let n = points.len();
    let e = n_level_equiv * n_level_equiv;
    let mut out = Vec::with_capacity(sections.len() * n * n * e);
    for s in sections {
        for pn in points {
            for pm in points {
                out.push(Y0 as f32);
                if n_level_equiv < 2 {
                    continue;
                }
                let diff = [0, 1, 2].map(|i| f64::from(pn[i]) - f64::from(pm[i]));
                let length = (diff[0] * diff[0] + diff[1] * diff[1] + diff[2] * diff[2]).sqrt();
                let scale = if length > 0.0 {
                    Y1_FACTOR / length
                } else {
                    0.0
                };
                // (S_aᵀ y)_i = Σ_j S_a[j][i] y_j
                let rotated =
                    [0, 1, 2].map(|i| s.iter().zip(&diff).map(|(row, y)| row[i] * y).sum::<f64>());
                out.extend(rotated.map(|r| (r * scale) as f32));
            }
        }
    }
    out
}

/// `(P,) → (P, d)` rows whose channels `2i`, `2i + 1` are `pair(x, div[i])`.
fn interleaved(
    indices: &[f32],
    div: &[f32],
    device: &Device,
    pair: impl Fn(f32, f32) -> (f32, f32) + Sync,
) -> Tensor<2> {
    let d = 2 * div.len();
    let mut values = vec![0.0f32; indices.len() * d];
    values
        .par_chunks_mut(d)
        .zip(indices.par_iter())
        .for_each(|(row, &x)| {
            for (channels, &w) in row.chunks_exact_mut(2).zip(div) {
                (channels[0], channels[1]) = pair(x, w);
            }
        });
    Tensor::from_data(TensorData::new(values, [indices.len(), d]), device)
}

/// `(P,) → (P, d)` interleaved sinusoidal embedding: channel `2i` is `sin(x·div[i])`, `2i + 1`
/// is `cos(x·div[i])`, in float32 like the official module.
fn sinusoidal(indices: &[f32], div: &[f32], device: &Device) -> Tensor<2> {
    interleaved(indices, div, device, |x, w| {
        let omega = x * w;
        (omega.sin(), omega.cos())
    })
}

/// `step · d/dx emb(x)` at `indices`, `(P, d)`: channel `2i` is `step · div[i] · cos(x·div[i])`,
/// `2i + 1` is `−step · div[i] · sin(x·div[i])`.
fn sinusoidal_slopes(indices: &[f32], div: &[f32], step: f64, device: &Device) -> Tensor<2> {
    interleaved(indices, div, device, |x, w| {
        let omega = f64::from(x) * f64::from(w);
        let scale = step * f64::from(w);
        ((scale * omega.cos()) as f32, (-scale * omega.sin()) as f32)
    })
}

/// The cubic Hermite weights `(h00, h10, h01, h11)` at `t ∈ [0, 1]`.
fn hermite_weights(t: f32) -> [f32; 4] {
    let (t2, u) = (t * t, 1.0 - t);
    [
        (1.0 + 2.0 * t) * u * u,
        t * u * u,
        t2 * (3.0 - 2.0 * t),
        t2 * (t - 1.0),
    ]
}

/// `f(x) = proj(emb(x))` tabulated at `x = i·step`, `i = 0..=last` (`last·step` past the
/// largest index), with its exact slopes (`emb'` through the projection's weight), for cubic
/// Hermite interpolation: error ≲ step⁴ / 384 · max |f⁗|.
struct Table {
    values: Tensor<2>,
    /// `step · f'(i·step)`.
    slopes: Tensor<2>,
    step: f64,
    last: usize,
}

impl Table {
    /// Tabulates `proj(emb(·))` over `[0, max]`.
    fn new(proj: &Linear, div: &[f32], step: f64, max: f64, device: &Device) -> Self {
        let last = (max / step).ceil() as usize + 1;
        let grid: Vec<f32> = (0..=last).map(|i| (i as f64 * step) as f32).collect();
        Self {
            values: linear(proj, sinusoidal(&grid, div, device)),
            slopes: sinusoidal_slopes(&grid, div, step, device).matmul(proj.weight.val()),
            step,
            last,
        }
    }

    /// The lower grid row and the position `t ∈ [0, 1]` towards the upper one, for index `x`.
    fn bracket(&self, x: f32) -> (usize, f32) {
        bracket(x, self.step, self.last)
    }

    /// Hermite interpolation of the table at `indices`.
    ///
    /// # Shapes
    /// - output: `(P, d)`
    fn interpolate(&self, indices: &[f32]) -> Tensor<2> {
        let device = self.values.device();
        let count = indices.len();
        let (lower, weights): (Vec<i64>, Vec<[f32; 4]>) = indices
            .iter()
            .map(|&x| {
                let (i, t) = self.bracket(x);
                (i as i64, hermite_weights(t))
            })
            .unzip();
        let upper: Vec<i64> = lower.iter().map(|i| i + 1).collect();
        let index = |values: Vec<i64>| {
            Tensor::<1, Int>::from_data(TensorData::new(values, [count]), &device)
        };
        let weight = |k: usize| {
            let column: Vec<f32> = weights.iter().map(|w| w[k]).collect();
            Tensor::<2>::from_data(TensorData::new(column, [count, 1]), &device)
        };
        let (lower, upper) = (index(lower), index(upper));
        let at = |table: &Tensor<2>, rows: &Tensor<1, Int>| table.clone().select(0, rows.clone());
        at(&self.values, &lower) * weight(0)
            + at(&self.slopes, &lower) * weight(1)
            + at(&self.values, &upper) * weight(2)
            + at(&self.slopes, &upper) * weight(3)
    }
}

/// A [`Table`]'s rows on the host with its grid, for the fused kernels.
struct HostTable<'a> {
    values: &'a [f32],
    slopes: &'a [f32],
    width: usize,
    step: f64,
    last: usize,
}

/// The lower row of the grid `i·step, i = 0..=last` below `x` (clamped to `[0, last − 1]`) and
/// the position `t` towards the upper one.
fn bracket(x: f32, step: f64, last: usize) -> (usize, f32) {
    let position = f64::from(x) / step;
    let i = (position.floor().max(0.0) as usize).min(last - 1);
    (i, (position - i as f64) as f32)
}

/// The [`HostTable`] of a table's `[values, slopes]` views and its `(step, last)` grid.
fn host_table(
    views: &[crate::host::HostView],
    width: usize,
    (step, last): (f64, usize),
) -> HostTable<'_> {
    HostTable {
        values: views[0].values(),
        slopes: views[1].values(),
        width,
        step,
        last,
    }
}

impl HostTable<'_> {
    /// As [`Table::bracket`].
    fn bracket(&self, x: f32) -> (usize, f32) {
        bracket(x, self.step, self.last)
    }

    /// The Hermite interpolant between grid rows `i` and `i + 1` at `t`, channel by channel.
    fn interpolate(&self, i: usize, t: f32) -> impl Iterator<Item = f32> + '_ {
        let d = self.width;
        let (p0, p1) = self.values[i * d..(i + 2) * d].split_at(d);
        let (m0, m1) = self.slopes[i * d..(i + 2) * d].split_at(d);
        let [h00, h10, h01, h11] = hermite_weights(t);
        p0.iter()
            .zip(m0)
            .zip(p1.iter().zip(m1))
            .map(move |((&p0, &m0), (&p1, &m1))| h00 * p0 + h10 * m0 + h01 * p1 + h11 * m1)
    }

    /// Adds `g`'s share of the interpolant at `(i, t)` to the value and slope gradients, on
    /// the channels `only` keeps.
    fn scatter(
        &self,
        (values, slopes): (&mut [f32], &mut [f32]),
        (i, t): (usize, f32),
        g: &[f32],
        only: impl Fn(usize) -> bool,
    ) {
        let d = self.width;
        let [h00, h10, h01, h11] = hermite_weights(t);
        let (v0, v1) = values[i * d..(i + 2) * d].split_at_mut(d);
        let (s0, s1) = slopes[i * d..(i + 2) * d].split_at_mut(d);
        for (c, &g) in g.iter().enumerate() {
            if only(c) {
                v0[c] += h00 * g;
                s0[c] += h10 * g;
                v1[c] += h01 * g;
                s1[c] += h11 * g;
            }
        }
    }
}

/// The fused-kernel path of the embedding (see [`crate::host`]): `E[n, m] = T_d(d[n, m]) +
/// reduce_j T_a(a[n, m, j])` straight from the two tables, one pass over the output.
///
/// # Shapes
/// - `d_idx`: `(N, N)`, `a_idx`: `(N, N, k)`;
/// - output: `(N · N · d)` row-major.
fn embed_fused(
    d_idx: &[f32],
    a_idx: &[f32],
    k: usize,
    distance: &HostTable<'_>,
    angle: &HostTable<'_>,
    reduction: AngleReduction,
) -> Vec<f32> {
    let d = distance.width;
    // Per pair: 1 + k Hermite interpolations (4 multiply-adds per channel) and the reduction.
    let pairs = d_idx.len() as f64;
    crate::profile::flops(pairs * (d * (8 * (1 + k) + k)) as f64);
    let scale = match reduction {
        AngleReduction::Max => 1.0,
        AngleReduction::Mean => 1.0 / k as f32,
    };
    let mut out = crate::host::zeroed(d_idx.len() * d);
    out.par_chunks_mut(d).enumerate().for_each_init(
        || vec![0.0f32; d],
        |reduced, (pair, e)| {
            for j in 0..k {
                let (i, t) = angle.bracket(a_idx[pair * k + j]);
                let values = angle.interpolate(i, t);
                match (j, reduction) {
                    (0, _) => reduced.iter_mut().zip(values).for_each(|(r, v)| *r = v),
                    (_, AngleReduction::Max) => {
                        reduced
                            .iter_mut()
                            .zip(values)
                            .for_each(|(r, v)| *r = r.max(v));
                    }
                    (_, AngleReduction::Mean) => {
                        reduced.iter_mut().zip(values).for_each(|(r, v)| *r += v);
                    }
                }
            }
            let (i, t) = distance.bracket(d_idx[pair]);
            let values = distance.interpolate(i, t);
            for ((o, v), &r) in e.iter_mut().zip(values).zip(reduced.iter()) {
                *o = v + r * scale;
            }
        },
    );
    out
}

/// Pairs per partial sum of the table gradients; partials are added in order, so the result
/// does not depend on the thread count.
const PAIRS_PER_PARTIAL: usize = 16384;

/// The backward pass of [`embed_fused`]: the gradients of the distance table's values and
/// slopes, then the angle table's, from the output gradient `grad` `(N · N, d)`. With `max`,
/// each channel's gradient goes to the first of the `k` angles that attains the maximum (the
/// composed twin's `max_dim`).
fn embed_fused_backward(
    grad: &[f32],
    (d_idx, a_idx, k): (&[f32], &[f32], usize),
    distance: &HostTable<'_>,
    angle: &HostTable<'_>,
    reduction: AngleReduction,
) -> [Vec<f32>; 4] {
    let d = distance.width;
    let zeros = || {
        [
            vec![0.0f32; distance.values.len()],
            vec![0.0f32; distance.slopes.len()],
            vec![0.0f32; angle.values.len()],
            vec![0.0f32; angle.slopes.len()],
        ]
    };
    let partials: Vec<[Vec<f32>; 4]> = grad
        .par_chunks(PAIRS_PER_PARTIAL * d)
        .enumerate()
        .map(|(block, grad)| {
            let [mut dv, mut ds, mut av, mut as_] = zeros();
            let (mut best, mut best_value) = (vec![0usize; d], vec![0.0f32; d]);
            let mean = 1.0 / k as f32;
            let mut scaled = vec![0.0f32; d];
            for (local, g) in grad.chunks_exact(d).enumerate() {
                let pair = block * PAIRS_PER_PARTIAL + local;
                distance.scatter((&mut dv, &mut ds), distance.bracket(d_idx[pair]), g, |_| {
                    true
                });
                let brackets = &a_idx[pair * k..(pair + 1) * k];
                match reduction {
                    AngleReduction::Max => {
                        for (j, &x) in brackets.iter().enumerate() {
                            let (i, t) = angle.bracket(x);
                            for (c, v) in angle.interpolate(i, t).enumerate() {
                                if j == 0 || v > best_value[c] {
                                    (best[c], best_value[c]) = (j, v);
                                }
                            }
                        }
                        for (j, &x) in brackets.iter().enumerate() {
                            angle.scatter((&mut av, &mut as_), angle.bracket(x), g, |c| {
                                best[c] == j
                            });
                        }
                    }
                    AngleReduction::Mean => {
                        scaled.iter_mut().zip(g).for_each(|(s, &g)| *s = g * mean);
                        for &x in brackets {
                            angle.scatter((&mut av, &mut as_), angle.bracket(x), &scaled, |_| true);
                        }
                    }
                }
            }
            [dv, ds, av, as_]
        })
        .collect();
    partials.into_iter().fold(zeros(), |mut total, partial| {
        for (t, p) in total.iter_mut().zip(partial) {
            t.iter_mut().zip(p).for_each(|(t, p)| *t += p);
        }
        total
    })
}

/// The table embedding as one autodiff node on the fused training path ([`crate::backward`]):
/// inputs the distance table's values and slopes, then the angle table's (each `(rows, d)`,
/// functions of `proj_d` / `proj_a` through [`Table::new`]), output `E` as `(N · N, d)`.
#[derive(Debug)]
struct EmbedOp {
    d_idx: Vec<f32>,
    a_idx: Vec<f32>,
    k: usize,
    reduction: AngleReduction,
    /// `(step, last)` of the distance table, then of the angle table.
    grids: [(f64, usize); 2],
}

impl EmbedOp {
    fn tables<'a>(
        &self,
        views: &'a [crate::host::HostView; 4],
        width: usize,
    ) -> [HostTable<'a>; 2] {
        [0, 1].map(|t| host_table(&views[2 * t..], width, self.grids[t]))
    }
}

impl crate::backward::FusedOp<4> for EmbedOp {
    /// The four tables.
    type Saved = [Tensor<2>; 4];

    fn forward(&self, tables: [Tensor<2>; 4]) -> (Tensor<2>, Self::Saved) {
        let width = tables[0].dims()[1];
        let views = tables.each_ref().map(crate::host::HostView::new);
        let [distance, angle] = self.tables(&views, width);
        let out = embed_fused(
            &self.d_idx,
            &self.a_idx,
            self.k,
            &distance,
            &angle,
            self.reduction,
        );
        let out = crate::host::from_host(out, [self.d_idx.len(), width], &tables[0].device());
        (out, tables)
    }

    fn backward(
        self,
        tables: Self::Saved,
        grad: Tensor<2>,
        wanted: [bool; 4],
    ) -> [Option<Tensor<2>>; 4] {
        if !wanted.contains(&true) {
            return [None, None, None, None];
        }
        let width = tables[0].dims()[1];
        let views = tables.each_ref().map(crate::host::HostView::new);
        let [distance, angle] = self.tables(&views, width);
        let grads = embed_fused_backward(
            crate::host::HostView::new(&grad).values(),
            (&self.d_idx, &self.a_idx, self.k),
            &distance,
            &angle,
            self.reduction,
        );
        let device = grad.device();
        let mut out = grads
            .into_iter()
            .zip(&tables)
            .zip(wanted)
            .map(|((g, table), w)| w.then(|| crate::host::from_host(g, table.dims(), &device)));
        std::array::from_fn(|_| out.next().flatten())
    }
}

impl GeometricStructureEmbedding {
    /// Its settings.
    pub fn config(&self) -> &EmbeddingConfig {
        &self.config
    }

    /// Embeds one cloud of superpoints: with both tables on the fused path, straight from the
    /// tables; otherwise with composed ops.
    ///
    /// # Shapes
    /// - `points`: `N` points
    /// - output: `E (N, N, d)` and, when `n_level_equiv > 0`, `EQ (A, N, N, e)`
    ///
    /// # Errors
    /// [`ModelError::InvalidInput`] if a coordinate is not finite or `N < angle_k + 1`.
    pub fn forward(&self, points: &[[f32; 3]]) -> Result<GeometricEmbeddings, ModelError> {
        let config = &self.config;
        let (n, k, d) = (points.len(), config.angle_k, config.hidden_dim);
        let (d_idx, a_idx) = embedding_indices(points, config.sigma_d, config.sigma_a, k)?;
        let device = self.proj_d.weight.device();
        let div: Vec<f32> = div_term(d).into_iter().map(|v| v as f32).collect();
        let angle_table = (config.angle_table_step > 0.0).then(|| {
            Table::new(
                &self.proj_a,
                &div,
                config.angle_table_step,
                180.0 / config.sigma_a,
                &device,
            )
        });
        // The distance table spans this cloud's largest distance; a cloud far wider than
        // sigma_d (e.g. coordinates in the wrong unit) would need an outsized table, so it is
        // embedded exactly instead.
        let max_distance = f64::from(d_idx.iter().fold(0.0f32, |m, &v| m.max(v)));
        let distance_table = (config.distance_table_step > 0.0
            && max_distance / config.distance_table_step <= MAX_TABLE_ROWS as f64)
            .then(|| {
                Table::new(
                    &self.proj_d,
                    &div,
                    config.distance_table_step,
                    max_distance,
                    &device,
                )
            });
        let embeddings = match (&distance_table, &angle_table) {
            (Some(distance), Some(angle)) if crate::host::enabled(&distance.values) => {
                let views = [
                    &distance.values,
                    &distance.slopes,
                    &angle.values,
                    &angle.slopes,
                ]
                .map(crate::host::HostView::new);
                let values = embed_fused(
                    &d_idx,
                    &a_idx,
                    k,
                    &host_table(&views[..2], d, (distance.step, distance.last)),
                    &host_table(&views[2..], d, (angle.step, angle.last)),
                    config.reduction_a,
                );
                crate::host::from_host(values, [n, n, d], &device)
            }
            (Some(distance), Some(angle)) if crate::host::trainable(&distance.values) => {
                let op = EmbedOp {
                    d_idx,
                    a_idx,
                    k,
                    reduction: config.reduction_a,
                    grids: [(distance.step, distance.last), (angle.step, angle.last)],
                };
                let tables = [
                    distance.values.clone(),
                    distance.slopes.clone(),
                    angle.values.clone(),
                    angle.slopes.clone(),
                ];
                crate::backward::apply(op, tables).reshape([n, n, d])
            }
            _ => self.embed_composed(n, &d_idx, &a_idx, &div, &distance_table, &angle_table),
        };

        let equivariant = (config.n_level_equiv > 0).then(|| {
            let values = equivariant_embedding(points, &self.sections, config.n_level_equiv);
            Tensor::<4>::from_data(
                TensorData::new(values, [self.sections.len(), n, n, config.d_equiv_embed()]),
                &device,
            )
        });
        Ok(GeometricEmbeddings {
            embeddings,
            equivariant,
        })
    }

    /// The composed-op path of the embedding (differentiable; exact where a table is absent),
    /// in row chunks of about 32 MB so the peak beyond the `(N, N, d)` output stays bounded.
    ///
    /// # Shapes
    /// - `d_idx`: `(N, N)`, `a_idx`: `(N, N, k)`;
    /// - output: `E (N, N, d)`.
    fn embed_composed(
        &self,
        n: usize,
        d_idx: &[f32],
        a_idx: &[f32],
        div: &[f32],
        distance_table: &Option<Table>,
        angle_table: &Option<Table>,
    ) -> Tensor<3> {
        let (k, d) = (self.config.angle_k, self.config.hidden_dim);
        let device = self.proj_d.weight.device();
        let rows_per_chunk = (CHUNK_FLOATS / (n * k * d).max(1)).clamp(1, n);
        let mut chunks = Vec::with_capacity(n.div_ceil(rows_per_chunk));
        for start in (0..n).step_by(rows_per_chunk) {
            let rows = rows_per_chunk.min(n - start);
            let pairs = rows * n;
            let distances = &d_idx[start * n..start * n + pairs];
            let distance = match distance_table {
                Some(table) => table.interpolate(distances),
                None => linear(&self.proj_d, sinusoidal(distances, div, &device)),
            };
            let angles = &a_idx[start * n * k..(start * n + pairs) * k];
            let angle = match angle_table {
                Some(table) => table.interpolate(angles),
                None => linear(&self.proj_a, sinusoidal(angles, div, &device)),
            }
            .reshape([pairs, k, d]);
            let angle = match self.config.reduction_a {
                AngleReduction::Max => angle.max_dim(1),
                AngleReduction::Mean => angle.mean_dim(1),
            };
            chunks.push((distance + angle.reshape([pairs, d])).reshape([rows, n, d]));
        }
        Tensor::cat(chunks, 0)
    }

    /// The official frozen entries of this module, keys relative to it: `embedding.div_term`
    /// `(d/2)` and, for `n_level_equiv > 0`, `anchors_wignerD.l` `(A, 2l+1, 2l+1)` (l = 0: ones;
    /// l = 1: `S_aᵀ`).
    pub fn frozen_tables(&self) -> Vec<FrozenTable> {
        let d = self.config.hidden_dim;
        let mut tables = vec![FrozenTable {
            key: "embedding.div_term".to_string(),
            shape: vec![d / 2],
            values: div_term(d),
        }];
        let a = self.sections.len();
        if self.config.n_level_equiv > 0 {
            tables.push(FrozenTable {
                key: "anchors_wignerD.0".to_string(),
                shape: vec![a, 1, 1],
                values: vec![1.0; a],
            });
        }
        if self.config.n_level_equiv > 1 {
            let values = self
                .sections
                .iter()
                .flat_map(|s| (0..3).flat_map(move |i| (0..3).map(move |j| s[j][i])))
                .collect();
            tables.push(FrozenTable {
                key: "anchors_wignerD.1".to_string(),
                shape: vec![a, 3, 3],
                values,
            });
        }
        tables
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedding_indices_reject_too_few_and_non_finite_points() {
        let three = [[0.0f32; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
        assert!(matches!(
            embedding_indices(&three, 0.2, 15.0, 3),
            Err(ModelError::InvalidInput(_))
        ));
        let bad = [
            [0.0f32; 3],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [f32::NAN, 0.0, 0.0],
        ];
        let error = embedding_indices(&bad, 0.2, 15.0, 3).unwrap_err();
        assert!(error.to_string().contains("superpoint 3"), "{error}");
    }

    #[test]
    fn angle_index_of_a_right_angle_is_ninety_degrees_over_sigma() {
        // Point 0 at the origin; its nearest neighbour is on +x; point 3 on +y.
        let points = [
            [0.0f32, 0.0, 0.0],
            [0.1, 0.0, 0.0],
            [0.0, 0.0, 0.5],
            [0.0, 1.0, 0.0],
        ];
        let (d_idx, a_idx) = embedding_indices(&points, 0.2, 15.0, 1).unwrap();
        assert!((d_idx[3] - 5.0).abs() < 1e-6);
        assert_eq!(d_idx[0], 0.0);
        // a_idx[n=0, m=3, j=0]: angle(+x, +y) = 90° → 90/15 = 6.
        assert!((a_idx[3] - 6.0).abs() < 1e-5, "{}", a_idx[3]);
        // m = n gives atan2(0, 0) = 0.
        assert_eq!(a_idx[0], 0.0);
    }

    #[test]
    fn equivariant_embedding_of_a_zero_difference_is_y0_only() {
        let sections = vec![[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]];
        let points = [[0.0f32, 0.0, 0.0], [0.0, 0.0, 2.0]];
        let eq = equivariant_embedding(&points, &sections, 2);
        assert_eq!(&eq[0..4], &[Y0 as f32, 0.0, 0.0, 0.0]);
        // p_0 - p_1 = (0, 0, -2): Y1 = 0.4886 * (0, 0, -1).
        assert!((eq[4 + 3] + Y1_FACTOR as f32).abs() < 1e-7);
    }
}
