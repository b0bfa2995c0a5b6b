//! End-to-end parity of the SE3ET-I2 forward pass with the official code (fixture
//! `model_i2_end_to_end`: official random I2 weights `se3eti2_random_weights`, the official
//! collated pyramid of the cropped demo pair `grid_subsample_and_neighbors`).

use burn::tensor::Device;
use se3et_model::config::Se3etConfig;
use se3et_model::se3et::{Se3et, Se3etInput};
use se3et_model::test_util::{
    Fixture, assert_close_slice, fixture_pyramid, shared_file_or_skip, tensor_values,
};

#[test]
fn se3et_i2_forward_matches_official_end_to_end_fixture() {
    let name = "se3et_i2_forward_matches_official_end_to_end_fixture";
    let (Some(expected), Some(pyramid_fx), Some(backbone_fx), Some(weights_path)) = (
        Fixture::open_or_skip("model_i2_end_to_end", name),
        Fixture::open_or_skip("grid_subsample_and_neighbors", name),
        Fixture::open_or_skip("backbone_i2", name),
        shared_file_or_skip(
            "fixtures/reference/se3eti2_random_weights.safetensors",
            name,
        ),
    ) else {
        return;
    };
    let device = Device::flex();
    let config = Se3etConfig::se3et_i2_3dmatch().with_reference_weights();
    let bytes = std::fs::read(&weights_path).unwrap();
    let model = Se3et::load_bytes(&config, bytes, "param.", &weights_path, &device)
        .expect("official I2 weights load (every key, frozen tables verified)");
    let output = model
        .forward(
            Se3etInput::Pyramid(Box::new(fixture_pyramid(&pyramid_fx, &device))),
            &device,
        )
        .unwrap();

    // Stage by stage: the backbone outputs first (fixture `backbone_i2`, same weights and input).
    for (name, actual) in [
        ("output.feats_f", tensor_values(&output.backbone.feats_f)),
        ("output.feats_c", tensor_values(&output.backbone.feats_c)),
    ] {
        let (atol, rtol) = backbone_fx.tolerance(name);
        assert_close_slice(&actual, &backbone_fx.f32_values(name).0, atol, rtol, name);
    }
    // The transformer output. The backbone differs from the official one by float32 rounding
    // (within the `backbone_i2` tolerance above, |diff| up to ~1e-5 on values up to 10); the
    // transformer amplifies that to ~1e-4 on its small output entries, which is above the
    // sidecar's f32-vs-f64 tolerance (measured on the official code alone). Fed the official
    // backbone features, the transformer matches that tolerance (transformer parity tests).
    for name in ["output.ref_feats_c", "output.src_feats_c"] {
        let actual = match name {
            "output.ref_feats_c" => tensor_values(&output.ref_feats_c),
            _ => tensor_values(&output.src_feats_c),
        };
        assert_close_slice(&actual, &expected.f32_values(name).0, 3e-4, 5e-3, name);
    }

    // Coarse matches: the same 256 pairs; near-tied neighbours in the ranking may swap.
    let indices = |name: &str| -> Vec<usize> {
        expected
            .i64_values(name)
            .0
            .iter()
            .map(|&i| i as usize)
            .collect()
    };
    let official_pairs: Vec<(usize, usize)> = indices("output.ref_node_corr_indices")
        .into_iter()
        .zip(indices("output.src_node_corr_indices"))
        .collect();
    let our_pairs: Vec<(usize, usize)> = output
        .coarse
        .ref_indices
        .iter()
        .copied()
        .zip(output.coarse.src_indices.iter().copied())
        .collect();
    let sorted = |mut v: Vec<(usize, usize)>| {
        v.sort_unstable();
        v
    };
    assert_eq!(
        sorted(our_pairs.clone()),
        sorted(official_pairs.clone()),
        "coarse pair sets"
    );
    for (position, pair) in official_pairs.iter().enumerate() {
        let ours = our_pairs.iter().position(|p| p == pair).unwrap();
        assert!(
            ours.abs_diff(position) <= 2,
            "pair {pair:?}: rank {ours}, official {position}"
        );
    }

    // OT log assignment of the official first 4 patch pairs, on the unmasked entries.
    let [_, k1, _] = output.matching_scores.dims();
    let all_scores = tensor_values(&output.matching_scores);
    let (stored, _) = expected.f32_values("output.matching_scores_first4");
    let (atol, rtol) = expected.tolerance("output.matching_scores_first4");
    for (slot, pair) in official_pairs.iter().take(4).enumerate() {
        let ours = our_pairs.iter().position(|p| p == pair).unwrap();
        let actual = &all_scores[ours * k1 * k1..(ours + 1) * k1 * k1];
        let official = &stored[slot * k1 * k1..(slot + 1) * k1 * k1];
        let (valid_actual, valid_expected): (Vec<f32>, Vec<f32>) = actual
            .iter()
            .zip(official)
            .filter(|(_, e)| **e > -1e10)
            .map(|(a, e)| (*a, *e))
            .unzip();
        assert_close_slice(
            &valid_actual,
            &valid_expected,
            atol.max(2e-4),
            rtol,
            "matching_scores",
        );
        assert!(
            actual
                .iter()
                .zip(official)
                .all(|(a, e)| *e > -1e10 || *a < -1e11)
        );
    }

    // Fine correspondences: the same set (order follows the coarse ranking), same scores.
    let key = |r: &[f32], s: &[f32]| -> [u32; 6] {
        [r[0], r[1], r[2], s[0], s[1], s[2]].map(f32::to_bits)
    };
    let c = &output.correspondences;
    let mut ours: Vec<([u32; 6], f32)> = c
        .ref_points
        .iter()
        .zip(&c.src_points)
        .zip(&c.scores)
        .map(|((r, s), &score)| (key(r, s), score))
        .collect();
    let (ref_expected, _) = expected.f32_values("output.ref_corr_points");
    let (src_expected, _) = expected.f32_values("output.src_corr_points");
    let (scores_expected, _) = expected.f32_values("output.corr_scores");
    let mut official: Vec<([u32; 6], f32)> = ref_expected
        .chunks_exact(3)
        .zip(src_expected.chunks_exact(3))
        .zip(&scores_expected)
        .map(|((r, s), &score)| (key(r, s), score))
        .collect();
    ours.sort_by_key(|entry| entry.0);
    official.sort_by_key(|entry| entry.0);
    assert_eq!(ours.len(), official.len(), "number of fine correspondences");
    assert!(
        ours.iter().zip(&official).all(|(a, b)| a.0 == b.0),
        "fine correspondence sets"
    );
    let (atol, rtol) = expected.tolerance("output.corr_scores");
    assert_close_slice(
        &ours.iter().map(|e| e.1).collect::<Vec<_>>(),
        &official.iter().map(|e| e.1).collect::<Vec<_>>(),
        atol.max(2e-4),
        rtol.max(1e-3),
        "corr_scores",
    );

    let m = output.ref_from_src.to_homogeneous();
    let actual: Vec<f32> = (0..16).map(|e| m[(e / 4, e % 4)] as f32).collect();
    let (atol, rtol) = expected.tolerance("output.estimated_transform");
    assert_close_slice(
        &actual,
        &expected.f32_values("output.estimated_transform").0,
        atol,
        rtol,
        "estimated_transform",
    );
}
