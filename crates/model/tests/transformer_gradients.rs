//! Gradients of the attention variants against central finite differences, in float64 (Flex
//! with f64 as the default float type for this test binary), on tiny shapes: for SA, ESA (with
//! the fused `proj_eq` term), ICA, ACA (`sq`) and RCA (`softplus`), the gradient of
//! `L = Σ out ⊙ R` (fixed random `R`) w.r.t. one input and one weight.

use burn::module::{Module, Param};
use burn::tensor::{DType, Device, FloatDType, Tensor, TensorData};
use se3et_model::test_util::{DeterministicParams, uniform_values};
use se3et_model::transformer::attention::{TransformerLayer, TransformerLayerConfig};
use se3et_model::transformer::{BlockKind, PositiveMap};

const D: usize = 8;
const HEADS: usize = 2;
const STEP: f64 = 1e-6;

/// The f64 autodiff Flex device. Every test calls this before creating any tensor, so the
/// first call (whichever thread) fixes f64 for the whole binary; later calls get
/// `AlreadyInitialized`, which is expected.
fn device() -> Device {
    let mut device = Device::flex();
    let _ = device.configure(FloatDType::F64);
    device.autodiff()
}

fn tensor<const R: usize>(shape: [usize; R], data: Vec<f64>, device: &Device) -> Tensor<R> {
    Tensor::from_data(TensorData::new(data, shape), device)
}

fn host<const R: usize>(x: &Tensor<R>) -> Vec<f64> {
    x.to_data()
        .convert::<f64>()
        .try_to_vec::<f64>()
        .expect("f64 data")
}

fn layer(
    kind: BlockKind,
    d_equiv_embed: usize,
    positive: PositiveMap,
    seed: u64,
) -> TransformerLayer {
    TransformerLayerConfig {
        d_model: D,
        num_heads: HEADS,
        kind,
        d_equiv_embed,
        attn_r_positive: positive,
    }
    .init(&device())
    .map(&mut DeterministicParams {
        seed,
        stride: 104_729,
    })
}

/// Compares analytic and central-difference gradients at a dozen spread-out entries.
fn compare(what: &str, analytic: &[f64], base: &[f64], loss_at: impl Fn(Vec<f64>) -> f64) {
    let scale = analytic.iter().fold(0.0f64, |m, g| m.max(g.abs()));
    assert!(scale > 1e-8, "{what}: gradient vanishes");
    let stride = (base.len() / 12).max(1);
    for i in (0..base.len()).step_by(stride) {
        let mut plus = base.to_vec();
        plus[i] += STEP;
        let mut minus = base.to_vec();
        minus[i] -= STEP;
        let numeric = (loss_at(plus) - loss_at(minus)) / (2.0 * STEP);
        let error = (numeric - analytic[i]).abs();
        assert!(
            error <= 1e-6 * scale.max(1.0),
            "{what}[{i}]: analytic {} numeric {numeric} (scale {scale})",
            analytic[i]
        );
    }
}

/// Checks `∂L/∂x` and `∂L/∂W` for `L = Σ forward(layer, x) ⊙ R`.
fn check<const R: usize, const O: usize>(
    name: &str,
    layer: &TransformerLayer,
    x_shape: [usize; R],
    forward: impl Fn(&TransformerLayer, Tensor<R>) -> Tensor<O>,
    weight: fn(&mut TransformerLayer) -> &mut Param<Tensor<2>>,
) {
    let dev = device();
    let x_values = uniform_values(x_shape.iter().product(), 7);
    let out_dims = forward(layer, tensor(x_shape, x_values.clone(), &dev)).dims();
    let r = tensor(out_dims, uniform_values(out_dims.iter().product(), 8), &dev);
    let loss = |layer: &TransformerLayer, x: Tensor<R>| (forward(layer, x) * r.clone()).sum();

    let x = tensor(x_shape, x_values.clone(), &dev).require_grad();
    assert_eq!(x.dtype(), DType::F64, "the gradient checks run in float64");
    let grads = loss(layer, x.clone()).backward();
    let grad_x = host(&x.grad(&grads).expect("input gradient"));
    let mut probe = layer.clone();
    let w = weight(&mut probe).val();
    let w_dims = w.dims();
    let w_values = host(&w);
    let grad_w = host(
        &weight(&mut layer.clone())
            .val()
            .grad(&grads)
            .expect("weight gradient"),
    );

    let scalar = |t: Tensor<1>| host(&t)[0];
    compare(&format!("{name} d/dx"), &grad_x, &x_values, |data| {
        scalar(loss(layer, tensor(x_shape, data, &dev)))
    });
    compare(&format!("{name} d/dW"), &grad_w, &w_values, |data| {
        let mut perturbed = layer.clone();
        *weight(&mut perturbed) = Param::from_tensor(tensor(w_dims, data, &dev));
        scalar(loss(&perturbed, tensor(x_shape, x_values.clone(), &dev)))
    });
}

#[test]
fn sa_gradients_match_finite_differences() {
    let dev = device();
    let n = 5;
    let embeddings = tensor([n, n, D], uniform_values(n * n * D, 1), &dev);
    let layer = layer(BlockKind::SelfAttention, 0, PositiveMap::Square, 10);
    check(
        "SA",
        &layer,
        [n, D],
        |layer, x| layer.forward_self(x, embeddings.clone()).0,
        |layer| &mut layer.attention.attention.proj_p.as_mut().unwrap().weight,
    );
}

#[test]
fn esa_with_equivariant_term_gradients_match_finite_differences() {
    let dev = device();
    let n = 4;
    let embeddings = tensor([n, n, D], uniform_values(n * n * D, 2), &dev);
    let equiv = tensor([6, n, n, 4], uniform_values(6 * n * n * 4, 3), &dev);
    let layer = layer(BlockKind::SelfEq, 4, PositiveMap::Square, 20);
    check(
        "ESA",
        &layer,
        [6, n, D],
        |layer, x| {
            layer
                .forward_self_eq(x, embeddings.clone(), Some(equiv.clone()))
                .0
        },
        |layer| &mut layer.attention.attention.proj_eq.as_mut().unwrap().weight,
    );
}

#[test]
fn ica_gradients_match_finite_differences() {
    let dev = device();
    let (n, m) = (4, 5);
    let x0 = tensor([n, D], uniform_values(n * D, 4), &dev);
    let x1 = tensor([m, D], uniform_values(m * D, 5), &dev);
    let layer = layer(BlockKind::Cross, 0, PositiveMap::Square, 30);
    check(
        "ICA",
        &layer,
        [6, m, D],
        |layer, v| {
            layer
                .forward_cross_equivariant_values(x0.clone(), x1.clone(), v)
                .0
        },
        |layer| &mut layer.attention.attention.proj_v.weight,
    );
}

#[test]
fn aca_gradients_match_finite_differences() {
    let dev = device();
    let (n, m) = (3, 4);
    let x0 = tensor([6, n, D], uniform_values(6 * n * D, 6), &dev);
    let layer = layer(BlockKind::CrossAnchorSoft, 0, PositiveMap::Square, 40);
    // Gradient w.r.t. the keys/values: flows through the global weights G and the softmax.
    check(
        "ACA",
        &layer,
        [6, m, D],
        |layer, x1| layer.forward_anchor_soft(x0.clone(), x1).0,
        |layer| &mut layer.attention.attention.proj_k.weight,
    );
}

#[test]
fn rca_gradients_match_finite_differences() {
    let dev = device();
    let (n, m) = (3, 4);
    let x1 = tensor([6, m, D], uniform_values(6 * m * D, 9), &dev);
    let layer = layer(BlockKind::CrossRotationSoft, 0, PositiveMap::Softplus, 50);
    check(
        "RCA",
        &layer,
        [6, n, D],
        |layer, x0| layer.forward_rotation_soft(x0, x1.clone()).0,
        |layer| &mut layer.attention.attention.proj_q.weight,
    );
}
