//! The convolution in the irrep basis of the anchors ([`super::irreps`]): the inference kernel
//! ([`convolve`]) and the training op with its backward ([`conv`]), for more than a few input
//! channels. The expanded weight `W_g` (`super::host::convolve_expanded`, and the composed burn
//! ops of `KpConvInterSo3::forward`) is the definition the tests compare with.

use burn::prelude::*;
use faer::{MatMut, MatRef};
use rayon::prelude::*;

use super::geometry::ConvGeometry;
use super::host::{
    CHUNK_FLOATS, Chunk, TransposedNeighbors, gather_flops, gather_scratch, query_gather, scatter,
    sum_rows,
};
use super::irreps::{INDEPENDENCE_TOLERANCE, IrrepBasis, NUM_PARTS, PAIRS};
use super::tables::NUM_ANCHORS;
use crate::backward::{FusedOp, apply};
use crate::host::{HostView, from_host, matmul_views, zeroed};

/// Largest transformed weight (floats) applied per tile of queries in one rayon task; larger
/// ones run per chunk of queries with parallel GEMMs.
const TILED_WEIGHT_FLOATS: usize = 1 << 18;
/// Floats of irrep features per tile of queries (512 KiB).
const TILE_FLOATS: usize = 1 << 17;

/// Per-thread buffers of one query's gather.
struct GatherScratch {
    gathered: Vec<f32>,
    nonzero: Vec<(usize, f32)>,
}

impl GatherScratch {
    fn new(cin: usize, geometry: &ConvGeometry) -> Self {
        Self {
            gathered: vec![0.0; PAIRS * cin],
            nonzero: gather_scratch(geometry),
        }
    }
}

/// The irrep features `z_ρ[p]` (`(dim ρ, n_ρ · Cin)` per part) of query `p`.
fn query_features(
    z: [&mut [f32]; NUM_PARTS],
    p: usize,
    x: &[f32],
    cin: usize,
    geometry: &ConvGeometry,
    basis: &IrrepBasis,
    scratch: &mut GatherScratch,
) {
    let GatherScratch { gathered, nonzero } = scratch;
    query_gather(gathered, p, x, cin, geometry, nonzero);
    for (z, part) in z.into_iter().zip(&basis.parts) {
        for (zim, terms) in z.chunks_exact_mut(cin).zip(&part.terms) {
            sum_rows(zim, terms, gathered, cin, 0);
        }
    }
}

/// Buffers of one block of queries: the features `z_ρ` and the products `y_ρ` per part.
struct Block {
    z: [Vec<f32>; NUM_PARTS],
    y: [Vec<f32>; NUM_PARTS],
}

impl Block {
    fn new(queries: usize, cin: usize, cout: usize, basis: &IrrepBasis) -> Self {
        Self {
            z: feature_widths(basis, cin).map(|w| vec![0.0; queries * w]),
            y: basis
                .parts
                .each_ref()
                .map(|p| vec![0.0; queries * p.dim * cout]),
        }
    }
}

/// The convolution of the queries `first..first + count` into `out` (`(count, 6, Cout)`):
/// features, one GEMM per part, the change back to anchors. With a `scratch` (inside a rayon
/// task) every step runs on this thread; without one each spreads over the rayon pool.
fn convolve_block(
    out: &mut [f32],
    first: usize,
    block: &mut Block,
    scratch: Option<&mut GatherScratch>,
    input: &Input<'_>,
) {
    let parallel = scratch.is_none();
    let Input {
        cin,
        cout,
        theta,
        basis,
        ..
    } = *input;
    let count = out.len() / (NUM_ANCHORS * cout);
    let widths = feature_widths(basis, cin);
    block_features(&mut block.z, first, count, scratch, input);
    for (q, part) in basis.parts.iter().enumerate() {
        let m = count * part.dim;
        crate::host::gemm(
            &mut block.y[q][..m * cout],
            &block.z[q][..count * widths[q]],
            &theta[q],
            [m, part.multiplicity() * cin, cout],
            false,
            parallel,
        );
    }
    let y = &block.y;
    let combine = |(p, out): (usize, &mut [f32])| {
        for (r, row) in out.chunks_exact_mut(cout).enumerate() {
            row.fill(0.0);
            for &(q, i, c) in &basis.combine[r] {
                let at = (p * basis.parts[q].dim + i) * cout;
                row.iter_mut()
                    .zip(&y[q][at..at + cout])
                    .for_each(|(o, &v)| *o += c * v);
            }
        }
    };
    if parallel {
        out.par_chunks_exact_mut(NUM_ANCHORS * cout)
            .enumerate()
            .for_each(combine);
    } else {
        out.chunks_exact_mut(NUM_ANCHORS * cout)
            .enumerate()
            .for_each(combine);
    }
}

/// Floats of each part's features per query: `dim ρ · n_ρ · Cin`.
fn feature_widths(basis: &IrrepBasis, cin: usize) -> [usize; NUM_PARTS] {
    basis
        .parts
        .each_ref()
        .map(|p| p.dim * p.multiplicity() * cin)
}

/// The irrep features of the queries `first..first + count` into `z` (per part
/// `(count · dim ρ, n_ρ · Cin)`); `scratch` as in [`convolve_block`].
fn block_features(
    z: &mut [Vec<f32>; NUM_PARTS],
    first: usize,
    count: usize,
    scratch: Option<&mut GatherScratch>,
    input: &Input<'_>,
) {
    let Input {
        x,
        cin,
        geometry,
        basis,
        ..
    } = *input;
    let widths = feature_widths(basis, cin);
    let [za, ze, zt] = z;
    let (za, ze, zt) = (
        &mut za[..count * widths[0]],
        &mut ze[..count * widths[1]],
        &mut zt[..count * widths[2]],
    );
    if let Some(scratch) = scratch {
        let rows = za
            .chunks_exact_mut(widths[0])
            .zip(ze.chunks_exact_mut(widths[1]))
            .zip(zt.chunks_exact_mut(widths[2]));
        for (i, ((a, e), t)) in rows.enumerate() {
            query_features([a, e, t], first + i, x, cin, geometry, basis, scratch);
        }
    } else {
        za.par_chunks_exact_mut(widths[0])
            .zip(ze.par_chunks_exact_mut(widths[1]))
            .zip(zt.par_chunks_exact_mut(widths[2]))
            .enumerate()
            .for_each_init(
                || GatherScratch::new(cin, geometry),
                |s, (i, ((a, e), t))| {
                    query_features([a, e, t], first + i, x, cin, geometry, basis, s);
                },
            );
    }
}

/// What every block of [`convolve`] reads.
#[derive(Clone, Copy)]
struct Input<'a> {
    x: &'a [f32],
    cin: usize,
    cout: usize,
    theta: &'a [Vec<f32>; NUM_PARTS],
    geometry: &'a ConvGeometry,
    basis: &'a IrrepBasis,
}

/// The convolution in the irrep basis ([`super::irreps`]), for `Cin` input channels:
/// the weight transformed once ([`IrrepBasis::weights`]); a small one applied per tile of
/// `queries_per_block` queries in one rayon task each, a large one per chunk of that many queries
/// with parallel steps. The same map as the expanded weight `W_g`.
///
/// # Shapes
/// - `x`: `(S, 6, Cin)`, `weight`: `(num_rows · Cin, Cout)`, both row-major;
/// - returns `(P, 6, Cout)` row-major.
pub fn convolve_with(
    x: &[f32],
    cin: usize,
    weight: &[f32],
    geometry: &ConvGeometry,
    basis: &IrrepBasis,
    queries_per_block: usize,
    tiled: bool,
) -> Vec<f32> {
    let cout = weight.len() / (basis.num_rows * cin);
    let theta = crate::profile::span("irrep weights", || basis.weights(weight, cin));
    let input = Input {
        x,
        cin,
        cout,
        theta: &theta,
        geometry,
        basis,
    };
    let mut out = crate::host::zeroed(geometry.num_queries * NUM_ANCHORS * cout);
    let per_block = queries_per_block.max(1);
    let block_len = per_block * NUM_ANCHORS * cout;
    if tiled {
        out.par_chunks_mut(block_len).enumerate().for_each_init(
            || {
                let block = Block::new(per_block, cin, cout, basis);
                (block, GatherScratch::new(cin, geometry))
            },
            |(block, scratch), (tile, out)| {
                convolve_block(out, tile * per_block, block, Some(scratch), &input);
            },
        );
    } else {
        let mut block = Block::new(per_block.min(geometry.num_queries.max(1)), cin, cout, basis);
        for (chunk, out) in out.chunks_mut(block_len).enumerate() {
            convolve_block(out, chunk * per_block, &mut block, None, &input);
        }
    }
    out
}

/// [`convolve_with`] with the block sizes of the fused path: tiles that stay in cache for a
/// weight of up to 256 Ki floats, chunks of bounded memory above.
///
/// # Shapes
/// As [`convolve_with`], with `weight` `(num_rows · Cin, Cout)`.
pub fn convolve(
    x: &[f32],
    cin: usize,
    weight: &[f32],
    geometry: &ConvGeometry,
    basis: &IrrepBasis,
) -> Vec<f32> {
    let width = basis.feature_width() * cin;
    if crate::profile::enabled() {
        count_arithmetic(cin, weight.len() / (basis.num_rows * cin), geometry, basis);
    }
    if weight.len() <= TILED_WEIGHT_FLOATS {
        convolve_with(x, cin, weight, geometry, basis, TILE_FLOATS / width, true)
    } else {
        let per_chunk = (CHUNK_FLOATS / width).clamp(1, geometry.num_queries.max(1));
        convolve_with(x, cin, weight, geometry, basis, per_chunk, false)
    }
}

/// Counts the arithmetic of [`convolve`] in the open profile span: the gather, the feature sums
/// (a multiply-add per term and input channel), the GEMM of each part, the change back to the
/// anchors and the weight transform.
fn count_arithmetic(cin: usize, cout: usize, geometry: &ConvGeometry, basis: &IrrepBasis) {
    let p = geometry.num_queries;
    let terms: usize = basis
        .parts
        .iter()
        .map(|part| part.terms.iter().map(Vec::len).sum::<usize>())
        .sum();
    let combine: usize = basis.combine.iter().map(Vec::len).sum();
    let mut flops =
        gather_flops(cin, geometry) + 2.0 * (terms * p * cin + combine * p * cout) as f64;
    for part in &basis.parts {
        let n = part.multiplicity();
        crate::profile::gemm([p * part.dim, n * cin, cout], true, 1);
        flops += 2.0 * (n * basis.num_rows * cin * cout) as f64;
    }
    crate::profile::flops(flops);
}

/// The convolution in the irrep basis as a training op ([`conv`]). Backward, per chunk of
/// queries: `dy_ρ = U_ρ dOut`; `dθ_ρ += z_ρᵀ dy_ρ` (the features recomputed, not stored);
/// `dz_ρ = dy_ρ θ_ρᵀ`, then `dF` by the transpose of the feature terms, scattered onto the
/// support rows ([`scatter`]); finally `dW = Tᵀ dθ`.
#[derive(Debug)]
pub(super) struct IrrepConvOp {
    pub(super) cin: usize,
    pub(super) basis: &'static IrrepBasis,
    pub(super) geometry: ConvGeometry,
}

impl FusedOp<2> for IrrepConvOp {
    /// `(x, weight)`.
    type Saved = (Tensor<2>, Tensor<2>);

    fn forward(&self, [x, weight]: [Tensor<2>; 2]) -> (Tensor<2>, Self::Saved) {
        let device = x.device();
        let out = convolve(
            HostView::new(&x).values(),
            self.cin,
            HostView::new(&weight).values(),
            &self.geometry,
            self.basis,
        );
        let width = NUM_ANCHORS * weight.dims()[1];
        let out = from_host(out, [self.geometry.num_queries, width], &device);
        (out, (x, weight))
    }

    fn backward(
        self,
        (x, weight): Self::Saved,
        grad: Tensor<2>,
        wanted: [bool; 2],
    ) -> [Option<Tensor<2>>; 2] {
        let device = grad.device();
        let (x_dims, w_dims) = (x.dims(), weight.dims());
        let per_chunk = (CHUNK_FLOATS / (self.basis.feature_width() * self.cin))
            .clamp(1, self.geometry.num_queries.max(1));
        let (dx, dw) = convolve_backward(
            HostView::new(&grad).values(),
            HostView::new(&x).values(),
            HostView::new(&weight).values(),
            &self,
            wanted,
            per_chunk,
        );
        [
            dx.map(|dx| from_host(dx, x_dims, &device)),
            dw.map(|dw| from_host(dw, w_dims, &device)),
        ]
    }
}

/// The gradients `(dx, dW)` of [`convolve`] (each only when wanted) from `grad = dOut`,
/// `per_chunk` queries at a time (`dx` does not depend on it).
///
/// # Shapes
/// - `grad`: `(P, 6, Cout)`, `x`: `(S, 6, Cin)`, `weight`: `(num_rows · Cin, Cout)`, all
///   row-major;
/// - returns `dx` shaped as `x`, `dW` as `weight`.
pub(super) fn convolve_backward(
    grad: &[f32],
    x: &[f32],
    weight: &[f32],
    op: &IrrepConvOp,
    [want_x, want_w]: [bool; 2],
    per_chunk: usize,
) -> (Option<Vec<f32>>, Option<Vec<f32>>) {
    let IrrepConvOp {
        cin,
        basis,
        geometry,
    } = op;
    let (cin, basis) = (*cin, *basis);
    let cout = weight.len() / (basis.num_rows * cin);
    let theta = basis.weights(weight, cin);
    let input = Input {
        x,
        cin,
        cout,
        theta: &theta,
        geometry,
        basis,
    };
    let depths = basis.parts.each_ref().map(|p| p.multiplicity() * cin);
    let mut d_theta = want_w.then(|| depths.map(|d| vec![0.0f32; d * cout]));
    let mut dx = want_x.then(|| zeroed(x.len()));
    let transposed = want_x.then(|| TransposedNeighbors::new(geometry));
    let mut cursors = transposed
        .as_ref()
        .map(|t| t.offsets[..geometry.num_support].to_vec());
    let mut block = Block::new(per_chunk, cin, cout, basis);
    let mut d_gathered = if want_x {
        zeroed(per_chunk * PAIRS * cin)
    } else {
        Vec::new()
    };
    for start in (0..geometry.num_queries).step_by(per_chunk) {
        let count = per_chunk.min(geometry.num_queries - start);
        let g = &grad[start * NUM_ANCHORS * cout..][..count * NUM_ANCHORS * cout];
        part_gradients(&mut block.y, g, count, cout, basis);
        if let Some(d_theta) = &mut d_theta {
            block_features(&mut block.z, start, count, None, &input);
            for (q, part) in basis.parts.iter().enumerate() {
                let m = count * part.dim;
                matmul_views(
                    MatMut::from_row_major_slice_mut(&mut d_theta[q], depths[q], cout),
                    MatRef::from_row_major_slice(&block.z[q][..m * depths[q]], m, depths[q])
                        .transpose(),
                    MatRef::from_row_major_slice(&block.y[q][..m * cout], m, cout),
                    true,
                    true,
                );
            }
        }
        if let (Some(dx), Some(transposed), Some(cursors)) = (&mut dx, &transposed, &mut cursors) {
            for (q, part) in basis.parts.iter().enumerate() {
                let m = count * part.dim;
                matmul_views(
                    MatMut::from_row_major_slice_mut(
                        &mut block.z[q][..m * depths[q]],
                        m,
                        depths[q],
                    ),
                    MatRef::from_row_major_slice(&block.y[q][..m * cout], m, cout),
                    MatRef::from_row_major_slice(&theta[q], depths[q], cout).transpose(),
                    false,
                    true,
                );
            }
            let d_gathered = &mut d_gathered[..count * PAIRS * cin];
            unfold_features(d_gathered, &block.z, cin, basis);
            let chunk = Chunk {
                start,
                end: start + count,
                d_gathered,
            };
            scatter(dx, &chunk, cin, geometry, transposed, cursors);
        }
    }
    let dw = d_theta.map(|d| basis.weight_gradient(&d, cin, cout));
    (dx, dw)
}

/// `dy_ρ[p, i] = Σ_r U_ρ[i, r] dOut[p, r]` (the transpose of the change back to the anchors)
/// for `count` queries, in parallel.
///
/// # Shapes
/// `grad`: `(count, 6, Cout)`; `dy`: per part `(count · dim ρ, Cout)` (a prefix).
fn part_gradients(
    dy: &mut [Vec<f32>; NUM_PARTS],
    grad: &[f32],
    count: usize,
    cout: usize,
    basis: &IrrepBasis,
) {
    for (dy, part) in dy.iter_mut().zip(&basis.parts) {
        dy[..count * part.dim * cout]
            .par_chunks_exact_mut(part.dim * cout)
            .zip(grad.par_chunks_exact(NUM_ANCHORS * cout))
            .for_each(|(dy, g)| {
                for (row, ui) in dy.chunks_exact_mut(cout).zip(&part.u) {
                    row.fill(0.0);
                    for (gr, &c) in g.chunks_exact(cout).zip(ui) {
                        if c.abs() > INDEPENDENCE_TOLERANCE {
                            let c = c as f32;
                            row.iter_mut().zip(gr).for_each(|(o, &v)| *o += c * v);
                        }
                    }
                }
            });
    }
}

/// The transpose of the feature terms: `dF[p, k·6 + a] = Σ c · dz_ρ[p, i, m]` over the terms
/// `(k·6 + a, c)` of every `(ρ, i, m)`, per query in parallel.
///
/// # Shapes
/// `d_gathered`: `(count, 15 · 6 · Cin)`; `dz`: per part `(count · dim ρ, n_ρ · Cin)` (a prefix).
fn unfold_features(
    d_gathered: &mut [f32],
    dz: &[Vec<f32>; NUM_PARTS],
    cin: usize,
    basis: &IrrepBasis,
) {
    let widths = feature_widths(basis, cin);
    d_gathered
        .par_chunks_exact_mut(PAIRS * cin)
        .enumerate()
        .for_each(|(p, df)| {
            df.fill(0.0);
            for (q, part) in basis.parts.iter().enumerate() {
                let dzp = &dz[q][p * widths[q]..(p + 1) * widths[q]];
                for (dzim, terms) in dzp.chunks_exact(cin).zip(&part.terms) {
                    for &(ka, c) in terms {
                        df[ka * cin..(ka + 1) * cin]
                            .iter_mut()
                            .zip(dzim)
                            .for_each(|(o, &v)| *o += c * v);
                    }
                }
            }
        });
}

/// The convolution in the irrep basis as a training op (callers check
/// [`crate::host::trainable`]); the same map and gradients as the composed ops.
///
/// # Shapes
/// - `x`: `(S, 6, Cin)`; `weight`: the parameter as `(num_rows · Cin, Cout)`;
/// - returns `(P, 6, Cout)`.
pub(super) fn conv(
    x: Tensor<3>,
    weight: Tensor<2>,
    basis: &'static IrrepBasis,
    geometry: &ConvGeometry,
) -> Tensor<3> {
    let [s, a, cin] = x.dims();
    let op = IrrepConvOp {
        cin,
        basis,
        geometry: geometry.clone(),
    };
    let out = apply(op, [x.reshape([s, a * cin]), weight]);
    let [p, width] = out.dims();
    out.reshape([p, NUM_ANCHORS, width / NUM_ANCHORS])
}

#[cfg(test)]
mod tests {
    use burn::tensor::Device;

    use super::super::host::convolve_expanded;
    use super::super::irreps::{equivariant_basis, reference_basis};
    use super::super::tables::WeightRows;
    use super::*;

    #[test]
    fn irrep_convolution_equals_the_expanded_weight_tiled_and_chunked() {
        let (points, neighbors) = crate::test_util::tiny_cloud(30);
        let geometry = ConvGeometry::new(&points, &points, &neighbors, 0.06, 0.05, &Device::flex())
            .expect("geometry");
        let (cin, cout) = (5usize, 7usize);
        for (rows, basis) in [
            (WeightRows::equivariant(), equivariant_basis()),
            (WeightRows::reference(), reference_basis()),
        ] {
            let draws =
                crate::test_util::uniform_values(30 * 6 * cin + rows.num_rows * cin * cout, 77);
            let (x, w) = draws.split_at(30 * 6 * cin);
            let x: Vec<f32> = x.iter().map(|&v| v as f32).collect();
            let w: Vec<f32> = w.iter().map(|&v| v as f32).collect();
            // W_g[(k, a, c), (r, d)] = W[w(r, k, a), c, d]: the definition of the tying.
            let mut expanded = vec![0.0f32; PAIRS * cin * NUM_ANCHORS * cout];
            for (ka, r, c, d) in (0..PAIRS).flat_map(|ka| {
                (0..NUM_ANCHORS).flat_map(move |r| {
                    (0..cin).flat_map(move |c| (0..cout).map(move |d| (ka, r, c, d)))
                })
            }) {
                let row = rows.row(r, ka / NUM_ANCHORS, ka % NUM_ANCHORS);
                expanded[(ka * cin + c) * NUM_ANCHORS * cout + r * cout + d] =
                    w[(row * cin + c) * cout + d];
            }
            let expected = convolve_expanded(&x, cin, &expanded, &geometry, 4);
            let scale = expected.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            assert!(scale > 0.1, "a non-trivial output");
            for (per_block, tiled) in [(7, true), (11, false), (30, false)] {
                let got = convolve_with(&x, cin, &w, &geometry, basis, per_block, tiled);
                crate::test_util::assert_close_slice(
                    &got,
                    &expected,
                    1e-5 * f64::from(scale),
                    1e-5,
                    &format!(
                        "{} rows, {per_block} per block, tiled {tiled}",
                        rows.num_rows
                    ),
                );
            }
        }
    }
}
