//! The fused CPU kernels of the inference path (`se3et_model::host`) against the composed burn
//! ops they replace: the same module and weights run once on the plain Flex device (fused) and
//! once on Flex with autodiff (composed, the differentiable definition).

use burn::module::{Module, Param};
use burn::prelude::*;
use se3et_cloud::pyramid::{PyramidConfig, build_pyramid};
use se3et_model::backbone::{
    BackboneConfig, BackboneInput, ConvGeometry, GroupNormEpn, GroupNormParams, NeighborIndices,
    WeightParametrization, max_pool,
};
use se3et_model::host;
use se3et_model::test_util::{demo_crop, tensor_values, uniform_values};

fn fused() -> Device {
    Device::flex()
}

fn composed() -> Device {
    Device::flex().autodiff()
}

/// `max |a − b| / max |b|`.
fn relative_error(actual: &[f32], expected: &[f32]) -> f64 {
    assert_eq!(actual.len(), expected.len());
    let scale = expected
        .iter()
        .fold(0.0f64, |m, &v| m.max(f64::from(v).abs()));
    let diff = actual.iter().zip(expected).fold(0.0f64, |m, (&a, &b)| {
        m.max((f64::from(a) - f64::from(b)).abs())
    });
    diff / scale.max(f64::MIN_POSITIVE)
}

/// Values drawn from a local stream, not the device's global RNG: tests run in parallel, and a
/// seed set by one could land between another's seed and its draw.
fn random<const D: usize>(shape: [usize; D], seed: u64) -> TensorData {
    let values: Vec<f32> = uniform_values(shape.iter().product(), seed)
        .into_iter()
        .map(|v| v as f32)
        .collect();
    TensorData::new(values, shape)
}

#[test]
fn the_fused_path_is_taken_exactly_for_f32_tensors_on_flex_without_autodiff() {
    assert!(host::enabled(&Tensor::<1>::zeros([2], &fused())));
    assert!(!host::enabled(&Tensor::<1>::zeros([2], &composed())));
    let f64_tensor = Tensor::<1>::zeros([2], &fused()).cast(burn::tensor::DType::F64);
    assert!(!host::enabled(&f64_tensor));
}

#[test]
fn fused_backbone_matches_the_composed_ops_for_both_parametrisations() {
    let pyramid = build_pyramid(
        &demo_crop("ref.npy", 1000),
        &demo_crop("src.npy", 1000),
        &PyramidConfig::three_dmatch(),
    )
    .expect("pyramid");
    for parametrization in [
        WeightParametrization::Equivariant,
        WeightParametrization::Reference,
    ] {
        fused().seed(17);
        let model = BackboneConfig::se3et2_3dmatch()
            .with_parametrization(parametrization)
            .init(&fused())
            .expect("config");
        let run = |device: &Device| {
            let input = BackboneInput::from_pyramid(&pyramid, device).expect("input");
            let out = model
                .clone()
                .to_device(device)
                .forward(&input)
                .expect("forward");
            (tensor_values(&out.feats_f), tensor_values(&out.feats_c))
        };
        let (fine_fused, coarse_fused) = run(&fused());
        let (fine_composed, coarse_composed) = run(&composed());
        for (what, a, b) in [
            ("feats_f", &fine_fused, &fine_composed),
            ("feats_c", &coarse_fused, &coarse_composed),
        ] {
            let error = relative_error(a, b);
            assert!(
                error <= 1e-5,
                "{parametrization:?} {what}: relative error {error:e}"
            );
        }
    }
}

#[test]
fn fused_group_norm_matches_the_composed_ops_with_affine_and_activation() {
    let (rows, anchors, channels, groups) = (97, 6, 24, 4);
    let x = random([rows, anchors, channels], 3);
    // Shifted and scaled so that the centring matters.
    let (weight, bias) = (random([channels], 4), random([channels], 5));
    let run = |device: &Device, leaky: bool| {
        let norm = GroupNormEpn {
            norm: GroupNormParams {
                weight: Param::from_tensor(Tensor::from_data(weight.clone(), device)),
                bias: Param::from_tensor(Tensor::from_data(bias.clone(), device)),
            },
            num_groups: groups,
        };
        let x = Tensor::<3>::from_data(x.clone(), device) * 3.0 + 5.0;
        let y = if leaky {
            norm.forward_leaky(x)
        } else {
            norm.forward(x)
        };
        tensor_values(&y)
    };
    for leaky in [false, true] {
        let (a, b) = (run(&fused(), leaky), run(&composed(), leaky));
        let error = relative_error(&a, &b);
        assert!(error <= 1e-5, "leaky {leaky}: relative error {error:e}");
    }
    let (plain, activated) = (run(&fused(), false), run(&fused(), true));
    assert!(
        plain.iter().any(|&v| v < -0.5),
        "the test needs negative outputs"
    );
    for (&p, &a) in plain.iter().zip(&activated) {
        let expected = if p < 0.0 { 0.1 * p } else { p };
        assert!((a - expected).abs() <= 1e-6, "{a} vs LeakyReLU({p})");
    }
}

#[test]
fn fused_max_pool_pads_with_zero_like_the_composed_ops() {
    // 5 support points, 3 queries; query 1 sees only negative rows and the sentinel (5).
    let neighbors = NeighborIndices {
        num_rows: 3,
        num_cols: 3,
        indices: vec![0, 1, 2, 3, 4, 5, 4, 0, 3],
        sentinel: 5,
    };
    let support: Vec<[f32; 3]> = (0..5).map(|i| [i as f32 * 0.01, 0.0, 0.0]).collect();
    let queries = support[..3].to_vec();
    let x = random([5, 6, 4], 9);
    let run = |device: &Device| {
        let geometry = ConvGeometry::new(&queries, &support, &neighbors, 0.05, 0.04, device)
            .expect("geometry");
        let x = Tensor::<3>::from_data(x.clone(), device) - 2.0;
        tensor_values(&max_pool(x, &geometry))
    };
    let (a, b) = (run(&fused()), run(&composed()));
    assert_eq!(a, b);
    // Rows 3 and 4 are all below zero, so the sentinel's zero wins for query 1.
    assert!(a[24..48].iter().all(|&v| v == 0.0));
    assert!(a[..24].iter().all(|&v| v < 0.0));
}

#[test]
fn vectorisable_exp_is_within_a_few_ulp_of_f64_exp() {
    let (lo, hi, steps) = (-87.0f64, 88.0f64, 1_000_000);
    let mut worst = 0.0f64;
    for i in 0..=steps {
        let x = (lo + (hi - lo) * f64::from(i) / f64::from(steps)) as f32;
        let exact = f64::from(x).exp();
        worst = worst.max((f64::from(host::exp(x)) - exact).abs() / exact);
    }
    // 4 ulp of f32 is 4.8e-7.
    assert!(worst <= 4.8e-7, "max relative error {worst:e}");
    assert_eq!(host::exp(0.0), 1.0);
    // Masked Sinkhorn entries are -1e12: their weight must be exactly zero.
    for x in [-87.4f32, -1e12, f32::NEG_INFINITY] {
        assert_eq!(host::exp(x), 0.0, "exp({x})");
    }
}

#[test]
fn fused_softmax_matches_the_composed_op() {
    // Rows of 70 (not a multiple of the 16 summation lanes) with a wide range of logits.
    let logits = random([3, 5, 70], 23);
    let run = |device: &Device| {
        let x = Tensor::<3>::from_data(logits.clone(), device) * 30.0;
        tensor_values(&host::softmax_last(x))
    };
    let (a, b) = (run(&fused()), run(&composed()));
    let error = relative_error(&a, &b);
    assert!(error <= 1e-6, "relative error {error:e}");
    for row in a.chunks_exact(70) {
        let sum: f32 = row.iter().sum();
        assert!((sum - 1.0).abs() <= 1e-6, "row sums to {sum}");
    }
}
