//! The supervision and the losses against the official code (fixtures
//! `loss_node_correspondences`, `loss_coarse_circle`, `loss_fine_point_matching`), within the
//! sidecars' tolerances.

use burn::tensor::{Device, Tensor};
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion};
use se3et_model::loss::{LossConfig, coarse_matching_loss, fine_matching_loss};
use se3et_model::matching::PatchPairs;
use se3et_model::supervision::{NodeCorrespondences, PatchSet, node_correspondences};
use se3et_model::test_util::{Fixture, assert_close_slice, tensor_values};

fn points3(fx: &Fixture, name: &str) -> Vec<[f32; 3]> {
    fx.f32_values(name)
        .0
        .chunks_exact(3)
        .map(|c| [c[0], c[1], c[2]])
        .collect()
}

fn usizes(fx: &Fixture, name: &str) -> Vec<usize> {
    fx.i64_values(name).0.iter().map(|&i| i as usize).collect()
}

/// The fixture's `(4, 4)` `input.transform` (src → ref).
fn transform(fx: &Fixture) -> Isometry3<f64> {
    let (m, shape) = fx.f32_values("input.transform");
    assert_eq!(shape, vec![4, 4]);
    let at = |r: usize, c: usize| f64::from(m[r * 4 + c]);
    let rotation = Rotation3::from_matrix_unchecked(Matrix3::from_fn(at));
    Isometry3::from_parts(
        Translation3::new(at(0, 3), at(1, 3), at(2, 3)),
        UnitQuaternion::from_rotation_matrix(&rotation),
    )
}

#[test]
fn node_correspondences_match_the_official_fixture() {
    let Some(fx) = Fixture::open_or_skip(
        "loss_node_correspondences",
        "node_correspondences_match_the_official_fixture",
    ) else {
        return;
    };
    let patch_set = |side: &str| {
        let (valid, shape) = fx.bool_values(&format!("input.{side}_knn_masks"));
        PatchSet {
            nodes: points3(&fx, &format!("input.{side}_nodes")),
            node_valid: fx.bool_values(&format!("input.{side}_masks")).0,
            point_limit: shape[1],
            knn_points: points3(&fx, &format!("input.{side}_knn_points")),
            knn_valid: valid,
        }
    };
    let radius = config_f32(&fx, "pos_radius");
    let gt = node_correspondences(
        &patch_set("ref"),
        &patch_set("src"),
        &transform(&fx),
        radius,
    )
    .unwrap();
    let expected = usizes(&fx, "output.corr_indices");
    let pairs: Vec<usize> = gt
        .ref_indices
        .iter()
        .zip(&gt.src_indices)
        .flat_map(|(&i, &j)| [i, j])
        .collect();
    assert_eq!(pairs, expected, "GT pairs, in the official order");
    let (atol, rtol) = fx.tolerance("output.corr_overlaps");
    assert_close_slice(
        &gt.overlaps,
        &fx.f32_values("output.corr_overlaps").0,
        atol,
        rtol,
        "corr_overlaps",
    );
}

fn config_f32(fx: &Fixture, key: &str) -> f32 {
    fx.config(key).as_f64().unwrap() as f32
}

#[test]
fn coarse_circle_loss_matches_the_official_fixture() {
    let Some(fx) = Fixture::open_or_skip(
        "loss_coarse_circle",
        "coarse_circle_loss_matches_the_official_fixture",
    ) else {
        return;
    };
    let device = Device::flex();
    let config = LossConfig {
        positive_margin: config_f32(&fx, "positive_margin"),
        negative_margin: config_f32(&fx, "negative_margin"),
        positive_optimal: config_f32(&fx, "positive_optimal"),
        negative_optimal: config_f32(&fx, "negative_optimal"),
        log_scale: config_f32(&fx, "log_scale"),
        positive_overlap: config_f32(&fx, "positive_overlap"),
        ..LossConfig::default()
    };
    assert_eq!(
        config,
        LossConfig::default(),
        "the fixture uses the 3DMatch values"
    );
    let pairs = usizes(&fx, "input.gt_node_corr_indices");
    let gt = NodeCorrespondences {
        ref_indices: pairs.iter().step_by(2).copied().collect(),
        src_indices: pairs.iter().skip(1).step_by(2).copied().collect(),
        overlaps: fx.f32_values("input.gt_node_corr_overlaps").0,
    };
    let loss = coarse_matching_loss(
        fx.float::<2>("input.ref_feats_c", &device),
        fx.float::<2>("input.src_feats_c", &device),
        &gt,
        &config,
    )
    .unwrap();
    assert_matches_output_loss(&fx, &loss, "coarse loss");
}

/// The fixture's `output.loss` against `loss`, within the fixture's tolerance.
fn assert_matches_output_loss(fx: &Fixture, loss: &Tensor<1>, what: &str) {
    let (atol, rtol) = fx.tolerance("output.loss");
    assert_close_slice(
        &tensor_values(loss),
        &fx.f32_values("output.loss").0,
        atol,
        rtol,
        what,
    );
}

#[test]
fn fine_point_matching_loss_matches_the_official_fixture() {
    let Some(fx) = Fixture::open_or_skip(
        "loss_fine_point_matching",
        "fine_point_matching_loss_matches_the_official_fixture",
    ) else {
        return;
    };
    let device = Device::flex();
    let config = LossConfig {
        positive_radius: config_f32(&fx, "positive_radius"),
        ..LossConfig::default()
    };
    let (_, shape) = fx.bool_values("input.ref_node_corr_knn_masks");
    let patches = PatchPairs {
        num_points: shape[1],
        ref_points: points3(&fx, "input.ref_node_corr_knn_points"),
        src_points: points3(&fx, "input.src_node_corr_knn_points"),
        ref_valid: fx.bool_values("input.ref_node_corr_knn_masks").0,
        src_valid: fx.bool_values("input.src_node_corr_knn_masks").0,
    };
    let loss = fine_matching_loss(
        fx.float::<3>("input.matching_scores", &device),
        &patches,
        &transform(&fx),
        &config,
    )
    .unwrap();
    assert_matches_output_loss(&fx, &loss, "fine loss");
}
