//! The fixed (gradient-free) geometry of one convolution call: neighbour indices and kernel-point
//! influences, computed in plain Rust with rayon and uploaded once (reference §3.2, §3.4).

use std::sync::{Arc, OnceLock};

use burn::prelude::*;
use burn::tensor::{Int, TensorData};
use rayon::prelude::*;

use super::tables::{NUM_KERNEL_POINTS, kernel_points_f32};
use crate::ModelError;

/// A row-major neighbour table: `num_rows` query points times `num_cols` support indices, padded
/// with `sentinel` (the number of support points).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NeighborIndices {
    /// Number of query points.
    pub num_rows: usize,
    /// Neighbours per query (the truncation limit).
    pub num_cols: usize,
    /// Support indices, row-major, `num_rows * num_cols` long.
    pub indices: Vec<usize>,
    /// The padding value, equal to the number of support points.
    pub sentinel: usize,
}

impl NeighborIndices {
    /// Checks the table against the number of query and support points.
    ///
    /// # Errors
    /// [`ModelError::InvalidInput`] when the shape is inconsistent or an index is out of range.
    pub fn validate(
        &self,
        what: &str,
        num_queries: usize,
        num_support: usize,
    ) -> Result<(), ModelError> {
        if self.num_rows != num_queries || self.indices.len() != self.num_rows * self.num_cols {
            return Err(ModelError::InvalidInput(format!(
                "{what}: table is {}x{} with {} entries, expected {num_queries} rows",
                self.num_rows,
                self.num_cols,
                self.indices.len()
            )));
        }
        if self.num_cols == 0 {
            return Err(ModelError::InvalidInput(format!(
                "{what}: table has no columns"
            )));
        }
        if self.sentinel != num_support {
            return Err(ModelError::InvalidInput(format!(
                "{what}: sentinel {} differs from the number of support points {num_support}",
                self.sentinel
            )));
        }
        if let Some(bad) = self.indices.iter().find(|&&i| i > num_support) {
            return Err(ModelError::InvalidInput(format!(
                "{what}: index {bad} out of range (support has {num_support} points)"
            )));
        }
        Ok(())
    }

    /// The first column (the nearest support point of every query).
    pub fn first_column(&self) -> Vec<usize> {
        self.indices
            .chunks(self.num_cols)
            .map(|row| row[0])
            .collect()
    }
}

/// Neighbour indices and kernel influences of one convolution call, kept on the host (the
/// fused kernels read them there; shared, so that a training op's backward keeps them at no
/// cost) and uploaded as tensors once, on first use by the composed path.
///
/// # Shapes
/// - `neighbors`: `(P * n)` flat support indices, sentinel `S` for padding;
/// - `influence`: `(P, 15, n)` row-major, `h[p, j, k]` transposed.
#[derive(Debug, Clone)]
pub struct ConvGeometry {
    /// Number of query points `P`.
    pub num_queries: usize,
    /// Neighbours per query `n`.
    pub num_neighbors: usize,
    /// Number of support points `S` (the sentinel value).
    pub num_support: usize,
    /// Flat neighbour indices into the zero-padded support features.
    pub neighbors: Arc<[usize]>,
    /// Transposed influences `h[p, k, j]`, row-major.
    pub influence: Arc<[f32]>,
    device: Device,
    tensors: OnceLock<(Tensor<1, Int>, Tensor<3>)>,
}

impl ConvGeometry {
    /// Computes the linear kernel influence `h = max(0, 1 - |(s_j - q_p) - kappa_k| / sigma)` with
    /// `kappa = 0.7 · radius · unit kernel points` (reference §3.2); sentinel neighbours get zero.
    ///
    /// # Errors
    /// [`ModelError::InvalidInput`] when the table does not fit the point sets or a point is not
    /// finite.
    pub fn new(
        query_points: &[[f32; 3]],
        support_points: &[[f32; 3]],
        neighbors: &NeighborIndices,
        radius: f64,
        sigma: f64,
        device: &Device,
    ) -> Result<Self, ModelError> {
        neighbors.validate(
            "convolution neighbours",
            query_points.len(),
            support_points.len(),
        )?;
        if let Some(p) = query_points
            .iter()
            .chain(support_points)
            .find(|p| p.iter().any(|c| !c.is_finite()))
        {
            return Err(ModelError::InvalidInput(format!(
                "point {p:?} is not finite"
            )));
        }
        if !(radius > 0.0 && sigma > 0.0) {
            return Err(ModelError::Config(format!(
                "radius {radius} and sigma {sigma} must be positive"
            )));
        }
        let n = neighbors.num_cols;
        let kernel = kernel_points_f32(radius);
        let sigma = sigma as f32;
        let mut influence = vec![0.0f32; query_points.len() * NUM_KERNEL_POINTS * n];
        // Per query, the offsets to its neighbours first, then one contiguous pass per kernel
        // point over them, which vectorises; a sentinel's offset is far outside every kernel
        // point's reach, so its influence is exactly 0.
        let far = [f32::MAX.sqrt() / 4.0; 3];
        influence
            .par_chunks_mut(NUM_KERNEL_POINTS * n)
            .zip(neighbors.indices.par_chunks(n))
            .zip(query_points.par_iter())
            .for_each_init(
                || vec![[0.0f32; 3]; n],
                |offsets, ((out, row), q)| {
                    for (d, &s) in offsets.iter_mut().zip(row) {
                        *d = support_points
                            .get(s)
                            .map_or(far, |sp| [sp[0] - q[0], sp[1] - q[1], sp[2] - q[2]]);
                    }
                    for (out, kp) in out.chunks_exact_mut(n).zip(&kernel) {
                        for (h, d) in out.iter_mut().zip(offsets.iter()) {
                            let (x, y, z) = (d[0] - kp[0], d[1] - kp[1], d[2] - kp[2]);
                            let dist = (x * x + y * y + z * z).sqrt();
                            *h = (1.0 - dist / sigma).max(0.0);
                        }
                    }
                },
            );
        Ok(Self {
            num_queries: query_points.len(),
            num_neighbors: n,
            num_support: support_points.len(),
            neighbors: neighbors.indices.as_slice().into(),
            influence: influence.into(),
            device: device.clone(),
            tensors: OnceLock::new(),
        })
    }

    fn tensors(&self) -> &(Tensor<1, Int>, Tensor<3>) {
        self.tensors.get_or_init(|| {
            let indices: Vec<i64> = self.neighbors.iter().map(|&i| i as i64).collect();
            (
                Tensor::from_data(
                    TensorData::new(indices, [self.neighbors.len()]),
                    &self.device,
                ),
                Tensor::from_data(
                    TensorData::new(
                        self.influence.to_vec(),
                        [self.num_queries, NUM_KERNEL_POINTS, self.num_neighbors],
                    ),
                    &self.device,
                ),
            )
        })
    }

    /// The flat neighbour indices as a tensor.
    ///
    /// # Shapes
    /// `(P * n)`.
    pub fn indices(&self) -> Tensor<1, Int> {
        self.tensors().0.clone()
    }

    /// The transposed influences as a tensor.
    ///
    /// # Shapes
    /// `(P, 15, n)`.
    pub fn influence_t(&self) -> Tensor<3> {
        self.tensors().1.clone()
    }

    /// The device the tensors live on.
    pub fn device(&self) -> &Device {
        &self.device
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn influences_are_the_kernel_formula_per_neighbour_and_zero_for_the_sentinel() {
        let values = crate::test_util::uniform_values(150, 7);
        let support: Vec<[f32; 3]> = values
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]].map(|v| ((v + 1.0) * 0.1) as f32))
            .collect();
        let queries = support[..20].to_vec();
        let n = 9;
        let neighbors = NeighborIndices {
            num_rows: queries.len(),
            num_cols: n,
            // Every fifth entry is the sentinel (50).
            indices: (0..queries.len() * n)
                .map(|i| if i % 5 == 0 { 50 } else { (i * 7) % 50 })
                .collect(),
            sentinel: 50,
        };
        let (radius, sigma) = (0.1, 0.06);
        let geometry = ConvGeometry::new(
            &queries,
            &support,
            &neighbors,
            radius,
            sigma,
            &Device::flex(),
        )
        .unwrap();
        let kernel = kernel_points_f32(radius);
        for (p, q) in queries.iter().enumerate() {
            for j in 0..n {
                let s = neighbors.indices[p * n + j];
                for (k, kp) in kernel.iter().enumerate() {
                    let expected = support.get(s).map_or(0.0, |sp| {
                        let (x, y, z) = (
                            sp[0] - q[0] - kp[0],
                            sp[1] - q[1] - kp[1],
                            sp[2] - q[2] - kp[2],
                        );
                        (1.0 - (x * x + y * y + z * z).sqrt() / sigma as f32).max(0.0)
                    });
                    let got = geometry.influence[(p * NUM_KERNEL_POINTS + k) * n + j];
                    assert_eq!(
                        got.to_bits(),
                        expected.to_bits(),
                        "query {p}, neighbour {j}, kernel point {k}"
                    );
                }
            }
        }
        assert!(geometry.influence.iter().any(|&h| h > 0.0));
    }
}
