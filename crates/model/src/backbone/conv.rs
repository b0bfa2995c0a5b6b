//! The quotient-space kernel-point convolution `KPConvInterSO3` (reference §3.4) and its block.

use burn::module::Param;
use burn::prelude::*;
use burn::tensor::{Distribution, Int, TensorData};
use serde::{Deserialize, Serialize};

use super::geometry::ConvGeometry;
use super::host::{CHUNK_FLOATS, convolve};
use super::tables::{
    NUM_ANCHORS, NUM_JOINT_ORBITS, NUM_KERNEL_ORBITS, NUM_KERNEL_POINTS, WeightRows,
};
use crate::host::HostView;

/// Up to this many input channels the fused path multiplies the gathered features by the
/// expanded weight instead: for the first layer (Cin = 1) the irrep features are mostly loop
/// overhead.
const EXPANDED_MAX_IN_DIM: usize = 4;

/// How the convolution weight is parametrised (reference §3.4; derivation in `tables`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WeightParametrization {
    /// Weights tied over the 27 joint C4 orbits of (kernel point, anchor) pairs: a
    /// `(27, 1, Cin, Cout)` parameter; the convolution is exactly equivariant at every depth.
    #[default]
    Equivariant,
    /// The official `(6, 6, Cin, Cout)` layout, `W_g[k, a, r] = W[o(r, k), beta(a, r)]`: loads
    /// official checkpoints, but is equivariant only for anchor-constant input (the first layer).
    Reference,
}

impl WeightParametrization {
    /// The weight shape for `in_dim -> out_dim`.
    pub fn weight_shape(self, in_dim: usize, out_dim: usize) -> [usize; 4] {
        match self {
            Self::Equivariant => [NUM_JOINT_ORBITS, 1, in_dim, out_dim],
            Self::Reference => [NUM_KERNEL_ORBITS, NUM_ANCHORS, in_dim, out_dim],
        }
    }

    fn weight_rows(self) -> WeightRows {
        match self {
            Self::Equivariant => WeightRows::equivariant(),
            Self::Reference => WeightRows::reference(),
        }
    }
}

/// Configuration of [`KpConvInterSo3`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KpConvInterSo3Config {
    /// Input channels per anchor.
    pub in_dim: usize,
    /// Output channels per anchor.
    pub out_dim: usize,
    /// Weight parametrisation.
    pub parametrization: WeightParametrization,
}

impl KpConvInterSo3Config {
    /// Builds the convolution with kaiming-uniform (a = √5) weights, as `torch.nn.init` computes
    /// them for the official 4-D weight: bound `1 / sqrt(6 · Cin · Cout)` (fan-in = dim 1 × the
    /// trailing dims); the `Equivariant` weight uses the same bound.
    pub fn init(&self, device: &Device) -> KpConvInterSo3 {
        let shape = self.parametrization.weight_shape(self.in_dim, self.out_dim);
        let bound = 1.0 / ((NUM_ANCHORS * self.in_dim * self.out_dim) as f64).sqrt();
        let weights = Tensor::random(shape, Distribution::Uniform(-bound, bound), device);
        KpConvInterSo3::from_weights(weights, self.parametrization)
    }
}

/// `KPConvInterSO3`: influence-weighted neighbour gather, then one GEMM per chunk of queries
/// against the expanded weight `W_g[k, a, r] = W[w(r, k, a)]`, gathered once per forward; on the
/// fused CPU path ([`crate::host`]) in the irrep basis of the anchors ([`super::irreps`]).
#[derive(Module, Debug)]
pub struct KpConvInterSo3 {
    /// The weight: `(6, 6, Cin, Cout)` (`Reference`) or `(27, 1, Cin, Cout)` (`Equivariant`).
    pub weights: Param<Tensor<4>>,
    /// Which parametrisation `weights` follows.
    #[module(skip)]
    pub parametrization: WeightParametrization,
    /// The weight row of every (kernel point, input anchor, output anchor).
    #[module(skip)]
    weight_rows: WeightRows,
}

impl KpConvInterSo3 {
    /// Wraps a weight tensor (for loading or tests).
    ///
    /// # Panics
    /// Panics if the weight's first two dims do not match the parametrisation.
    pub fn from_weights(weights: Tensor<4>, parametrization: WeightParametrization) -> Self {
        let [rows, anchors, _, _] = weights.dims();
        let expected = parametrization.weight_shape(1, 1);
        assert_eq!(
            [rows, anchors],
            [expected[0], expected[1]],
            "weight shape does not fit {parametrization:?}"
        );
        Self {
            weights: Param::from_tensor(weights),
            parametrization,
            weight_rows: parametrization.weight_rows(),
        }
    }

    /// Input channels per anchor.
    pub fn in_dim(&self) -> usize {
        self.weights.dims()[2]
    }

    /// Output channels per anchor.
    pub fn out_dim(&self) -> usize {
        self.weights.dims()[3]
    }

    /// The expanded weight `W_g`, rows `(k, a, c)`, columns `(r, d)`, gathered from the
    /// parameter by a differentiable row select.
    ///
    /// # Shapes
    /// Returns `(15 · 6 · Cin, 6 · Cout)`.
    fn expanded_weight(&self) -> Tensor<2> {
        let [r0, r1, cin, cout] = self.weights.dims();
        let (k, a) = (NUM_KERNEL_POINTS, NUM_ANCHORS);
        let index: Vec<i64> = self.weight_rows.rows.iter().map(|&w| w as i64).collect();
        let index = Tensor::<1, Int>::from_data(
            TensorData::new(index, [k * a * a]),
            &self.weights.device(),
        );
        // (k, a, r, c, d) -> (k, a, c, r, d)
        self.weights
            .val()
            .reshape([r0 * r1, cin * cout])
            .select(0, index)
            .reshape([k * a, a, cin, cout])
            .swap_dims(1, 2)
            .reshape([k * a * cin, a * cout])
    }

    /// Applies the convolution (reference §3.4): `out[p, r] = sum_{k, a} F[p, k, a] W_g[k, a, r]`
    /// with `F[p, k, a] = sum_j h[p, j, k] x[nb[p, j], a]`.
    ///
    /// # Shapes
    /// - `x`: `(S, 6, Cin)` support features;
    /// - returns `(P, 6, Cout)`.
    ///
    /// # Panics
    /// Panics if `x` does not have `S` rows, 6 anchors and `Cin` channels.
    pub fn forward(&self, x: Tensor<3>, geometry: &ConvGeometry) -> Tensor<3> {
        let [s, a, cin] = x.dims();
        assert_eq!(
            [s, a, cin],
            [geometry.num_support, NUM_ANCHORS, self.in_dim()],
            "conv input shape"
        );
        if crate::host::enabled(&x) || crate::host::trainable(&x) {
            return self.forward_fused(x, geometry);
        }
        let device = x.device();
        let cout = self.out_dim();
        let n = geometry.num_neighbors;
        // Sentinel row: zero features (the support point at 1e6 has zero influence anyway).
        let x_pad = Tensor::cat(
            vec![
                x.reshape([s, a * cin]),
                Tensor::zeros([1, a * cin], &device),
            ],
            0,
        );
        let weight = self.expanded_weight();
        let chunk = (CHUNK_FLOATS / (n * a * cin)).max(1);
        let mut outputs = Vec::new();
        let mut start = 0;
        while start < geometry.num_queries {
            let end = (start + chunk).min(geometry.num_queries);
            let pc = end - start;
            let idx = geometry.indices().slice(start * n..end * n);
            let gathered = x_pad.clone().select(0, idx).reshape([pc, n, a * cin]);
            let h_t = geometry.influence_t().slice(start..end);
            // (P, 15, n) x (P, n, 6 Cin) -> F[p, (k, a, c)].
            let f = h_t
                .matmul(gathered)
                .reshape([pc, NUM_KERNEL_POINTS * a * cin]);
            outputs.push(f.matmul(weight.clone()).reshape([pc, a, cout]));
            start = end;
        }
        Tensor::cat(outputs, 0)
    }

    /// The fused-kernel path of [`Self::forward`] (see [`crate::host`]): for a few input
    /// channels, the gathered features times the expanded weight ([`super::host::convolve_expanded`]);
    /// otherwise the same map in the irrep basis of the anchors ([`super::irreps`]: per query and
    /// input channel 60 GEMM rows for `Equivariant`, 98 for `Reference`, against the 6 · 90 of
    /// `W_g`). On the training path ([`crate::host::trainable`]) each runs as one autodiff node
    /// with a hand-written backward ([`super::backward::conv`], [`super::irrep_conv::conv`]).
    ///
    /// # Shapes
    /// As [`Self::forward`].
    fn forward_fused(&self, x: Tensor<3>, geometry: &ConvGeometry) -> Tensor<3> {
        let cin = self.in_dim();
        let device = x.device();
        let shape = [geometry.num_queries, NUM_ANCHORS, self.out_dim()];
        if cin <= EXPANDED_MAX_IN_DIM {
            let weight = self.expanded_weight();
            if crate::host::trainable(&x) {
                return super::backward::conv(x, weight, geometry);
            }
            let (x, weight) = (HostView::new(&x), HostView::new(&weight));
            let out = convolve(x.values(), cin, weight.values(), geometry);
            return crate::host::from_host(out, shape, &device);
        }
        let basis = match self.parametrization {
            WeightParametrization::Equivariant => super::irreps::equivariant_basis(),
            WeightParametrization::Reference => super::irreps::reference_basis(),
        };
        let [r0, r1, _, cout] = self.weights.dims();
        let weight = self.weights.val().reshape([r0 * r1 * cin, cout]);
        if crate::host::trainable(&x) {
            return super::irrep_conv::conv(x, weight, basis, geometry);
        }
        let (x, weight) = (HostView::new(&x), HostView::new(&weight));
        let out = super::irrep_conv::convolve(x.values(), cin, weight.values(), geometry, basis);
        crate::host::from_host(out, shape, &device)
    }
}
