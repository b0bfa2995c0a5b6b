//! The stack-mode pyramid and neighbour-limit calibration against brute force.

use std::cell::Cell;

use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use se3et_cloud::CloudError;
use se3et_cloud::neighbors::squared_distance;
use se3et_cloud::pyramid::{
    CalibrationConfig, NeighborTable, PyramidConfig, build_pyramid, calibrate_neighbor_limits,
    hist_size,
};
use se3et_cloud::voxel::{VoxelMode, voxel_subsample_points};

/// A (ref, src) pair of clouds.
type Pair = (Vec<[f32; 3]>, Vec<[f32; 3]>);

/// A jittered 2 cm lattice in a `size`-metre box with holes: a voxelised-looking indoor patch.
fn synthetic_cloud(rng: &mut StdRng, size: f32) -> Vec<[f32; 3]> {
    let n = (size / 0.02) as i32;
    let mut points = Vec::new();
    for i in 0..n {
        for j in 0..n {
            for k in 0..3 {
                if rng.random::<f32>() < 0.7 {
                    let z = if k == 0 {
                        0.0
                    } else {
                        0.02 * k as f32 + (i as f32 * 0.01).sin() * 0.05
                    };
                    let base = [i as f32 * 0.02, j as f32 * 0.02, z];
                    points.push(base.map(|c| c + (rng.random::<f32>() - 0.5) * 0.004));
                }
            }
        }
    }
    points
}

/// Brute-force stack-mode table: ref queries in ref support, src in src, sorted by (d^2, index).
fn brute_table(
    queries: &[[f32; 3]],
    query_lengths: [usize; 2],
    support: &[[f32; 3]],
    support_lengths: [usize; 2],
    radius: f32,
    limit: usize,
) -> NeighborTable {
    let r2 = radius * radius;
    let rows: Vec<Vec<usize>> = queries
        .iter()
        .enumerate()
        .map(|(qi, q)| {
            let range = if qi < query_lengths[0] {
                0..support_lengths[0]
            } else {
                support_lengths[0]..support.len()
            };
            let mut found: Vec<(f32, usize)> = range
                .map(|j| (squared_distance(q, &support[j]), j))
                .filter(|&(d, _)| d < r2)
                .collect();
            found.sort_by(|a, b| a.partial_cmp(b).unwrap());
            found.into_iter().take(limit).map(|(_, j)| j).collect()
        })
        .collect();
    let num_cols = rows.iter().map(Vec::len).max().unwrap_or(0);
    let sentinel = support.len();
    let mut indices = Vec::new();
    for row in &rows {
        indices.extend(
            row.iter()
                .copied()
                .chain(std::iter::repeat(sentinel))
                .take(num_cols),
        );
    }
    NeighborTable {
        num_rows: rows.len(),
        num_cols,
        indices,
        sentinel,
    }
}

fn small_config() -> PyramidConfig {
    PyramidConfig {
        num_stages: 4,
        init_voxel_size_m: 0.02,
        init_radius_m: 0.05,
        neighbor_limits: vec![12, 9, 10, 7],
        last_stage_max_points: Some(2000),
        subsample_mode: VoxelMode::NearestToCentroid,
    }
}

#[test]
fn pyramid_stages_and_tables_match_per_cloud_subsampling_and_brute_force_radius_search() {
    let mut rng = StdRng::seed_from_u64(21);
    let ref_points = synthetic_cloud(&mut rng, 0.6);
    let src_points = synthetic_cloud(&mut rng, 0.5);
    for mode in [VoxelMode::NearestToCentroid, VoxelMode::Centroid] {
        let config = PyramidConfig {
            subsample_mode: mode,
            ..small_config()
        };
        let p = build_pyramid(&ref_points, &src_points, &config).unwrap();
        assert_eq!(p.num_stages(), 4);
        assert_eq!(
            (p.neighbors.len(), p.subsampling.len(), p.upsampling.len()),
            (4, 3, 3)
        );
        assert_eq!(p.ref_points(0), &ref_points[..]);
        assert_eq!(p.src_points(0), &src_points[..]);
        for i in 1..4 {
            let v = config.voxel_size_m(i);
            assert_eq!(
                p.ref_points(i),
                &voxel_subsample_points(p.ref_points(i - 1), v, mode).unwrap()[..]
            );
            assert_eq!(
                p.src_points(i),
                &voxel_subsample_points(p.src_points(i - 1), v, mode).unwrap()[..]
            );
            assert!(p.lengths[i][0] < p.lengths[i - 1][0] && p.lengths[i][1] < p.lengths[i - 1][1]);
        }
        let l = &config.neighbor_limits;
        let mut limit_reached = 0;
        for i in 0..4 {
            let r = config.radius_m(i);
            let expected = brute_table(
                &p.points[i],
                p.lengths[i],
                &p.points[i],
                p.lengths[i],
                r,
                l[i],
            );
            assert_eq!(p.neighbors[i], expected, "{mode:?} neighbors.{i}");
            // The query itself comes first.
            assert!((0..expected.num_rows).all(|q| p.neighbors[i].row(q)[0] == q));
            limit_reached += usize::from(p.neighbors[i].num_cols == l[i]);
            if i < 3 {
                let sub = brute_table(
                    &p.points[i + 1],
                    p.lengths[i + 1],
                    &p.points[i],
                    p.lengths[i],
                    r,
                    l[i],
                );
                assert_eq!(p.subsampling[i], sub, "{mode:?} subsampling.{i}");
                let up = brute_table(
                    &p.points[i],
                    p.lengths[i],
                    &p.points[i + 1],
                    p.lengths[i + 1],
                    2.0 * r,
                    l[i + 1],
                );
                assert_eq!(p.upsampling[i], up, "{mode:?} upsampling.{i}");
            }
        }
        assert!(limit_reached >= 2, "the limits must truncate some rows");
    }
}

#[test]
fn last_stage_keeps_the_first_points_of_each_cloud_in_subsampling_order() {
    let mut rng = StdRng::seed_from_u64(22);
    let ref_points = synthetic_cloud(&mut rng, 0.6);
    let src_points = synthetic_cloud(&mut rng, 0.4);
    let uncapped = build_pyramid(
        &ref_points,
        &src_points,
        &PyramidConfig {
            last_stage_max_points: None,
            ..small_config()
        },
    )
    .unwrap();
    let cap = 5;
    let capped = build_pyramid(
        &ref_points,
        &src_points,
        &PyramidConfig {
            last_stage_max_points: Some(cap),
            ..small_config()
        },
    )
    .unwrap();
    assert!(uncapped.lengths[3][0] > cap && uncapped.lengths[3][1] > cap);
    assert_eq!(capped.lengths[3], [cap, cap]);
    assert_eq!(capped.ref_points(3), &uncapped.ref_points(3)[..cap]);
    assert_eq!(capped.src_points(3), &uncapped.src_points(3)[..cap]);
    assert_eq!(capped.points[..3], uncapped.points[..3]);
    assert_eq!(capped.neighbors[..3], uncapped.neighbors[..3]);
    assert_eq!(capped.upsampling[2].sentinel, 2 * cap);
}

#[test]
fn single_stage_pyramid_has_only_the_stage0_neighbors_and_caps_stage0() {
    let mut rng = StdRng::seed_from_u64(23);
    let ref_points = synthetic_cloud(&mut rng, 0.3);
    let src_points = synthetic_cloud(&mut rng, 0.3);
    let config = PyramidConfig {
        num_stages: 1,
        neighbor_limits: vec![20],
        last_stage_max_points: Some(100),
        ..small_config()
    };
    let p = build_pyramid(&ref_points, &src_points, &config).unwrap();
    assert_eq!(p.lengths, vec![[100, 100]]);
    assert_eq!(
        (p.neighbors.len(), p.subsampling.len(), p.upsampling.len()),
        (1, 0, 0)
    );
    assert_eq!(p.ref_points(0), &ref_points[..100]);
}

#[test]
fn tiny_clouds_give_a_valid_pyramid() {
    // x = 0.99 and 1.01 share a voxel from stage 2 (0.08 m) on, not at stage 1 (0.04 m).
    let p = build_pyramid(
        &[[0.0, 0.0, 0.0]],
        &[[0.99, 1.0, 1.0], [1.01, 1.0, 1.0]],
        &small_config(),
    )
    .unwrap();
    assert_eq!(p.lengths, vec![[1, 2], [1, 2], [1, 1], [1, 1]]);
    assert_eq!(p.neighbors[0].row(0), &[0, 3]);
    assert_eq!(p.neighbors[0].row(1), &[1, 2]);
    assert_eq!(p.neighbors[0].row(2), &[2, 1]);
    assert_eq!(p.upsampling[2].indices, vec![0, 1]);
    assert_eq!(p.subsampling[1].indices, vec![0, 3, 1, 2]);
}

#[test]
fn bad_clouds_and_configs_are_typed_errors() {
    let good = vec![[0.0f32, 0.0, 0.0], [0.1, 0.0, 0.0]];
    let config = small_config();
    let err = build_pyramid(&[], &good, &config).unwrap_err();
    assert!(
        matches!(&err, CloudError::EmptyCloud { what } if what.contains("ref")),
        "{err}"
    );
    let err = build_pyramid(&good, &[], &config).unwrap_err();
    assert!(
        matches!(&err, CloudError::EmptyCloud { what } if what.contains("src")),
        "{err}"
    );
    let err = build_pyramid(&good, &[[0.0, f32::NAN, 0.0]], &config).unwrap_err();
    assert!(
        matches!(err, CloudError::NonFinitePoint { index: 0, .. }),
        "{err}"
    );
    let bad_configs = [
        PyramidConfig {
            num_stages: 0,
            neighbor_limits: vec![],
            ..small_config()
        },
        PyramidConfig {
            num_stages: 1 << 33,
            neighbor_limits: vec![],
            ..small_config()
        },
        PyramidConfig {
            neighbor_limits: vec![10, 10],
            ..small_config()
        },
        PyramidConfig {
            neighbor_limits: vec![10, 0, 10, 10],
            ..small_config()
        },
        PyramidConfig {
            init_radius_m: -1.0,
            ..small_config()
        },
        PyramidConfig {
            last_stage_max_points: Some(0),
            ..small_config()
        },
    ];
    for bad in &bad_configs {
        let err = build_pyramid(&good, &good, bad).unwrap_err();
        assert!(
            matches!(err, CloudError::InvalidConfig { .. }),
            "{bad:?}: {err}"
        );
    }
    let err = build_pyramid(
        &good,
        &good,
        &PyramidConfig {
            init_voxel_size_m: f32::NAN,
            ..small_config()
        },
    )
    .unwrap_err();
    assert!(matches!(err, CloudError::InvalidVoxelSize { .. }), "{err}");
}

#[test]
fn pyramid_config_defaults_to_3dmatch_and_round_trips_through_json() {
    let config: PyramidConfig = serde_json::from_str("{}").unwrap();
    assert_eq!(config, PyramidConfig::three_dmatch());
    assert_eq!(config.neighbor_limits, vec![38, 36, 36, 38]);
    assert_eq!([config.radius_m(3), config.voxel_size_m(3)], [0.5, 0.2]);
    let kitti = PyramidConfig::kitti(vec![1, 2, 3, 4, 5]);
    let json = serde_json::to_string(&kitti).unwrap();
    assert!(
        json.contains("\"subsample_mode\":\"nearest_to_centroid\""),
        "{json}"
    );
    assert_eq!(serde_json::from_str::<PyramidConfig>(&json).unwrap(), kitti);
    assert!(serde_json::from_str::<PyramidConfig>("{\"num_stage\": 3}").is_err());
    assert_eq!(hist_size(&PyramidConfig::three_dmatch()), 180);
    assert_eq!(hist_size(&kitti), 607);
}

/// The reference computation written out: per stage, brute-force neighbour counts capped at hist_n,
/// a histogram without the bin hist_n, then the number of bins with CDF below keep_ratio.
fn direct_limits(pairs: &[Pair], config: &PyramidConfig, keep: f64) -> Vec<usize> {
    let hist_n = hist_size(config);
    let mut hists = vec![vec![0u64; hist_n]; config.num_stages];
    for (r, s) in pairs {
        let p = build_pyramid(r, s, config).unwrap();
        for (i, hist) in hists.iter_mut().enumerate() {
            let r2 = config.radius_m(i) * config.radius_m(i);
            for (q, cloud) in [
                (p.ref_points(i), p.ref_points(i)),
                (p.src_points(i), p.src_points(i)),
            ] {
                for a in q {
                    let count = cloud
                        .iter()
                        .filter(|b| squared_distance(a, b) < r2)
                        .count()
                        .min(hist_n);
                    if count < hist_n {
                        hist[count] += 1;
                    }
                }
            }
        }
    }
    hists
        .iter()
        .map(|h| {
            let total: u64 = h.iter().sum();
            (1..=hist_n)
                .find(|&c| h[..c].iter().sum::<u64>() as f64 >= keep * total as f64)
                .map_or(hist_n, |c| c - 1)
        })
        .collect()
}

#[test]
fn calibration_matches_a_direct_count_and_stops_after_enough_points() {
    let mut rng = StdRng::seed_from_u64(24);
    let pairs: Vec<Pair> = (0..6)
        .map(|k| {
            (
                synthetic_cloud(&mut rng, 0.3 + 0.05 * k as f32),
                synthetic_cloud(&mut rng, 0.35),
            )
        })
        .collect();
    let config = small_config();
    let calibration = CalibrationConfig {
        keep_ratio: 0.8,
        sample_threshold: 60,
    };
    // Points per pair at the last stage decide when the loop stops.
    let last_counts: Vec<usize> = pairs
        .iter()
        .map(|(r, s)| build_pyramid(r, s, &config).unwrap().points[3].len())
        .collect();
    let mut expected_pairs = 0;
    let mut total = 0;
    while total <= calibration.sample_threshold {
        total += last_counts[expected_pairs];
        expected_pairs += 1;
    }
    assert!(
        expected_pairs > 1 && expected_pairs < pairs.len(),
        "{last_counts:?}"
    );
    let consumed = Cell::new(0);
    let limits = calibrate_neighbor_limits(
        pairs
            .iter()
            .inspect(|_| consumed.set(consumed.get() + 1))
            .map(|(r, s)| (r, s)),
        &config,
        &calibration,
    )
    .unwrap();
    assert_eq!(consumed.get(), expected_pairs);
    assert_eq!(
        limits,
        direct_limits(&pairs[..expected_pairs], &config, 0.8)
    );
    assert!(limits.iter().all(|&l| l > 1), "{limits:?}");

    let all = calibrate_neighbor_limits(
        pairs.iter().map(|(r, s)| (r, s)),
        &config,
        &CalibrationConfig {
            keep_ratio: 0.5,
            sample_threshold: usize::MAX,
        },
    )
    .unwrap();
    assert_eq!(all, direct_limits(&pairs, &config, 0.5));
}

#[test]
fn calibration_without_pairs_or_with_a_bad_keep_ratio_is_an_error() {
    let none: Vec<Pair> = Vec::new();
    let err = calibrate_neighbor_limits(none, &small_config(), &CalibrationConfig::default())
        .unwrap_err();
    assert!(matches!(err, CloudError::NoCalibrationData), "{err}");
    let pair = vec![(vec![[0.0f32; 3]], vec![[0.0f32; 3]])];
    let bad = CalibrationConfig {
        keep_ratio: 1.5,
        ..CalibrationConfig::default()
    };
    let err = calibrate_neighbor_limits(pair, &small_config(), &bad).unwrap_err();
    assert!(matches!(err, CloudError::InvalidConfig { .. }), "{err}");
}
