//! GT node correspondences and the training target on hand-made inputs: partner counting on
//! both sides, masks, the overlap threshold and the seeded sampling.

use nalgebra::Isometry3;
use se3et_model::matching::CoarseMatchingConfig;
use se3et_model::supervision::{
    NodeCorrespondences, PatchSet, node_correspondences, training_targets,
};

fn patch_set(nodes: Vec<[f32; 3]>, patches: Vec<Vec<[f32; 3]>>, k: usize) -> PatchSet {
    let mut knn_points = Vec::new();
    let mut knn_valid = Vec::new();
    for patch in &patches {
        for s in 0..k {
            knn_points.push(patch.get(s).copied().unwrap_or([0.0; 3]));
            knn_valid.push(s < patch.len());
        }
    }
    PatchSet {
        node_valid: patches.iter().map(|p| !p.is_empty()).collect(),
        nodes,
        point_limit: k,
        knn_points,
        knn_valid,
    }
}

#[test]
fn node_correspondences_count_partners_on_both_sides() {
    // Ref node 0: 2 points; src node 0 has 1 point near one of them, 1 far away.
    let ref_patches = patch_set(
        vec![[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [9.0, 0.0, 0.0]],
        vec![
            vec![[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]],
            vec![[5.0, 0.0, 0.0]],
            vec![],
        ],
        3,
    );
    // Shifted by -1 in x; ref_from_src adds it back.
    let src_patches = patch_set(
        vec![[-1.0, 0.0, 0.0], [8.0, 0.0, 0.0]],
        vec![
            vec![[-0.98, 0.0, 0.0], [-0.7, 0.0, 0.0], [-1.5, 0.0, 0.0]],
            vec![[8.0, 0.0, 0.0]],
        ],
        3,
    );
    let transform = Isometry3::translation(1.0, 0.0, 0.0);
    let gt = node_correspondences(&ref_patches, &src_patches, &transform, 0.05).unwrap();
    // (0, 0): ref 1/2 matched, src 1/3 matched. (2, 1) is excluded: ref node 2 is empty.
    assert_eq!(gt.ref_indices, vec![0]);
    assert_eq!(gt.src_indices, vec![0]);
    assert!((gt.overlaps[0] - (0.5 + 1.0 / 3.0) / 2.0).abs() < 1e-6);
    assert!(node_correspondences(&ref_patches, &src_patches, &transform, 0.0).is_err());
}

#[test]
fn training_targets_filter_by_overlap_and_sample_deterministically() {
    let n = 300;
    let gt = NodeCorrespondences {
        ref_indices: (0..n).collect(),
        src_indices: (0..n).map(|i| n - i).collect(),
        overlaps: (0..n)
            .map(|i| if i % 3 == 0 { 0.05 } else { 0.5 })
            .collect(),
    };
    let config = CoarseMatchingConfig::default();
    let a = training_targets(&gt, &config, 1);
    assert_eq!(a.len(), config.num_targets);
    assert!(a.overlaps.iter().all(|&o| o > config.overlap_threshold));
    let mut unique = a.ref_indices.clone();
    unique.sort_unstable();
    unique.dedup();
    assert_eq!(unique.len(), a.len(), "drawn without replacement");
    assert!(
        a.ref_indices
            .iter()
            .zip(&a.src_indices)
            .all(|(&r, &s)| s == n - r),
        "pairs stay pairs"
    );
    assert_eq!(
        training_targets(&gt, &config, 1),
        a,
        "same seed, same targets"
    );
    assert_ne!(
        training_targets(&gt, &config, 2),
        a,
        "another seed, other targets"
    );
    // At most num_targets positives: all of them, in GT order, whatever the seed.
    let few = CoarseMatchingConfig {
        num_targets: 1000,
        ..config
    };
    let all = training_targets(&gt, &few, 5);
    assert_eq!(all.len(), 200);
    assert_eq!(all, training_targets(&gt, &few, 6));
    assert!(all.ref_indices.windows(2).all(|w| w[0] < w[1]));
}
