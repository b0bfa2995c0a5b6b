//! The backbone's fused kernels as training ops with hand-written backward passes (see
//! [`crate::backward`]): the convolution, GroupNorm with its activation, max pooling and the
//! residual join. Their composed twins in `conv` / `blocks` are the definition the tests compare
//! against.

use std::sync::Arc;

use burn::prelude::*;
use faer::{MatMut, MatRef};
use rayon::prelude::*;

use super::geometry::ConvGeometry;
use super::host::{
    self, CHUNK_FLOATS, Chunk, GROUP_NORM_EPS, TransposedNeighbors, convolve, scatter,
};
use super::tables::{NUM_ANCHORS, NUM_KERNEL_POINTS};
use crate::backward::{FusedOp, apply};
use crate::host::{HostView, from_host, matmul_views, zeroed};

/// Rows per partial sum of the GroupNorm backward's reductions (fixed, so the result does not
/// depend on the thread count).
const ROWS_PER_PARTIAL: usize = 4096;

/// The convolution for a few input channels, `out = F(x) · W_g` ([`convolve`], `F` the gathered
/// features). Backward, per chunk of queries: `dW_g += Fᵀ · dy` (the features recomputed, not
/// stored), `dF = dy · W_gᵀ`, scattered onto the support rows in parallel over support points,
/// each adding its `(query, neighbour)` entries in a fixed order. More channels take the irrep
/// basis (`super::irrep_conv::conv`).
#[derive(Debug)]
struct ConvOp {
    cin: usize,
    geometry: ConvGeometry,
}

impl FusedOp<2> for ConvOp {
    /// `(x, weight)`.
    type Saved = (Tensor<2>, Tensor<2>);

    fn forward(&self, [x, weight]: [Tensor<2>; 2]) -> (Tensor<2>, Self::Saved) {
        let device = x.device();
        let out = convolve(
            HostView::new(&x).values(),
            self.cin,
            HostView::new(&weight).values(),
            &self.geometry,
        );
        let out = from_host(out, [self.geometry.num_queries, weight.dims()[1]], &device);
        (out, (x, weight))
    }

    fn backward(
        self,
        (x, weight): Self::Saved,
        grad: Tensor<2>,
        [want_x, want_w]: [bool; 2],
    ) -> [Option<Tensor<2>>; 2] {
        let device = grad.device();
        let (x_dims, w_dims) = (x.dims(), weight.dims());
        let depth = NUM_KERNEL_POINTS * NUM_ANCHORS * self.cin;
        let per_chunk = (CHUNK_FLOATS / depth).clamp(1, self.geometry.num_queries.max(1));
        let (dx, dw) = convolve_backward(
            HostView::new(&grad).values(),
            HostView::new(&x).values(),
            HostView::new(&weight).values(),
            &self,
            [want_x, want_w],
            per_chunk,
        );
        [
            dx.map(|dx| from_host(dx, x_dims, &device)),
            dw.map(|dw| from_host(dw, w_dims, &device)),
        ]
    }
}

/// The gradients `(dx, dW)` of [`convolve`] (each only when wanted) from `grad = dy`,
/// `per_chunk` queries at a time (`dx` does not depend on it).
///
/// # Shapes
/// - `grad`: `(P, 6, Cout)`, `x`: `(S, 6, Cin)`, `weight` as [`convolve`], all row-major;
/// - returns `dx` shaped as `x`, `dW` as `weight`.
fn convolve_backward(
    grad: &[f32],
    x: &[f32],
    weight: &[f32],
    op: &ConvOp,
    [want_x, want_w]: [bool; 2],
    per_chunk: usize,
) -> (Option<Vec<f32>>, Option<Vec<f32>>) {
    let ConvOp { cin, geometry } = op;
    let cin = *cin;
    let queries = geometry.num_queries;
    let depth = NUM_KERNEL_POINTS * NUM_ANCHORS * cin;
    let cols = weight.len() / depth;
    let mut dw = want_w.then(|| vec![0.0f32; weight.len()]);
    let mut dx = want_x.then(|| zeroed(x.len()));
    let transposed = want_x.then(|| TransposedNeighbors::new(geometry));
    let mut cursors = transposed
        .as_ref()
        .map(|t| t.offsets[..geometry.num_support].to_vec());
    let mut features = zeroed(per_chunk * depth);
    let weight = MatRef::from_row_major_slice(weight, depth, cols);
    for start in (0..queries).step_by(per_chunk) {
        let count = per_chunk.min(queries - start);
        let g = MatRef::from_row_major_slice(&grad[start * cols..][..count * cols], count, cols);
        let features = &mut features[..count * depth];
        if let Some(dw) = &mut dw {
            gather(features, x, cin, geometry, start);
            matmul_views(
                MatMut::from_row_major_slice_mut(dw, depth, cols),
                MatRef::from_row_major_slice(features, count, depth).transpose(),
                g,
                true,
                true,
            );
        }
        if let (Some(dx), Some(transposed), Some(cursors)) = (&mut dx, &transposed, &mut cursors) {
            matmul_views(
                MatMut::from_row_major_slice_mut(features, count, depth),
                g,
                weight.transpose(),
                false,
                true,
            );
            let chunk = Chunk {
                start,
                end: start + count,
                d_gathered: features,
            };
            scatter(dx, &chunk, cin, geometry, transposed, cursors);
        }
    }
    (dx, dw)
}

/// The gathered features `F` of queries `start..` into `out` (`(count, 15 · 6 · Cin)`), in
/// parallel.
fn gather(out: &mut [f32], x: &[f32], cin: usize, geometry: &ConvGeometry, start: usize) {
    let width = NUM_KERNEL_POINTS * NUM_ANCHORS * cin;
    out.par_chunks_mut(host::QUERIES_PER_TASK * width)
        .enumerate()
        .for_each_init(
            || host::gather_scratch(geometry),
            |nonzero, (task, block)| {
                for (i, f) in block.chunks_mut(width).enumerate() {
                    let p = start + task * host::QUERIES_PER_TASK + i;
                    host::query_gather(f, p, x, cin, geometry, nonzero);
                }
            },
        );
}

/// The fused convolution for a few input channels as a training op (callers check
/// [`crate::host::trainable`]).
///
/// # Shapes
/// - `x`: `(S, 6, Cin)`; `weight`: `W_g` as `(15 · 6 · Cin, 6 · Cout)`;
/// - returns `(P, 6, Cout)`.
pub(super) fn conv(x: Tensor<3>, weight: Tensor<2>, geometry: &ConvGeometry) -> Tensor<3> {
    let [s, a, cin] = x.dims();
    let op = ConvOp {
        cin,
        geometry: geometry.clone(),
    };
    let out = apply(op, [x.reshape([s, a * cin]), weight]);
    let [p, width] = out.dims();
    out.reshape([p, NUM_ANCHORS, width / NUM_ANCHORS])
}

/// GroupNorm with its optional LeakyReLU ([`host::group_norm`]). Backward, with the forward's
/// group statistics, in two passes over `x` and `dy`: per-channel sums of `dz` and `dz · x̂`
/// (`z` the pre-activation, `x̂` the normalised input), which give `dβ`, `dγ` and the group
/// means of `dx̂ = γ dz` and `dx̂ · x̂`; then `dx = σ⁻¹ (dx̂ − mean(dx̂) − x̂ · mean(dx̂ · x̂))` per
/// element.
#[derive(Debug)]
struct GroupNormOp {
    groups: usize,
    slope: Option<f32>,
}

impl FusedOp<3> for GroupNormOp {
    /// `(x, γ, β)` and the forward's per-channel means and variances.
    type Saved = (Tensor<2>, Tensor<2>, Tensor<2>, Vec<f64>, Vec<f64>);

    fn forward(&self, [x, weight, bias]: [Tensor<2>; 3]) -> (Tensor<2>, Self::Saved) {
        let device = x.device();
        let mut out = HostView::new(&x).values().to_vec();
        let (means, variances) = host::group_norm(
            &mut out,
            HostView::new(&weight).values(),
            HostView::new(&bias).values(),
            self.groups,
            GROUP_NORM_EPS,
            self.slope,
        );
        let out = from_host(out, x.dims(), &device);
        (out, (x, weight, bias, means, variances))
    }

    fn backward(
        self,
        (x, weight, bias, means, variances): Self::Saved,
        grad: Tensor<2>,
        [want_x, want_w, want_b]: [bool; 3],
    ) -> [Option<Tensor<2>>; 3] {
        let device = grad.device();
        let [m, c] = x.dims();
        let (xv, gv) = (HostView::new(&x), HostView::new(&grad));
        let x = xv.values();
        let gamma: Vec<f64> = HostView::new(&weight)
            .values()
            .iter()
            .map(|&v| f64::from(v))
            .collect();
        let rstd: Vec<f64> = variances
            .iter()
            .map(|v| 1.0 / (v + GROUP_NORM_EPS).sqrt())
            .collect();
        // The pre-activation z = x · scale + shift as the forward rounds it, for LeakyReLU's
        // derivative.
        let (scale, shift) = host::norm_affine(
            &means,
            &variances,
            HostView::new(&weight).values(),
            HostView::new(&bias).values(),
            GROUP_NORM_EPS,
        );
        let slope = self.slope.unwrap_or(1.0);
        let partials = gv
            .values()
            .par_chunks(ROWS_PER_PARTIAL * c)
            .zip(x.par_chunks(ROWS_PER_PARTIAL * c))
            .map(|(g, x)| dz_sums(g, x, &scale, &shift, slope))
            .collect();
        let sums = crate::host::add_partials_in_order(partials, 2 * c);
        // The view shares the gradient's buffer; without it, `dx` can take that buffer over.
        drop(gv);
        // Σ dz · x̂ = σ⁻¹ (Σ dz · x − mean · Σ dz), so the loop above reads no statistics.
        let (sum_dz, sum_dz_x) = sums.split_at(c);
        let sum_dz_xhat: Vec<f64> = (0..c)
            .map(|ch| rstd[ch] * (sum_dz_x[ch] - means[ch] * sum_dz[ch]))
            .collect();
        let sum_dz_xhat = &sum_dz_xhat[..];
        let dx = want_x.then(|| {
            let per_group = c / self.groups;
            let count = (m * per_group) as f64;
            let group_mean = |sums: &[f64], ch: usize| -> f64 {
                let g = ch / per_group;
                (g * per_group..(g + 1) * per_group)
                    .map(|i| gamma[i] * sums[i])
                    .sum::<f64>()
                    / count
            };
            // dx = a · dz + b · x + k per channel.
            let mut coefficients = [vec![0.0f32; c], vec![0.0f32; c], vec![0.0f32; c]];
            for ch in 0..c {
                let (mean_d, mean_dx) = (group_mean(sum_dz, ch), group_mean(sum_dz_xhat, ch));
                let r = rstd[ch];
                coefficients[0][ch] = (r * gamma[ch]) as f32;
                coefficients[1][ch] = (-r * r * mean_dx) as f32;
                coefficients[2][ch] = (r * r * mean_dx * means[ch] - r * mean_d) as f32;
            }
            // Over the gradient's buffer in place: each dz is read before its dx is written.
            crate::host::in_place(grad, |g| {
                g.par_chunks_mut(ROWS_PER_PARTIAL * c)
                    .zip(x.par_chunks(ROWS_PER_PARTIAL * c))
                    .for_each(|(g, x)| dx_in_place(g, x, &coefficients, [&scale, &shift], slope));
            })
        });
        let row =
            |sums: &[f64]| from_host(sums.iter().map(|&v| v as f32).collect(), [1, c], &device);
        [
            dx,
            want_w.then(|| row(sum_dz_xhat)),
            want_b.then(|| row(sum_dz)),
        ]
    }
}

/// The gradient through LeakyReLU: `g` where the pre-activation `x · scale + shift` is
/// positive, `g · slope` elsewhere (a select, so the loops over it vectorise).
#[inline(always)]
fn dz(g: f32, x: f32, scale: f32, shift: f32, slope: f32) -> f32 {
    g * if x * scale + shift > 0.0 { 1.0 } else { slope }
}

/// `g = a · dz(g) + b · x + k` per element of a block of `(rows, C)` rows, `[a, b, k]` per
/// channel: the second pass of [`GroupNormOp`]'s backward, over its output gradient. A function
/// of its own, as the kernels below: inlined into the rayon closure, LLVM left the loop scalar
/// (5× slower in the train-step bench).
#[inline(never)]
fn dx_in_place(
    g: &mut [f32],
    x: &[f32],
    [a, b, k]: &[Vec<f32>; 3],
    [scale, shift]: [&[f32]; 2],
    slope: f32,
) {
    let c = scale.len();
    for (gr, xr) in g.chunks_exact_mut(c).zip(x.chunks_exact(c)) {
        for ((d, &x), ((&a, &b), (&k, (&sc, &sh)))) in gr
            .iter_mut()
            .zip(xr)
            .zip(a.iter().zip(b).zip(k.iter().zip(scale.iter().zip(shift))))
        {
            *d = a * dz(*d, x, sc, sh, slope) + b * x + k;
        }
    }
}

/// Per channel, `Σ dz` and `Σ dz · x` over a block of `(rows, C)` rows in `f64`, where
/// `dz = g · (1 or slope)` by the sign of the pre-activation `x · scale + shift`: the first pass
/// of [`GroupNormOp`]'s backward. Returns `[Σ dz; Σ dz · x]`.
#[inline(never)]
fn dz_sums(g: &[f32], x: &[f32], scale: &[f32], shift: &[f32], slope: f32) -> Vec<f64> {
    let c = scale.len();
    let mut sums = vec![0.0f64; 2 * c];
    let (first, second) = sums.split_at_mut(c);
    for (gr, xr) in g.chunks_exact(c).zip(x.chunks_exact(c)) {
        for (((s1, s2), (&g, &x)), (&sc, &sh)) in first
            .iter_mut()
            .zip(second.iter_mut())
            .zip(gr.iter().zip(xr))
            .zip(scale.iter().zip(shift))
        {
            let d = f64::from(dz(g, x, sc, sh, slope));
            *s1 += d;
            *s2 += d * f64::from(x);
        }
    }
    sums
}

/// GroupNorm (and LeakyReLU with `slope`) of `(M, C)` rows as a training op (callers check
/// [`crate::host::trainable`]).
///
/// # Shapes
/// `x`: `(M, C)` -> `(M, C)`.
pub(super) fn group_norm(
    x: Tensor<2>,
    [weight, bias]: [Tensor<1>; 2],
    groups: usize,
    slope: Option<f32>,
) -> Tensor<2> {
    let [_, c] = x.dims();
    apply(
        GroupNormOp { groups, slope },
        [x, weight.reshape([1, c]), bias.reshape([1, c])],
    )
}

/// Max pooling over each query's neighbours ([`host::max_pool`]); backward: each output's
/// gradient added to the support row its maximum came from (none for the zero sentinel row).
#[derive(Debug)]
struct MaxPoolOp {
    geometry: ConvGeometry,
}

impl FusedOp<1> for MaxPoolOp {
    /// The source row of every output entry and the input shape.
    type Saved = (Arc<[u32]>, [usize; 2]);

    fn forward(&self, [x]: [Tensor<2>; 1]) -> (Tensor<2>, Self::Saved) {
        let device = x.device();
        let [s, width] = x.dims();
        let (out, sources) = host::max_pool(HostView::new(&x).values(), width, &self.geometry);
        let out = from_host(out, [self.geometry.num_queries, width], &device);
        (out, (sources.into(), [s, width]))
    }

    fn backward(
        self,
        (sources, [s, width]): Self::Saved,
        grad: Tensor<2>,
        [want_x]: [bool; 1],
    ) -> [Option<Tensor<2>>; 1] {
        let device = grad.device();
        let dx = want_x.then(|| {
            let grad = HostView::new(&grad);
            let mut dx = vec![0.0f32; s * width];
            // Serial, in output order: a few million adds at most, deterministic.
            for (i, (&source, &g)) in sources.iter().zip(grad.values()).enumerate() {
                if (source as usize) < s {
                    dx[source as usize * width + i % width] += g;
                }
            }
            from_host(dx, [s, width], &device)
        });
        [dx]
    }
}

/// Max pooling of `(S, width)` rows as a training op (callers check
/// [`crate::host::trainable`]).
///
/// # Shapes
/// `x`: `(S, width)` -> `(P, width)`.
pub(super) fn max_pool(x: Tensor<2>, geometry: &ConvGeometry) -> Tensor<2> {
    apply(
        MaxPoolOp {
            geometry: geometry.clone(),
        },
        [x],
    )
}

/// The residual join `LeakyReLU(y + shortcut)` of the bottleneck block ([`host::add_leaky`]).
/// Backward: `dy` scaled by the slope where the output is not positive, the same gradient for
/// both inputs.
#[derive(Debug)]
struct ResidualJoinOp {
    slope: f32,
}

impl FusedOp<2> for ResidualJoinOp {
    /// The output (its sign is that of the sum, as the slope is positive).
    type Saved = Tensor<2>;

    fn forward(&self, [y, shortcut]: [Tensor<2>; 2]) -> (Tensor<2>, Self::Saved) {
        let device = y.device();
        let mut out = HostView::new(&y).values().to_vec();
        host::add_leaky(&mut out, HostView::new(&shortcut).values(), self.slope);
        let out = from_host(out, y.dims(), &device);
        (out.clone(), out)
    }

    fn backward(
        self,
        out: Self::Saved,
        grad: Tensor<2>,
        [want_y, want_shortcut]: [bool; 2],
    ) -> [Option<Tensor<2>>; 2] {
        let ov = HostView::new(&out);
        let slope = self.slope;
        // Over the output gradient's buffer in place (copied first only if it is shared).
        let d = crate::host::in_place(grad, |g| {
            g.par_chunks_mut(1 << 16)
                .zip(ov.values().par_chunks(1 << 16))
                .for_each(|(g, o)| leaky_backward_in_place(g, o, slope));
        });
        [want_y.then(|| d.clone()), want_shortcut.then_some(d)]
    }
}

/// `g = g · (1 or slope)` by the sign of LeakyReLU's output `out` (the sign of its input, as
/// the slope is positive); a kernel of its own so that it vectorises (see [`dx_in_place`]).
#[inline(never)]
fn leaky_backward_in_place(g: &mut [f32], out: &[f32], slope: f32) {
    for (g, &o) in g.iter_mut().zip(out) {
        *g *= if o > 0.0 { 1.0 } else { slope };
    }
}

/// `LeakyReLU(y + shortcut)` of `(M, C)` rows as a training op (callers check
/// [`crate::host::trainable`]).
///
/// # Shapes
/// `y`, `shortcut`: `(M, C)` -> `(M, C)`.
pub(super) fn residual_join(y: Tensor<2>, shortcut: Tensor<2>, slope: f32) -> Tensor<2> {
    apply(ResidualJoinOp { slope }, [y, shortcut])
}

#[cfg(test)]
mod tests {
    use super::super::irrep_conv::{self, IrrepConvOp};
    use super::super::irreps;
    use super::*;
    use crate::backbone::NeighborIndices;

    /// 60 points on a helix, each with its 9 nearest indices as neighbours and a sentinel
    /// column.
    fn helix_geometry() -> ConvGeometry {
        let n = 60;
        let points: Vec<[f32; 3]> = (0..n)
            .map(|i| {
                let t = i as f32 * 0.3;
                [0.05 * t.cos(), 0.05 * t.sin(), 0.004 * i as f32]
            })
            .collect();
        let indices = (0..n)
            .flat_map(|i: usize| (0..9).map(move |d| (i + d).min(n)).chain([n]))
            .collect();
        let table = NeighborIndices {
            num_rows: n,
            num_cols: 10,
            indices,
            sentinel: n,
        };
        let device = burn::tensor::Device::flex();
        ConvGeometry::new(&points, &points, &table, 0.0625, 0.05, &device).expect("geometry")
    }

    fn values(len: usize, seed: u64) -> Vec<f32> {
        crate::test_util::uniform_values(len, seed)
            .into_iter()
            .map(|v| v as f32)
            .collect()
    }

    /// `(dx, dW)` of one op from `(threads, queries per chunk)`.
    type Backward<'a> = Box<dyn Fn(usize) -> (Option<Vec<f32>>, Option<Vec<f32>>) + Sync + 'a>;

    /// The same bytes whatever the chunking and the thread count: the expanded op (Cin = 2,
    /// `W_g` with 6 · 2 columns) and the irrep ops of both tyings (Cin = 5, Cout = 3).
    #[test]
    fn conv_backward_is_deterministic_across_chunk_sizes_and_thread_counts() {
        let geometry = helix_geometry();
        let n = geometry.num_queries;
        let expanded = ConvOp {
            cin: 2,
            geometry: geometry.clone(),
        };
        let (x2, w2, g2) = (
            values(n * NUM_ANCHORS * 2, 1),
            values(NUM_KERNEL_POINTS * NUM_ANCHORS * 2 * 12, 2),
            values(n * 12, 3),
        );
        let (x5, g5) = (
            values(n * NUM_ANCHORS * 5, 4),
            values(n * NUM_ANCHORS * 3, 5),
        );
        let ops: Vec<(IrrepConvOp, Vec<f32>)> =
            [irreps::equivariant_basis(), irreps::reference_basis()]
                .into_iter()
                .map(|basis| {
                    let op = IrrepConvOp {
                        cin: 5,
                        basis,
                        geometry: geometry.clone(),
                    };
                    (op, values(basis.num_rows * 5 * 3, 6))
                })
                .collect();
        let mut cases: Vec<Backward<'_>> = vec![Box::new(|chunk| {
            convolve_backward(&g2, &x2, &w2, &expanded, [true, true], chunk)
        })];
        for (op, w5) in &ops {
            cases.push(Box::new(|chunk| {
                irrep_conv::convolve_backward(&g5, &x5, w5, op, [true, true], chunk)
            }));
        }
        for backward in &cases {
            let run = |threads: usize, per_chunk: usize| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .expect("pool")
                    .install(|| backward(per_chunk))
            };
            let (dx, dw) = run(1, 60);
            for (threads, per_chunk) in [(3, 60), (1, 7), (4, 13)] {
                let (dx2, dw2) = run(threads, per_chunk);
                assert_eq!(dx2, dx, "dx with {threads} threads, chunks of {per_chunk}");
                if per_chunk == 60 {
                    assert_eq!(dw2, dw, "dW with {threads} threads");
                }
            }
        }
    }
}
