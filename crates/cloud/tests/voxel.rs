//! Voxel subsampling against a naive implementation, and its invariances.

use std::collections::BTreeMap;

use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand::{RngExt, SeedableRng};
use se3et_cloud::neighbors::squared_distance;
use se3et_cloud::voxel::{
    VoxelMode, voxel_cell, voxel_subsample, voxel_subsample_indices, voxel_subsample_points,
};
use se3et_cloud::{CloudError, PointCloud};

/// Points on a 2^-12 m lattice in [0, 1)^3: every f64 sum of a few thousand of them is exact, so the
/// naive sequential sum below equals the exact sum.
fn lattice_cloud(rng: &mut StdRng, n: usize) -> Vec<[f32; 3]> {
    (0..n)
        .map(|_| std::array::from_fn(|_| (rng.random_range(0..4096u32) as f32) / 4096.0 - 0.37))
        .collect()
}

fn random_cloud(rng: &mut StdRng, n: usize) -> Vec<[f32; 3]> {
    (0..n)
        .map(|_| std::array::from_fn(|_| rng.random::<f32>() * 2.0 - 1.0))
        .collect()
}

/// The rule written out directly: BTreeMap of cells, sequential f64 sum, first minimum.
fn naive_nearest(points: &[[f32; 3]], v: f32) -> Vec<usize> {
    let mut voxels: BTreeMap<[i64; 3], Vec<usize>> = BTreeMap::new();
    for (i, p) in points.iter().enumerate() {
        let cell = p.map(|c| (f64::from(c) / f64::from(v)).floor() as i64);
        voxels.entry(cell).or_default().push(i);
    }
    let mut picks: Vec<usize> = voxels
        .values()
        .map(|members| {
            let inv = (1.0 / members.len() as f64) as f32;
            let c: [f32; 3] = std::array::from_fn(|a| {
                members
                    .iter()
                    .map(|&i| f64::from(points[i][a]))
                    .sum::<f64>() as f32
                    * inv
            });
            let mut best = members[0];
            for &i in members {
                if squared_distance(&points[i], &c).sqrt()
                    < squared_distance(&points[best], &c).sqrt()
                {
                    best = i;
                }
            }
            best
        })
        .collect();
    // Output order: by the smallest index of each voxel.
    let mut first: Vec<(usize, usize)> = voxels
        .values()
        .map(|m| m[0])
        .zip(picks.iter().copied())
        .collect();
    first.sort_unstable();
    picks = first.into_iter().map(|(_, p)| p).collect();
    picks
}

#[test]
fn nearest_mode_matches_a_naive_implementation_on_lattice_and_random_clouds() {
    let mut rng = StdRng::seed_from_u64(1);
    for (cloud, v) in [
        (lattice_cloud(&mut rng, 5000), 0.05f32),
        (lattice_cloud(&mut rng, 5000), 0.2),
        (random_cloud(&mut rng, 4000), 0.1),
        (random_cloud(&mut rng, 300), 0.013),
    ] {
        assert_eq!(
            voxel_subsample_indices(&cloud, v).unwrap(),
            naive_nearest(&cloud, v),
            "v = {v}"
        );
    }
}

#[test]
fn nearest_mode_keeps_the_smallest_index_among_exactly_equidistant_points() {
    // A two-point voxel with dyadic coordinates: both points are exactly as far from the midpoint.
    let points = [
        [0.25f32, 0.5, 0.5],
        [0.125, 0.5, 0.5],
        [5.0, 5.0, 5.0],
        [5.9, 5.9, 5.9],
    ];
    assert_eq!(voxel_subsample_indices(&points, 1.0).unwrap(), vec![0, 2]);
    let swapped = [points[1], points[0], points[2], points[3]];
    assert_eq!(voxel_subsample_indices(&swapped, 1.0).unwrap(), vec![0, 2]);
}

#[test]
fn nearest_mode_keeps_a_real_point_in_every_occupied_voxel_in_first_index_order() {
    let mut rng = StdRng::seed_from_u64(2);
    let cloud = random_cloud(&mut rng, 3000);
    let v = 0.15;
    let picks = voxel_subsample_indices(&cloud, v).unwrap();
    let mut cells: Vec<[i64; 3]> = cloud.iter().map(|p| voxel_cell(p, v)).collect();
    let first_of_cell = |cell: &[i64; 3]| cells.iter().position(|c| c == cell).unwrap();
    let firsts: Vec<usize> = picks.iter().map(|&i| first_of_cell(&cells[i])).collect();
    assert!(
        firsts.windows(2).all(|w| w[0] < w[1]),
        "ordered by the first index of each voxel"
    );
    cells.sort_unstable();
    cells.dedup();
    assert_eq!(picks.len(), cells.len(), "one point per occupied voxel");
}

#[test]
fn subsampling_is_idempotent_and_deterministic() {
    let mut rng = StdRng::seed_from_u64(3);
    let cloud = random_cloud(&mut rng, 4000);
    for mode in [VoxelMode::NearestToCentroid, VoxelMode::Centroid] {
        let once = voxel_subsample_points(&cloud, 0.1, mode).unwrap();
        assert_eq!(voxel_subsample_points(&cloud, 0.1, mode).unwrap(), once);
        let twice = voxel_subsample_points(&once, 0.1, mode).unwrap();
        assert_eq!(twice, once, "{mode:?}");
    }
}

#[test]
fn permuting_the_input_leaves_the_centroids_unchanged_bit_for_bit() {
    let mut rng = StdRng::seed_from_u64(4);
    let cloud = random_cloud(&mut rng, 5000);
    let mut permuted = cloud.clone();
    permuted.shuffle(&mut rng);
    let sorted = |mut v: Vec<[f32; 3]>| {
        v.sort_by(|a, b| a.map(f32::to_bits).cmp(&b.map(f32::to_bits)));
        v
    };
    let a = voxel_subsample_points(&cloud, 0.2, VoxelMode::Centroid).unwrap();
    let b = voxel_subsample_points(&permuted, 0.2, VoxelMode::Centroid).unwrap();
    assert_eq!(sorted(a), sorted(b));
}

#[test]
fn permuting_the_input_keeps_the_same_nearest_point_in_every_voxel_except_exact_ties() {
    let mut rng = StdRng::seed_from_u64(5);
    let cloud = random_cloud(&mut rng, 5000);
    let mut order: Vec<usize> = (0..cloud.len()).collect();
    order.shuffle(&mut rng);
    let permuted: Vec<[f32; 3]> = order.iter().map(|&i| cloud[i]).collect();
    let v = 0.2;
    let by_cell = |points: &[[f32; 3]]| -> BTreeMap<[i64; 3], [f32; 3]> {
        voxel_subsample_points(points, v, VoxelMode::NearestToCentroid)
            .unwrap()
            .into_iter()
            .map(|p| (voxel_cell(&p, v), p))
            .collect()
    };
    let centroids: BTreeMap<[i64; 3], [f32; 3]> =
        voxel_subsample_points(&cloud, v, VoxelMode::Centroid)
            .unwrap()
            .into_iter()
            .map(|p| (voxel_cell(&p, v), p))
            .collect();
    let (a, b) = (by_cell(&cloud), by_cell(&permuted));
    assert_eq!(a.len(), b.len());
    let mut ties = 0;
    for (cell, p) in &a {
        let q = b[cell];
        if *p != q {
            let c = centroids[cell];
            assert_eq!(
                squared_distance(p, &c).sqrt(),
                squared_distance(&q, &c).sqrt(),
                "only ties may differ"
            );
            ties += 1;
        }
    }
    assert!(ties * 10 < a.len(), "{ties} of {} voxels differ", a.len());
}

#[test]
fn invalid_voxel_sizes_and_non_finite_points_are_typed_errors() {
    let cloud = [[0.0f32, 0.0, 0.0], [1.0, 1.0, 1.0]];
    for v in [0.0f32, -0.1, f32::NAN, f32::INFINITY] {
        let err = voxel_subsample_indices(&cloud, v).unwrap_err();
        assert!(
            matches!(err, CloudError::InvalidVoxelSize { .. }),
            "{v}: {err}"
        );
        let err = voxel_subsample_points(&cloud, v, VoxelMode::Centroid).unwrap_err();
        assert!(
            matches!(err, CloudError::InvalidVoxelSize { .. }),
            "{v}: {err}"
        );
    }
    let bad = [[0.0f32, 0.0, 0.0], [0.0, f32::NAN, 0.0]];
    let err = voxel_subsample_indices(&bad, 0.1).unwrap_err();
    assert!(
        matches!(err, CloudError::NonFinitePoint { index: 1, .. }),
        "{err}"
    );
    let err = voxel_subsample_indices(&[[1e30f32, 0.0, 0.0]], 1e-20).unwrap_err();
    assert!(matches!(err, CloudError::InvalidConfig { .. }), "{err}");
    assert!(voxel_subsample_indices(&[], 0.1).unwrap().is_empty());
}

#[test]
fn centroid_mode_averages_attributes_and_renormalises_normals() {
    let cloud = PointCloud {
        points: vec![[0.1, 0.1, 0.1], [0.3, 0.1, 0.1], [2.5, 0.0, 0.0]],
        normals: Some(vec![[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),
        colors: Some(vec![[10, 20, 255], [11, 40, 0], [1, 2, 3]]),
        intensity: Some(vec![0.25, 0.75, 9.0]),
    };
    let out = voxel_subsample(&cloud, 1.0, VoxelMode::Centroid).unwrap();
    assert_eq!(out.points, vec![[0.2, 0.1, 0.1], [2.5, 0.0, 0.0]]);
    let h = std::f32::consts::FRAC_1_SQRT_2;
    let n = out.normals.unwrap();
    assert!(
        (n[0][0] - h).abs() < 1e-7 && (n[0][1] - h).abs() < 1e-7 && n[0][2] == 0.0,
        "{n:?}"
    );
    assert_eq!(n[1], [0.0, 0.0, 1.0]);
    assert_eq!(out.colors.unwrap(), vec![[11, 30, 128], [1, 2, 3]]);
    assert_eq!(out.intensity.unwrap(), vec![0.5, 9.0]);

    let nearest = voxel_subsample(&cloud, 1.0, VoxelMode::NearestToCentroid).unwrap();
    assert_eq!(nearest, cloud.select(&[0, 2]));

    let broken = PointCloud {
        intensity: Some(vec![1.0]),
        ..cloud
    };
    let err = voxel_subsample(&broken, 1.0, VoxelMode::Centroid).unwrap_err();
    assert!(matches!(err, CloudError::InvalidConfig { .. }), "{err}");
}
