//! Fused CPU kernels of the backbone's inference path (see [`crate::host`]): the convolution's
//! gather and influence contraction in one pass per query (and its transpose, the scatter of the
//! backward), the convolution for a few input channels, max pooling and GroupNorm with its
//! activation. Each has a composed-op twin in `conv` / `blocks`; tests compare the two.

use rayon::prelude::*;

use super::geometry::ConvGeometry;
use super::tables::{NUM_ANCHORS, NUM_KERNEL_POINTS};

/// Support points per rayon task of the convolution's scatter-add.
const SUPPORT_PER_TASK: usize = 64;
/// Queries per rayon task (the per-query work is 10–100 µs).
pub(super) const QUERIES_PER_TASK: usize = 16;
/// Largest number of floats of the gathered neighbour features held at once; the queries are
/// processed in chunks of this size so memory stays bounded on large clouds.
pub(crate) const CHUNK_FLOATS: usize = 1 << 23;
/// Floats of gathered features per tile of queries (512 KiB).
const TILE_FLOATS: usize = 1 << 17;
/// GroupNorm epsilon of the official code (`nn.GroupNorm` default).
pub const GROUP_NORM_EPS: f64 = 1e-5;
/// Rows per partial sum of the GroupNorm statistics; partials are added in order, so the
/// result does not depend on the thread count.
const ROWS_PER_PARTIAL: usize = 4096;

/// Columns of the gathered features summed per sweep over the kernel points: the neighbours'
/// rows of that many columns (about 20 KB) stay in L1 while every kernel point reads them.
const GATHER_COLUMNS: usize = 128;

/// Scratch of [`query_gather`] for one thread: the non-zero influences of one query.
pub(super) fn gather_scratch(geometry: &ConvGeometry) -> Vec<(usize, f32)> {
    vec![(0, 0.0); NUM_KERNEL_POINTS * geometry.num_neighbors]
}

/// The gathered, influence-weighted features `F[p, k, a, c] = Σ_j h[p, k, j] x[nb[p, j], a, c]`
/// (`(15, 6, Cin)`) of query `p` (sentinel neighbours contribute nothing); `nonzero` is
/// [`gather_scratch`]. Each sum runs over `j` in order ([`sum_rows`]).
pub(super) fn query_gather(
    gathered: &mut [f32],
    p: usize,
    x: &[f32],
    cin: usize,
    geometry: &ConvGeometry,
    nonzero: &mut [(usize, f32)],
) {
    let (n, width) = (geometry.num_neighbors, NUM_ANCHORS * cin);
    let h = &geometry.influence[p * NUM_KERNEL_POINTS * n..][..NUM_KERNEL_POINTS * n];
    let neighbors = &geometry.neighbors[p * n..(p + 1) * n];
    // The ~30 % non-zero influences of each kernel point, compacted without branching on each.
    let mut ends = [0usize; NUM_KERNEL_POINTS];
    let mut count = 0;
    for (end, h) in ends.iter_mut().zip(h.chunks_exact(n)) {
        for (&s, &w) in neighbors.iter().zip(h) {
            // Sentinel neighbours have zero influence, so a kept s is a support point.
            nonzero[count] = (s, w);
            count += usize::from(w != 0.0);
        }
        *end = count;
    }
    for column in (0..width).step_by(GATHER_COLUMNS) {
        let columns = GATHER_COLUMNS.min(width - column);
        let mut first = 0;
        for (k, &end) in ends.iter().enumerate() {
            let out = &mut gathered[k * width + column..][..columns];
            sum_rows(out, &nonzero[first..end], x, width, column);
            first = end;
        }
    }
}

/// `out[i] = Σ w · x[s · width + column + i]` over the `terms` `(s, w)`, in their order (so the
/// bytes do not depend on the blocking), each block of columns summed in registers: one load
/// per term and vector instead of the load, load and store of an in-place update.
pub(super) fn sum_rows(
    out: &mut [f32],
    terms: &[(usize, f32)],
    x: &[f32],
    width: usize,
    column: usize,
) {
    let mut done = sum_blocks::<64>(out, terms, x, width, column, 0);
    done = sum_blocks::<16>(out, terms, x, width, column, done);
    let rest = &mut out[done..];
    rest.fill(0.0);
    for &(s, w) in terms {
        let xs = &x[s * width + column + done..][..rest.len()];
        rest.iter_mut().zip(xs).for_each(|(o, &v)| *o += w * v);
    }
}

/// [`sum_rows`] on the whole blocks of `B` columns from `done`; returns where they end.
#[inline(always)]
fn sum_blocks<const B: usize>(
    out: &mut [f32],
    terms: &[(usize, f32)],
    x: &[f32],
    width: usize,
    column: usize,
    mut done: usize,
) -> usize {
    while done + B <= out.len() {
        let mut sum = [0.0f32; B];
        for &(s, w) in terms {
            let xs: &[f32; B] = x[s * width + column + done..][..B]
                .try_into()
                .expect("a block of B columns");
            sum.iter_mut().zip(xs).for_each(|(o, &v)| *o += w * v);
        }
        out[done..done + B].copy_from_slice(&sum);
        done += B;
    }
    done
}

/// The convolution for very few input channels, where the irrep features cost more than they
/// save: `out[p] = F[p] · W_g` with the expanded weight `W_g` (`(15 · 6 · Cin, 6 · Cout)`,
/// rows `(k, a, c)`, columns `(r, d)`), per tile of queries.
///
/// # Shapes
/// - `x`: `(S, 6, Cin)`, `expanded`: `(15 · 6 · Cin, 6 · Cout)`, both row-major;
/// - returns `(P, 6, Cout)` row-major.
pub fn convolve_expanded(
    x: &[f32],
    cin: usize,
    expanded: &[f32],
    geometry: &ConvGeometry,
    queries_per_tile: usize,
) -> Vec<f32> {
    let depth = NUM_KERNEL_POINTS * NUM_ANCHORS * cin;
    let width = expanded.len() / depth;
    let mut out = crate::host::zeroed(geometry.num_queries * width);
    out.par_chunks_mut(queries_per_tile * width)
        .enumerate()
        .for_each_init(
            || {
                let gathered = vec![0.0f32; queries_per_tile * depth];
                let nonzero = gather_scratch(geometry);
                (gathered, nonzero)
            },
            |(gathered, nonzero), (tile, out)| {
                let count = out.len() / width;
                let gathered = &mut gathered[..count * depth];
                for (i, f) in gathered.chunks_exact_mut(depth).enumerate() {
                    let p = tile * queries_per_tile + i;
                    query_gather(f, p, x, cin, geometry, nonzero);
                }
                crate::host::gemm(out, gathered, expanded, [count, depth, width], false, false);
            },
        );
    out
}

/// The fused convolution for a few input channels on host buffers ([`convolve_expanded`], per
/// tile of queries that stays in cache); more channels take the irrep basis
/// (`super::irrep_conv::convolve`).
///
/// # Shapes
/// - `x`: `(S, 6, Cin)`, `expanded`: `W_g` as `(15 · 6 · Cin, 6 · Cout)`, both row-major;
/// - returns `(P, 6, Cout)` row-major.
pub(crate) fn convolve(
    x: &[f32],
    cin: usize,
    expanded: &[f32],
    geometry: &ConvGeometry,
) -> Vec<f32> {
    let depth = NUM_KERNEL_POINTS * NUM_ANCHORS * cin;
    if crate::profile::enabled() {
        crate::profile::gemm(
            [geometry.num_queries, depth, expanded.len() / depth],
            true,
            1,
        );
        crate::profile::flops(gather_flops(cin, geometry));
    }
    convolve_expanded(x, cin, expanded, geometry, (TILE_FLOATS / depth).max(1))
}

/// The arithmetic of [`query_gather`] over every query, for the profile: a multiply-add per
/// non-zero influence and input channel of each anchor.
pub(super) fn gather_flops(cin: usize, geometry: &ConvGeometry) -> f64 {
    let nonzero = geometry.influence.iter().filter(|&&w| w != 0.0).count();
    2.0 * nonzero as f64 * (NUM_ANCHORS * cin) as f64
}

/// For each support point, the flat neighbour entries `p · n + j` that name it, ascending.
pub(super) struct TransposedNeighbors {
    /// Support point `s` owns `entries[offsets[s]..offsets[s + 1]]`.
    pub(super) offsets: Vec<usize>,
    entries: Vec<usize>,
}

impl TransposedNeighbors {
    pub(super) fn new(geometry: &ConvGeometry) -> Self {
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

/// The gathered-feature gradients `dF` (`(end − start, 15, 6 · Cin)`) of a chunk of queries.
pub(super) struct Chunk<'a> {
    pub(super) start: usize,
    pub(super) end: usize,
    pub(super) d_gathered: &'a [f32],
}

/// `dx[s] += Σ_{(p, j): nb[p, j] = s} Σ_k h[p, k, j] dF[p, k]` over the chunk's queries, in
/// parallel over support points; `cursors[s]` is where support point `s` resumes in its
/// ascending entries, so every row adds its terms in query order whatever the chunking.
pub(super) fn scatter(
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

/// Max over each query's neighbours, a zero row standing for the sentinel (the official
/// `max_pool` pads with zeros), and the support row each maximum came from (the first on ties;
/// the sentinel `S` for the zero row).
///
/// # Shapes
/// - `x`: `(S, width)` row-major;
/// - returns `(P, width)` twice.
pub fn max_pool(x: &[f32], width: usize, geometry: &ConvGeometry) -> (Vec<f32>, Vec<u32>) {
    let n = geometry.num_neighbors;
    let sentinel = geometry.num_support as u32;
    let mut out = vec![f32::NEG_INFINITY; geometry.num_queries * width];
    let mut sources = vec![sentinel; geometry.num_queries * width];
    out.par_chunks_mut(width)
        .zip(sources.par_chunks_mut(width))
        .zip(geometry.neighbors.par_chunks(n))
        .for_each(|((o, from), row)| {
            for &s in row {
                let xs = x.get(s * width..(s + 1) * width);
                for (c, (m, f)) in o.iter_mut().zip(from.iter_mut()).enumerate() {
                    let v = xs.map_or(0.0, |xs| xs[c]);
                    if v > *m {
                        *m = v;
                        *f = s as u32;
                    }
                }
            }
        });
    (out, sources)
}

/// The maxima of [`max_pool`] without their sources (the inference path needs no backward):
/// without the argmax bookkeeping the loop over channels vectorises.
///
/// # Shapes
/// - `x`: `(S, width)` row-major;
/// - returns `(P, width)`.
pub fn max_pool_values(x: &[f32], width: usize, geometry: &ConvGeometry) -> Vec<f32> {
    let n = geometry.num_neighbors;
    let mut out = vec![f32::NEG_INFINITY; geometry.num_queries * width];
    out.par_chunks_mut(width)
        .zip(geometry.neighbors.par_chunks(n))
        .for_each(|(o, row)| {
            for &s in row {
                match x.get(s * width..(s + 1) * width) {
                    Some(xs) => o.iter_mut().zip(xs).for_each(|(m, &v)| *m = m.max(v)),
                    None => o.iter_mut().for_each(|m| *m = m.max(0.0)),
                }
            }
        });
    out
}

/// Per-channel `[Σ_rows d; Σ_rows d²]` of `d = x[row, c] - shift[c]` in `f64`, in one pass,
/// in fixed row blocks added in order (so the result does not depend on the thread count).
/// Accumulating per channel keeps the inner loop free of a serial dependency, so it vectorises.
fn shifted_channel_sums(x: &[f32], shift: &[f64]) -> Vec<f64> {
    let c = shift.len();
    let partials = x
        .par_chunks(ROWS_PER_PARTIAL * c)
        .map(|block| {
            let mut sums = vec![0.0f64; 2 * c];
            let (first, second) = sums.split_at_mut(c);
            for row in block.chunks_exact(c) {
                for (((s1, s2), &v), &m) in
                    first.iter_mut().zip(second.iter_mut()).zip(row).zip(shift)
                {
                    let d = f64::from(v) - m;
                    *s1 += d;
                    *s2 += d * d;
                }
            }
            sums
        })
        .collect();
    crate::host::add_partials_in_order(partials, 2 * c)
}

/// The per-channel mean and variance of `(M, C)` rows with statistics per group of
/// `C / groups` channels over all M rows, as [`group_norm`] uses them: one pass of sums shifted
/// by the first row (a value of each channel's own range, so the sum of squares does not lose
/// the variance to cancellation as raw moments would), then per group, in `f64`,
/// `Σ (x - m)² = Σ_ch [Σ d² + 2 (shift - m) Σ d + M (shift - m)²]`.
fn group_statistics(x: &[f32], c: usize, groups: usize) -> (Vec<f64>, Vec<f64>) {
    let per_group = c / groups;
    let rows = x.len() / c;
    let count = (rows * per_group) as f64;
    let shift: Vec<f64> = x.get(..c).map_or(vec![0.0; c], |row| {
        row.iter().map(|&v| f64::from(v)).collect()
    });
    let sums = shifted_channel_sums(x, &shift);
    let (first, second) = sums.split_at(c);
    let mut means = vec![0.0; c];
    let mut variances = vec![0.0; c];
    for g in 0..groups {
        let channels = g * per_group..(g + 1) * per_group;
        let mean = channels
            .clone()
            .map(|ch| shift[ch] * rows as f64 + first[ch])
            .sum::<f64>()
            / count;
        let squares: f64 = channels
            .clone()
            .map(|ch| {
                let offset = shift[ch] - mean;
                second[ch] + 2.0 * offset * first[ch] + rows as f64 * offset * offset
            })
            .sum();
        for ch in channels {
            means[ch] = mean;
            variances[ch] = (squares / count).max(0.0);
        }
    }
    (means, variances)
}

/// GroupNorm of `(M, C)` rows in place, statistics per group of `C / groups` channels over all
/// M rows (mean, then the mean square of the centred values, in `f64`), then the affine map and,
/// with `slope`, LeakyReLU. Returns the per-channel means and variances it used (the training
/// backward reuses them instead of two more passes over the input).
///
/// # Shapes
/// `x`: `(M, C)` row-major; `weight`, `bias`: `(C)`.
pub fn group_norm(
    x: &mut [f32],
    weight: &[f32],
    bias: &[f32],
    groups: usize,
    eps: f64,
    slope: Option<f32>,
) -> (Vec<f64>, Vec<f64>) {
    let c = weight.len();
    let (means, variances) = group_statistics(x, c, groups);
    let (scale, shift) = norm_affine(&means, &variances, weight, bias, eps);
    // LeakyReLU with a slope below 1 is max(y, slope · y); slope 1 is the identity.
    let slope = slope.unwrap_or(1.0);
    x.par_chunks_mut(ROWS_PER_PARTIAL * c).for_each(|block| {
        for row in block.chunks_exact_mut(c) {
            for ((v, &s), &b) in row.iter_mut().zip(&scale).zip(&shift) {
                let y = *v * s + b;
                *v = y.max(y * slope);
            }
        }
    });
    (means, variances)
}

/// GroupNorm as a per-channel `x * scale + shift` (in `f32`, as the forward and the training
/// backward both round it).
pub(super) fn norm_affine(
    means: &[f64],
    variances: &[f64],
    weight: &[f32],
    bias: &[f32],
    eps: f64,
) -> (Vec<f32>, Vec<f32>) {
    (0..weight.len())
        .map(|ch| {
            let s = f64::from(weight[ch]) / (variances[ch] + eps).sqrt();
            (s as f32, (f64::from(bias[ch]) - means[ch] * s) as f32)
        })
        .unzip()
}

/// The affine parameters and group count of one GroupNorm, for [`norm_join`].
#[derive(Debug, Clone, Copy)]
pub struct NormParams<'a> {
    /// Per-channel scale `(C)`.
    pub weight: &'a [f32],
    /// Per-channel shift `(C)`.
    pub bias: &'a [f32],
    /// Groups of `C / groups` channels sharing statistics.
    pub groups: usize,
}

/// The bottleneck block's tail in one pass over its output: `y = LeakyReLU(GN_y(y) + GN_s(s))`,
/// or `LeakyReLU(GN_y(y) + s)` without `s_norm`. Its composed twin is [`group_norm`] on each
/// (no slope), then [`add_leaky`]; the values are the same bytes, as each element takes the same
/// operations in the same order, and the two normalised tensors are never written.
///
/// # Shapes
/// `y`, `s`: `(M, C)` row-major.
pub fn norm_join(
    y: &mut [f32],
    y_norm: NormParams<'_>,
    s: &[f32],
    s_norm: Option<NormParams<'_>>,
    eps: f64,
    slope: f32,
) {
    let c = y_norm.weight.len();
    let affine = |x: &[f32], p: NormParams<'_>| {
        let (means, variances) = group_statistics(x, c, p.groups);
        norm_affine(&means, &variances, p.weight, p.bias, eps)
    };
    let (y_scale, y_shift) = affine(y, y_norm);
    let s_affine = s_norm.map(|p| affine(s, p));
    y.par_chunks_mut(ROWS_PER_PARTIAL * c)
        .zip(s.par_chunks(ROWS_PER_PARTIAL * c))
        .for_each(|(y, s)| {
            for (y, s) in y.chunks_exact_mut(c).zip(s.chunks_exact(c)) {
                match &s_affine {
                    Some((s_scale, s_shift)) => {
                        for ((((v, &t), &a), &b), (&sa, &sb)) in y
                            .iter_mut()
                            .zip(s)
                            .zip(&y_scale)
                            .zip(&y_shift)
                            .zip(s_scale.iter().zip(s_shift))
                        {
                            let sum = (*v * a + b) + (t * sa + sb);
                            *v = sum.max(sum * slope);
                        }
                    }
                    None => {
                        for (((v, &t), &a), &b) in y.iter_mut().zip(s).zip(&y_scale).zip(&y_shift) {
                            let sum = (*v * a + b) + t;
                            *v = sum.max(sum * slope);
                        }
                    }
                }
            }
        });
}

/// `x = LeakyReLU(x + y)` in place (the residual join of the bottleneck block).
///
/// # Shapes
/// `x`, `y`: the same length.
pub fn add_leaky(x: &mut [f32], y: &[f32], slope: f32) {
    x.par_chunks_mut(1 << 16)
        .zip(y.par_chunks(1 << 16))
        .for_each(|(x, y)| {
            for (a, &b) in x.iter_mut().zip(y) {
                let s = *a + b;
                *a = s.max(s * slope);
            }
        });
}

#[cfg(test)]
mod tests {
    use burn::tensor::Device;

    use super::super::geometry::NeighborIndices;
    use super::*;

    #[test]
    fn one_pass_group_statistics_match_the_two_pass_definition_far_from_zero() {
        // Channels with means of 1e3 and spreads of 1e-2: raw moments would lose the variance.
        let (rows, c, groups) = (2 * ROWS_PER_PARTIAL + 5, 6, 2);
        let draws = crate::test_util::uniform_values(rows * c, 17);
        let x: Vec<f32> = draws
            .iter()
            .enumerate()
            .map(|(i, &v)| (1000.0 + (i % c) as f64 * 0.01 + v * 0.01) as f32)
            .collect();
        let (means, variances) = group_statistics(&x, c, groups);
        let per_group = c / groups;
        for g in 0..groups {
            let values: Vec<f64> = x
                .chunks_exact(c)
                .flat_map(|row| &row[g * per_group..(g + 1) * per_group])
                .map(|&v| f64::from(v))
                .collect();
            let mean = values.iter().sum::<f64>() / values.len() as f64;
            let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / values.len() as f64;
            for ch in g * per_group..(g + 1) * per_group {
                assert!(
                    (means[ch] - mean).abs() <= 1e-12 * mean,
                    "{} {mean}",
                    means[ch]
                );
                assert!(
                    (variances[ch] - var).abs() <= 1e-9 * var,
                    "{} {var}",
                    variances[ch]
                );
            }
        }
    }

    #[test]
    fn norm_join_gives_the_bytes_of_its_composed_twin() {
        let (rows, c, groups) = (ROWS_PER_PARTIAL + 37, 24, 4);
        let draws = crate::test_util::uniform_values(2 * rows * c + 4 * c, 31);
        let f = |range: std::ops::Range<usize>, scale: f64, offset: f64| -> Vec<f32> {
            draws[range]
                .iter()
                .map(|&v| (v * scale + offset) as f32)
                .collect()
        };
        let y = f(0..rows * c, 3.0, 0.5);
        let s = f(rows * c..2 * rows * c, 0.2, -1.0);
        let params: Vec<Vec<f32>> = (0..4)
            .map(|i| f(2 * rows * c + i * c..2 * rows * c + (i + 1) * c, 1.0, 0.3))
            .collect();
        let norm = |i: usize| NormParams {
            weight: &params[i],
            bias: &params[i + 1],
            groups,
        };
        for with_norm in [true, false] {
            let mut twin_y = y.clone();
            group_norm(
                &mut twin_y,
                norm(0).weight,
                norm(0).bias,
                groups,
                GROUP_NORM_EPS,
                None,
            );
            let mut twin_s = s.clone();
            if with_norm {
                group_norm(
                    &mut twin_s,
                    norm(2).weight,
                    norm(2).bias,
                    groups,
                    GROUP_NORM_EPS,
                    None,
                );
            }
            add_leaky(&mut twin_y, &twin_s, 0.1);
            let mut fused = y.clone();
            norm_join(
                &mut fused,
                norm(0),
                &s,
                with_norm.then(|| norm(2)),
                GROUP_NORM_EPS,
                0.1,
            );
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                bits(&fused),
                bits(&twin_y),
                "with the shortcut's norm: {with_norm}"
            );
            assert!(fused.iter().any(|&v| v < 0.0) && fused.iter().any(|&v| v > 0.0));
        }
    }

    #[test]
    fn sum_rows_gives_the_bytes_of_the_plain_sum_at_every_blocking() {
        // Widths below, between and across the 64- and 16-column blocks, at an offset column.
        let rows = 9usize;
        for (width, column, columns) in [(6, 0, 6), (48, 0, 48), (200, 8, 150), (400, 3, 397)] {
            let draws = crate::test_util::uniform_values(rows * width + rows, 99 + width as u64);
            let x: Vec<f32> = draws[..rows * width].iter().map(|&v| v as f32).collect();
            let terms: Vec<(usize, f32)> = [7usize, 0, 3, 3, 8]
                .iter()
                .zip(&draws[rows * width..])
                .map(|(&s, &w)| (s, w as f32))
                .collect();
            let mut got = vec![f32::NAN; columns];
            sum_rows(&mut got, &terms, &x, width, column);
            let mut expected = vec![0.0f32; columns];
            for &(s, w) in &terms {
                for (i, o) in expected.iter_mut().enumerate() {
                    *o += w * x[s * width + column + i];
                }
            }
            let same = got
                .iter()
                .zip(&expected)
                .all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(same, "width {width}: {got:?} against {expected:?}");
        }
    }

    #[test]
    fn max_pool_values_are_the_maxima_of_max_pool() {
        // 40 support rows, 25 queries of 7 neighbours, some the sentinel (40); values of both
        // signs, so the sentinel's zero wins some channels and loses others.
        let (support, queries, n, width) = (40usize, 25usize, 7usize, 12usize);
        let draws = crate::test_util::uniform_values(queries * n + support * width, 12345);
        let (picks, values) = draws.split_at(queries * n);
        let neighbors = NeighborIndices {
            num_rows: queries,
            num_cols: n,
            indices: picks
                .iter()
                .map(|&v| (((v + 1.0) / 2.0 * (support + 1) as f64) as usize).min(support))
                .collect(),
            sentinel: support,
        };
        let x: Vec<f32> = values.iter().map(|&v| v as f32 - 0.2).collect();
        let points: Vec<[f32; 3]> = (0..support).map(|i| [i as f32 * 0.01, 0.0, 0.0]).collect();
        let geometry = ConvGeometry::new(
            &points[..queries],
            &points,
            &neighbors,
            0.05,
            0.04,
            &Device::flex(),
        )
        .expect("geometry");
        let (expected, _) = max_pool(&x, width, &geometry);
        assert_eq!(max_pool_values(&x, width, &geometry), expected);
    }
}
