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
use burn::tensor::{Device, Tensor, TensorData};
use rayon::prelude::*;

use super::config::AngleReduction;
use super::sinusoid::{EmbedOp, Table, embed_fused, host_table, sinusoidal};
use crate::ModelError;

/// `Y_0` of e3nn's 'integral' normalisation, `1 / (2√π)`.
const Y0: f64 = 0.282_094_791_773_878_1;
/// The factor of `Y_1 = √(3 / 4π) · unit(x)`.
const Y1_FACTOR: f64 = 0.488_602_511_902_919_9;
/// Floats per embedding chunk (about 32 MB), bounding the `(rows, N, k, d)` angle embeddings.
const CHUNK_FLOATS: usize = 8 << 20;
/// Most rows of an interpolation table (2 × 16 MB at d = 256); beyond, the embedding is exact.
const MAX_TABLE_ROWS: usize = 1 << 14;

/// An official frozen, geometry-derived entry, recomputed (not loaded), for writing into and
/// verifying against a checkpoint.
#[derive(Debug, Clone, PartialEq)]
pub struct FrozenTable {
    /// The official key relative to the module that reports it.
    pub key: String,
    /// Its shape.
    pub shape: Vec<usize>,
    /// Its values, row-major (integer tables as exact floats).
    pub values: Vec<f64>,
}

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
