//! Parity of the transformer modules with the official PyTorch code: the golden fixtures
//! `transformer_*`, `geometric_embedding{,_e}` and `geometric_transformer_{i,e}` of
//! `shared/fixtures/reference` (random weights loaded by their official names; tolerances from
//! the sidecars, derived there from float32-vs-float64 reruns of the official code).

use burn::tensor::{Device, Tensor};
use se3et_model::test_util::{Fixture, assert_close, assert_close_slice, tensor_values};
use se3et_model::transformer::anchors::AnchorTables;
use se3et_model::transformer::attention::{
    RotCompressOutput, TransformerLayer, TransformerLayerConfig,
};
use se3et_model::transformer::embedding::{EmbeddingConfig, embedding_indices};
use se3et_model::transformer::{
    AngleReduction, BlockKind, GeometricTransformer, PositiveMap, TransformerConfig,
    TransformerInput,
};

fn device() -> Device {
    Device::flex()
}

/// A layer of width 32, 4 heads, with the fixture's parameters loaded (every key but the
/// frozen anchor tables must be taken).
fn layer_from_fixture(fx: &Fixture, kind: BlockKind, d_equiv_embed: usize) -> TransformerLayer {
    let mut layer = TransformerLayerConfig {
        d_model: 32,
        num_heads: 4,
        kind,
        d_equiv_embed,
        attn_r_positive: PositiveMap::Square,
    }
    .init(&device());
    let report = fx.load_params(&mut layer, "").unwrap();
    for key in &report.unused_keys {
        assert!(
            key.ends_with(".anchors") || key.contains(".trace_idx_"),
            "{}: parameter {key} not taken by the module",
            fx.case
        );
    }
    layer
}

fn check<const D: usize>(fx: &Fixture, actual: &Tensor<D>, name: &str) {
    let (atol, rtol) = fx.tolerance(name);
    let (expected, shape) = fx.f32_values(name);
    assert_eq!(
        actual.dims().iter().product::<usize>(),
        shape.iter().product::<usize>(),
        "{}: {name} size",
        fx.case
    );
    assert_close_slice(
        &tensor_values(actual),
        &expected,
        atol,
        rtol,
        &format!("{} {name}", fx.case),
    );
}

/// `(1, ...)` fixture tensor without its batch dimension.
fn unbatched<const D: usize, const E: usize>(fx: &Fixture, name: &str) -> Tensor<E> {
    let tensor: Tensor<D> = fx.float(name, &device());
    let dims = tensor.dims();
    assert_eq!(dims[0], 1);
    let mut shape = [0; E];
    shape.copy_from_slice(&dims[1..]);
    tensor.reshape(shape)
}

#[test]
fn self_eq_layer_matches_official_esa_of_se3et_i() {
    let Some(fx) = Fixture::open_or_skip(
        "transformer_self_eq",
        "self_eq_layer_matches_official_esa_of_se3et_i",
    ) else {
        return;
    };
    let layer = layer_from_fixture(&fx, BlockKind::SelfEq, 0);
    let x = unbatched::<4, 3>(&fx, "input.x");
    let embeddings = unbatched::<4, 3>(&fx, "input.embeddings");
    let (y, probabilities) = layer.forward_self_eq(x, embeddings, None);
    check(&fx, &y, "output.y");
    check(
        &fx,
        &probabilities.expect("inference returns the probabilities"),
        "output.attention_scores",
    );
}

#[test]
fn self_eq_layer_with_equivariant_embedding_matches_official_esa_of_se3et_e() {
    let Some(fx) = Fixture::open_or_skip(
        "transformer_self_eq_e",
        "self_eq_layer_with_equivariant_embedding_matches_official_esa_of_se3et_e",
    ) else {
        return;
    };
    let layer = layer_from_fixture(&fx, BlockKind::SelfEq, 4);
    let x = unbatched::<4, 3>(&fx, "input.x");
    let embeddings = unbatched::<4, 3>(&fx, "input.embeddings");
    let equiv = unbatched::<5, 4>(&fx, "input.equiv_embeddings");
    let (y, probabilities) = layer.forward_self_eq(x, embeddings, Some(equiv));
    check(&fx, &y, "output.y");
    check(
        &fx,
        &probabilities.expect("inference returns the probabilities"),
        "output.attention_scores",
    );
}

#[test]
fn self_layer_matches_official_geotransformer_self_attention() {
    let Some(fx) = Fixture::open_or_skip(
        "transformer_self",
        "self_layer_matches_official_geotransformer_self_attention",
    ) else {
        return;
    };
    let layer = layer_from_fixture(&fx, BlockKind::SelfAttention, 0);
    let x = unbatched::<3, 2>(&fx, "input.x");
    let embeddings = unbatched::<4, 3>(&fx, "input.embeddings");
    let (y, probabilities) = layer.forward_self(x, embeddings);
    check(&fx, &y, "output.y");
    check(
        &fx,
        &probabilities.expect("inference returns the probabilities"),
        "output.attention_scores",
    );
}

#[test]
fn cross_layer_matches_official_vanilla_cross_attention() {
    let Some(fx) = Fixture::open_or_skip(
        "transformer_cross",
        "cross_layer_matches_official_vanilla_cross_attention",
    ) else {
        return;
    };
    let layer = layer_from_fixture(&fx, BlockKind::Cross, 0);
    let x0 = unbatched::<3, 2>(&fx, "input.x0");
    let x1 = unbatched::<3, 2>(&fx, "input.x1");
    let (y, probabilities) = layer.forward_cross(x0, x1);
    check(&fx, &y, "output.y");
    check(&fx, &probabilities, "output.attention_scores");
}

#[test]
fn cross_layer_with_equivariant_values_matches_official_ica() {
    let Some(fx) = Fixture::open_or_skip(
        "transformer_ica",
        "cross_layer_with_equivariant_values_matches_official_ica",
    ) else {
        return;
    };
    let layer = layer_from_fixture(&fx, BlockKind::Cross, 0);
    let x0 = unbatched::<3, 2>(&fx, "input.x0");
    let x1 = unbatched::<3, 2>(&fx, "input.x1");
    let values = unbatched::<4, 3>(&fx, "input.x1_eq");
    let (y, probabilities) = layer.forward_cross_equivariant_values(x0, x1, values);
    check(&fx, &y, "output.y");
    check(&fx, &probabilities, "output.attention_scores");
}

#[test]
fn anchor_soft_layer_matches_official_aca_and_its_anchor_weights() {
    let Some(fx) = Fixture::open_or_skip(
        "transformer_aca",
        "anchor_soft_layer_matches_official_aca_and_its_anchor_weights",
    ) else {
        return;
    };
    let layer = layer_from_fixture(&fx, BlockKind::CrossAnchorSoft, 0);
    let x0 = unbatched::<4, 3>(&fx, "input.x0");
    let x1 = unbatched::<4, 3>(&fx, "input.x1");
    let (y, weights) = layer.forward_anchor_soft(x0, x1);
    check(&fx, &y, "output.y");
    check(&fx, &weights, "output.attn_w");
}

#[test]
fn rotation_soft_layer_matches_official_rca_and_its_rotation_weights() {
    let Some(fx) = Fixture::open_or_skip(
        "transformer_rca",
        "rotation_soft_layer_matches_official_rca_and_its_rotation_weights",
    ) else {
        return;
    };
    let layer = layer_from_fixture(&fx, BlockKind::CrossRotationSoft, 0);
    let x0 = unbatched::<4, 3>(&fx, "input.x0");
    let x1 = unbatched::<4, 3>(&fx, "input.x1");
    let (y, weights) = layer.forward_rotation_soft(x0, x1);
    check(&fx, &y, "output.y");
    check(&fx, &weights, "output.attn_w");
    // The recomputed anchor tables equal the module's frozen official parameters.
    let tables = AnchorTables::octahedral();
    let (trace_ori, _) = fx.i64_values("param.attention.attention.trace_idx_ori");
    let ours: Vec<i64> = tables
        .permutations
        .iter()
        .flatten()
        .map(|&i| i as i64)
        .collect();
    assert_eq!(ours, trace_ori);
    let (trace_rot, _) = fx.i64_values("param.attention.attention.trace_idx_rot");
    let ours: Vec<i64> = tables
        .inverse_permutations
        .iter()
        .flatten()
        .map(|&i| i as i64)
        .collect();
    assert_eq!(ours, trace_rot);
    let (anchors, _) = fx.f32_values("param.attention.attention.anchors");
    let ours: Vec<f32> = tables
        .rotations
        .iter()
        .flatten()
        .flatten()
        .map(|&v| v as f32)
        .collect();
    assert_close_slice(&ours, &anchors, 1e-6, 0.0, "anchors");
}

#[test]
fn rotcompress_matches_official_rotcompress_output() {
    let Some(fx) = Fixture::open_or_skip(
        "transformer_rotcompress",
        "rotcompress_matches_official_rotcompress_output",
    ) else {
        return;
    };
    let mut module = RotCompressOutput::new(32, 6, &device());
    let report = fx.load_params(&mut module, "").unwrap();
    assert!(report.unused_keys.is_empty(), "{:?}", report.unused_keys);
    let x = unbatched::<4, 3>(&fx, "input.x");
    let y = module.forward(x);
    check(&fx, &y, "output.y");
}

/// Checks `(N, N, d)` embeddings: off-diagonal entries with the tight sidecar tolerance, the
/// diagonal (an exact 0 distance here, sqrt of rounding noise officially) with the whole-tensor one.
fn check_embeddings(fx: &Fixture, actual: &Tensor<3>) {
    let [n, _, d] = actual.dims();
    let actual = tensor_values(actual);
    let (expected, _) = fx.f32_values("output.embeddings");
    let (atol_off, rtol_off) = fx.tolerance("output.embeddings (off-diagonal entries n != m)");
    let (atol_all, rtol_all) = fx.tolerance("output.embeddings");
    let split = |values: &[f32], diagonal: bool| -> Vec<f32> {
        values
            .chunks_exact(d)
            .enumerate()
            .filter(|(pair, _)| (pair / n == pair % n) == diagonal)
            .flat_map(|(_, row)| row.iter().copied())
            .collect()
    };
    assert_close_slice(
        &split(&actual, false),
        &split(&expected, false),
        atol_off,
        rtol_off,
        "embeddings off-diagonal",
    );
    assert_close_slice(
        &split(&actual, true),
        &split(&expected, true),
        atol_all,
        rtol_all,
        "embeddings diagonal",
    );
}

fn embedding_from_fixture(
    fx: &Fixture,
    n_level_equiv: usize,
    (angle_table_step, distance_table_step): (f64, f64),
) -> se3et_model::transformer::embedding::GeometricStructureEmbedding {
    let mut embedding = EmbeddingConfig {
        hidden_dim: 32,
        sigma_d: 0.2,
        sigma_a: 15.0,
        angle_k: 3,
        reduction_a: AngleReduction::Max,
        n_level_equiv,
        angle_table_step,
        distance_table_step,
    }
    .init(AnchorTables::octahedral().sections, &device());
    let report = fx.load_params(&mut embedding, "").unwrap();
    let mut unused = report.unused_keys.clone();
    unused.sort();
    let mut frozen: Vec<String> = embedding
        .frozen_tables()
        .into_iter()
        .map(|table| table.key)
        .collect();
    frozen.sort();
    assert_eq!(unused, frozen, "only the frozen tables stay unused");
    for table in embedding.frozen_tables() {
        let (values, shape) = fx.f32_values(&format!("param.{}", table.key));
        assert_eq!(shape, table.shape, "{}", table.key);
        let ours: Vec<f32> = table.values.iter().map(|&v| v as f32).collect();
        // The official Wigner-D of S_aᵀ comes from e3nn's angle round trip: ~2e-6 off exact.
        assert_close_slice(&ours, &values, 5e-6, 0.0, &table.key);
    }
    embedding
}

fn fixture_points(fx: &Fixture, name: &str) -> Vec<[f32; 3]> {
    let (values, shape) = fx.f32_values(name);
    assert_eq!(shape[2], 3);
    values.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
}

#[test]
fn geometric_embedding_matches_official_indices_and_embeddings() {
    let Some(fx) = Fixture::open_or_skip(
        "geometric_embedding",
        "geometric_embedding_matches_official_indices_and_embeddings",
    ) else {
        return;
    };
    let points = fixture_points(&fx, "input.points");
    let n = points.len();
    let (d_idx, a_idx) = embedding_indices(&points, 0.2, 15.0, 3).unwrap();
    let (d_expected, _) = fx.f32_values("buffer.d_indices");
    let off = |values: &[f32]| -> Vec<f32> {
        values
            .iter()
            .enumerate()
            .filter(|(i, _)| i / n != i % n)
            .map(|(_, &v)| v)
            .collect()
    };
    assert_close_slice(
        &off(&d_idx),
        &off(&d_expected),
        1e-5,
        1e-5,
        "d_indices off-diagonal",
    );
    let (a_expected, _) = fx.f32_values("buffer.a_indices");
    assert_close_slice(&a_idx, &a_expected, 1e-4, 1e-4, "a_indices");

    // Exact (one projection per pair and triplet, as officially; composed ops) and interpolated
    // from the distance and angle tables (the fused kernel on this CPU device).
    for steps in [(0.0, 0.0), (1e-3, 5e-3)] {
        let embedding = embedding_from_fixture(&fx, 0, steps);
        let out = embedding.forward(&points).unwrap();
        assert!(out.equivariant.is_none());
        check_embeddings(&fx, &out.embeddings);
    }
}

#[test]
fn geometric_embedding_e_matches_official_equivariant_embedding() {
    let Some(fx) = Fixture::open_or_skip(
        "geometric_embedding_e",
        "geometric_embedding_e_matches_official_equivariant_embedding",
    ) else {
        return;
    };
    let points = fixture_points(&fx, "input.points");
    let embedding = embedding_from_fixture(&fx, 2, (1e-3, 5e-3));
    let out = embedding.forward(&points).unwrap();
    check_embeddings(&fx, &out.embeddings);
    let equivariant = out.equivariant.expect("n_level_equiv 2");
    check(&fx, &equivariant, "output.equiv_embeddings");
}

fn transformer_from_fixture(fx: &Fixture) -> GeometricTransformer {
    let config = fx.sidecar["config"].clone();
    let blocks: Vec<BlockKind> = config["blocks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|b| b.as_str().unwrap().parse().unwrap())
        .collect();
    let positive = match config["attn_r_positive"].as_str().unwrap() {
        "sq" => PositiveMap::Square,
        "softplus" => PositiveMap::Softplus,
        other => panic!("unexpected attn_r_positive {other}"),
    };
    let uint = |key: &str| config[key].as_u64().unwrap() as usize;
    let config = TransformerConfig {
        input_dim: uint("input_dim"),
        hidden_dim: uint("hidden_dim"),
        output_dim: uint("output_dim"),
        num_heads: uint("num_heads"),
        blocks,
        sigma_d: config["sigma_d"].as_f64().unwrap(),
        sigma_a: config["sigma_a"].as_f64().unwrap(),
        angle_k: uint("angle_k"),
        reduction_a: AngleReduction::Max,
        n_level_equiv: uint("n_level_equiv"),
        attn_r_positive: positive,
        angle_table_step: 1e-3,
        distance_table_step: 5e-3,
    };
    let mut model = config.init(&device()).unwrap();
    let report = fx.load_params(&mut model, "").unwrap();
    let mut unused = report.unused_keys.clone();
    unused.sort();
    let tables = model.frozen_tables();
    let mut frozen: Vec<String> = tables.iter().map(|t| t.key.clone()).collect();
    frozen.sort();
    assert_eq!(
        unused, frozen,
        "{}: only the frozen tables stay unused",
        fx.case
    );
    for table in tables {
        let name = format!("param.{}", table.key);
        let ours: Vec<f32> = table.values.iter().map(|&v| v as f32).collect();
        let theirs: Vec<f32> = if table.key.contains("trace_idx_") {
            fx.i64_values(&name)
                .0
                .into_iter()
                .map(|v| v as f32)
                .collect()
        } else {
            fx.f32_values(&name).0
        };
        assert_close_slice(&ours, &theirs, 5e-6, 0.0, &table.key);
    }
    model
}

fn run_transformer_case(case: &str, test_name: &str) {
    let Some(fx) = Fixture::open_or_skip(case, test_name) else {
        return;
    };
    let model = transformer_from_fixture(&fx);
    let input = TransformerInput {
        ref_points: unbatched::<3, 2>(&fx, "input.ref_points"),
        src_points: unbatched::<3, 2>(&fx, "input.src_points"),
        ref_feats: unbatched::<4, 3>(&fx, "input.ref_feats"),
        src_feats: unbatched::<4, 3>(&fx, "input.src_feats"),
    };
    let out = model.forward(input).unwrap();
    for (name, actual) in [
        ("output.ref_feats", &out.ref_feats),
        ("output.src_feats", &out.src_feats),
    ] {
        let (atol, rtol) = fx.tolerance(name);
        let expected = unbatched::<3, 2>(&fx, name);
        assert_close(actual, &expected, atol, rtol, &format!("{case} {name}"));
    }
}

#[test]
fn geometric_transformer_matches_official_se3et_i_block_loop() {
    run_transformer_case(
        "geometric_transformer_i",
        "geometric_transformer_matches_official_se3et_i_block_loop",
    );
}

#[test]
fn geometric_transformer_matches_official_se3et_e_block_loop() {
    run_transformer_case(
        "geometric_transformer_e",
        "geometric_transformer_matches_official_se3et_e_block_loop",
    );
}
