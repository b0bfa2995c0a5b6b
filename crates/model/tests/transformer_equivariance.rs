//! Equivariance of the transformer under the 24 octahedral rotations (reference §4.3, §11.8).
//!
//! Convention, from the anchor permutation table `π_g = trace_idx_ori[g]` (`R_g v_a = v_{π_g(a)}`):
//! rotating a cloud by `R_g` moves the content of anchor `a` to anchor `π_g(a)`, so equivariant
//! features transform as `f'[a] = f[π_g⁻¹(a)]` (a `select` with `trace_idx_rot[g]`). The test
//! `equivariant_embedding_permutes_by_the_inverse_anchor_permutation_up_to_the_c4_residue` checks
//! this direction on the geometric side. Octahedral rotations are signed permutation matrices,
//! so rotated f32 points are exact and every difference below is float reordering only.
//!
//! Weights are deterministic pseudo-random values (not burn's RNG), so the tests are
//! reproducible.

use burn::module::Module;
use burn::tensor::{Device, Int, Tensor, TensorData};
use se3et_model::test_util::{DeterministicParams, tensor_values, uniform_values};
use se3et_model::transformer::anchors::AnchorTables;
use se3et_model::transformer::attention::{
    RotCompressOutput, TransformerLayer, TransformerLayerConfig, align_by_rotation_weights,
};
use se3et_model::transformer::embedding::{EmbeddingConfig, equivariant_embedding};
use se3et_model::transformer::{
    AngleReduction, BlockKind, DEFAULT_ANGLE_TABLE_STEP, DEFAULT_DISTANCE_TABLE_STEP, PositiveMap,
    TransformerConfig, TransformerInput,
};

const TOLERANCE: f64 = 1e-5;
const D: usize = 16;
const HEADS: usize = 4;

fn device() -> Device {
    Device::flex()
}

fn values(count: usize, seed: u64) -> Vec<f32> {
    uniform_values(count, seed)
        .into_iter()
        .map(|v| v as f32)
        .collect()
}

fn tensor<const R: usize>(shape: [usize; R], seed: u64) -> Tensor<R> {
    let count = shape.iter().product();
    Tensor::from_data(TensorData::new(values(count, seed), shape), &device())
}

fn deterministic<M: Module>(module: M, seed: u64) -> M {
    module.map(&mut DeterministicParams { seed, stride: 7919 })
}

fn layer(kind: BlockKind, d_equiv_embed: usize, seed: u64) -> TransformerLayer {
    let layer = TransformerLayerConfig {
        d_model: D,
        num_heads: HEADS,
        kind,
        d_equiv_embed,
        attn_r_positive: PositiveMap::Square,
    }
    .init(&device());
    deterministic(layer, seed)
}

fn index(values: &[usize]) -> Tensor<1, Int> {
    let values: Vec<i64> = values.iter().map(|&v| v as i64).collect();
    Tensor::from_data(TensorData::new(values.clone(), [values.len()]), &device())
}

/// `x'[a] = x[π_g⁻¹(a)]` along `dim`.
fn rotate_anchors<const R: usize>(
    x: Tensor<R>,
    dim: usize,
    tables: &AnchorTables,
    g: usize,
) -> Tensor<R> {
    x.select(dim, index(&tables.inverse_permutations[g]))
}

fn rotate_points(points: &[[f32; 3]], r: &[[f64; 3]; 3]) -> Vec<[f32; 3]> {
    points
        .iter()
        .map(|p| [0, 1, 2].map(|i| (0..3).map(|j| r[i][j] as f32 * p[j]).sum()))
        .collect()
}

fn points(count: usize, seed: u64) -> Vec<[f32; 3]> {
    values(3 * count, seed)
        .chunks_exact(3)
        .map(|c| [c[0], c[1], c[2]])
        .collect()
}

fn points_tensor(points: &[[f32; 3]]) -> Tensor<2> {
    let flat: Vec<f32> = points.iter().flatten().copied().collect();
    Tensor::from_data(TensorData::new(flat, [points.len(), 3]), &device())
}

/// `max |a − b| / max |b|`.
fn relative_error<const R: usize>(actual: &Tensor<R>, expected: &Tensor<R>) -> f64 {
    assert_eq!(actual.dims(), expected.dims());
    let (a, b) = (tensor_values(actual), tensor_values(expected));
    let scale = b.iter().fold(0.0f64, |m, &v| m.max(f64::from(v).abs()));
    let diff = a.iter().zip(&b).fold(0.0f64, |m, (&x, &y)| {
        m.max((f64::from(x) - f64::from(y)).abs())
    });
    diff / scale.max(f64::MIN_POSITIVE)
}

fn assert_equivariant<const R: usize>(actual: &Tensor<R>, expected: &Tensor<R>, what: &str) {
    let error = relative_error(actual, expected);
    assert!(error <= TOLERANCE, "{what}: relative error {error:e}");
}

/// `actual` is `expected` with its anchor axis (0) permuted by rotation `g`.
fn assert_anchors_rotated<const R: usize>(
    actual: &Tensor<R>,
    expected: &Tensor<R>,
    tables: &AnchorTables,
    g: usize,
    what: &str,
) {
    assert_equivariant(
        actual,
        &rotate_anchors(expected.clone(), 0, tables, g),
        what,
    );
}

/// Index of `R_h⁻¹ R_r R_g` among the group's rotations.
fn conjugate(tables: &AnchorTables, h: usize, r: usize, g: usize) -> usize {
    let mul = |a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]| {
        [0, 1, 2].map(|i| [0, 1, 2].map(|j| (0..3).map(|k| a[i][k] * b[k][j]).sum::<f64>()))
    };
    let transpose = |a: &[[f64; 3]; 3]| [0, 1, 2].map(|i| [0, 1, 2].map(|j| a[j][i]));
    let target = mul(
        &mul(&transpose(&tables.rotations[h]), &tables.rotations[r]),
        &tables.rotations[g],
    );
    tables
        .rotations
        .iter()
        .position(|m| (0..3).all(|i| (0..3).all(|j| (m[i][j] - target[i][j]).abs() < 1e-9)))
        .expect("the group is closed")
}

#[test]
fn esa_is_anchor_permutation_equivariant_with_and_without_the_equivariant_term() {
    let tables = AnchorTables::octahedral();
    let n = 9;
    let x = tensor([6, n, D], 1);
    let embeddings = tensor([n, n, D], 2);
    let equiv = tensor([6, n, n, 4], 3);
    for (d_equiv, eq) in [(0, None), (4, Some(equiv))] {
        let layer = layer(BlockKind::SelfEq, d_equiv, 10 + d_equiv as u64);
        let (out, probabilities) = layer.forward_self_eq(x.clone(), embeddings.clone(), eq.clone());
        for g in 0..24 {
            let (out_g, probabilities_g) = layer.forward_self_eq(
                rotate_anchors(x.clone(), 0, &tables, g),
                embeddings.clone(),
                eq.clone().map(|e| rotate_anchors(e, 0, &tables, g)),
            );
            let what = format!("ESA (e = {d_equiv}) rotation {g}");
            assert_anchors_rotated(&out_g, &out, &tables, g, &what);
            let probabilities_of =
                |p: &Option<Tensor<4>>| p.clone().expect("inference returns the probabilities");
            assert_anchors_rotated(
                &probabilities_of(&probabilities_g),
                &probabilities_of(&probabilities),
                &tables,
                g,
                &what,
            );
        }
    }
}

#[test]
fn ica_output_permutes_with_its_equivariant_values() {
    let tables = AnchorTables::octahedral();
    let layer = layer(BlockKind::Cross, 0, 20);
    let (x0, x1, values) = (
        tensor([7, D], 21),
        tensor([9, D], 22),
        tensor([6, 9, D], 23),
    );
    let (out, _) = layer.forward_cross_equivariant_values(x0.clone(), x1.clone(), values.clone());
    for g in 0..24 {
        let (out_g, _) = layer.forward_cross_equivariant_values(
            x0.clone(),
            x1.clone(),
            rotate_anchors(values.clone(), 0, &tables, g),
        );
        assert_anchors_rotated(&out_g, &out, &tables, g, &format!("ICA {g}"));
    }
}

#[test]
fn aca_is_equivariant_in_the_query_anchors_and_invariant_in_the_key_anchors() {
    let tables = AnchorTables::octahedral();
    let layer = layer(BlockKind::CrossAnchorSoft, 0, 30);
    let (x0, x1) = (tensor([6, 7, D], 31), tensor([6, 9, D], 32));
    let (out, weights) = layer.forward_anchor_soft(x0.clone(), x1.clone());
    for g in 0..24 {
        let h = (5 * g + 3) % 24;
        let (out_gh, weights_gh) = layer.forward_anchor_soft(
            rotate_anchors(x0.clone(), 0, &tables, g),
            rotate_anchors(x1.clone(), 0, &tables, h),
        );
        let what = format!("ACA query {g} key {h}");
        assert_anchors_rotated(&out_gh, &out, &tables, g, &what);
        // W'[a, e] = W[π_g⁻¹(a), π_h⁻¹(e)]
        let expected = rotate_anchors(
            rotate_anchors(weights.clone(), 0, &tables, g),
            1,
            &tables,
            h,
        );
        assert_equivariant(&weights_gh, &expected, &what);
    }
}

#[test]
fn rca_is_equivariant_for_group_permutations_and_its_weights_follow_conjugation() {
    let tables = AnchorTables::octahedral();
    let layer = layer(BlockKind::CrossRotationSoft, 0, 40);
    let (x0, x1) = (tensor([6, 7, D], 41), tensor([6, 9, D], 42));
    let (out, weights) = layer.forward_rotation_soft(x0.clone(), x1.clone());
    let weights = tensor_values(&weights);
    for g in 0..24 {
        let h = (7 * g + 11) % 24;
        let (out_gh, weights_gh) = layer.forward_rotation_soft(
            rotate_anchors(x0.clone(), 0, &tables, g),
            rotate_anchors(x1.clone(), 0, &tables, h),
        );
        let what = format!("RCA query {g} key {h}");
        assert_anchors_rotated(&out_gh, &out, &tables, g, &what);
        // w'[r] = w[h⁻¹ r g]
        let expected: Vec<f32> = (0..24)
            .map(|r| weights[conjugate(&tables, h, r, g)])
            .collect();
        let expected = Tensor::<2>::from_data(TensorData::new(expected, [1, 24]), &device());
        assert_equivariant(&weights_gh, &expected, &what);
    }
}

#[test]
fn rotcompress_after_rca_alignment_is_invariant_to_src_rotation_and_follows_ref_rotation() {
    let tables = AnchorTables::octahedral();
    let layer = layer(BlockKind::CrossRotationSoft, 0, 50);
    let rotcompress = deterministic(RotCompressOutput::new(D, 6, &device()), 51);
    let (ref_eq, src_eq) = (tensor([6, 7, D], 52), tensor([6, 9, D], 53));
    // The block of reference §4.4: ref update, src update with the new ref, eq → inv.
    let run = |ref_eq: Tensor<3>, src_eq: Tensor<3>| {
        let (x0, w0) = layer.forward_rotation_soft(ref_eq, src_eq.clone());
        let (x1, _) = layer.forward_rotation_soft(src_eq, x0.clone());
        let aligned = align_by_rotation_weights(x1, w0, &tables);
        (x0, aligned)
    };
    let (x0, aligned) = run(ref_eq.clone(), src_eq.clone());
    let (ref_inv, src_inv) = (
        rotcompress.forward(x0.clone()),
        rotcompress.forward(aligned.clone()),
    );
    for g in 0..24 {
        // src rotated: both compressed features unchanged.
        let (x0_h, aligned_h) = run(
            ref_eq.clone(),
            rotate_anchors(src_eq.clone(), 0, &tables, g),
        );
        let what = format!("src rotation {g}");
        assert_equivariant(&rotcompress.forward(x0_h), &ref_inv, &what);
        assert_equivariant(&rotcompress.forward(aligned_h), &src_inv, &what);
        // ref rotated: the aligned src follows the ref anchor frame.
        let (x0_g, aligned_g) = run(
            rotate_anchors(ref_eq.clone(), 0, &tables, g),
            src_eq.clone(),
        );
        let what = format!("ref rotation {g}");
        assert_anchors_rotated(&x0_g, &x0, &tables, g, &what);
        assert_anchors_rotated(&aligned_g, &aligned, &tables, g, &what);
    }
}

#[test]
fn equivariant_embedding_permutes_by_the_inverse_anchor_permutation_up_to_the_c4_residue() {
    // EQ[a] = [Y0, S_aᵀ Y1]. With R_gᵀ S_a = S_b Q (b = π_g⁻¹(a), Q ∈ C4 about z), the rotated
    // cloud gives S_aᵀ R_g Y1 = Qᵀ S_bᵀ Y1: Y0 and the z entry move exactly to b, the (x, y)
    // pair turns by a multiple of 90° (so its norm moves exactly).
    let tables = AnchorTables::octahedral();
    let cloud = points(8, 60);
    let n = cloud.len();
    let eq = equivariant_embedding(&cloud, &tables.sections, 2);
    let at = |values: &[f32], a: usize, pair: usize, c: usize| values[(a * n * n + pair) * 4 + c];
    let mut exact_rotations = 0;
    for g in 0..24 {
        let eq_g = equivariant_embedding(
            &rotate_points(&cloud, &tables.rotations[g]),
            &tables.sections,
            2,
        );
        let mut all_exact = true;
        for a in 0..6 {
            let b = tables.inverse_permutations[g][a];
            for pair in 0..n * n {
                for c in [0, 3] {
                    assert!(
                        (at(&eq_g, a, pair, c) - at(&eq, b, pair, c)).abs() < 1e-6,
                        "rotation {g}"
                    );
                }
                let norm = |v: &[f32], a| at(v, a, pair, 1).hypot(at(v, a, pair, 2));
                assert!((norm(&eq_g, a) - norm(&eq, b)).abs() < 1e-6, "rotation {g}");
                all_exact &=
                    (1..3).all(|c| (at(&eq_g, a, pair, c) - at(&eq, b, pair, c)).abs() < 1e-6);
            }
        }
        exact_rotations += usize::from(all_exact);
        // The other direction (π_g instead of π_g⁻¹) is wrong for every non-involution.
        if tables.permutations[g] != tables.inverse_permutations[g] {
            let wrong = (0..6).any(|a| {
                let b = tables.permutations[g][a];
                (0..n * n).any(|pair| (at(&eq_g, a, pair, 3) - at(&eq, b, pair, 3)).abs() > 1e-3)
            });
            assert!(wrong, "rotation {g}: both directions agree");
        }
    }
    // Only the identity permutes the (x, y) entries exactly: SE3ET-E's eq term is equivariant
    // under anchor permutation of its input, not under rotation of the points.
    assert_eq!(exact_rotations, 1);
}

fn small_config(blocks: Vec<BlockKind>, n_level_equiv: usize) -> TransformerConfig {
    TransformerConfig {
        input_dim: 8,
        hidden_dim: D,
        output_dim: 8,
        num_heads: HEADS,
        blocks,
        sigma_d: 0.2,
        sigma_a: 15.0,
        angle_k: 3,
        reduction_a: AngleReduction::Max,
        n_level_equiv,
        attn_r_positive: PositiveMap::Square,
        angle_table_step: DEFAULT_ANGLE_TABLE_STEP,
        distance_table_step: DEFAULT_DISTANCE_TABLE_STEP,
    }
}

struct Pair {
    ref_points: Vec<[f32; 3]>,
    src_points: Vec<[f32; 3]>,
    ref_feats: Tensor<3>,
    src_feats: Tensor<3>,
}

impl Pair {
    fn new() -> Self {
        Self {
            ref_points: points(10, 70),
            src_points: points(12, 71),
            ref_feats: tensor([10, 6, 8], 72),
            src_feats: tensor([12, 6, 8], 73),
        }
    }

    /// Rotates ref by `R_g` and src by `R_h`, backbone features `f'[n, a] = f[n, π⁻¹(a)]`.
    fn rotated(&self, tables: &AnchorTables, g: usize, h: usize) -> TransformerInput {
        TransformerInput {
            ref_points: points_tensor(&rotate_points(&self.ref_points, &tables.rotations[g])),
            src_points: points_tensor(&rotate_points(&self.src_points, &tables.rotations[h])),
            ref_feats: rotate_anchors(self.ref_feats.clone(), 1, tables, g),
            src_feats: rotate_anchors(self.src_feats.clone(), 1, tables, h),
        }
    }
}

#[test]
fn se3et_i_transformer_is_invariant_under_all_24_rotations_of_either_cloud() {
    use BlockKind::{Cross, SelfEq};
    let tables = AnchorTables::octahedral();
    let config = small_config(vec![SelfEq, Cross, SelfEq, Cross, SelfEq, Cross], 0);
    let model = deterministic(config.init(&device()).unwrap(), 80);
    let pair = Pair::new();
    let out = model.forward(pair.rotated(&tables, 0, 0)).unwrap();
    for g in 0..24 {
        let h = (g + 5) % 24;
        let out_gh = model.forward(pair.rotated(&tables, g, h)).unwrap();
        let what = format!("SE3ET-I ref {g} src {h}");
        assert_equivariant(&out_gh.ref_feats, &out.ref_feats, &what);
        assert_equivariant(&out_gh.src_feats, &out.src_feats, &what);
        for (i, (block_gh, block)) in out_gh.blocks.iter().zip(&out.blocks).enumerate() {
            let ref_eq = block.ref_equivariant.clone().unwrap();
            let src_eq = block.src_equivariant.clone().unwrap();
            let what = format!("{what} block {i}");
            // ICA takes its values from the other cloud: from block 1 on, the ref equivariant
            // features live in the src anchor frame (the first ICA gives ref src's values).
            let ref_frame = if i == 0 { g } else { h };
            assert_anchors_rotated(
                block_gh.ref_equivariant.as_ref().unwrap(),
                &ref_eq,
                &tables,
                ref_frame,
                &what,
            );
            assert_anchors_rotated(
                block_gh.src_equivariant.as_ref().unwrap(),
                &src_eq,
                &tables,
                h,
                &what,
            );
        }
    }
}

#[test]
fn se3et_e_block_list_is_invariant_under_all_24_rotations_of_src() {
    // The E block list without the eq term (n_level_equiv 0; see the C4-residue test for why the
    // eq term cannot be exactly rotation-equivariant). Invariance holds for src only: the ref
    // RotCompress flattens anchors in ref's own frame (reference §4.3 f).
    use BlockKind::{Cross, CrossAnchorSoft, CrossRotationSoft, SelfAttention, SelfEq};
    let tables = AnchorTables::octahedral();
    let blocks = vec![
        SelfEq,
        CrossAnchorSoft,
        SelfEq,
        CrossRotationSoft,
        SelfAttention,
        Cross,
        SelfAttention,
        Cross,
    ];
    let model = deterministic(small_config(blocks, 0).init(&device()).unwrap(), 90);
    let pair = Pair::new();
    let out = model.forward(pair.rotated(&tables, 0, 0)).unwrap();
    for h in 0..24 {
        let out_h = model.forward(pair.rotated(&tables, 0, h)).unwrap();
        let what = format!("SE3ET-E blocks, src rotation {h}");
        assert_equivariant(&out_h.ref_feats, &out.ref_feats, &what);
        assert_equivariant(&out_h.src_feats, &out.src_feats, &what);
        for i in 0..4 {
            let (block_h, block) = (&out_h.blocks[i], &out.blocks[i]);
            let what = format!("{what} block {i}");
            assert_equivariant(
                block_h.ref_equivariant.as_ref().unwrap(),
                block.ref_equivariant.as_ref().unwrap(),
                &what,
            );
            assert_anchors_rotated(
                block_h.src_equivariant.as_ref().unwrap(),
                block.src_equivariant.as_ref().unwrap(),
                &tables,
                h,
                &what,
            );
        }
    }
}

/// The SE3ET-I embedding settings (sigma_d 0.2 m, sigma_a 15°, 3 angle neighbours, max) at
/// width `hidden_dim` with the given table steps.
fn embedding_config(hidden_dim: usize, angle_step: f64, distance_step: f64) -> EmbeddingConfig {
    EmbeddingConfig {
        hidden_dim,
        sigma_d: 0.2,
        sigma_a: 15.0,
        angle_k: 3,
        reduction_a: AngleReduction::Max,
        n_level_equiv: 0,
        angle_table_step: angle_step,
        distance_table_step: distance_step,
    }
}

#[test]
fn geometric_embedding_is_invariant_under_the_octahedral_rotations() {
    let tables = AnchorTables::octahedral();
    let embedding = deterministic(
        embedding_config(D, DEFAULT_ANGLE_TABLE_STEP, DEFAULT_DISTANCE_TABLE_STEP)
            .init(tables.sections.clone(), &device()),
        100,
    );
    let cloud = points(11, 101);
    let reference = embedding.forward(&cloud).unwrap().embeddings;
    for g in 0..24 {
        let rotated = embedding
            .forward(&rotate_points(&cloud, &tables.rotations[g]))
            .unwrap()
            .embeddings;
        assert_equivariant(&rotated, &reference, &format!("embedding rotation {g}"));
    }
}

#[test]
fn interpolated_embedding_matches_the_exact_one_within_float_noise() {
    let tables = AnchorTables::octahedral();
    let build = |(angle_step, distance_step), device: &Device| {
        deterministic(
            embedding_config(64, angle_step, distance_step).init(tables.sections.clone(), device),
            110,
        )
    };
    let cloud = points(30, 111);
    let steps = (DEFAULT_ANGLE_TABLE_STEP, DEFAULT_DISTANCE_TABLE_STEP);
    let exact = build((0.0, 0.0), &device())
        .forward(&cloud)
        .unwrap()
        .embeddings;
    // On the plain CPU device the tables feed the fused kernel; with autodiff, composed ops.
    let fused = build(steps, &device()).forward(&cloud).unwrap().embeddings;
    let composed = build(steps, &device().autodiff())
        .forward(&cloud)
        .unwrap()
        .embeddings;
    let composed = Tensor::<3>::from_data(composed.into_data(), &device());
    for (name, interpolated) in [("fused", &fused), ("composed", &composed)] {
        let error = relative_error(interpolated, &exact);
        assert!(error <= 1e-6, "{name}: relative error {error:e}");
    }
    let error = relative_error(&fused, &composed);
    assert!(error <= 1e-6, "fused vs composed: relative error {error:e}");
}

#[test]
fn a_cloud_too_wide_for_the_distance_table_is_embedded_exactly() {
    let tables = AnchorTables::octahedral();
    let build = |distance_step| {
        deterministic(
            embedding_config(32, DEFAULT_ANGLE_TABLE_STEP, distance_step)
                .init(tables.sections.clone(), &device()),
            120,
        )
    };
    // 200 m across: 1000 distance units of sigma_d, 20,000 table rows at the default step.
    let wide: Vec<[f32; 3]> = points(12, 121)
        .iter()
        .map(|p| p.map(|c| c * 100.0))
        .collect();
    let tabulated = build(DEFAULT_DISTANCE_TABLE_STEP)
        .forward(&wide)
        .unwrap()
        .embeddings;
    let exact = build(0.0).forward(&wide).unwrap().embeddings;
    assert_eq!(tensor_values(&tabulated), tensor_values(&exact));
    // A room-sized cloud does use the table: the results differ in the last bits.
    let room = points(12, 121);
    let tabulated = build(DEFAULT_DISTANCE_TABLE_STEP)
        .forward(&room)
        .unwrap()
        .embeddings;
    let exact = build(0.0).forward(&room).unwrap().embeddings;
    assert_ne!(tensor_values(&tabulated), tensor_values(&exact));
    assert!(relative_error(&tabulated, &exact) <= 1e-6);
}
