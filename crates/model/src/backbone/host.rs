//! Fused CPU kernels of the backbone's inference path (see [`crate::host`]): the convolution's
//! gather, influence contraction and weight-row sums in one pass per query, max pooling and
//! GroupNorm with its activation. Each has a composed-op twin in `conv` / `blocks`; tests
//! compare the two.

use rayon::prelude::*;

use super::geometry::ConvGeometry;
use super::tables::{NUM_ANCHORS, NUM_KERNEL_POINTS, WeightRows};

/// Queries per rayon task (the per-query work is 10–100 µs).
pub(super) const QUERIES_PER_TASK: usize = 16;
/// Largest number of floats of the gathered neighbour features held at once; the queries are
/// processed in chunks of this size so memory stays bounded on large clouds.
pub(crate) const CHUNK_FLOATS: usize = 1 << 23;
/// Largest weight (floats) the fused path applies per tile of queries: it stays in the L2
/// cache beside the tile (1 MiB).
const TILED_WEIGHT_FLOATS: usize = 1 << 18;
/// Floats of weight-row sums per tile of queries (512 KiB).
const TILE_FLOATS: usize = 1 << 17;
/// GroupNorm epsilon of the official code (`nn.GroupNorm` default).
pub const GROUP_NORM_EPS: f64 = 1e-5;
/// Rows per partial sum of the GroupNorm statistics; partials are added in order, so the
/// result does not depend on the thread count.
const ROWS_PER_PARTIAL: usize = 4096;

/// `members[r · rows + w]`: the (kernel point, input anchor) pairs `k · 6 + a` summed into
/// `G[r, w]` (1, 2 or 4 of them).
pub(super) fn orbit_members(rows: &WeightRows) -> Vec<Vec<usize>> {
    let mut members = vec![Vec::new(); NUM_ANCHORS * rows.num_rows];
    for k in 0..NUM_KERNEL_POINTS {
        for a in 0..NUM_ANCHORS {
            for r in 0..NUM_ANCHORS {
                members[r * rows.num_rows + rows.row(r, k, a)].push(k * NUM_ANCHORS + a);
            }
        }
    }
    members
}

/// Per-thread buffers of [`query_sums`].
struct QueryScratch {
    /// `F[k, a, c]` of one query.
    gathered: Vec<f32>,
    /// The non-zero influences of one query: (support point, kernel point, influence).
    nonzero: Vec<(usize, usize, f32)>,
}

impl QueryScratch {
    fn new(cin: usize, geometry: &ConvGeometry) -> Self {
        Self {
            gathered: vec![0.0; NUM_KERNEL_POINTS * NUM_ANCHORS * cin],
            nonzero: vec![(0, 0, 0.0); NUM_KERNEL_POINTS * geometry.num_neighbors],
        }
    }
}

/// The row sums `g = G[p]` (`(6, rows, Cin)`) of query `p`, see [`orbit_sums`].
fn query_sums(
    g: &mut [f32],
    p: usize,
    x: &[f32],
    cin: usize,
    geometry: &ConvGeometry,
    members: &[Vec<usize>],
    scratch: &mut QueryScratch,
) {
    let QueryScratch { gathered, nonzero } = scratch;
    query_gather(gathered, p, x, cin, geometry, nonzero);
    for (gw, pairs) in g.chunks_exact_mut(cin).zip(members) {
        let (first, rest) = pairs.split_first().expect("every row has a pair");
        gw.copy_from_slice(&gathered[first * cin..(first + 1) * cin]);
        for &ka in rest {
            gw.iter_mut()
                .zip(&gathered[ka * cin..(ka + 1) * cin])
                .for_each(|(o, &v)| *o += v);
        }
    }
}

/// The gathered, influence-weighted features `f = F[p]` (`(15, 6, Cin)`) of query `p`, see
/// [`orbit_sums`]; `nonzero` is scratch for `15 · n` entries.
pub(super) fn query_gather(
    gathered: &mut [f32],
    p: usize,
    x: &[f32],
    cin: usize,
    geometry: &ConvGeometry,
    nonzero: &mut [(usize, usize, f32)],
) {
    let (n, width) = (geometry.num_neighbors, NUM_ANCHORS * cin);
    let h = &geometry.influence[p * NUM_KERNEL_POINTS * n..][..NUM_KERNEL_POINTS * n];
    // Compact the ~30 % non-zero influences without branching on each one.
    let mut count = 0;
    for (j, &s) in geometry.neighbors[p * n..(p + 1) * n].iter().enumerate() {
        for k in 0..NUM_KERNEL_POINTS {
            let w = h[k * n + j];
            nonzero[count] = (s, k, w);
            count += usize::from(w != 0.0);
        }
    }
    gathered.fill(0.0);
    for &(s, k, w) in &nonzero[..count] {
        // Sentinel neighbours have zero influence, so s is a support point.
        let xs = &x[s * width..(s + 1) * width];
        gathered[k * width..(k + 1) * width]
            .iter_mut()
            .zip(xs)
            .for_each(|(o, &v)| *o += w * v);
    }
}

/// The row sums `G[p, r, w, c] = Σ_{(k, a): w(r, k, a) = w} F[p, k, a, c]` of the gathered,
/// influence-weighted features `F[p, k, a, c] = Σ_j h[p, k, j] x[nb[p, j], a, c]`, for the
/// queries `queries` (sentinel neighbours contribute nothing). Contracting `G` with the
/// `(rows, Cin, Cout)` weight is the convolution, with GEMM depth `rows · Cin` instead of
/// `15 · 6 · Cin`.
///
/// # Shapes
/// - `x`: `(S, 6, Cin)` row-major;
/// - `out`: `(len(queries), 6, rows, Cin)` row-major.
pub fn orbit_sums(
    out: &mut [f32],
    x: &[f32],
    cin: usize,
    geometry: &ConvGeometry,
    rows: &WeightRows,
    queries: std::ops::Range<usize>,
) {
    let members = orbit_members(rows);
    let out_width = NUM_ANCHORS * rows.num_rows * cin;
    out.par_chunks_mut(QUERIES_PER_TASK * out_width)
        .enumerate()
        .for_each_init(
            || QueryScratch::new(cin, geometry),
            |scratch, (task, block)| {
                for (i, g) in block.chunks_mut(out_width).enumerate() {
                    let p = queries.start + task * QUERIES_PER_TASK + i;
                    query_sums(g, p, x, cin, geometry, &members, scratch);
                }
            },
        );
}

/// The whole convolution `out[p, r] = Σ_w G[p, r, w] · W[w]` for a weight small enough to stay
/// in cache: each rayon task computes the row sums of a few queries ([`orbit_sums`]) into a
/// cache-sized tile and multiplies it straight into its rows of the output.
///
/// # Shapes
/// - `x`: `(S, 6, Cin)`, `weight`: `(rows · Cin, Cout)`, both row-major;
/// - returns `(P, 6, Cout)` row-major.
pub fn convolve_tiled(
    x: &[f32],
    cin: usize,
    weight: &[f32],
    geometry: &ConvGeometry,
    rows: &WeightRows,
    queries_per_tile: usize,
) -> Vec<f32> {
    let members = orbit_members(rows);
    let depth = rows.num_rows * cin;
    let cout = weight.len() / depth;
    let mut out = crate::host::zeroed(geometry.num_queries * NUM_ANCHORS * cout);
    out.par_chunks_mut(queries_per_tile * NUM_ANCHORS * cout)
        .enumerate()
        .for_each_init(
            || {
                let sums = vec![0.0f32; queries_per_tile * NUM_ANCHORS * depth];
                (sums, QueryScratch::new(cin, geometry))
            },
            |(sums, scratch), (tile, out)| {
                let count = out.len() / (NUM_ANCHORS * cout);
                let sums = &mut sums[..count * NUM_ANCHORS * depth];
                for (i, g) in sums.chunks_exact_mut(NUM_ANCHORS * depth).enumerate() {
                    let p = tile * queries_per_tile + i;
                    query_sums(g, p, x, cin, geometry, &members, scratch);
                }
                contract_sums(out, sums, weight, cout, false);
            },
        );
    out
}

/// The convolution of [`convolve_tiled`] for a weight too large to stay in cache: per chunk of
/// `queries_per_chunk` queries, their row sums ([`orbit_sums`], in parallel) into one reused
/// buffer, then one parallel GEMM into the chunk's rows of the output.
///
/// # Shapes
/// As [`convolve_tiled`].
pub fn convolve_chunked(
    x: &[f32],
    cin: usize,
    weight: &[f32],
    geometry: &ConvGeometry,
    rows: &WeightRows,
    queries_per_chunk: usize,
) -> Vec<f32> {
    let depth = rows.num_rows * cin;
    let cout = weight.len() / depth;
    let mut out = crate::host::zeroed(geometry.num_queries * NUM_ANCHORS * cout);
    let mut sums = crate::host::zeroed(queries_per_chunk * NUM_ANCHORS * depth);
    for (i, out) in out
        .chunks_mut(queries_per_chunk * NUM_ANCHORS * cout)
        .enumerate()
    {
        let start = i * queries_per_chunk;
        let count = out.len() / (NUM_ANCHORS * cout);
        let sums = &mut sums[..count * NUM_ANCHORS * depth];
        orbit_sums(sums, x, cin, geometry, rows, start..start + count);
        contract_sums(out, sums, weight, cout, true);
    }
    out
}

/// `out = G · W` for row sums `G` (`(rows, depth)`) and a `(depth, cout)` weight, all
/// row-major; `parallel` as in [`crate::host::gemm`].
fn contract_sums(out: &mut [f32], sums: &[f32], weight: &[f32], cout: usize, parallel: bool) {
    let (rows, depth) = (out.len() / cout, weight.len() / cout);
    crate::host::gemm(out, sums, weight, [rows, depth, cout], false, parallel);
}

/// The convolution for very few input channels, where the weight-row sums cost more than
/// they save: `out[p] = F[p] · W_g` with the expanded weight `W_g` (`(15 · 6 · Cin, 6 · Cout)`,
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
                let nonzero = vec![(0, 0, 0.0); NUM_KERNEL_POINTS * geometry.num_neighbors];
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

/// How the fused convolution contracts the gathered features with its weight.
#[derive(Debug, Clone)]
pub(crate) enum Contraction {
    /// The gathered features `F` (`(15 · 6 · Cin)` per query) times the expanded weight `W_g`
    /// (`(15 · 6 · Cin, 6 · Cout)`).
    Expanded,
    /// The weight-row sums `G` (`(6, rows · Cin)` per query) times the parameter
    /// (`(rows · Cin, Cout)`).
    Sums(WeightRows),
}

/// The fused convolution on host buffers: [`convolve_expanded`], or for the row sums a
/// weight that fits in cache applied per tile of queries while their `G` is still in cache
/// ([`convolve_tiled`]), a larger one per chunk of queries by one parallel GEMM
/// ([`convolve_chunked`]).
///
/// # Shapes
/// - `x`: `(S, 6, Cin)` row-major;
/// - `weight`: `W_g` or the parameter, as `contraction` says, row-major;
/// - returns `(P, 6, Cout)` row-major.
pub(crate) fn convolve(
    x: &[f32],
    cin: usize,
    weight: &[f32],
    contraction: &Contraction,
    geometry: &ConvGeometry,
) -> Vec<f32> {
    if crate::profile::enabled() {
        count_arithmetic(cin, weight.len(), contraction, geometry);
    }
    match contraction {
        Contraction::Expanded => {
            let per_tile = (TILE_FLOATS / (NUM_KERNEL_POINTS * NUM_ANCHORS * cin)).max(1);
            convolve_expanded(x, cin, weight, geometry, per_tile)
        }
        Contraction::Sums(rows) => {
            let depth = rows.num_rows * cin;
            if weight.len() <= TILED_WEIGHT_FLOATS {
                let per_tile = (TILE_FLOATS / (NUM_ANCHORS * depth)).max(1);
                convolve_tiled(x, cin, weight, geometry, rows, per_tile)
            } else {
                let per_chunk =
                    (CHUNK_FLOATS / (NUM_ANCHORS * depth)).clamp(1, geometry.num_queries.max(1));
                convolve_chunked(x, cin, weight, geometry, rows, per_chunk)
            }
        }
    }
}

/// Counts the arithmetic of [`convolve`] in the open profile span: the gather (a multiply-add
/// per non-zero influence and input channel of each anchor), the weight-row sums (an add per
/// (kernel point, anchor) pair beyond the first of its row) and the GEMM.
fn count_arithmetic(
    cin: usize,
    weight_len: usize,
    contraction: &Contraction,
    geometry: &ConvGeometry,
) {
    let nonzero = geometry.influence.iter().filter(|&&w| w != 0.0).count();
    let (p, a) = (geometry.num_queries, NUM_ANCHORS);
    let gather = 2.0 * nonzero as f64 * (a * cin) as f64;
    match contraction {
        Contraction::Expanded => {
            let depth = NUM_KERNEL_POINTS * a * cin;
            crate::profile::gemm([p, depth, weight_len / depth], true, 1);
            crate::profile::flops(gather);
        }
        Contraction::Sums(rows) => {
            let depth = rows.num_rows * cin;
            crate::profile::gemm([p * a, depth, weight_len / depth], true, 1);
            let pairs = NUM_KERNEL_POINTS * a * a;
            let sums = (pairs - a * rows.num_rows) as f64 * (p * cin) as f64;
            crate::profile::flops(gather + sums);
        }
    }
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

/// Per-channel `Σ_rows term(x[row, c], centre[c])` in `f64`, in fixed row blocks added in order
/// (so the result does not depend on the thread count). Accumulating per channel keeps the
/// inner loop free of a serial dependency, so it vectorises.
fn channel_sums(x: &[f32], centre: &[f64], square: bool) -> Vec<f64> {
    let c = centre.len();
    x.par_chunks(ROWS_PER_PARTIAL * c)
        .map(|block| {
            let mut sums = vec![0.0f64; c];
            for row in block.chunks_exact(c) {
                for ((s, &v), &m) in sums.iter_mut().zip(row).zip(centre) {
                    let d = f64::from(v) - m;
                    *s += if square { d * d } else { d };
                }
            }
            sums
        })
        .collect::<Vec<_>>()
        .into_iter()
        .fold(vec![0.0; c], |mut acc, partial| {
            acc.iter_mut().zip(partial).for_each(|(a, v)| *a += v);
            acc
        })
}

/// The per-channel mean and variance of `(M, C)` rows with statistics per group of
/// `C / groups` channels over all M rows (mean, then the mean square of the centred values, in
/// `f64`), as [`group_norm`] uses them.
fn group_statistics(x: &[f32], c: usize, groups: usize) -> (Vec<f64>, Vec<f64>) {
    let per_group = c / groups;
    let count = (x.len() / c * per_group) as f64;
    let per_channel = |sums: Vec<f64>| -> Vec<f64> {
        let by_group: Vec<f64> = sums
            .chunks_exact(per_group)
            .map(|g| g.iter().sum())
            .collect();
        (0..c).map(|ch| by_group[ch / per_group] / count).collect()
    };
    let means = per_channel(channel_sums(x, &vec![0.0; c], false));
    let variances = per_channel(channel_sums(x, &means, true));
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
    let (scale, shift): (Vec<f32>, Vec<f32>) = (0..c)
        .map(|ch| {
            let s = f64::from(weight[ch]) / (variances[ch] + eps).sqrt();
            (s as f32, (f64::from(bias[ch]) - means[ch] * s) as f32)
        })
        .unzip();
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
