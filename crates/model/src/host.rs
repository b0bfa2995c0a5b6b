//! The fused-kernel inference path.
//!
//! Gathers, small batched products and chains of element-wise ops cost far more than their
//! arithmetic on burn's Flex CPU backend (each op is a separate pass over memory, the neighbour
//! gather of a stage-0 convolution alone is ~1 GB). For inference on Flex the hot spots therefore
//! run as fused Rust kernels over the tensors' host buffers ([`crate::backbone::host`],
//! the embedding's table lookup), with their GEMMs by faer straight into the output buffer
//! (burn's CPU matmul zero-fills a buffer and copies it once more to align it before it writes
//! the product). Everywhere else (autodiff devices, GPU backends, `f64`) the same functions run
//! as composed burn ops, which is the differentiable definition; tests check that both paths
//! agree.

use std::cell::Cell;

use burn::backend::Flex;
use burn::backend::flex::FlexTensor;
use burn::nn::Linear;
use burn::tensor::{DType, Device, Tensor, TensorData};
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

thread_local! {
    /// Set while [`composed`] runs: every op takes its composed twin on this thread.
    static COMPOSED: Cell<bool> = const { Cell::new(false) };
}

/// Runs `f` with the fused kernels off on this thread, inference and training alike: every op
/// takes its composed twin (for tests and benchmarks that compare the two paths in one process).
pub fn composed<R>(f: impl FnOnce() -> R) -> R {
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            COMPOSED.set(self.0);
        }
    }
    let _restore = Restore(COMPOSED.replace(true));
    f()
}

/// Whether `tensor` takes the fused-kernel path: an `f32` tensor on the Flex device without
/// autodiff (outside [`composed`]).
pub fn enabled<const D: usize>(tensor: &Tensor<D>) -> bool {
    let device = tensor.device();
    tensor.dtype() == DType::F32
        && !device.is_autodiff()
        && device == Device::flex()
        && !COMPOSED.get()
}

/// Whether `tensor` takes the fused training path ([`crate::backward`]): an `f32` tensor on the
/// Flex device with autodiff (outside [`composed`]).
pub fn trainable<const D: usize>(tensor: &Tensor<D>) -> bool {
    let device = tensor.device();
    tensor.dtype() == DType::F32
        && device.is_autodiff()
        && device.inner() == Device::flex()
        && !COMPOSED.get()
}

/// Runs `kernel` on the row-major values of `tensor` in place and returns the tensor (no copy
/// when the buffer is not shared: `into_data` hands it over, unlike converting it to a `Vec`,
/// which re-allocates to drop burn's alignment).
///
/// # Panics
/// If the tensor is not `f32` (callers check [`enabled`] first).
pub(crate) fn in_place<const D: usize>(
    tensor: Tensor<D>,
    kernel: impl FnOnce(&mut [f32]),
) -> Tensor<D> {
    let device = tensor.device();
    let mut data = tensor.into_data();
    kernel(
        data.as_mut_slice::<f32>()
            .expect("the fused path runs on f32 tensors"),
    );
    Tensor::from_data(data, &device)
}

/// A tensor of `shape` from row-major values.
pub(crate) fn from_host<const D: usize>(
    values: Vec<f32>,
    shape: [usize; D],
    device: &Device,
) -> Tensor<D> {
    Tensor::from_data(TensorData::new(values, shape), device)
}

/// A read-only view of the `f32` host buffer of a Flex tensor. It shares the buffer, so unlike
/// `into_data` it copies nothing when other handles hold it too (only a strided tensor is made
/// contiguous first).
pub(crate) struct HostView(FlexTensor);

impl HostView {
    /// Views `tensor` (callers check [`enabled`] first).
    ///
    /// # Panics
    /// If `tensor` is not on the Flex device.
    pub(crate) fn new<const D: usize>(tensor: &Tensor<D>) -> Self {
        let primitive = tensor
            .clone()
            .try_into_primitive::<Flex>()
            .expect("the fused path runs on Flex tensors");
        if primitive.is_contiguous() && primitive.layout().start_offset() == 0 {
            Self(primitive)
        } else {
            Self(primitive.to_contiguous())
        }
    }

    /// The values, row-major.
    pub(crate) fn values(&self) -> &[f32] {
        &self.0.storage::<f32>()[..self.0.layout().num_elements()]
    }
}

/// `out = a · b` (with `accumulate`: `out += a · b`) for row-major `a: (m, k)`, `b: (k, n)` and
/// `out: (m, n)`. `parallel` splits one large product over the rayon pool; inside a rayon task
/// pass `false`.
pub(crate) fn gemm(
    out: &mut [f32],
    a: &[f32],
    b: &[f32],
    [m, k, n]: [usize; 3],
    accumulate: bool,
    parallel: bool,
) {
    matmul_views(
        MatMut::from_row_major_slice_mut(out, m, n),
        MatRef::from_row_major_slice(a, m, k),
        MatRef::from_row_major_slice(b, k, n),
        accumulate,
        parallel,
    );
}

/// [`gemm`] on faer views (for transposed operands: `view.transpose()`).
pub(crate) fn matmul_views(
    out: MatMut<'_, f32>,
    a: MatRef<'_, f32>,
    b: MatRef<'_, f32>,
    accumulate: bool,
    parallel: bool,
) {
    matmul(
        out,
        if accumulate {
            Accum::Add
        } else {
            Accum::Replace
        },
        a,
        b,
        1.0f32,
        if parallel { Par::rayon(0) } else { Par::Seq },
    );
}

/// Output floats per task of [`linear_fused`]: a tile of rows whose output stays in cache while the
/// bias is written and the product added to it (256 KiB).
const LINEAR_TILE_FLOATS: usize = 1 << 16;

/// `layer(x)` over the last axis on the fused path (callers check [`enabled`]; the dispatch is
/// [`crate::layers::linear`]): one GEMM per tile of rows onto the bias-initialised output (see
/// [`LINEAR_TILE_FLOATS`]).
///
/// # Shapes
/// `x`: `[..., in]` -> `[..., out]`.
pub(crate) fn linear_fused<const D: usize>(layer: &Linear, x: Tensor<D>) -> Tensor<D> {
    let device = x.device();
    let mut dims = x.dims();
    let [cin, cout] = layer.weight.dims();
    let rows = dims[..D - 1].iter().product::<usize>();
    let input = HostView::new(&x);
    drop(x);
    let weight = HostView::new(&layer.weight.val());
    let bias = layer.bias.as_ref().map(|bias| HostView::new(&bias.val()));
    let out = linear_rows(
        input.values(),
        weight.values(),
        bias.as_ref().map(HostView::values),
        [rows, cin, cout],
    );
    dims[D - 1] = cout;
    from_host(out, dims, &device)
}

/// `x · W + b` for row-major `x: (rows, in)`, `W: (in, out)`, `b: (out)`: one GEMM per tile of
/// rows onto its bias-initialised output, in parallel over tiles.
pub(crate) fn linear_rows(
    input: &[f32],
    weight: &[f32],
    bias: Option<&[f32]>,
    [rows, cin, cout]: [usize; 3],
) -> Vec<f32> {
    use rayon::prelude::*;
    crate::profile::gemm([rows, cin, cout], true, 1);
    let tile_rows = (LINEAR_TILE_FLOATS / cout).max(1);
    let mut out = zeroed(rows * cout);
    out.par_chunks_mut(tile_rows * cout)
        .enumerate()
        .for_each(|(tile, out)| {
            let count = out.len() / cout;
            if let Some(bias) = bias {
                out.chunks_exact_mut(cout)
                    .for_each(|row| row.copy_from_slice(bias));
            }
            let start = tile * tile_rows * cin;
            gemm(
                out,
                &input[start..start + count * cin],
                weight,
                [count, cin, cout],
                true,
                false,
            );
        });
    out
}

/// `e^x` in `f32` from arithmetic only, so that loops over it vectorise (libm's `expf` is one
/// call per element): `2^n · p(r)` with `n = round(x / ln 2)`, `r = x − n ln 2` (ln 2 in two
/// parts) and the degree-7 Taylor polynomial `p` on `|r| ≤ ln 2 / 2` (truncation < 4e-9).
/// Within a few ulp of `f32::exp` for `x ≤ 88`; 0 below −87.33, where `f32` has no normal
/// result.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LOG2_E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // Adding and subtracting 1.5 · 2^23 rounds to the nearest integer.
    const ROUND: f32 = 12_582_912.0;
    const LOWEST: f32 = -87.33;
    let clamped = x.clamp(LOWEST, 88.0);
    let shifted = clamped * LOG2_E + ROUND;
    let n = shifted - ROUND;
    let r = (clamped - n * LN2_HI) - n * LN2_LO;
    let mut p = 1.0 / 5040.0;
    for c in [
        1.0 / 720.0,
        1.0 / 120.0,
        1.0 / 24.0,
        1.0 / 6.0,
        0.5,
        1.0,
        1.0,
    ] {
        p = p * r + c;
    }
    // The low mantissa bits of `shifted` hold n (two's complement), so 2^n needs no float to
    // int conversion (whose saturating semantics do not vectorise).
    let n_bits = shifted.to_bits().wrapping_sub(ROUND.to_bits());
    let scale = f32::from_bits(n_bits.wrapping_add(127) << 23);
    if x < LOWEST { 0.0 } else { p * scale }
}

/// Lanes of the vectorised reductions below.
const LANES: usize = 16;

/// Softmax over the last axis: in place with [`exp`] on the fused path, else burn's.
///
/// # Shapes
/// `x`: `[..., n]` -> `[..., n]`.
pub fn softmax_last<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    if !enabled(&x) {
        return burn::tensor::activation::softmax(x, D - 1);
    }
    let n = x.dims()[D - 1];
    in_place(x, |values| {
        use rayon::prelude::*;
        values.par_chunks_mut(n).for_each(|row| {
            let max = row.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
            row.iter_mut().for_each(|v| *v = exp(*v - max));
            let split = n - n % LANES;
            let mut sums = [0.0f32; LANES];
            for chunk in row[..split].chunks_exact(LANES) {
                sums.iter_mut().zip(chunk).for_each(|(s, &v)| *s += v);
            }
            let inverse = 1.0 / (sums.iter().sum::<f32>() + row[split..].iter().sum::<f32>());
            row.iter_mut().for_each(|v| *v *= inverse);
        });
    })
}

/// Concatenation of matrices along the columns: one row-interleaving copy on the fused path,
/// else `Tensor::cat`.
///
/// # Shapes
/// `parts[i]`: `(N, C_i)` -> `(N, Σ C_i)`.
pub fn cat_columns(parts: Vec<Tensor<2>>) -> Tensor<2> {
    use rayon::prelude::*;
    if !parts.iter().all(enabled) {
        return Tensor::cat(parts, 1);
    }
    let device = parts[0].device();
    let rows = parts[0].dims()[0];
    let widths: Vec<usize> = parts.iter().map(|p| p.dims()[1]).collect();
    let views: Vec<HostView> = parts.iter().map(HostView::new).collect();
    let width: usize = widths.iter().sum();
    let mut out = zeroed(rows * width);
    out.par_chunks_mut(width).enumerate().for_each(|(r, row)| {
        let mut start = 0;
        for (view, &w) in views.iter().zip(&widths) {
            row[start..start + w].copy_from_slice(&view.values()[r * w..(r + 1) * w]);
            start += w;
        }
    });
    from_host(out, [rows, width], &device)
}

/// The sum of per-block partial sums (each of length `len`), added in block order, so that a
/// parallel reduction does not depend on the thread count.
pub(crate) fn add_partials_in_order(partials: Vec<Vec<f64>>, len: usize) -> Vec<f64> {
    partials
        .into_iter()
        .fold(vec![0.0; len], |mut acc, partial| {
            acc.iter_mut().zip(partial).for_each(|(a, v)| *a += v);
            acc
        })
}

/// A zeroed buffer of `len` floats, written by the rayon pool: `vec![0.0; len]` zeroes a
/// reused large block with one thread (or leaves fresh pages to fault one task at a time).
pub(crate) fn zeroed(len: usize) -> Vec<f32> {
    use rayon::prelude::*;
    let mut out = Vec::with_capacity(len);
    out.par_extend(rayon::iter::repeat_n(0.0f32, len));
    out
}
