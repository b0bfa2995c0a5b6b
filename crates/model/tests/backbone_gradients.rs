//! Autodiff gradients of the backbone ops against central finite differences, in f64 (the Flex
//! device of this test binary is configured with f64 as its default float), on tiny shapes.
//!
//! The loss is `sum(R ⊙ y²)` with a fixed random `R`: quadratic in the convolution's input and
//! weight, so central differences are exact there up to rounding; for GroupNorm and the strided
//! block (max pooling, LeakyReLU) the step 1e-4 keeps the O(h²) truncation below the tolerance.
//! Autodiff gradients are compared after rounding to f32, hence tolerances of 1e-5 relative.

use burn::module::Param;
use burn::prelude::*;
use burn::tensor::{Distribution, FloatDType, TensorData};
use se3et_model::backbone::{
    BackboneConfig, BackboneInput, ConvGeometry, GroupNormEpn, KpConvInterSo3, NeighborIndices,
    ResnetBottleneckBlockEpn, WeightParametrization,
};
use se3et_model::test_util::{tensor_values, tiny_cloud};

/// The autodiff Flex device with f64 default floats (configured once for this test binary).
fn f64_device() -> Device {
    static CONFIGURED: std::sync::OnceLock<()> = std::sync::OnceLock::new();
    CONFIGURED.get_or_init(|| {
        let mut device = Device::flex();
        device
            .configure(FloatDType::F64)
            .expect("Flex supports f64");
    });
    Device::flex().autodiff()
}

fn values<const D: usize>(t: &Tensor<D>) -> Vec<f32> {
    tensor_values(t)
}

fn tensor<const D: usize>(v: Vec<f32>, shape: [usize; D], device: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(v, shape), device)
}

fn loss<const D: usize>(y: Tensor<D>, r: &Tensor<D>) -> Tensor<1> {
    (y.clone() * y * r.clone()).sum()
}

fn scalar(t: Tensor<1>) -> f64 {
    assert_eq!(
        t.dtype(),
        burn::tensor::DType::F64,
        "the loss is computed in f64"
    );
    t.to_data()
        .convert::<f64>()
        .try_to_vec::<f64>()
        .expect("f64 data")[0]
}

/// Compares `analytic` with central differences of `f` around `x0` on every entry.
fn check_gradient(
    f: impl Fn(&[f32]) -> f64,
    x0: &[f32],
    analytic: &[f32],
    step: f32,
    atol: f64,
    rtol: f64,
    what: &str,
) {
    assert_eq!(x0.len(), analytic.len());
    let mut worst = 0.0f64;
    for i in 0..x0.len() {
        let mut plus = x0.to_vec();
        let mut minus = x0.to_vec();
        plus[i] += step;
        minus[i] -= step;
        let numeric = (f(&plus) - f(&minus)) / (f64::from(plus[i]) - f64::from(minus[i]));
        let a = f64::from(analytic[i]);
        let excess = (a - numeric).abs() - (atol + rtol * numeric.abs());
        assert!(
            excess <= 0.0,
            "{what}[{i}]: autodiff {a:e}, finite differences {numeric:e}"
        );
        worst = worst.max((a - numeric).abs());
    }
    assert!(
        analytic.iter().any(|g| g.abs() > 1e-3),
        "{what}: gradient is not trivially zero"
    );
    assert!(worst.is_finite());
}

fn conv_gradients_match_finite_differences(parametrization: WeightParametrization) {
    let device = f64_device();
    device.seed(3);
    let (points, table) = tiny_cloud(7);
    let geometry =
        ConvGeometry::new(&points, &points, &table, 0.0625, 0.05, &device).expect("geometry");
    let (cin, cout) = (2, 3);
    let shape = parametrization.weight_shape(cin, cout);
    let w0 = values(&Tensor::<4>::random(
        shape,
        Distribution::Normal(0.0, 1.0),
        &device,
    ));
    let x0 = values(&Tensor::<3>::random(
        [7, 6, cin],
        Distribution::Normal(0.0, 1.0),
        &device,
    ));
    let r = Tensor::<3>::random([7, 6, cout], Distribution::Normal(0.0, 1.0), &device);
    let eval = |x: &[f32], w: &[f32]| {
        let conv =
            KpConvInterSo3::from_weights(tensor(w.to_vec(), shape, &device), parametrization);
        scalar(loss(
            conv.forward(tensor(x.to_vec(), [7, 6, cin], &device), &geometry),
            &r,
        ))
    };
    let x = tensor(x0.clone(), [7, 6, cin], &device).require_grad();
    let conv = KpConvInterSo3::from_weights(
        tensor(w0.clone(), shape, &device).require_grad(),
        parametrization,
    );
    let grads = loss(conv.forward(x.clone(), &geometry), &r).backward();
    let gx = values(&x.grad(&grads).expect("input gradient"));
    let gw = values(&conv.weights.val().grad(&grads).expect("weight gradient"));
    check_gradient(|x| eval(x, &w0), &x0, &gx, 1e-2, 1e-5, 1e-5, "dL/dx");
    check_gradient(|w| eval(&x0, w), &w0, &gw, 1e-2, 1e-5, 1e-5, "dL/dW");
}

#[test]
fn equivariant_conv_gradients_match_finite_differences() {
    conv_gradients_match_finite_differences(WeightParametrization::Equivariant);
}

#[test]
fn reference_conv_gradients_match_finite_differences() {
    conv_gradients_match_finite_differences(WeightParametrization::Reference);
}

#[test]
fn group_norm_gradients_match_finite_differences() {
    let device = f64_device();
    device.seed(4);
    let shape = [5, 6, 4];
    let x0 = values(&Tensor::<3>::random(
        shape,
        Distribution::Normal(0.0, 1.0),
        &device,
    ));
    let gamma0 = values(&Tensor::<1>::random(
        [4],
        Distribution::Normal(1.0, 0.2),
        &device,
    ));
    let beta0 = values(&Tensor::<1>::random(
        [4],
        Distribution::Normal(0.0, 0.2),
        &device,
    ));
    let r = Tensor::<3>::random(shape, Distribution::Normal(0.0, 1.0), &device);
    let norm_with = |gamma: &[f32], beta: &[f32], track: bool| {
        let mut norm = GroupNormEpn::new(2, 4, &device);
        let g = tensor(gamma.to_vec(), [4], &device);
        let b = tensor(beta.to_vec(), [4], &device);
        norm.norm.weight = Param::from_tensor(if track { g.require_grad() } else { g });
        norm.norm.bias = Param::from_tensor(if track { b.require_grad() } else { b });
        norm
    };
    let eval = |x: &[f32], gamma: &[f32], beta: &[f32]| {
        scalar(loss(
            norm_with(gamma, beta, false).forward(tensor(x.to_vec(), shape, &device)),
            &r,
        ))
    };
    let norm = norm_with(&gamma0, &beta0, true);
    let x = tensor(x0.clone(), shape, &device).require_grad();
    let grads = loss(norm.forward(x.clone()), &r).backward();
    let gx = values(&x.grad(&grads).expect("input gradient"));
    let gg = values(
        &norm
            .norm
            .weight
            .val()
            .grad(&grads)
            .expect("weight gradient"),
    );
    let gb = values(&norm.norm.bias.val().grad(&grads).expect("bias gradient"));
    check_gradient(
        |x| eval(x, &gamma0, &beta0),
        &x0,
        &gx,
        1e-4,
        1e-5,
        1e-4,
        "dL/dx",
    );
    check_gradient(
        |g| eval(&x0, g, &beta0),
        &gamma0,
        &gg,
        1e-4,
        1e-5,
        1e-4,
        "dL/dgamma",
    );
    check_gradient(
        |b| eval(&x0, &gamma0, b),
        &beta0,
        &gb,
        1e-4,
        1e-5,
        1e-4,
        "dL/dbeta",
    );
}

#[test]
fn strided_resnet_block_input_gradient_matches_finite_differences() {
    let device = f64_device();
    device.seed(5);
    let (points, _) = tiny_cloud(8);
    // Queries: the first 3 points; neighbours: all 8 support points plus the sentinel.
    let queries = points[..3].to_vec();
    let indices = (0..3).flat_map(|_| (0..8).chain([8])).collect();
    let table = NeighborIndices {
        num_rows: 3,
        num_cols: 9,
        indices,
        sentinel: 8,
    };
    let geometry =
        ConvGeometry::new(&queries, &points, &table, 0.0625, 0.05, &device).expect("geometry");
    let block =
        ResnetBottleneckBlockEpn::new(8, 8, 2, true, WeightParametrization::Equivariant, &device);
    let x0 = values(&Tensor::<3>::random(
        [8, 6, 8],
        Distribution::Normal(0.0, 1.0),
        &device,
    ));
    let r = Tensor::<3>::random([3, 6, 8], Distribution::Normal(0.0, 1.0), &device);
    let eval = |x: &[f32]| {
        scalar(loss(
            block.forward(tensor(x.to_vec(), [8, 6, 8], &device), &geometry),
            &r,
        ))
    };
    let x = tensor(x0.clone(), [8, 6, 8], &device).require_grad();
    let grads = loss(block.forward(x.clone(), &geometry), &r).backward();
    let gx = values(&x.grad(&grads).expect("input gradient"));
    check_gradient(eval, &x0, &gx, 1e-4, 1e-5, 1e-4, "dL/dx");
}

#[test]
fn backbone_backward_reaches_the_first_and_last_convolutions_and_the_decoder() {
    let device = f64_device();
    device.seed(6);
    let (points, table) = tiny_cloud(12);
    // A 4-stage pyramid over the same 12 points: enough to exercise every op's backward pass.
    let up = NeighborIndices {
        num_rows: 12,
        num_cols: 1,
        indices: (0..12).collect(),
        sentinel: 12,
    };
    let input = BackboneInput::new(
        vec![points; 4],
        vec![table.clone(); 4],
        vec![table; 3],
        vec![up; 3],
        &device,
    )
    .expect("input");
    let config = BackboneConfig {
        init_dim: 4,
        output_dim: 8,
        group_norm: 1,
        ..BackboneConfig::se3et_3dmatch()
    };
    let backbone = config.init(&device).expect("config");
    let out = backbone.forward(&input).expect("forward");
    let total = out.feats_f.clone().square().sum() + out.feats_c.clone().square().sum();
    let grads = total.backward();
    let w = backbone
        .encoder1_1
        .interso3
        .conv
        .weights
        .val()
        .grad(&grads)
        .expect("first conv gradient");
    let w_last = backbone
        .encoder4_3
        .interso3
        .conv
        .weights
        .val()
        .grad(&grads)
        .expect("last conv gradient");
    let d = backbone
        .decoder2
        .mlp
        .weight
        .val()
        .grad(&grads)
        .expect("decoder gradient");
    for (name, g) in [
        ("encoder1_1", values(&w)),
        ("encoder4_3", values(&w_last)),
        ("decoder2", values(&d)),
    ] {
        assert!(
            g.iter().all(|v| v.is_finite()),
            "{name}: non-finite gradient"
        );
        assert!(g.iter().any(|v| v.abs() > 0.0), "{name}: zero gradient");
    }
}
