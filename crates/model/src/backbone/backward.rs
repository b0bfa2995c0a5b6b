//! The backbone's fused kernels as training ops with hand-written backward passes (see
//! [`crate::backward`]): the convolution, GroupNorm with its activation, max pooling and the
//! residual join. Their composed twins in `conv` / `blocks` are the definition the tests compare
//! against.

use std::sync::Arc;

use burn::prelude::*;
use faer::{MatMut, MatRef};
use rayon::prelude::*;

use super::geometry::ConvGeometry;
use super::host::{self, CHUNK_FLOATS, Contraction, GROUP_NORM_EPS, convolve};
use super::tables::{NUM_ANCHORS, NUM_KERNEL_POINTS};
use crate::backward::{FusedOp, apply};
use crate::host::{HostView, from_host, matmul_views, zeroed};

/// Rows per partial sum of the GroupNorm backward's reductions (fixed, so the result does not
/// depend on the thread count).
const ROWS_PER_PARTIAL: usize = 4096;
/// Support points per rayon task of the convolution's scatter-add.
const SUPPORT_PER_TASK: usize = 64;

/// The convolution `out = Feat(x) · weight` ([`convolve`]), `Feat` the gathered features or
/// their weight-row sums (`contraction`). Backward, per chunk of queries: `dW += Featᵀ · dy`
/// (the features recomputed, not stored), `dFeat = dy · Wᵀ`, then `dF` from `dFeat` (the
/// transpose of the row sums) scattered onto the support rows in parallel over support points,
/// each adding its `(query, neighbour)` entries in a fixed order.
#[derive(Debug)]
struct ConvOp {
    cin: usize,
    contraction: Contraction,
    geometry: ConvGeometry,
}

impl ConvOp {
    /// The rows per query and the depth of the features `Feat` the weight multiplies.
    fn feature_layout(&self) -> (usize, usize) {
        match &self.contraction {
            Contraction::Expanded => (1, NUM_KERNEL_POINTS * NUM_ANCHORS * self.cin),
            Contraction::Sums(rows) => (NUM_ANCHORS, rows.num_rows * self.cin),
        }
    }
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
            &self.contraction,
            &self.geometry,
        );
        let width = match self.contraction {
            Contraction::Expanded => weight.dims()[1],
            Contraction::Sums(_) => NUM_ANCHORS * weight.dims()[1],
        };
        let out = from_host(out, [self.geometry.num_queries, width], &device);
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
        let (rows_per_query, depth) = self.feature_layout();
        let per_chunk =
            (CHUNK_FLOATS / (rows_per_query * depth)).clamp(1, self.geometry.num_queries.max(1));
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

/// For each support point, the flat neighbour entries `p · n + j` that name it, ascending.
struct TransposedNeighbors {
    /// Support point `s` owns `entries[offsets[s]..offsets[s + 1]]`.
    offsets: Vec<usize>,
    entries: Vec<usize>,
}

impl TransposedNeighbors {
    fn new(geometry: &ConvGeometry) -> Self {
        let s = geometry.num_support;
        let mut offsets = vec![0usize; s + 1];
        for &i in geometry.neighbors.iter().filter(|&&i| i < s) {
            offsets[i + 1] += 1;
        }
        for i in 0..s {
            offsets[i + 1] += offsets[i];
        }
        let mut next = offsets[..s].to_vec();
        let mut entries = vec![0; offsets[s]];
        for (e, &i) in geometry.neighbors.iter().enumerate() {
            if i < s {
                entries[next[i]] = e;
                next[i] += 1;
            }
        }
        Self { offsets, entries }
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
    let ConvOp {
        cin,
        contraction,
        geometry,
    } = op;
    let cin = *cin;
    let queries = geometry.num_queries;
    let gathered_width = NUM_KERNEL_POINTS * NUM_ANCHORS * cin;
    let (rows_per_query, depth) = op.feature_layout();
    let cols = weight.len() / depth;
    let per_query = rows_per_query * depth;
    let members = match contraction {
        Contraction::Expanded => Vec::new(),
        Contraction::Sums(rows) => host::orbit_members(rows),
    };
    let mut dw = want_w.then(|| vec![0.0f32; weight.len()]);
    let mut dx = want_x.then(|| zeroed(x.len()));
    let transposed = want_x.then(|| TransposedNeighbors::new(geometry));
    let mut cursors = transposed
        .as_ref()
        .map(|t| t.offsets[..geometry.num_support].to_vec());
    let mut features = zeroed(per_chunk * per_query);
    let mut d_gathered = match contraction {
        Contraction::Sums(_) if want_x => zeroed(per_chunk * gathered_width),
        _ => Vec::new(),
    };
    let weight = MatRef::from_row_major_slice(weight, depth, cols);
    for start in (0..queries).step_by(per_chunk) {
        let count = per_chunk.min(queries - start);
        let m = count * rows_per_query;
        let g = MatRef::from_row_major_slice(
            &grad[start * rows_per_query * cols..][..m * cols],
            m,
            cols,
        );
        let features = &mut features[..count * per_query];
        if let Some(dw) = &mut dw {
            match contraction {
                Contraction::Expanded => gather(features, x, cin, geometry, start),
                Contraction::Sums(rows) => {
                    host::orbit_sums(features, x, cin, geometry, rows, start..start + count);
                }
            }
            matmul_views(
                MatMut::from_row_major_slice_mut(dw, depth, cols),
                MatRef::from_row_major_slice(features, m, depth).transpose(),
                g,
                true,
                true,
            );
        }
        if let (Some(dx), Some(transposed), Some(cursors)) = (&mut dx, &transposed, &mut cursors) {
            matmul_views(
                MatMut::from_row_major_slice_mut(features, m, depth),
                g,
                weight.transpose(),
                false,
                true,
            );
            let d_gathered: &[f32] = match contraction {
                Contraction::Expanded => features,
                Contraction::Sums(_) => {
                    let d_gathered = &mut d_gathered[..count * gathered_width];
                    unfold_sums(d_gathered, features, cin, &members);
                    d_gathered
                }
            };
            let chunk = Chunk {
                start,
                end: start + count,
                d_gathered,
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
            || vec![(0, 0, 0.0); NUM_KERNEL_POINTS * geometry.num_neighbors],
            |nonzero, (task, block)| {
                for (i, f) in block.chunks_mut(width).enumerate() {
                    let p = start + task * host::QUERIES_PER_TASK + i;
                    host::query_gather(f, p, x, cin, geometry, nonzero);
                }
            },
        );
}

/// The transpose of the weight-row sums: `dF[p, k, a] = Σ_r dG[p, r, w(r, k, a)]`, per query
/// in parallel.
///
/// # Shapes
/// `d_gathered`: `(count, 15 · 6 · Cin)`; `d_sums`: `(count, 6 · rows · Cin)`.
fn unfold_sums(d_gathered: &mut [f32], d_sums: &[f32], cin: usize, members: &[Vec<usize>]) {
    d_gathered
        .par_chunks_mut(NUM_KERNEL_POINTS * NUM_ANCHORS * cin)
        .zip(d_sums.par_chunks(members.len() * cin))
        .for_each(|(df, dg)| {
            df.fill(0.0);
            for (sum, pairs) in dg.chunks_exact(cin).zip(members) {
                for &ka in pairs {
                    df[ka * cin..(ka + 1) * cin]
                        .iter_mut()
                        .zip(sum)
                        .for_each(|(o, &v)| *o += v);
                }
            }
        });
}

/// The gathered-feature gradients `dF` (`(end − start, 15, 6 · Cin)`) of a chunk of queries.
struct Chunk<'a> {
    start: usize,
    end: usize,
    d_gathered: &'a [f32],
}

/// `dx[s] += Σ_{(p, j): nb[p, j] = s} Σ_k h[p, k, j] dF[p, k]` over the chunk's queries, in
/// parallel over support points; `cursors[s]` is where support point `s` resumes in its
/// ascending entries, so every row adds its terms in query order whatever the chunking.
fn scatter(
    dx: &mut [f32],
    chunk: &Chunk<'_>,
    cin: usize,
    geometry: &ConvGeometry,
    transposed: &TransposedNeighbors,
    cursors: &mut [usize],
) {
    let width = NUM_ANCHORS * cin;
    let n = geometry.num_neighbors;
    dx.par_chunks_mut(width)
        .zip(cursors.par_iter_mut())
        .enumerate()
        .with_min_len(SUPPORT_PER_TASK)
        .for_each(|(s, (row, cursor))| {
            let end = transposed.offsets[s + 1];
            while *cursor < end {
                let e = transposed.entries[*cursor];
                let (p, j) = (e / n, e % n);
                if p >= chunk.end {
                    break;
                }
                let h = &geometry.influence[p * NUM_KERNEL_POINTS * n..][..NUM_KERNEL_POINTS * n];
                let df = &chunk.d_gathered[(p - chunk.start) * NUM_KERNEL_POINTS * width..]
                    [..NUM_KERNEL_POINTS * width];
                for (k, dfk) in df.chunks_exact(width).enumerate() {
                    let w = h[k * n + j];
                    if w != 0.0 {
                        row.iter_mut().zip(dfk).for_each(|(o, &v)| *o += w * v);
                    }
                }
                *cursor += 1;
            }
        });
}

/// The fused convolution as a training op (callers check [`crate::host::trainable`]).
///
/// # Shapes
/// - `x`: `(S, 6, Cin)`; `weight`: `W_g` or the parameter as `(rows · Cin, Cout)`, as
///   `contraction` says;
/// - returns `(P, 6, Cout)`.
pub(super) fn conv(
    x: Tensor<3>,
    weight: Tensor<2>,
    contraction: Contraction,
    geometry: &ConvGeometry,
) -> Tensor<3> {
    let [s, a, cin] = x.dims();
    let op = ConvOp {
        cin,
        contraction,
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
        let (x, grad) = (xv.values(), gv.values());
        let gamma: Vec<f64> = HostView::new(&weight)
            .values()
            .iter()
            .map(|&v| f64::from(v))
            .collect();
        let beta = HostView::new(&bias);
        let rstd: Vec<f64> = variances
            .iter()
            .map(|v| 1.0 / (v + GROUP_NORM_EPS).sqrt())
            .collect();
        // The pre-activation z = x · scale + shift as the forward rounds it, for LeakyReLU's
        // derivative.
        let (scale, shift): (Vec<f32>, Vec<f32>) = (0..c)
            .map(|ch| {
                let s = gamma[ch] / (variances[ch] + GROUP_NORM_EPS).sqrt();
                (
                    s as f32,
                    (f64::from(beta.values()[ch]) - means[ch] * s) as f32,
                )
            })
            .unzip();
        let slope = self.slope.unwrap_or(1.0);
        let dz = |g: f32, x: f32, ch: usize| {
            if x * scale[ch] + shift[ch] > 0.0 {
                g
            } else {
                g * slope
            }
        };
        let sums = grad
            .par_chunks(ROWS_PER_PARTIAL * c)
            .zip(x.par_chunks(ROWS_PER_PARTIAL * c))
            .map(|(g, x)| {
                let mut sums = vec![0.0f64; 2 * c];
                for (gr, xr) in g.chunks_exact(c).zip(x.chunks_exact(c)) {
                    for ch in 0..c {
                        let d = f64::from(dz(gr[ch], xr[ch], ch));
                        sums[ch] += d;
                        sums[c + ch] += d * (f64::from(xr[ch]) - means[ch]) * rstd[ch];
                    }
                }
                sums
            })
            .collect::<Vec<_>>()
            .into_iter()
            .fold(vec![0.0f64; 2 * c], |mut acc, partial| {
                acc.iter_mut().zip(partial).for_each(|(a, v)| *a += v);
                acc
            });
        let (sum_dz, sum_dz_xhat) = sums.split_at(c);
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
            // dx = a · dz + b · x + c per channel.
            let coefficients: Vec<[f32; 3]> = (0..c)
                .map(|ch| {
                    let (mean_d, mean_dx) = (group_mean(sum_dz, ch), group_mean(sum_dz_xhat, ch));
                    let r = rstd[ch];
                    [
                        (r * gamma[ch]) as f32,
                        (-r * r * mean_dx) as f32,
                        (r * r * mean_dx * means[ch] - r * mean_d) as f32,
                    ]
                })
                .collect();
            let mut dx = zeroed(m * c);
            dx.par_chunks_mut(ROWS_PER_PARTIAL * c)
                .zip(grad.par_chunks(ROWS_PER_PARTIAL * c))
                .zip(x.par_chunks(ROWS_PER_PARTIAL * c))
                .for_each(|((dx, g), x)| {
                    for ((dr, gr), xr) in dx
                        .chunks_exact_mut(c)
                        .zip(g.chunks_exact(c))
                        .zip(x.chunks_exact(c))
                    {
                        for ch in 0..c {
                            let [a, b, k] = coefficients[ch];
                            dr[ch] = a * dz(gr[ch], xr[ch], ch) + b * xr[ch] + k;
                        }
                    }
                });
            from_host(dx, [m, c], &device)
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
        let device = grad.device();
        let dims = grad.dims();
        let (ov, gv) = (HostView::new(&out), HostView::new(&grad));
        let mut d = zeroed(ov.values().len());
        d.par_chunks_mut(1 << 16)
            .zip(gv.values().par_chunks(1 << 16))
            .zip(ov.values().par_chunks(1 << 16))
            .for_each(|((d, g), o)| {
                for ((d, &g), &o) in d.iter_mut().zip(g).zip(o) {
                    *d = if o > 0.0 { g } else { g * self.slope };
                }
            });
        let d = from_host(d, dims, &device);
        [want_y.then(|| d.clone()), want_shortcut.then_some(d)]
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
    use super::*;
    use crate::backbone::NeighborIndices;
    use crate::backbone::tables::WeightRows;

    /// A conv op over `n` points on a helix, each with its 9 nearest indices as neighbours and
    /// a sentinel column, and random features, weight and output gradient.
    fn case(cin: usize, contraction: Contraction) -> (ConvOp, Vec<f32>, Vec<f32>, Vec<f32>) {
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
        let geometry =
            ConvGeometry::new(&points, &points, &table, 0.0625, 0.05, &device).expect("geometry");
        let op = ConvOp {
            cin,
            contraction,
            geometry,
        };
        let (rows_per_query, depth) = op.feature_layout();
        // W_g has 6 · Cout columns, the parameter Cout (Cout = 2 and 3 here).
        let cols = if rows_per_query == 1 { 12 } else { 3 };
        let values = |len: usize, seed: u64| -> Vec<f32> {
            crate::test_util::uniform_values(len, seed)
                .into_iter()
                .map(|v| v as f32)
                .collect()
        };
        let x = values(n * NUM_ANCHORS * cin, 1);
        let weight = values(depth * cols, 2);
        let grad = values(n * rows_per_query * cols, 3);
        (op, x, weight, grad)
    }

    /// The same bytes whatever the chunking and the thread count.
    #[test]
    fn conv_backward_is_deterministic_across_chunk_sizes_and_thread_counts() {
        for (cin, contraction) in [
            (2, Contraction::Expanded),
            (5, Contraction::Sums(WeightRows::equivariant())),
            (5, Contraction::Sums(WeightRows::reference())),
        ] {
            let (op, x, weight, grad) = case(cin, contraction);
            let run = |threads: usize, per_chunk: usize| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .expect("pool")
                    .install(|| convolve_backward(&grad, &x, &weight, &op, [true, true], per_chunk))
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
