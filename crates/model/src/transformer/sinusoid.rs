//! The sinusoidal embedding of the distance and angle indices, and `proj(emb(·))` tabulated
//! with exact slopes for cubic Hermite interpolation: the tables and the fused op that embeds
//! straight from them, with its backward.

use burn::nn::Linear;
use burn::tensor::{Device, Int, Tensor, TensorData};
use rayon::prelude::*;

use super::config::AngleReduction;
use crate::layers::linear;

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
pub(super) fn sinusoidal(indices: &[f32], div: &[f32], device: &Device) -> Tensor<2> {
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
pub(super) struct Table {
    pub(super) values: Tensor<2>,
    /// `step · f'(i·step)`.
    pub(super) slopes: Tensor<2>,
    pub(super) step: f64,
    pub(super) last: usize,
}

impl Table {
    /// Tabulates `proj(emb(·))` over `[0, max]`.
    pub(super) fn new(proj: &Linear, div: &[f32], step: f64, max: f64, device: &Device) -> Self {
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
    pub(super) fn interpolate(&self, indices: &[f32]) -> Tensor<2> {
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
pub(super) struct HostTable<'a> {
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
pub(super) fn host_table(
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
pub(super) fn embed_fused(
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
pub(super) struct EmbedOp {
    pub(super) d_idx: Vec<f32>,
    pub(super) a_idx: Vec<f32>,
    pub(super) k: usize,
    pub(super) reduction: AngleReduction,
    /// `(step, last)` of the distance table, then of the angle table.
    pub(super) grids: [(f64, usize); 2],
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
