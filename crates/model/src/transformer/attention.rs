//! The attention layers of the equivariant transformer (reference §4.3), post-norm, dropout none.
//!
//! One [`TransformerLayer`] type serves every block kind, because all of them hold the same
//! official parameters (`attention.attention.proj_{q,k,v}[,proj_p][,proj_eq]`,
//! `attention.{linear,norm}`, `output.{expand,squeeze,norm}`); the kind decides which forward is
//! valid:
//!
//! | kind | forward | query | key/value | output |
//! |---|---|---|---|---|
//! | `self` (SA) | [`TransformerLayer::forward_self`] | `(N, d)` | same + embedding `(N, N, d)` | `(N, d)` |
//! | `self_eq` (ESA) | [`TransformerLayer::forward_self_eq`] | `(A, N, d)` | same + embedding (+ eq `(A, N, N, e)`) | `(A, N, d)` |
//! | `cross` (CA) | [`TransformerLayer::forward_cross`] | `(N, d)` | `(M, d)` | `(N, d)` |
//! | `cross` (ICA) | [`TransformerLayer::forward_cross_equivariant_values`] | `(N, d)` | keys `(M, d)`, values `(A, M, d)` | `(A, N, d)` |
//! | `cross_a_soft` (ACA) | [`TransformerLayer::forward_anchor_soft`] | `(A, N, d)` | `(A, M, d)` | `(A, N, d)`, W `(A, A)` |
//! | `cross_r_soft` (RCA) | [`TransformerLayer::forward_rotation_soft`] | `(A, N, d)` | `(A, M, d)` | `(A, N, d)`, w `(1, G)` |
//!
//! Multi-head split: channel `h·c + j` is head `h`, channel `j` (c = d / H). Every layer ends with
//! `y = LN(x + linear(attn))` and the FFN `LN(y + squeeze(ReLU(expand(y))))`.
//!
//! The geometric terms are fused into the score computation, so the `(N, N, d)` projections
//! `proj_p(E)` and `proj_eq(EQ)` of the official code are never materialised:
//! `q·(W e + b) = (Wᵀq)·e + q·b`.

use crate::host::softmax_last;
use crate::layers::linear;
use crate::profile::matmul;
use burn::module::Module;
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::{relu, softplus};
use burn::tensor::{Device, Tensor, TensorData};

use super::anchors::AnchorTables;
use super::config::{BlockKind, PositiveMap};
use super::rpe_training::RpeAttentionOp;

/// The FFN `LN(x + squeeze(ReLU(expand(x))))` with a 2× hidden width (official `AttentionOutput`).
#[derive(Module, Debug)]
pub struct AttentionOutput {
    /// `d → 2d`.
    pub expand: Linear,
    /// `2d → d`.
    pub squeeze: Linear,
    /// LayerNorm over `d` (eps 1e-5).
    pub norm: LayerNorm,
}

impl AttentionOutput {
    /// A new FFN of width `d_model` on `device`.
    pub fn new(d_model: usize, device: &Device) -> Self {
        Self {
            expand: LinearConfig::new(d_model, 2 * d_model).init(device),
            squeeze: LinearConfig::new(2 * d_model, d_model).init(device),
            norm: LayerNormConfig::new(d_model).init(device),
        }
    }

    /// Applies the FFN to the last axis.
    ///
    /// # Shapes
    /// - input and output: `[..., d]`
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let hidden = linear(&self.squeeze, relu(linear(&self.expand, x.clone())));
        self.norm.forward(x + hidden)
    }
}

/// The eq → inv compression after RCA (official `RotCompressOutput`, reference §4.3 f):
/// `LN(max_a x + squeeze(ReLU(expand(flatten_{a,c} x))))` with flatten index `a·d + c`.
#[derive(Module, Debug)]
pub struct RotCompressOutput {
    /// `A·d → 2d`.
    pub expand: Linear,
    /// `2d → d`.
    pub squeeze: Linear,
    /// LayerNorm over `d`.
    pub norm: LayerNorm,
}

impl RotCompressOutput {
    /// A new compression for `num_anchors` anchors of width `d_model`.
    pub fn new(d_model: usize, num_anchors: usize, device: &Device) -> Self {
        Self {
            expand: LinearConfig::new(d_model * num_anchors, 2 * d_model).init(device),
            squeeze: LinearConfig::new(2 * d_model, d_model).init(device),
            norm: LayerNormConfig::new(d_model).init(device),
        }
    }

    /// Compresses equivariant features to invariant ones.
    ///
    /// # Shapes
    /// - `x`: `(A, N, d)`
    /// - output: `(N, d)`
    pub fn forward(&self, x: Tensor<3>) -> Tensor<2> {
        let [a, n, d] = x.dims();
        let max = x.clone().max_dim(0).reshape([n, d]);
        let flat = x.permute([1, 0, 2]).reshape([n, a * d]);
        let hidden = linear(&self.squeeze, relu(linear(&self.expand, flat)));
        self.norm.forward(max + hidden)
    }
}

/// The inner projections (official `attention.attention`: `RPEMultiHeadAttention`,
/// `MultiHeadAttention` or `MultiHeadAttentionEQ`).
#[derive(Module, Debug)]
pub struct MultiHeadProjections {
    /// Query projection `d → d`.
    pub proj_q: Linear,
    /// Key projection `d → d`.
    pub proj_k: Linear,
    /// Value projection `d → d`.
    pub proj_v: Linear,
    /// Geometric-embedding projection `d → d` (self-attention kinds only).
    pub proj_p: Option<Linear>,
    /// Equivariant-embedding projection `e → d` (ESA of SE3ET-E only).
    pub proj_eq: Option<Linear>,
    /// Number of heads `H`.
    pub num_heads: usize,
}

/// Attention with its output projection and post-norm (official `attention`: `linear`, `norm`).
#[derive(Module, Debug)]
pub struct AttentionLayer {
    /// The multi-head projections.
    pub attention: MultiHeadProjections,
    /// Output projection `d → d`.
    pub linear: Linear,
    /// LayerNorm of `x + linear(attn)`.
    pub norm: LayerNorm,
}

/// Settings of one [`TransformerLayer`].
#[derive(Debug, Clone, PartialEq)]
pub struct TransformerLayerConfig {
    /// Width `d`.
    pub d_model: usize,
    /// Heads `H` (`d` divisible by `H`).
    pub num_heads: usize,
    /// Which block this layer implements.
    pub kind: BlockKind,
    /// Width `e` of the equivariant embedding (0: no `proj_eq`); used by `self_eq` only.
    pub d_equiv_embed: usize,
    /// The non-negative map of the anchor/rotation-soft global weights.
    pub attn_r_positive: PositiveMap,
}

impl TransformerLayerConfig {
    /// Builds the layer with burn's default (random) initialisation.
    ///
    /// # Panics
    /// If `d_model` is not divisible by `num_heads` ([`super::TransformerConfig::validate`]
    /// rejects such configs with an error first).
    pub fn init(&self, device: &Device) -> TransformerLayer {
        assert!(
            self.num_heads > 0 && self.d_model.is_multiple_of(self.num_heads),
            "d_model {} not divisible by num_heads {}",
            self.d_model,
            self.num_heads
        );
        let d = self.d_model;
        let linear = |i, o| LinearConfig::new(i, o).init(device);
        let is_self = matches!(self.kind, BlockKind::SelfAttention | BlockKind::SelfEq);
        let has_eq = self.kind == BlockKind::SelfEq && self.d_equiv_embed > 0;
        let anchor_tables = matches!(
            self.kind,
            BlockKind::CrossAnchorSoft | BlockKind::CrossRotationSoft
        )
        .then(AnchorTables::octahedral);
        TransformerLayer {
            attention: AttentionLayer {
                attention: MultiHeadProjections {
                    proj_q: linear(d, d),
                    proj_k: linear(d, d),
                    proj_v: linear(d, d),
                    proj_p: is_self.then(|| linear(d, d)),
                    proj_eq: has_eq.then(|| linear(self.d_equiv_embed, d)),
                    num_heads: self.num_heads,
                },
                linear: linear(d, d),
                norm: LayerNormConfig::new(d).init(device),
            },
            output: AttentionOutput::new(d, device),
            kind: self.kind,
            attn_r_positive: self.attn_r_positive,
            anchor_tables,
        }
    }
}

/// One transformer block (official `RPETransformerLayer` or `TransformerLayer`).
#[derive(Module, Debug)]
pub struct TransformerLayer {
    /// Attention, output projection and post-norm.
    pub attention: AttentionLayer,
    /// The FFN.
    pub output: AttentionOutput,
    #[module(skip)]
    kind: BlockKind,
    #[module(skip)]
    attn_r_positive: PositiveMap,
    #[module(skip)]
    anchor_tables: Option<AnchorTables>,
}

/// `(L, N, d) → (L, H, N, c)`.
fn split_heads(x: Tensor<3>, num_heads: usize) -> Tensor<4> {
    let [l, n, d] = x.dims();
    x.reshape([l, n, num_heads, d / num_heads]).swap_dims(1, 2)
}

/// `(L, H, N, c) → (L, N, d)`.
fn merge_heads(x: Tensor<4>) -> Tensor<3> {
    let [l, h, n, c] = x.dims();
    x.swap_dims(1, 2).reshape([l, n, h * c])
}

/// Per-head view of a linear map applied on the query side: for burn's `[in, out]` weight with
/// output channel `h·c + j`, returns `(H, c, in)` so that `q_h · (W x)_h = (q_h W_h) · x`.
fn per_head_weight(layer: &Linear, num_heads: usize) -> Tensor<3> {
    let weight = layer.weight.val();
    let [d_in, d_out] = weight.dims();
    weight
        .reshape([d_in, num_heads, d_out / num_heads])
        .permute([1, 2, 0])
}

/// `Σ_j q[l, h, n, j] b[h·c + j]` for a linear layer's bias, `(L, H, N, 1)`.
fn query_dot_bias(q: &Tensor<4>, layer: &Linear) -> Option<Tensor<4>> {
    let [_, h, _, c] = q.dims();
    layer
        .bias
        .as_ref()
        .map(|bias| (q.clone() * bias.val().reshape([1, h, 1, c])).sum_dim(3))
}

/// The geometric score term `(q W_p)·E = q·proj_p(E) − q·b_p` of the RPE self-attention, without
/// materialising `proj_p(E)`: on the fused path by [`geometric_scores_fused`], else batched
/// over the query point `n` with composed ops.
///
/// # Shapes
/// - `q`: `(L, H, N, c)`; `proj_p` weight `(d, H·c)`; `embeddings`: `(N, M, d)`
/// - output: `(L, H, N, M)`
pub fn geometric_scores(q: &Tensor<4>, proj_p: &Linear, embeddings: &Tensor<3>) -> Tensor<4> {
    if crate::host::enabled(q) {
        return geometric_scores_fused(q, proj_p, embeddings);
    }
    let [l, h, n, c] = q.dims();
    let [_, m, d] = embeddings.dims();
    q.clone()
        .swap_dims(0, 1)
        .reshape([h, l * n, c])
        .matmul(per_head_weight(proj_p, h))
        .reshape([h, l, n, d])
        .permute([2, 1, 0, 3])
        .reshape([n, l * h, d])
        .matmul(embeddings.clone().swap_dims(1, 2))
        .reshape([n, l, h, m])
        .permute([1, 2, 0, 3])
}

/// The fused-kernel path of the geometric score term `(q W_p)·E` (without the bias term; see
/// [`crate::host`]): `qp = q W_pᵀ` per (head, anchor) by one GEMM each, then per query point `n`
/// one GEMM `qp[n] (H·L, d) × E[n]ᵀ (d, M)`, reading `E` in place.
///
/// # Shapes
/// - `q`: `(L, H, N, c)`; `proj_p` weight `(d, H·c)`; `embeddings`: `(N, M, d)`
/// - output: `(L, H, N, M)`
fn geometric_scores_fused(q: &Tensor<4>, proj_p: &Linear, embeddings: &Tensor<3>) -> Tensor<4> {
    use faer::MatRef;
    use rayon::prelude::*;
    let [l, h, n, c] = q.dims();
    let [_, m, d] = embeddings.dims();
    let device = q.device();
    let (q, weight, e) = (
        crate::host::HostView::new(q),
        crate::host::HostView::new(&proj_p.weight.val()),
        crate::host::HostView::new(embeddings),
    );
    let (q, weight, e) = (q.values(), weight.values(), e.values());
    crate::profile::gemm([n, c, d], true, h * l);
    crate::profile::gemm([h * l, d, m], true, n);
    // qp[h, l, n, i] = Σ_j q[l, h, n, j] W[i, h·c + j]
    let mut qp = crate::host::zeroed(h * l * n * d);
    qp.par_chunks_mut(n * d).enumerate().for_each(|(hl, out)| {
        let (head, anchor) = (hl / l, hl % l);
        let q_block = &q[(anchor * h + head) * n * c..][..n * c];
        let w_block = MatRef::from_row_major_slice_with_stride(&weight[head * c..], d, c, h * c);
        faer::linalg::matmul::matmul(
            faer::MatMut::from_row_major_slice_mut(out, n, d),
            faer::Accum::Replace,
            MatRef::from_row_major_slice(q_block, n, c),
            w_block.transpose(),
            1.0f32,
            faer::Par::Seq,
        );
    });
    // out[n, h, l, m] = Σ_i qp[h, l, n, i] E[n, m, i]
    let mut out = crate::host::zeroed(n * h * l * m);
    out.par_chunks_mut(h * l * m)
        .enumerate()
        .for_each(|(point, out)| {
            let lhs = MatRef::from_row_major_slice_with_stride(&qp[point * d..], h * l, d, n * d);
            let rhs = MatRef::from_column_major_slice(&e[point * m * d..][..m * d], d, m);
            faer::linalg::matmul::matmul(
                faer::MatMut::from_row_major_slice_mut(out, h * l, m),
                faer::Accum::Replace,
                lhs,
                rhs,
                1.0f32,
                faer::Par::Seq,
            );
        });
    crate::host::from_host(out, [n, h, l, m], &device).permute([2, 1, 0, 3])
}

impl TransformerLayer {
    /// The block kind this layer was built for.
    pub fn kind(&self) -> BlockKind {
        self.kind
    }

    fn projections(&self) -> &MultiHeadProjections {
        &self.attention.attention
    }

    /// `y = LN(x + linear(h))`, then the FFN.
    fn finish<const D: usize>(&self, x: Tensor<D>, hidden: Tensor<D>) -> Tensor<D> {
        let y = self
            .attention
            .norm
            .forward(x + linear(&self.attention.linear, hidden));
        self.output.forward(y)
    }

    /// Scaled scores of the relative-position self-attention (reference §4.3 a, b).
    ///
    /// # Shapes
    /// - `q`, `k`: `(L, H, N, c)`; `embeddings`: `(N, N, d)`; `equiv`: `(L, N, N, e)`
    /// - output: `(L, H, N, N)`
    fn rpe_scores(
        &self,
        q: Tensor<4>,
        k: Tensor<4>,
        embeddings: Tensor<3>,
        equiv: Option<Tensor<4>>,
    ) -> Tensor<4> {
        let projections = self.projections();
        let proj_p = projections
            .proj_p
            .as_ref()
            .expect("self-attention layer without proj_p");
        let [l, h, n, c] = q.dims();
        let [_, m, _] = embeddings.dims();
        let mut scores = matmul(q.clone(), k.swap_dims(2, 3));
        // q·proj_p(E) = (q W_p)·E + q·b_p.
        scores = scores + geometric_scores(&q, proj_p, &embeddings);
        if let Some(bias) = query_dot_bias(&q, proj_p) {
            scores = scores + bias;
        }
        if let Some(proj_eq) = &projections.proj_eq {
            let equiv = equiv.expect("ESA with proj_eq needs the equivariant embedding");
            let [_, _, _, e] = equiv.dims();
            // q·proj_eq(EQ) = (q W_eq)·EQ + q·b_eq, batched over (anchor, query point).
            let q_eq = q
                .clone()
                .swap_dims(0, 1)
                .reshape([h, l * n, c])
                .matmul(per_head_weight(proj_eq, h))
                .reshape([h, l, n, e])
                .permute([1, 2, 0, 3])
                .reshape([l * n, h, e]);
            let scores_eq = q_eq
                .matmul(equiv.reshape([l * n, m, e]).swap_dims(1, 2))
                .reshape([l, n, h, m])
                .swap_dims(1, 2);
            scores = scores + scores_eq;
            if let Some(bias) = query_dot_bias(&q, proj_eq) {
                scores = scores + bias;
            }
        }
        scores / (c as f64).sqrt()
    }

    /// RPE attention on `(L, N, d)` features, returning the attended features and the
    /// probabilities; on the fused training path (without `proj_eq`) one autodiff node
    /// ([`RpeAttentionOp`]) that does not return the probabilities.
    fn rpe_attention(
        &self,
        x: Tensor<3>,
        embeddings: Tensor<3>,
        equiv: Option<Tensor<4>>,
    ) -> (Tensor<3>, Option<Tensor<4>>) {
        let projections = self.projections();
        let h = projections.num_heads;
        let x_device = x.device();
        let q = linear(&projections.proj_q, x.clone());
        let k = linear(&projections.proj_k, x.clone());
        let v = linear(&projections.proj_v, x);
        if crate::host::trainable(&q) && projections.proj_eq.is_none() {
            let proj_p = projections
                .proj_p
                .as_ref()
                .expect("self-attention layer without proj_p");
            let [l, n, d] = q.dims();
            let [_, m, de] = embeddings.dims();
            let op = RpeAttentionOp {
                anchors: l,
                heads: h,
            };
            let rows = |x: Tensor<3>| x.reshape([l * n, d]);
            let bias = match &proj_p.bias {
                Some(bias) => bias.val().reshape([1, d]),
                None => Tensor::zeros([1, d], &x_device),
            };
            let inputs = [
                rows(q),
                rows(k),
                rows(v),
                embeddings.reshape([n * m, de]),
                proj_p.weight.val(),
                bias,
            ];
            let hidden = crate::backward::apply(op, inputs).reshape([l, n, d]);
            return (hidden, None);
        }
        let (q, k, v) = (split_heads(q, h), split_heads(k, h), split_heads(v, h));
        let probabilities = softmax_last(self.rpe_scores(q, k, embeddings, equiv));
        let hidden = merge_heads(matmul(probabilities.clone(), v));
        (hidden, Some(probabilities))
    }

    /// SA: GeoTransformer geometric self-attention on invariant features (reference §4.3 a).
    ///
    /// # Shapes
    /// - `x`: `(N, d)`; `embeddings`: `(N, N, d)`
    /// - output: `(N, d)` and the attention probabilities `(H, N, N)` (`None` on the fused
    ///   training path)
    ///
    /// # Panics
    /// If the layer is not a `self` layer (no `proj_p`).
    pub fn forward_self(
        &self,
        x: Tensor<2>,
        embeddings: Tensor<3>,
    ) -> (Tensor<2>, Option<Tensor<3>>) {
        let [n, d] = x.dims();
        let x3 = x.clone().reshape([1, n, d]);
        let (hidden, probabilities) = self.rpe_attention(x3, embeddings, None);
        let probabilities = probabilities.map(|p| {
            let [_, h, _, m] = p.dims();
            p.reshape([h, n, m])
        });
        (self.finish(x, hidden.reshape([n, d])), probabilities)
    }

    /// ESA: per-anchor geometric self-attention with shared weights, plus the `q·proj_eq(EQ)`
    /// term when the layer has `proj_eq` (reference §4.3 b).
    ///
    /// # Shapes
    /// - `x`: `(A, N, d)`; `embeddings`: `(N, N, d)`; `equiv`: `(A, N, N, e)`
    /// - output: `(A, N, d)` and the attention probabilities `(A, H, N, N)` (`None` on the
    ///   fused training path without `proj_eq`)
    ///
    /// # Panics
    /// If the layer is not a `self_eq` layer, or it has `proj_eq` and `equiv` is `None`.
    pub fn forward_self_eq(
        &self,
        x: Tensor<3>,
        embeddings: Tensor<3>,
        equiv: Option<Tensor<4>>,
    ) -> (Tensor<3>, Option<Tensor<4>>) {
        let (hidden, probabilities) = self.rpe_attention(x.clone(), embeddings, equiv);
        (self.finish(x, hidden), probabilities)
    }

    /// Softmax probabilities `(H, N, M)` of invariant cross-attention.
    fn cross_probabilities(&self, x0: Tensor<2>, x1: Tensor<2>) -> Tensor<3> {
        let projections = self.projections();
        let h = projections.num_heads;
        let [n, d] = x0.dims();
        let [m, _] = x1.dims();
        let c = d / h;
        let q = split_heads(linear(&projections.proj_q, x0).reshape([1, n, d]), h);
        let k = split_heads(linear(&projections.proj_k, x1).reshape([1, m, d]), h);
        let scores = matmul(q, k.swap_dims(2, 3)) / (c as f64).sqrt();
        softmax_last(scores).reshape([h, n, m])
    }

    /// CA: vanilla cross-attention (reference §4.3 c).
    ///
    /// # Shapes
    /// - `x0`: `(N, d)` queries; `x1`: `(M, d)` keys and values
    /// - output: `(N, d)` and the attention probabilities `(H, N, M)`
    pub fn forward_cross(&self, x0: Tensor<2>, x1: Tensor<2>) -> (Tensor<2>, Tensor<3>) {
        let projections = self.projections();
        let h = projections.num_heads;
        let [n, d] = x0.dims();
        let [m, _] = x1.dims();
        let probabilities = self.cross_probabilities(x0.clone(), x1.clone());
        let v = split_heads(linear(&projections.proj_v, x1).reshape([1, m, d]), h);
        let hidden = merge_heads(matmul(probabilities.clone().reshape([1, h, n, m]), v));
        (self.finish(x0, hidden.reshape([n, d])), probabilities)
    }

    /// ICA: invariant queries and keys, equivariant values (reference §4.3 c); the residual
    /// broadcasts the invariant query over the anchors.
    ///
    /// # Shapes
    /// - `x0`: `(N, d)`; `x1`: `(M, d)`; `values`: `(A, M, d)`
    /// - output: `(A, N, d)` and the attention probabilities `(H, N, M)`
    pub fn forward_cross_equivariant_values(
        &self,
        x0: Tensor<2>,
        x1: Tensor<2>,
        values: Tensor<3>,
    ) -> (Tensor<3>, Tensor<3>) {
        let projections = self.projections();
        let h = projections.num_heads;
        let [n, d] = x0.dims();
        let [a, m, _] = values.dims();
        let c = d / h;
        let probabilities = self.cross_probabilities(x0.clone(), x1);
        // Anchors ride along the value channels: (H, M, A·c), one matmul for all anchors.
        let v = linear(&projections.proj_v, values)
            .reshape([a, m, h, c])
            .permute([2, 1, 0, 3])
            .reshape([h, m, a * c]);
        let hidden = matmul(probabilities.clone(), v)
            .reshape([h, n, a, c])
            .permute([2, 1, 0, 3])
            .reshape([a, n, d]);
        let x0 = x0.reshape([1, n, d]).expand([a, n, d]);
        (self.finish(x0, hidden), probabilities)
    }

    /// Local scores `S (H, A·N, E·M)` (scaled), values `(H, E·M, c)` and the global anchor-pair
    /// affinities `G (A, E)` shared by ACA and RCA.
    fn anchor_pair_scores(
        &self,
        x0: Tensor<3>,
        x1: Tensor<3>,
    ) -> (Tensor<3>, Tensor<3>, Tensor<2>) {
        let projections = self.projections();
        let h = projections.num_heads;
        let [a, n, d] = x0.dims();
        let [e, m, _] = x1.dims();
        let c = d / h;
        let heads_first = |x: Tensor<3>, rows: usize, points: usize| {
            x.reshape([rows, points, h, c])
                .permute([2, 0, 1, 3])
                .reshape([h, rows * points, c])
        };
        let q = heads_first(linear(&projections.proj_q, x0), a, n);
        let k = heads_first(linear(&projections.proj_k, x1.clone()), e, m);
        let v = heads_first(linear(&projections.proj_v, x1), e, m);
        let scores = matmul(q, k.swap_dims(1, 2)) / (c as f64).sqrt();
        // The mean over heads comes before the non-negative map (reference §4.3 d).
        let mean_heads = scores.clone().mean_dim(0).reshape([a, n, e, m]);
        let positive = match self.attn_r_positive {
            PositiveMap::Square => mean_heads.square(),
            PositiveMap::Softplus => softplus(mean_heads, 1.0),
        };
        let affinity = positive.mean_dim(3).mean_dim(1).reshape([a, e]);
        (scores, v, affinity)
    }

    /// `h[a] = Σ_e W[a, e] Σ_m softmax_m(S[a, e])[n, m] v[e, m]`, merged to `(A, N, d)`.
    fn weighted_anchor_attention(
        scores: Tensor<3>,
        values: Tensor<3>,
        weights: Tensor<2>,
        num_anchors: usize,
    ) -> Tensor<3> {
        let [h, an, em] = scores.dims();
        let [_, _, c] = values.dims();
        let [_, e] = weights.dims();
        let (a, n, m) = (num_anchors, an / num_anchors, em / e);
        let probabilities = softmax_last(scores.reshape([h, an, e, m])).reshape([h, a, n, e, m]);
        let weighted = probabilities * weights.reshape([1, a, 1, e, 1]);
        matmul(weighted.reshape([h, an, em]), values)
            .reshape([h, a, n, c])
            .permute([1, 2, 0, 3])
            .reshape([a, n, h * c])
    }

    /// ACA: anchor-soft cross-attention (reference §4.3 d).
    ///
    /// # Shapes
    /// - `x0`: `(A, N, d)` queries; `x1`: `(A, M, d)` keys and values
    /// - output: `(A, N, d)` and the global anchor weights `W (A, A)` (rows sum to 1)
    pub fn forward_anchor_soft(&self, x0: Tensor<3>, x1: Tensor<3>) -> (Tensor<3>, Tensor<2>) {
        let [a, _, _] = x0.dims();
        let (scores, values, affinity) = self.anchor_pair_scores(x0.clone(), x1);
        let weights = affinity.clone() / affinity.sum_dim(1);
        let hidden = Self::weighted_anchor_attention(scores, values, weights.clone(), a);
        (self.finish(x0, hidden), weights)
    }

    /// Rotation-soft weights `w (1, G)` from anchor-pair affinities `G (A, E)`:
    /// `ρ[r] = mean_a G[a, π_r(a)]`, `w = ρ / Σρ`.
    fn rotation_weights(&self, affinity: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let tables = self
            .anchor_tables
            .as_ref()
            .expect("rotation-soft layer without anchor tables");
        let [a, e] = affinity.dims();
        let mask = Tensor::<2>::from_data(
            TensorData::new(
                tables.rotation_anchor_pair_mask(),
                [tables.num_rotations(), a * e],
            ),
            &affinity.device(),
        );
        let rho = affinity
            .reshape([1, a * e])
            .matmul(mask.clone().transpose())
            / a as f64;
        let weights = rho.clone() / rho.sum_dim(1);
        (weights, mask)
    }

    /// RCA: rotation-soft cross-attention over the `G` anchor permutations (reference §4.3 e).
    ///
    /// Computed exactly as `Σ_r w[r] softmax(S[a, π_r(a)]) v[π_r(a)]`, folded into anchor-pair
    /// weights `W[a, e] = Σ_{r: π_r(a) = e} w[r]` so that no `(G, A, H, N, M)` tensor exists.
    ///
    /// # Shapes
    /// - `x0`: `(A, N, d)` queries; `x1`: `(A, M, d)` keys and values
    /// - output: `(A, N, d)` and the rotation weights `w (1, G)` (summing to 1)
    ///
    /// # Panics
    /// If the layer is not a `cross_r_soft` layer.
    pub fn forward_rotation_soft(&self, x0: Tensor<3>, x1: Tensor<3>) -> (Tensor<3>, Tensor<2>) {
        let [a, _, _] = x0.dims();
        let (scores, values, affinity) = self.anchor_pair_scores(x0.clone(), x1);
        let (rotation_weights, anchor_pair_weights) = self.rotation_pair_weights(affinity);
        let hidden = Self::weighted_anchor_attention(scores, values, anchor_pair_weights, a);
        (self.finish(x0, hidden), rotation_weights)
    }

    /// `(w (1, G), W (A, A))` of RCA from the affinities.
    fn rotation_pair_weights(&self, affinity: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let [a, e] = affinity.dims();
        let (weights, mask) = self.rotation_weights(affinity);
        let pair = weights.clone().matmul(mask).reshape([a, e]);
        (weights, pair)
    }
}

/// Aligns equivariant features to the query frame of an RCA call (official `eq2inv_soft`, align
/// mode '0'): `f_aligned[a] = Σ_r w[r] f[π_r(a)]`.
///
/// # Shapes
/// - `features`: `(A, M, d)`; `rotation_weights`: `(1, G)`
/// - output: `(A, M, d)`
pub fn align_by_rotation_weights(
    features: Tensor<3>,
    rotation_weights: Tensor<2>,
    tables: &AnchorTables,
) -> Tensor<3> {
    let [a, m, d] = features.dims();
    let mask = Tensor::<2>::from_data(
        TensorData::new(
            tables.rotation_anchor_pair_mask(),
            [tables.num_rotations(), a * a],
        ),
        &features.device(),
    );
    let pair = rotation_weights.matmul(mask).reshape([a, a]);
    pair.matmul(features.reshape([a, m * d])).reshape([a, m, d])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{DeterministicParams, tensor_values, uniform_values};
    use burn::module::Param;

    /// `Σ R ⊙ hidden` of the RPE attention core and its gradients with respect to the input
    /// features `x`, the embedding `E` and `proj_p`'s weight, on the current path.
    fn core_gradients(
        layer: &TransformerLayer,
        [x, e, w]: [&[f32]; 3],
        shape @ [l, n, d]: [usize; 3],
        r: &[f32],
    ) -> (f64, [Vec<f32>; 3]) {
        let device = Device::flex().autodiff();
        fn leaf<const D: usize>(values: &[f32], dims: [usize; D], device: &Device) -> Tensor<D> {
            Tensor::from_data(TensorData::new(values.to_vec(), dims), device).require_grad()
        }
        let x = leaf(x, shape, &device);
        let e = leaf(e, [n, n, d], &device);
        let w = leaf(w, [d, d], &device);
        let mut layer = layer.clone();
        layer
            .attention
            .attention
            .proj_p
            .as_mut()
            .expect("proj_p")
            .weight = Param::from_tensor(w.clone());
        let (hidden, _) = layer.rpe_attention(x.clone(), e.clone(), None);
        let r = Tensor::<1>::from_data(TensorData::new(r.to_vec(), [l * n * d]), &device);
        let loss = (hidden.reshape([l * n * d]) * r).sum();
        let value = f64::from(tensor_values(&loss)[0]);
        let grads = loss.backward();
        let grad = |t: Tensor<2>| tensor_values(&t);
        (
            value,
            [
                grad(x.grad(&grads).expect("dx").reshape([l * n, d])),
                grad(e.grad(&grads).expect("dE").reshape([n * n, d])),
                grad(w.grad(&grads).expect("dW")),
            ],
        )
    }

    /// The fused RPE attention node (SA: one anchor, ESA: six) against the composed twin's
    /// autodiff and against central differences of the fused forward.
    #[test]
    fn fused_rpe_attention_gradients_match_the_composed_twin_and_central_differences() {
        let (d, n) = (8, 5);
        for (kind, l, seed) in [(BlockKind::SelfAttention, 1, 1), (BlockKind::SelfEq, 6, 2)] {
            let layer = TransformerLayerConfig {
                d_model: d,
                num_heads: 2,
                kind,
                d_equiv_embed: 0,
                attn_r_positive: PositiveMap::Square,
            }
            .init(&Device::flex().autodiff())
            .map(&mut DeterministicParams {
                seed,
                stride: 104_729,
            });
            let values = |count: usize, s: u64| -> Vec<f32> {
                uniform_values(count, seed * 10 + s)
                    .into_iter()
                    .map(|v| v as f32)
                    .collect()
            };
            let (x, e, w, r) = (
                values(l * n * d, 1),
                values(n * n * d, 2),
                values(d * d, 3),
                values(l * n * d, 4),
            );
            let shape = [l, n, d];
            let (_, fused) = core_gradients(&layer, [&x, &e, &w], shape, &r);
            let (_, composed) =
                crate::host::composed(|| core_gradients(&layer, [&x, &e, &w], shape, &r));
            for (input, (f, c)) in ["x", "E", "W_p"].iter().zip(fused.iter().zip(&composed)) {
                let scale = c.iter().fold(0.0f32, |m, v| m.max(v.abs()));
                assert!(scale > 1e-4, "{kind:?} d/d{input}: the gradient vanishes");
                for (k, (a, b)) in f.iter().zip(c).enumerate() {
                    assert!(
                        (a - b).abs() <= 1e-4 * scale,
                        "{kind:?} d/d{input}[{k}]: fused {a}, composed {b}"
                    );
                }
            }
            let step = 1e-2f32;
            for (i, analytic) in fused.iter().enumerate() {
                let scale = analytic.iter().fold(0.0f32, |m, v| m.max(v.abs()));
                for k in (0..analytic.len()).step_by(7) {
                    let mut inputs = [x.clone(), e.clone(), w.clone()];
                    let at = |inputs: &[Vec<f32>; 3]| {
                        let [x, e, w] = inputs;
                        core_gradients(&layer, [x, e, w], shape, &r).0
                    };
                    inputs[i][k] += step;
                    let plus = at(&inputs);
                    inputs[i][k] -= 2.0 * step;
                    let minus = at(&inputs);
                    let numeric = ((plus - minus) / (2.0 * f64::from(step))) as f32;
                    assert!(
                        (numeric - analytic[k]).abs() <= 3e-3 * scale + 1e-4,
                        "{kind:?} input {i}[{k}]: analytic {}, numeric {numeric}",
                        analytic[k]
                    );
                }
            }
        }
    }
}
