//! The fused-kernel training path: fused host kernels ([`crate::host`]) registered as custom
//! operations on `Autodiff<Flex>` with hand-written backward passes.
//!
//! burn's autodiff records every composed op of a training forward and replays its generic
//! backward (a neighbour gather's backward alone is a single-threaded scatter-add over the
//! whole gathered tensor). Where [`crate::host::trainable`] holds, a module runs its fused
//! kernel on the inner Flex tensors instead and records one node whose backward is a fused
//! kernel too ([`FusedOp`]). The composed twin stays the definition: tests compare both paths'
//! gradients and check them against finite differences; GPU backends and `f64` keep the
//! composed path.

use std::fmt::Debug;

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::{
    BalancedCheckpointing, CheckpointStrategy, NoCheckpointing,
};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::{Autodiff, DispatchKindConversion, DispatchTensor, Flex};
use burn::nn::Linear;
use burn::tensor::{GradientCheckpointingStrategy, Tensor};
use faer::{MatMut, MatRef};

use crate::host::{HostView, from_host, matmul_views};

/// A fused operation of `N` matrix inputs with its hand-written backward. Both passes run on
/// plain Flex tensors (no autodiff), so the fused inference kernels serve as the forward.
pub(crate) trait FusedOp<const N: usize>: Debug + Send + Sized + 'static {
    /// What the backward pass needs from the forward (tensor handles share their buffers).
    type Saved: Clone + Send + Debug + 'static;

    /// The output and what the backward pass needs.
    fn forward(&self, inputs: [Tensor<2>; N]) -> (Tensor<2>, Self::Saved);

    /// The gradients of the inputs marked in `wanted` (shaped like the inputs), from the
    /// output gradient `grad`.
    fn backward(
        self,
        saved: Self::Saved,
        grad: Tensor<2>,
        wanted: [bool; N],
    ) -> [Option<Tensor<2>>; N];
}

/// The autodiff node of a [`FusedOp`].
#[derive(Debug)]
struct Node<Op>(Op);

impl<Op: FusedOp<N>, const N: usize> Backward<Flex, N> for Node<Op> {
    type State = Op::Saved;

    fn backward(self, ops: Ops<Self::State, N>, grads: &mut Gradients, _: &mut Checkpointer) {
        let grad = Tensor::from_primitive::<Flex>(grads.consume::<Flex>(&ops.node));
        let wanted = ops.parents.each_ref().map(Option::is_some);
        // Timed per op type under `profile::profiled` (the train-step bench's `--spans`).
        let name = std::any::type_name::<Op>()
            .rsplit("::")
            .next()
            .unwrap_or("fused op");
        let input_grads = crate::profile::span(name, || self.0.backward(ops.state, grad, wanted));
        for (parent, input_grad) in ops.parents.into_iter().zip(input_grads) {
            if let (Some(parent), Some(input_grad)) = (parent, input_grad) {
                let input_grad = input_grad
                    .try_into_primitive::<Flex>()
                    .expect("fused backward passes return Flex tensors");
                grads.register::<Flex>(parent.id, input_grad);
            }
        }
    }
}

/// Runs `op` on autodiff tensors (callers check [`crate::host::trainable`] on the first; the
/// others are made autodiff constants if they are not) and records its backward.
pub(crate) fn apply<Op: FusedOp<N>, const N: usize>(op: Op, inputs: [Tensor<2>; N]) -> Tensor<2> {
    match inputs[0].gradient_checkpointing_strategy() {
        Some(GradientCheckpointingStrategy::Balanced) => {
            record::<BalancedCheckpointing, Op, N>(op, inputs)
        }
        _ => record::<NoCheckpointing, Op, N>(op, inputs),
    }
}

fn record<C, Op, const N: usize>(op: Op, inputs: [Tensor<2>; N]) -> Tensor<2>
where
    C: CheckpointStrategy,
    Op: FusedOp<N>,
    DispatchTensor: DispatchKindConversion<Autodiff<Flex, C>>,
{
    let inputs = inputs.map(|input| {
        input
            .autodiff()
            .try_into_primitive::<Autodiff<Flex, C>>()
            .expect("the fused training path runs on Autodiff<Flex> tensors")
    });
    // The guards are taken before the primitives are consumed.
    let guards = inputs.each_ref().map(|input| input.node());
    let plain = inputs.map(|input| Tensor::<2>::from_primitive::<Flex>(input.into_primitive()));
    let (output, saved) = op.forward(plain);
    let output = output
        .try_into_primitive::<Flex>()
        .expect("fused kernels return Flex tensors");
    let output = match Node(op).prepare::<C>(guards).compute_bound().stateful() {
        OpsKind::Tracked(prep) => prep.finish(saved, output),
        OpsKind::UnTracked(prep) => prep.finish(output),
    };
    Tensor::from_primitive::<Autodiff<Flex, C>>(output)
}

/// Rows per partial sum of the column sums; partials are added in order, so the result does
/// not depend on the thread count.
const ROWS_PER_PARTIAL: usize = 4096;

/// Column sums of a row-major `(rows, cols)` matrix in `f64`, in fixed row blocks added in
/// order.
pub(crate) fn column_sums(values: &[f32], cols: usize) -> Vec<f64> {
    use rayon::prelude::*;
    let partials = values
        .par_chunks(ROWS_PER_PARTIAL * cols)
        .map(|block| block_column_sums(block, cols))
        .collect();
    crate::host::add_partials_in_order(partials, cols)
}

/// Column sums of one block of rows in `f64`; a function of its own so that LLVM vectorises it
/// (inlined into a rayon closure, such loops stayed scalar).
#[inline(never)]
fn block_column_sums(block: &[f32], cols: usize) -> Vec<f64> {
    let mut sums = vec![0.0f64; cols];
    for row in block.chunks_exact(cols) {
        sums.iter_mut()
            .zip(row)
            .for_each(|(s, &v)| *s += f64::from(v));
    }
    sums
}

/// `x · W + b` with `W: (in, out)` ([`crate::host::linear_rows`]); backward: `dx = dy · Wᵀ`,
/// `dW = xᵀ · dy`, `db = Σ_rows dy`, each one parallel GEMM or reduction.
#[derive(Debug)]
struct LinearOp {
    has_bias: bool,
}

impl FusedOp<3> for LinearOp {
    /// `(x, W)`.
    type Saved = (Tensor<2>, Tensor<2>);

    fn forward(&self, [x, weight, bias]: [Tensor<2>; 3]) -> (Tensor<2>, Self::Saved) {
        let [rows, cin] = x.dims();
        let [_, cout] = weight.dims();
        let bias = self.has_bias.then(|| HostView::new(&bias));
        let out = crate::host::linear_rows(
            HostView::new(&x).values(),
            HostView::new(&weight).values(),
            bias.as_ref().map(HostView::values),
            [rows, cin, cout],
        );
        let out = from_host(out, [rows, cout], &x.device());
        (out, (x, weight))
    }

    fn backward(
        self,
        (x, weight): Self::Saved,
        grad: Tensor<2>,
        [want_x, want_w, want_b]: [bool; 3],
    ) -> [Option<Tensor<2>>; 3] {
        let device = grad.device();
        let [rows, cout] = grad.dims();
        let [cin, _] = weight.dims();
        let g = HostView::new(&grad);
        let g = MatRef::from_row_major_slice(g.values(), rows, cout);
        let dx = want_x.then(|| {
            let w = HostView::new(&weight);
            let mut dx = crate::host::zeroed(rows * cin);
            matmul_views(
                MatMut::from_row_major_slice_mut(&mut dx, rows, cin),
                g,
                MatRef::from_row_major_slice(w.values(), cin, cout).transpose(),
                false,
                true,
            );
            from_host(dx, [rows, cin], &device)
        });
        let dw = want_w.then(|| {
            let x = HostView::new(&x);
            let mut dw = vec![0.0f32; cin * cout];
            matmul_views(
                MatMut::from_row_major_slice_mut(&mut dw, cin, cout),
                MatRef::from_row_major_slice(x.values(), rows, cin).transpose(),
                g,
                false,
                true,
            );
            from_host(dw, [cin, cout], &device)
        });
        let db = (want_b && self.has_bias).then(|| {
            let sums = column_sums(HostView::new(&grad).values(), cout);
            from_host(
                sums.into_iter().map(|v| v as f32).collect(),
                [1, cout],
                &device,
            )
        });
        [dx, dw, db]
    }
}

/// [`crate::layers::linear`] on the fused training path (callers check
/// [`crate::host::trainable`]).
///
/// # Shapes
/// `x`: `[..., in]` -> `[..., out]`.
pub(crate) fn linear<const D: usize>(layer: &Linear, x: Tensor<D>) -> Tensor<D> {
    let mut dims = x.dims();
    let [cin, cout] = layer.weight.dims();
    let rows = dims[..D - 1].iter().product::<usize>();
    let (bias, has_bias) = match &layer.bias {
        Some(bias) => (bias.val().reshape([1, cout]), true),
        None => (Tensor::zeros([1, cout], &x.device()), false),
    };
    let y = apply(
        LinearOp { has_bias },
        [x.reshape([rows, cin]), layer.weight.val(), bias],
    );
    dims[D - 1] = cout;
    y.reshape(dims)
}
