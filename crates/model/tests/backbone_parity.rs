//! Parity of the E2PN backbone (`Reference` weights) with the official PyTorch modules, on the
//! golden fixtures of `../shared/fixtures/reference` (reference §3.4-3.5; provenance in the
//! fixtures README). Skipped when ../shared is absent.

use burn::prelude::*;
use burn::store::ModuleSnapshot;
use burn::tensor::TensorData;
use se3et_model::backbone::tables::{NUM_ANCHORS, e2pn, kernel_points_f32};
use se3et_model::backbone::{
    BackboneConfig, BackboneInput, ConvGeometry, KpConvInterSo3, NeighborIndices,
    ResnetBottleneckBlockEpn, SimpleBlockEpn, UnaryBlock, UnaryBlockEpn, WeightParametrization,
};
use se3et_model::test_util::{Fixture, assert_close, tensor_values};
use se3et_model::weights::DerivedValues;

const REFERENCE: WeightParametrization = WeightParametrization::Reference;

fn points(fx: &Fixture, name: &str) -> Vec<[f32; 3]> {
    let (values, shape) = fx.f32_values(name);
    assert_eq!(shape[1], 3);
    values.chunks(3).map(|p| [p[0], p[1], p[2]]).collect()
}

fn table(fx: &Fixture, name: &str, sentinel: usize) -> NeighborIndices {
    let (values, shape) = fx.i64_values(name);
    NeighborIndices {
        num_rows: shape[0],
        num_cols: shape[1],
        indices: values
            .into_iter()
            .map(|v| usize::try_from(v).expect("non-negative index"))
            .collect(),
        sentinel,
    }
}

fn geometry(fx: &Fixture, q: &str, s: &str, nb: &str, device: &Device) -> ConvGeometry {
    let (q, s) = (points(fx, q), points(fx, s));
    let nb = table(fx, nb, s.len());
    ConvGeometry::new(&q, &s, &nb, 0.0625, 0.05, device).expect("valid fixture geometry")
}

/// The geometry of a block fixture's inputs `input.{q_pts, s_pts, neighb_inds}`.
fn block_geometry(fx: &Fixture, device: &Device) -> ConvGeometry {
    geometry(
        fx,
        "input.q_pts",
        "input.s_pts",
        "input.neighb_inds",
        device,
    )
}

/// Loads a block fixture's official parameters into `block`; the only keys left unused must be
/// the frozen geometry tables, which are recomputed rather than loaded.
fn load_block<M: Module + ModuleSnapshot>(fx: &Fixture, block: &mut M) {
    let report = fx.load_params(block, "").expect("weights load");
    assert!(
        report.unused_keys.iter().all(|k| is_frozen_table(k)),
        "unused: {:?}",
        report.unused_keys
    );
}

fn check(fx: &Fixture, actual: &Tensor<3>, name: &str, device: &Device) {
    let (atol, rtol) = fx.tolerance(name);
    assert_close(actual, &fx.float::<3>(name, device), atol, rtol, name);
}

#[test]
fn index_tables_and_kernel_points_match_the_official_buffers() {
    let Some(fx) = Fixture::open_or_skip(
        "e2pn_conv",
        "index_tables_and_kernel_points_match_the_official_buffers",
    ) else {
        return;
    };
    let (kidx, _) = fx.i64_values("buffer.kidx_rot_table");
    let (ridx, _) = fx.i64_values("buffer.ridx_rot_table");
    let ours_k: Vec<i64> = e2pn()
        .kidx_rot
        .iter()
        .flatten()
        .map(|&v| v as i64)
        .collect();
    let ours_r: Vec<i64> = e2pn()
        .ridx_rot
        .iter()
        .flatten()
        .map(|&v| v as i64)
        .collect();
    assert_eq!(ours_k, kidx);
    assert_eq!(ours_r, ridx);
    let (kp, _) = fx.f32_values("param.kernel_points");
    let ours: Vec<f32> = kernel_points_f32(0.0625).concat();
    se3et_model::test_util::assert_close_slice(&ours, &kp, 1e-8, 1e-6, "kernel_points");
}

#[test]
fn conv_matches_official_kpconv_inter_so3_non_strided_and_strided() {
    let Some(fx) = Fixture::open_or_skip(
        "e2pn_conv",
        "conv_matches_official_kpconv_inter_so3_non_strided_and_strided",
    ) else {
        return;
    };
    let device = Device::flex();
    let conv = KpConvInterSo3::from_weights(fx.float::<4>("param.weights", &device), REFERENCE);
    let x = fx.float::<3>("input.x", &device);
    let y = conv.forward(x.clone(), &block_geometry(&fx, &device));
    check(&fx, &y, "output.y", &device);
    let g = geometry(
        &fx,
        "input.q_pts_strided",
        "input.s_pts",
        "input.neighb_inds_strided",
        &device,
    );
    let y = conv.forward(x, &g);
    check(&fx, &y, "output.y_strided", &device);
}

#[test]
fn simple_block_matches_official_simple_block_epn() {
    let Some(fx) = Fixture::open_or_skip(
        "e2pn_blocks_simple",
        "simple_block_matches_official_simple_block_epn",
    ) else {
        return;
    };
    let device = Device::flex();
    let mut block = SimpleBlockEpn::new(1, 16, 4, REFERENCE, &device);
    load_block(&fx, &mut block);
    let g = block_geometry(&fx, &device);
    let y = block.forward(fx.float::<3>("input.x", &device), &g);
    check(&fx, &y, "output.y", &device);
}

#[test]
fn resnet_bottleneck_block_matches_official_resnetb_with_skip_conv() {
    let Some(fx) = Fixture::open_or_skip(
        "e2pn_blocks_resnetb",
        "resnet_bottleneck_block_matches_official_resnetb_with_skip_conv",
    ) else {
        return;
    };
    let device = Device::flex();
    let mut block = ResnetBottleneckBlockEpn::new(16, 32, 4, false, REFERENCE, &device);
    load_block(&fx, &mut block);
    let g = block_geometry(&fx, &device);
    let y = block.forward(fx.float::<3>("input.x", &device), &g);
    check(&fx, &y, "output.y", &device);
}

#[test]
fn strided_resnet_block_matches_official_resnetb_strided_with_max_pool_shortcut() {
    let Some(fx) = Fixture::open_or_skip(
        "e2pn_blocks_resnetb_strided",
        "strided_resnet_block_matches_official_resnetb_strided_with_max_pool_shortcut",
    ) else {
        return;
    };
    let device = Device::flex();
    let mut block = ResnetBottleneckBlockEpn::new(32, 32, 4, true, REFERENCE, &device);
    assert!(block.skip_conv.is_none());
    load_block(&fx, &mut block);
    let g = block_geometry(&fx, &device);
    let y = block.forward(fx.float::<3>("input.x", &device), &g);
    check(&fx, &y, "output.y", &device);
}

#[test]
fn unary_block_matches_official_unary_block_epn() {
    let Some(fx) = Fixture::open_or_skip(
        "e2pn_blocks_unary",
        "unary_block_matches_official_unary_block_epn",
    ) else {
        return;
    };
    let device = Device::flex();
    let mut block = UnaryBlockEpn::new(16, 32, 4, false, &device);
    let report = fx.load_params(&mut block, "").expect("weights load");
    assert!(report.unused_keys.is_empty());
    let y = block.forward(fx.float::<3>("input.x", &device));
    check(&fx, &y, "output.y", &device);
}

#[test]
fn decoder_unary_block_matches_official_kpconv_unary_block() {
    let Some(fx) = Fixture::open_or_skip(
        "e2pn_blocks_decoder_unary",
        "decoder_unary_block_matches_official_kpconv_unary_block",
    ) else {
        return;
    };
    let device = Device::flex();
    let mut block = UnaryBlock::new(48, 16, 4, &device);
    fx.load_params(&mut block, "").expect("weights load");
    let y = block.forward(fx.float::<2>("input.x", &device));
    let (atol, rtol) = fx.tolerance("output.y");
    assert_close(
        &y,
        &fx.float::<2>("output.y", &device),
        atol,
        rtol,
        "output.y",
    );
}

fn is_frozen_table(key: &str) -> bool {
    [
        "kernel_points",
        "anchors",
        "quotient_anchors",
        "kidx_rot",
        "ridx_rot",
    ]
    .iter()
    .any(|t| key.ends_with(&format!("conv.{t}")))
}

#[test]
fn backbone_i2_matches_official_e2pn_on_the_fixture_pyramid() {
    let test = "backbone_i2_matches_official_e2pn_on_the_fixture_pyramid";
    let (Some(fx), Some(grid), Some(weights)) = (
        Fixture::open_or_skip("backbone_i2", test),
        Fixture::open_or_skip("grid_subsample_and_neighbors", test),
        Fixture::open_or_skip("se3eti2_random_weights", test),
    ) else {
        return;
    };
    let device = Device::flex();
    let stages = 4;
    let pts: Vec<Vec<[f32; 3]>> = (0..stages)
        .map(|i| points(&grid, &format!("output.points.{i}")))
        .collect();
    let neighbors = (0..stages)
        .map(|i| table(&grid, &format!("output.neighbors.{i}"), pts[i].len()))
        .collect();
    let subsampling = (0..stages - 1)
        .map(|i| table(&grid, &format!("output.subsampling.{i}"), pts[i].len()))
        .collect();
    let upsampling = (0..stages - 1)
        .map(|i| table(&grid, &format!("output.upsampling.{i}"), pts[i + 1].len()))
        .collect();
    let mut input = BackboneInput::new(pts, neighbors, subsampling, upsampling, &device)
        .expect("valid pyramid");
    let (features, shape) = grid.f32_values("output.features");
    input.features = Tensor::from_data(TensorData::new(features, [shape[0], shape[1]]), &device);

    let mut backbone = BackboneConfig::se3et2_3dmatch()
        .with_parametrization(REFERENCE)
        .init(&device)
        .expect("valid config");
    let report = weights
        .load_params(&mut backbone, "backbone.")
        .expect("weights load");
    assert!(
        report
            .unused_keys
            .iter()
            .filter(|k| k.starts_with("backbone."))
            .all(|k| is_frozen_table(k)),
        "unused backbone keys: {:?}",
        report.unused_keys
    );
    let out = backbone.forward(&input).expect("forward");
    let (atol, rtol) = fx.tolerance("output.feats_f");
    assert_close(
        &out.feats_f,
        &fx.float::<2>("output.feats_f", &device),
        atol,
        rtol,
        "feats_f",
    );
    check(&fx, &out.feats_c, "output.feats_c", &device);
    assert_eq!(out.stage_equivariant.len(), stages);
    assert_eq!(tensor_values(&out.decoder[0]), tensor_values(&out.feats_f));
    assert_eq!(out.feats_c.dims()[1], NUM_ANCHORS);
}

#[test]
fn derived_tables_reproduce_every_frozen_backbone_entry_of_the_official_state_dict() {
    let test = "derived_tables_reproduce_every_frozen_backbone_entry_of_the_official_state_dict";
    let Some(weights) = Fixture::open_or_skip("se3eti2_random_weights", test) else {
        return;
    };
    let device = Device::flex();
    let backbone = BackboneConfig::se3et2_3dmatch()
        .with_parametrization(REFERENCE)
        .init(&device)
        .expect("valid config");
    let tables = backbone.derived_tables("param.backbone.");
    let frozen: Vec<String> = weights
        .names()
        .into_iter()
        .filter(|k| k.starts_with("param.backbone.") && is_frozen_table(k))
        .collect();
    assert_eq!(
        tables.len(),
        frozen.len(),
        "one derived table per frozen entry"
    );
    for table in &tables {
        assert_eq!(weights.shape(&table.key), table.shape, "{}", table.key);
        match &table.values {
            DerivedValues::F32(v) => {
                let (expected, _) = weights.f32_values(&table.key);
                se3et_model::test_util::assert_close_slice(v, &expected, 1e-7, 1e-6, &table.key);
            }
            DerivedValues::I64(v) => {
                assert_eq!(v, &weights.i64_values(&table.key).0, "{}", table.key)
            }
        }
    }
}
