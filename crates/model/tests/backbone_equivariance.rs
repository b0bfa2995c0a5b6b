//! Rotation equivariance of the E2PN backbone under all 24 octahedral rotations, on a real
//! 3DMatch crop (data/demo, shipped with the repo).
//!
//! The pyramid is built once from the unrotated crop and its tables are kept for the rotated
//! copies: the network is then compared on exactly the same neighbourhoods (the octahedral
//! rotations are signed coordinate permutations, so rotated coordinates are exact; only the
//! summation order inside distances changes). Rebuilding the pyramid from the rotated cloud would
//! also test the voxel grid's alignment, which is the pyramid's property, not the network's.

use burn::prelude::*;
use se3et_cloud::pyramid::{PyramidConfig, build_pyramid};
use se3et_model::backbone::tables::{anchor_permutation, octahedral_rotations};
use se3et_model::backbone::{
    BackboneConfig, BackboneInput, BackboneOutput, ConvGeometry, E2pn, SimpleBlockEpn,
    WeightParametrization,
};
use se3et_model::test_util::{demo_crop, tensor_values};

fn demo_input(device: &Device) -> BackboneInput {
    let pyramid = build_pyramid(
        &demo_crop("ref.npy", 1200),
        &demo_crop("src.npy", 1200),
        &PyramidConfig::three_dmatch(),
    )
    .expect("pyramid");
    BackboneInput::from_pyramid(&pyramid, device).expect("input")
}

fn rotate(points: &[[f32; 3]], m: &nalgebra::Matrix3<f64>) -> Vec<[f32; 3]> {
    // Entries are 0/±1, so this is exact in f32.
    points
        .iter()
        .map(|p| std::array::from_fn(|i| (0..3).map(|j| m[(i, j)] as f32 * p[j]).sum::<f32>()))
        .collect()
}

fn rotated(input: &BackboneInput, m: &nalgebra::Matrix3<f64>) -> BackboneInput {
    BackboneInput {
        points: input.points.iter().map(|p| rotate(p, m)).collect(),
        ..input.clone()
    }
}

/// `max |a - b| / max |b|`.
fn relative_error(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(0.0f64, |m, v| m.max(f64::from(v.abs())));
    let diff = a
        .iter()
        .zip(b)
        .fold(0.0f64, |m, (x, y)| m.max(f64::from((x - y).abs())));
    diff / scale
}

/// `x[:, perm]`: features of the rotated run read at the rotated anchors.
fn permute_anchors(x: &Tensor<3>, perm: &[usize; 6]) -> Vec<f32> {
    let idx: Vec<i64> = perm.iter().map(|&p| p as i64).collect();
    let idx = Tensor::<1, Int>::from_data(burn::tensor::TensorData::new(idx, [6]), &x.device());
    tensor_values(&x.clone().select(1, idx))
}

/// Per rotation: the worst equivariant and invariant relative errors over all stages and outputs.
fn equivariance_errors(backbone: &E2pn, input: &BackboneInput) -> Vec<(f64, f64)> {
    let base: BackboneOutput = backbone.forward(input).expect("forward");
    octahedral_rotations()
        .iter()
        .map(|m| {
            let perm = anchor_permutation(m);
            let out = backbone.forward(&rotated(input, m)).expect("forward");
            let eq = out
                .stage_equivariant
                .iter()
                .zip(&base.stage_equivariant)
                .map(|(r, b)| relative_error(&permute_anchors(r, &perm), &tensor_values(b)))
                .fold(0.0, f64::max);
            let inv = out
                .stage_invariant
                .iter()
                .chain(&out.decoder)
                .zip(base.stage_invariant.iter().chain(&base.decoder))
                .map(|(r, b)| relative_error(&tensor_values(r), &tensor_values(b)))
                .fold(0.0, f64::max);
            (eq, inv)
        })
        .collect()
}

fn small_config(parametrization: WeightParametrization) -> BackboneConfig {
    BackboneConfig {
        init_dim: 8,
        output_dim: 16,
        group_norm: 2,
        ..BackboneConfig::se3et_3dmatch()
    }
    .with_parametrization(parametrization)
}

#[test]
fn equivariant_backbone_is_exactly_equivariant_at_every_stage_for_all_24_rotations() {
    let device = Device::flex();
    device.seed(11);
    let input = demo_input(&device);
    assert!(
        input.points[3].len() >= 10,
        "the crop reaches the last stage"
    );
    let backbone = small_config(WeightParametrization::Equivariant)
        .init(&device)
        .expect("config");
    let errors = equivariance_errors(&backbone, &input);
    for (g, &(eq, inv)) in errors.iter().enumerate() {
        assert!(
            eq <= 1e-5,
            "rotation {g}: equivariant features off by {eq:e}"
        );
        assert!(
            inv <= 1e-5,
            "rotation {g}: invariant features off by {inv:e}"
        );
    }
}

#[test]
fn reference_backbone_is_not_equivariant_beyond_the_first_layer() {
    let device = Device::flex();
    device.seed(12);
    let input = demo_input(&device);
    // The first layer alone (lifted, anchor-constant input) is exactly equivariant (reference §3.4).
    let layer = SimpleBlockEpn::new(1, 8, 2, WeightParametrization::Reference, &device);
    let p = &input.points[0];
    let run = |points: &[[f32; 3]]| {
        let g = ConvGeometry::new(points, points, &input.neighbors[0], 0.0625, 0.05, &device)
            .expect("geometry");
        layer.forward(Tensor::ones([points.len(), 6, 1], &device), &g)
    };
    let base = tensor_values(&run(p));
    for m in octahedral_rotations() {
        let err = relative_error(
            &permute_anchors(&run(&rotate(p, &m)), &anchor_permutation(&m)),
            &base,
        );
        assert!(err <= 1e-5, "first layer off by {err:e}");
    }
    // The full backbone is not: every non-identity rotation changes its features by far more
    // than rounding.
    let backbone = small_config(WeightParametrization::Reference)
        .init(&device)
        .expect("config");
    let errors = equivariance_errors(&backbone, &input);
    assert!(
        errors[0].0 <= 1e-5 && errors[0].1 <= 1e-5,
        "identity reproduces the features"
    );
    for (g, &(eq, inv)) in errors.iter().enumerate().skip(1) {
        assert!(eq > 1e-2, "rotation {g}: equivariant error only {eq:e}");
        assert!(inv > 1e-3, "rotation {g}: invariant error only {inv:e}");
    }
}
