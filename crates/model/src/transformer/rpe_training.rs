//! The core of the relative-position self-attention (SA and ESA without `proj_eq`, reference
//! §4.3 a, b) as one autodiff node on the fused training path ([`crate::backward`]):
//!
//! ```text
//! T[l,h,n,m] = q[l,n,h]·k[l,m,h] + (W_p,hᵀ q[l,n,h])·E[n,m]        P = softmax_m(T / √c)
//! out[l,n,h] = Σ_m P[l,h,n,m] v[l,m,h]
//! ```
//!
//! The composed twin ([`super::attention`]) adds `q·b_p` too; it is constant along `m`, so the
//! softmax cancels it: the fused node leaves it out of the forward and gives `b_p` its exact
//! gradient, zero.
//!
//! Backward, with `G` the output gradient: `dv = Pᵀ G`, `dP = G vᵀ`,
//! `dT = P ⊙ (dP − Σ_m P ⊙ dP) / √c`, `dq = dT k + W_p,h (dT E)`, `dk = dTᵀ q`,
//! `dE[n] = Σ_{l,h} dT[l,h,n]ᵀ (W_p,hᵀ q[l,n,h])`, `dW_p,h = Σ_{l,n} (dT E) ⊗ q`. Every
//! product is a GEMM over one (anchor, head) block or one query point, summed in a fixed
//! order, so the bytes do not depend on the thread count.

use std::sync::Arc;

use burn::tensor::Tensor;
use faer::{MatMut, MatRef};
use rayon::prelude::*;

use crate::backward::FusedOp;
use crate::host::{HostView, from_host, matmul_views, zeroed};

/// The attention core of one layer; inputs `(q, k, v, E, W_p, b_p)`: `q`, `k`, `v` `(L·N, d)`
/// (anchor blocks of the `(L, N, d)` projections, head `h` on channels `h·c .. (h+1)·c`), `E`
/// `(N·N, d_e)`, `W_p` burn's `(d_e, d)` weight, `b_p` `(1, d)`; output `(L·N, d)`.
#[derive(Debug)]
pub(crate) struct RpeAttentionOp {
    /// Anchors `L` (1 for SA).
    pub anchors: usize,
    /// Heads `H`.
    pub heads: usize,
}

/// What the backward pass replays.
#[derive(Debug, Clone)]
pub(crate) struct RpeSaved {
    inputs: [Tensor<2>; 6],
    /// `P`, `(L, H, N, N)`.
    probabilities: Arc<Vec<f32>>,
    /// `W_p,hᵀ q`, `(L, H, N, d_e)`.
    projected: Arc<Vec<f32>>,
}

/// The sizes of one application.
#[derive(Debug, Clone, Copy)]
struct Dims {
    l: usize,
    h: usize,
    n: usize,
    c: usize,
    d: usize,
    de: usize,
}

impl Dims {
    fn of(op: &RpeAttentionOp, inputs: &[Tensor<2>; 6]) -> Self {
        let [rows, d] = inputs[0].dims();
        let [_, de] = inputs[3].dims();
        Self {
            l: op.anchors,
            h: op.heads,
            n: rows / op.anchors,
            c: d / op.heads,
            d,
            de,
        }
    }

    /// Block `(anchor, head)` of a `(L·N, d)` matrix: `(N, c)` with row stride `d`.
    fn head<'a>(&self, x: &'a [f32], block: usize) -> MatRef<'a, f32> {
        let (li, hi) = (block / self.h, block % self.h);
        MatRef::from_row_major_slice_with_stride(
            &x[li * self.n * self.d + hi * self.c..],
            self.n,
            self.c,
            self.d,
        )
    }

    /// Head `h`'s columns of `W_p`: `(d_e, c)` with row stride `d`.
    fn weight<'a>(&self, w: &'a [f32], head: usize) -> MatRef<'a, f32> {
        MatRef::from_row_major_slice_with_stride(&w[head * self.c..], self.de, self.c, self.d)
    }

    /// Rows `(l, h)` at query point `n` of an `(L, H, N, cols)` buffer: `(L·H, cols)` with row
    /// stride `N · cols`.
    fn at_point<'a>(&self, x: &'a [f32], point: usize, cols: usize) -> MatRef<'a, f32> {
        MatRef::from_row_major_slice_with_stride(
            &x[point * cols..],
            self.l * self.h,
            cols,
            self.n * cols,
        )
    }

    /// Writes `(L·H, N, c)` head blocks into a `(L·N, d)` matrix.
    fn merge_heads(&self, blocks: &[f32]) -> Vec<f32> {
        let mut out = zeroed(self.l * self.n * self.d);
        out.par_chunks_mut(self.n * self.d)
            .enumerate()
            .for_each(|(li, out)| {
                for hi in 0..self.h {
                    let block = &blocks[(li * self.h + hi) * self.n * self.c..][..self.n * self.c];
                    for (row, values) in
                        out.chunks_exact_mut(self.d).zip(block.chunks_exact(self.c))
                    {
                        row[hi * self.c..][..self.c].copy_from_slice(values);
                    }
                }
            });
        out
    }
}

/// `count` row-major `(rows, cols)` blocks, block `i` written (in parallel) by
/// `fill(i, its view)`.
fn blocks_of(
    count: usize,
    [rows, cols]: [usize; 2],
    fill: impl Fn(usize, MatMut<'_, f32>) + Sync,
) -> Vec<f32> {
    let mut out = zeroed(count * rows * cols);
    out.par_chunks_mut(rows * cols)
        .enumerate()
        .for_each(|(i, block)| fill(i, MatMut::from_row_major_slice_mut(block, rows, cols)));
    out
}

/// `row = softmax(row)`, shifted by its maximum.
fn softmax_row(row: &mut [f32]) {
    let max = row.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
    let mut sum = 0.0f32;
    for v in row.iter_mut() {
        *v = crate::host::exp(*v - max);
        sum += *v;
    }
    let inverse = 1.0 / sum;
    row.iter_mut().for_each(|v| *v *= inverse);
}

impl FusedOp<6> for RpeAttentionOp {
    type Saved = RpeSaved;

    fn forward(&self, inputs: [Tensor<2>; 6]) -> (Tensor<2>, Self::Saved) {
        let dims = Dims::of(self, &inputs);
        let Dims { l, h, n, c, de, .. } = dims;
        let views = inputs.each_ref().map(HostView::new);
        let [q, k, v, e, w, _] = views.each_ref().map(HostView::values);
        let (blocks, scale) = (l * h, 1.0 / (c as f32).sqrt());
        // W_p,hᵀ q per (anchor, head) block.
        let projected = blocks_of(blocks, [n, de], |block, out| {
            let weight = dims.weight(w, block % h).transpose();
            matmul_views(out, dims.head(q, block), weight, false, false);
        });
        // The geometric scores per query point: (L·H, d_e) × E[n]ᵀ, laid out (N, L·H, N).
        let geometric = blocks_of(n, [blocks, n], |point, out| {
            let embedding = MatRef::from_column_major_slice(&e[point * n * de..][..n * de], de, n);
            matmul_views(
                out,
                dims.at_point(&projected, point, de),
                embedding,
                false,
                false,
            );
        });
        let mut probabilities = zeroed(blocks * n * n);
        probabilities
            .par_chunks_mut(n * n)
            .enumerate()
            .for_each(|(block, scores)| {
                let out = MatMut::from_row_major_slice_mut(scores, n, n);
                matmul_views(
                    out,
                    dims.head(q, block),
                    dims.head(k, block).transpose(),
                    false,
                    false,
                );
                for (point, row) in scores.chunks_exact_mut(n).enumerate() {
                    let geometric = &geometric[(point * blocks + block) * n..][..n];
                    row.iter_mut()
                        .zip(geometric)
                        .for_each(|(x, &g)| *x = (*x + g) * scale);
                    softmax_row(row);
                }
            });
        let hidden = blocks_of(blocks, [n, c], |block, out| {
            let p = MatRef::from_row_major_slice(&probabilities[block * n * n..][..n * n], n, n);
            matmul_views(out, p, dims.head(v, block), false, false);
        });
        let out = from_host(
            dims.merge_heads(&hidden),
            [l * n, dims.d],
            &inputs[0].device(),
        );
        let saved = RpeSaved {
            inputs,
            probabilities: Arc::new(probabilities),
            projected: Arc::new(projected),
        };
        (out, saved)
    }

    fn backward(
        self,
        saved: RpeSaved,
        grad: Tensor<2>,
        wanted: [bool; 6],
    ) -> [Option<Tensor<2>>; 6] {
        let dims = Dims::of(&self, &saved.inputs);
        let Dims { l, h, n, c, d, de } = dims;
        let views = saved.inputs.each_ref().map(HostView::new);
        let [q, k, v, e, w, _] = views.each_ref().map(HostView::values);
        let g = HostView::new(&grad);
        let g = g.values();
        let (p, projected) = (&saved.probabilities[..], &saved.projected[..]);
        let (blocks, scale) = (l * h, 1.0 / (c as f32).sqrt());
        // Per (anchor, head): dv, then dT (in place of dP), dq's attention term and dk.
        let mut dt = zeroed(blocks * n * n);
        let (mut dq, mut dk, mut dv) = (
            zeroed(blocks * n * c),
            zeroed(blocks * n * c),
            zeroed(blocks * n * c),
        );
        dt.par_chunks_mut(n * n)
            .zip(dq.par_chunks_mut(n * c))
            .zip(dk.par_chunks_mut(n * c).zip(dv.par_chunks_mut(n * c)))
            .enumerate()
            .for_each(|(block, ((dt, dq), (dk, dv)))| {
                let p_block = &p[block * n * n..][..n * n];
                let p_view = MatRef::from_row_major_slice(p_block, n, n);
                let g_head = dims.head(g, block);
                matmul_views(
                    MatMut::from_row_major_slice_mut(dv, n, c),
                    p_view.transpose(),
                    g_head,
                    false,
                    false,
                );
                matmul_views(
                    MatMut::from_row_major_slice_mut(dt, n, n),
                    g_head,
                    dims.head(v, block).transpose(),
                    false,
                    false,
                );
                for (row, p_row) in dt.chunks_exact_mut(n).zip(p_block.chunks_exact(n)) {
                    let dot: f32 = row.iter().zip(p_row).map(|(&a, &b)| a * b).sum();
                    row.iter_mut()
                        .zip(p_row)
                        .for_each(|(x, &p)| *x = p * (*x - dot) * scale);
                }
                let dt_view = MatRef::from_row_major_slice(dt, n, n);
                matmul_views(
                    MatMut::from_row_major_slice_mut(dq, n, c),
                    dt_view,
                    dims.head(k, block),
                    false,
                    false,
                );
                matmul_views(
                    MatMut::from_row_major_slice_mut(dk, n, c),
                    dt_view.transpose(),
                    dims.head(q, block),
                    false,
                    false,
                );
            });
        // Per query point: d(W_p,hᵀ q) = dT E[n], laid out (N, L·H, d_e), and dE[n].
        let d_projected = blocks_of(n, [blocks, de], |point, out| {
            let embedding = MatRef::from_row_major_slice(&e[point * n * de..][..n * de], n, de);
            matmul_views(out, dims.at_point(&dt, point, n), embedding, false, false);
        });
        let de_grad = wanted[3].then(|| {
            blocks_of(n, [n, de], |point, out| {
                let lhs = dims.at_point(&dt, point, n).transpose();
                matmul_views(out, lhs, dims.at_point(projected, point, de), false, false);
            })
        });
        // dq += d(W_p,hᵀ q) W_p,hᵀ-side; dW_p,h = Σ_l d(W_p,hᵀ q)ᵀ q.
        let d_projected_block = |block: usize| {
            MatRef::from_row_major_slice_with_stride(&d_projected[block * de..], n, de, blocks * de)
        };
        dq.par_chunks_mut(n * c)
            .enumerate()
            .for_each(|(block, dq)| {
                let out = MatMut::from_row_major_slice_mut(dq, n, c);
                matmul_views(
                    out,
                    d_projected_block(block),
                    dims.weight(w, block % h),
                    true,
                    false,
                );
            });
        let dw = wanted[4].then(|| {
            let heads = blocks_of(h, [de, c], |hi, mut out| {
                for li in 0..l {
                    let block = li * h + hi;
                    let lhs = d_projected_block(block).transpose();
                    matmul_views(out.as_mut(), lhs, dims.head(q, block), li > 0, false);
                }
            });
            let mut dw = zeroed(de * d);
            for (hi, head) in heads.chunks_exact(de * c).enumerate() {
                for (row, values) in dw.chunks_exact_mut(d).zip(head.chunks_exact(c)) {
                    row[hi * c..][..c].copy_from_slice(values);
                }
            }
            dw
        });
        let device = grad.device();
        let rows = [l * n, d];
        let merged = |wanted: bool, blocks: &[f32]| {
            wanted.then(|| from_host(dims.merge_heads(blocks), rows, &device))
        };
        [
            merged(wanted[0], &dq),
            merged(wanted[1], &dk),
            merged(wanted[2], &dv),
            de_grad.map(|values| from_host(values, [n * n, de], &device)),
            dw.map(|values| from_host(values, [de, d], &device)),
            wanted[5].then(|| from_host(vec![0.0; d], [1, d], &device)),
        ]
    }
}
