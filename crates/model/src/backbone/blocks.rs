//! The E2PN blocks (reference §3.5): GroupNorm over (channels, anchors, points), LeakyReLU(0.1),
//! the unary, simple and ResNet-bottleneck blocks, max pooling and nearest upsampling.

use burn::module::Param;
use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::Int;

use super::conv::{KpConvInterSo3, KpConvInterSo3Config, WeightParametrization};
use super::geometry::ConvGeometry;
use crate::profile::span;

pub use super::host::GROUP_NORM_EPS;
/// Negative slope of every LeakyReLU in the backbone.
pub const LEAKY_RELU_SLOPE: f64 = 0.1;

/// LeakyReLU with slope 0.1.
pub fn leaky_relu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    burn::tensor::activation::leaky_relu(x, LEAKY_RELU_SLOPE)
}

/// The affine parameters of one `nn.GroupNorm` (state-dict `norm.weight`, `norm.bias`).
#[derive(Module, Debug)]
pub struct GroupNormParams {
    /// Per-channel scale.
    pub weight: Param<Tensor<1>>,
    /// Per-channel shift.
    pub bias: Param<Tensor<1>>,
}

impl GroupNormParams {
    fn new(channels: usize, device: &Device) -> Self {
        Self {
            weight: Param::from_tensor(Tensor::ones([channels], device)),
            bias: Param::from_tensor(Tensor::zeros([channels], device)),
        }
    }
}

/// Normalises `(M, C)` rows with statistics per channel group over all M rows, then applies
/// LeakyReLU(0.1) when `leaky`.
///
/// # Shapes
/// `x`: `(M, C)` -> `(M, C)`; `C` divisible by `num_groups`.
fn group_norm_rows(
    x: Tensor<2>,
    params: &GroupNormParams,
    num_groups: usize,
    leaky: bool,
) -> Tensor<2> {
    let [m, c] = x.dims();
    if crate::host::trainable(&x) {
        let slope = leaky.then_some(LEAKY_RELU_SLOPE as f32);
        return super::backward::group_norm(
            x,
            [params.weight.val(), params.bias.val()],
            num_groups,
            slope,
        );
    }
    if crate::host::enabled(&x) {
        use crate::host::HostView;
        let (weight, bias) = (
            HostView::new(&params.weight.val()),
            HostView::new(&params.bias.val()),
        );
        return crate::host::in_place(x, |x| {
            super::host::group_norm(
                x,
                weight.values(),
                bias.values(),
                num_groups,
                GROUP_NORM_EPS,
                leaky.then_some(LEAKY_RELU_SLOPE as f32),
            );
        });
    }
    let grouped = x.reshape([m, num_groups, c / num_groups]);
    let mean = grouped.clone().mean_dim(2).mean_dim(0);
    let centred = grouped - mean;
    let var = centred.clone().square().mean_dim(2).mean_dim(0);
    let normalised = (centred / (var + GROUP_NORM_EPS).sqrt()).reshape([m, c]);
    let y = normalised * params.weight.val().reshape([1, c]) + params.bias.val().reshape([1, c]);
    if leaky { leaky_relu(y) } else { y }
}

/// `GroupNormEPN`: GroupNorm of `(N, A, C)` features with statistics over `C/G` channels × all
/// anchors × all points of the stacked clouds (the official `(1, C, A, N)` reshape; eps 1e-5,
/// affine).
#[derive(Module, Debug)]
pub struct GroupNormEpn {
    /// The affine parameters (`norm.norm.*`).
    pub norm: GroupNormParams,
    /// Number of groups.
    pub num_groups: usize,
}

impl GroupNormEpn {
    /// Builds a GroupNorm with unit scale and zero shift.
    ///
    /// # Panics
    /// Panics if `channels` is not divisible by `num_groups`.
    pub fn new(num_groups: usize, channels: usize, device: &Device) -> Self {
        assert!(
            num_groups > 0 && channels.is_multiple_of(num_groups),
            "{channels} channels in {num_groups} groups"
        );
        Self {
            norm: GroupNormParams::new(channels, device),
            num_groups,
        }
    }

    /// Normalises equivariant features.
    ///
    /// # Shapes
    /// `x`: `(N, A, C)` -> `(N, A, C)`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.forward_rows(x, false)
    }

    /// [`Self::forward`] followed by LeakyReLU(0.1), fused on the host path.
    ///
    /// # Shapes
    /// `x`: `(N, A, C)` -> `(N, A, C)`.
    pub fn forward_leaky(&self, x: Tensor<3>) -> Tensor<3> {
        self.forward_rows(x, true)
    }

    fn forward_rows(&self, x: Tensor<3>, leaky: bool) -> Tensor<3> {
        let [n, a, c] = x.dims();
        group_norm_rows(x.reshape([n * a, c]), &self.norm, self.num_groups, leaky)
            .reshape([n, a, c])
    }

    /// Normalises invariant features (the kpconv `GroupNorm`, statistics over `C/G` × all points),
    /// then LeakyReLU(0.1) when `leaky`.
    ///
    /// # Shapes
    /// `x`: `(N, C)` -> `(N, C)`.
    pub fn forward_invariant(&self, x: Tensor<2>, leaky: bool) -> Tensor<2> {
        group_norm_rows(x, &self.norm, self.num_groups, leaky)
    }
}

/// `UnaryBlockEPN`: `Linear` per (point, anchor) -> `GroupNormEPN` -> LeakyReLU unless `no_relu`.
#[derive(Module, Debug)]
pub struct UnaryBlockEpn {
    /// The linear layer (`mlp`).
    pub mlp: Linear,
    /// The normalisation (`norm`).
    pub norm: GroupNormEpn,
    /// Whether the activation is skipped.
    pub no_relu: bool,
}

impl UnaryBlockEpn {
    /// Builds the block with PyTorch's default `nn.Linear` init.
    pub fn new(
        in_dim: usize,
        out_dim: usize,
        group_norm: usize,
        no_relu: bool,
        device: &Device,
    ) -> Self {
        Self {
            mlp: LinearConfig::new(in_dim, out_dim).init(device),
            norm: GroupNormEpn::new(group_norm, out_dim, device),
            no_relu,
        }
    }

    /// # Shapes
    /// `x`: `(N, A, Cin)` -> `(N, A, Cout)`.
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let y = crate::layers::linear(&self.mlp, x);
        if self.no_relu {
            self.norm.forward(y)
        } else {
            self.norm.forward_leaky(y)
        }
    }
}

/// `SimpleBlockEPN`: `KPConvInterSO3Block` (conv, GN, LReLU) followed by a second GN and LReLU.
#[derive(Module, Debug)]
pub struct SimpleBlockEpn {
    /// Conv block (`interso3`).
    pub interso3: KpConvInterSo3Block,
    /// The second normalisation (`norm`).
    pub norm: GroupNormEpn,
}

impl SimpleBlockEpn {
    /// Builds the block.
    pub fn new(
        in_dim: usize,
        out_dim: usize,
        group_norm: usize,
        parametrization: WeightParametrization,
        device: &Device,
    ) -> Self {
        Self {
            interso3: KpConvInterSo3Block::new(
                in_dim,
                out_dim,
                group_norm,
                parametrization,
                device,
            ),
            norm: GroupNormEpn::new(group_norm, out_dim, device),
        }
    }

    /// # Shapes
    /// `x`: `(S, 6, Cin)` -> `(P, 6, Cout)`.
    pub fn forward(&self, x: Tensor<3>, geometry: &ConvGeometry) -> Tensor<3> {
        self.norm.forward_leaky(self.interso3.forward(x, geometry))
    }
}

/// `KPConvInterSO3Block`: convolution, GroupNorm over (channels, anchors, points), LeakyReLU(0.1).
#[derive(Module, Debug)]
pub struct KpConvInterSo3Block {
    /// The convolution (`interso3.conv`).
    pub conv: KpConvInterSo3,
    /// The normalisation (`interso3.norm`).
    pub norm: GroupNormEpn,
}

impl KpConvInterSo3Block {
    /// Builds the block.
    pub fn new(
        in_dim: usize,
        out_dim: usize,
        group_norm: usize,
        parametrization: WeightParametrization,
        device: &Device,
    ) -> Self {
        Self {
            conv: KpConvInterSo3Config {
                in_dim,
                out_dim,
                parametrization,
            }
            .init(device),
            norm: GroupNormEpn::new(group_norm, out_dim, device),
        }
    }

    /// Conv -> GN -> LeakyReLU.
    ///
    /// # Shapes
    /// `x`: `(S, 6, Cin)` -> `(P, 6, Cout)`.
    pub fn forward(&self, x: Tensor<3>, geometry: &ConvGeometry) -> Tensor<3> {
        let y = span("kpconv", || self.conv.forward(x, geometry));
        span("norm", || self.norm.forward_leaky(y))
    }
}

/// `ResnetBottleneckBlockEPN` (`resnetb` / `resnetb_strided`), mid width `out / 4`.
#[derive(Module, Debug)]
pub struct ResnetBottleneckBlockEpn {
    /// `in -> mid` unary (`unary1`).
    pub unary1: UnaryBlockEpn,
    /// `mid -> mid` conv block (`interso3`).
    pub interso3: KpConvInterSo3Block,
    /// The second normalisation after the conv block (`norm`).
    pub norm: GroupNormEpn,
    /// `mid -> out` unary without activation (`unary2`).
    pub unary2: UnaryBlockEpn,
    /// Shortcut projection when `in != out` (`skip_conv`).
    pub skip_conv: Option<UnaryBlockEpn>,
    /// Whether the block downsamples (max-pooled shortcut).
    pub strided: bool,
}

impl ResnetBottleneckBlockEpn {
    /// Builds the block.
    pub fn new(
        in_dim: usize,
        out_dim: usize,
        group_norm: usize,
        strided: bool,
        parametrization: WeightParametrization,
        device: &Device,
    ) -> Self {
        let mid = out_dim / 4;
        Self {
            unary1: UnaryBlockEpn::new(in_dim, mid, group_norm, false, device),
            interso3: KpConvInterSo3Block::new(mid, mid, group_norm, parametrization, device),
            norm: GroupNormEpn::new(group_norm, mid, device),
            unary2: UnaryBlockEpn::new(mid, out_dim, group_norm, true, device),
            skip_conv: (in_dim != out_dim)
                .then(|| UnaryBlockEpn::new(in_dim, out_dim, group_norm, true, device)),
            strided,
        }
    }

    /// # Shapes
    /// `x`: `(S, 6, Cin)` -> `(P, 6, Cout)`; for a non-strided block `P = S`.
    pub fn forward(&self, x: Tensor<3>, geometry: &ConvGeometry) -> Tensor<3> {
        let y = span("unary1", || self.unary1.forward(x.clone()));
        let y = span("interso3", || self.interso3.forward(y, geometry));
        let y = span("norm", || self.norm.forward_leaky(y));
        if crate::host::enabled(&y)
            && self.unary2.no_relu
            && self.skip_conv.as_ref().is_none_or(|conv| conv.no_relu)
        {
            return self.fused_tail(x, y, geometry);
        }
        let y = span("unary2", || self.unary2.forward(y));
        let shortcut = span("shortcut", || {
            let skip = if self.strided {
                max_pool(x, geometry)
            } else {
                x
            };
            match &self.skip_conv {
                Some(conv) => conv.forward(skip),
                None => skip,
            }
        });
        span("join", || residual_join(y, shortcut))
    }

    /// The inference tail on the host: the products of `unary2` and the shortcut, then both
    /// GroupNorms and the join in one pass ([`super::host::norm_join`]); the composed tail above
    /// is its twin.
    ///
    /// # Shapes
    /// `x`: `(S, 6, Cin)`, `y`: `(P, 6, mid)` -> `(P, 6, Cout)`.
    fn fused_tail(&self, x: Tensor<3>, y: Tensor<3>, geometry: &ConvGeometry) -> Tensor<3> {
        use crate::host::HostView;
        let y = span("unary2", || crate::layers::linear(&self.unary2.mlp, y));
        let (shortcut, skip_conv) = span("shortcut", || {
            let skip = if self.strided {
                max_pool(x, geometry)
            } else {
                x
            };
            match &self.skip_conv {
                Some(conv) => (crate::layers::linear(&conv.mlp, skip), Some(conv)),
                None => (skip, None),
            }
        });
        span("join", || {
            let view = |n: &GroupNormEpn| {
                [
                    HostView::new(&n.norm.weight.val()),
                    HostView::new(&n.norm.bias.val()),
                ]
            };
            let y_params = view(&self.unary2.norm);
            let s_params = skip_conv.map(|conv| view(&conv.norm));
            fn params<'a>(
                [w, b]: &'a [HostView; 2],
                n: &GroupNormEpn,
            ) -> super::host::NormParams<'a> {
                super::host::NormParams {
                    weight: w.values(),
                    bias: b.values(),
                    groups: n.num_groups,
                }
            }
            let shortcut = HostView::new(&shortcut);
            crate::host::in_place(y, |y| {
                super::host::norm_join(
                    y,
                    params(&y_params, &self.unary2.norm),
                    shortcut.values(),
                    s_params
                        .as_ref()
                        .zip(skip_conv)
                        .map(|(p, conv)| params(p, &conv.norm)),
                    GROUP_NORM_EPS,
                    LEAKY_RELU_SLOPE as f32,
                );
            })
        })
    }
}

/// The bottleneck block's residual join, `LeakyReLU(0.1)` of `y + shortcut`.
///
/// # Shapes
/// `y`, `shortcut`: `(P, A, C)` -> `(P, A, C)`.
pub fn residual_join(y: Tensor<3>, shortcut: Tensor<3>) -> Tensor<3> {
    let [p, a, c] = y.dims();
    if crate::host::trainable(&y) {
        return super::backward::residual_join(
            y.reshape([p, a * c]),
            shortcut.reshape([p, a * c]),
            LEAKY_RELU_SLOPE as f32,
        )
        .reshape([p, a, c]);
    }
    if crate::host::enabled(&y) {
        let shortcut = crate::host::HostView::new(&shortcut);
        return crate::host::in_place(y, |y| {
            super::host::add_leaky(y, shortcut.values(), LEAKY_RELU_SLOPE as f32);
        });
    }
    leaky_relu(y + shortcut)
}

/// Max over each query's neighbours, with a zero row for the sentinel (so padded rows are
/// clamped at >= 0, as in the official `max_pool`).
///
/// # Shapes
/// `x`: `(S, A, C)` -> `(P, A, C)`.
pub fn max_pool(x: Tensor<3>, geometry: &ConvGeometry) -> Tensor<3> {
    let [s, a, c] = x.dims();
    if crate::host::trainable(&x) {
        return super::backward::max_pool(x.reshape([s, a * c]), geometry).reshape([
            geometry.num_queries,
            a,
            c,
        ]);
    }
    if crate::host::enabled(&x) {
        let device = x.device();
        let pooled =
            super::host::max_pool_values(crate::host::HostView::new(&x).values(), a * c, geometry);
        return crate::host::from_host(pooled, [geometry.num_queries, a, c], &device);
    }
    let n = geometry.num_neighbors;
    let x_pad = Tensor::cat(
        vec![
            x.reshape([s, a * c]),
            Tensor::zeros([1, a * c], geometry.device()),
        ],
        0,
    );
    let chunk = (super::host::CHUNK_FLOATS / (n * a * c)).max(1);
    let mut outputs = Vec::new();
    let mut start = 0;
    while start < geometry.num_queries {
        let end = (start + chunk).min(geometry.num_queries);
        let idx = geometry.indices().slice(start * n..end * n);
        let gathered = x_pad
            .clone()
            .select(0, idx)
            .reshape([end - start, n, a * c]);
        outputs.push(gathered.max_dim(1).reshape([end - start, a, c]));
        start = end;
    }
    Tensor::cat(outputs, 0)
}

/// Nearest upsampling: each fine point copies the features of its nearest coarse point (column 0
/// of the upsampling table), zero for the sentinel.
///
/// # Shapes
/// `x`: `(S, C)` coarse features, `nearest`: `(P)` indices -> `(P, C)`.
pub fn nearest_upsample(x: Tensor<2>, nearest: Tensor<1, Int>) -> Tensor<2> {
    let [_, c] = x.dims();
    let device = x.device();
    Tensor::cat(vec![x, Tensor::zeros([1, c], &device)], 0).select(0, nearest)
}

/// Max over anchors: the invariant features of `InvOutBlockEPN`.
///
/// # Shapes
/// `x`: `(N, A, C)` -> `(N, C)`.
pub fn max_over_anchors(x: Tensor<3>) -> Tensor<2> {
    let [n, a, c] = x.dims();
    if crate::host::enabled(&x) {
        use rayon::prelude::*;
        let device = x.device();
        let x = crate::host::HostView::new(&x);
        let mut out = crate::host::zeroed(n * c);
        out.par_chunks_mut(c)
            .zip(x.values().par_chunks(a * c))
            .for_each(|(o, anchors)| {
                o.copy_from_slice(&anchors[..c]);
                for anchor in anchors[c..].chunks_exact(c) {
                    o.iter_mut().zip(anchor).for_each(|(m, &v)| *m = m.max(v));
                }
            });
        return crate::host::from_host(out, [n, c], &device);
    }
    x.max_dim(1).reshape([n, c])
}

/// The decoder `UnaryBlock`: `Linear` -> GroupNorm over (C/G channels × N points) -> LeakyReLU.
#[derive(Module, Debug)]
pub struct UnaryBlock {
    /// The linear layer (`mlp`).
    pub mlp: Linear,
    /// The normalisation (`norm`).
    pub norm: GroupNormEpn,
}

impl UnaryBlock {
    /// Builds the block.
    pub fn new(in_dim: usize, out_dim: usize, group_norm: usize, device: &Device) -> Self {
        Self {
            mlp: LinearConfig::new(in_dim, out_dim).init(device),
            norm: GroupNormEpn::new(group_norm, out_dim, device),
        }
    }

    /// # Shapes
    /// `x`: `(N, Cin)` -> `(N, Cout)`.
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        self.norm
            .forward_invariant(crate::layers::linear(&self.mlp, x), true)
    }
}

/// The decoder `LastUnaryBlock`: `Linear` only.
#[derive(Module, Debug)]
pub struct LastUnaryBlock {
    /// The linear layer (`mlp`).
    pub mlp: Linear,
}

impl LastUnaryBlock {
    /// Builds the block.
    pub fn new(in_dim: usize, out_dim: usize, device: &Device) -> Self {
        Self {
            mlp: LinearConfig::new(in_dim, out_dim).init(device),
        }
    }

    /// # Shapes
    /// `x`: `(N, Cin)` -> `(N, Cout)`.
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        crate::layers::linear(&self.mlp, x)
    }
}
