//! KD-tree kNN and radius search against brute force on adversarial clouds.

use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use se3et_cloud::CloudError;
use se3et_cloud::neighbors::{KdTree, Neighbor, squared_distance};

/// Every point with its distance, sorted by (distance, index).
fn brute_sorted(points: &[[f32; 3]], query: &[f32; 3]) -> Vec<Neighbor> {
    let mut all: Vec<Neighbor> = points
        .iter()
        .enumerate()
        .map(|(index, p)| Neighbor {
            index,
            distance_sq: squared_distance(query, p),
        })
        .collect();
    all.sort_by(|a, b| {
        a.distance_sq
            .partial_cmp(&b.distance_sq)
            .unwrap()
            .then(a.index.cmp(&b.index))
    });
    all
}

fn brute_knn(points: &[[f32; 3]], query: &[f32; 3], k: usize) -> Vec<Neighbor> {
    let mut all = brute_sorted(points, query);
    all.truncate(k);
    all
}

fn brute_radius(
    points: &[[f32; 3]],
    query: &[f32; 3],
    radius: f32,
    cap: Option<usize>,
) -> Vec<Neighbor> {
    let r2 = radius * radius;
    let mut all: Vec<Neighbor> = brute_sorted(points, query)
        .into_iter()
        .filter(|n| n.distance_sq < r2)
        .collect();
    if let Some(cap) = cap {
        all.truncate(cap);
    }
    all
}

fn random_cloud(rng: &mut StdRng, n: usize, scale: f32) -> Vec<[f32; 3]> {
    (0..n)
        .map(|_| std::array::from_fn(|_| (rng.random::<f32>() - 0.5) * scale))
        .collect()
}

/// A 6x6x6 lattice of spacing 0.1 with every point repeated `copies` times: many exact ties.
fn lattice_with_duplicates(copies: usize) -> Vec<[f32; 3]> {
    let mut points = Vec::new();
    for _ in 0..copies {
        for i in 0..6 {
            for j in 0..6 {
                for k in 0..6 {
                    points.push([i as f32 * 0.1, j as f32 * 0.1, k as f32 * 0.1]);
                }
            }
        }
    }
    points
}

fn queries_for(points: &[[f32; 3]], rng: &mut StdRng) -> Vec<[f32; 3]> {
    let mut queries: Vec<[f32; 3]> = points.iter().step_by(7).copied().collect();
    queries.extend(
        random_cloud(rng, 30, 0.8)
            .iter()
            .map(|q| [q[0] + 0.25, q[1] + 0.25, q[2] + 0.25]),
    );
    queries.push([0.25, 0.25, 0.25]);
    queries.push([0.05, 0.05, 0.05]);
    queries.push([1e4, -3e4, 2e4]);
    queries
}

fn check_cloud(points: &[[f32; 3]], rng: &mut StdRng) {
    let tree = KdTree::new(points).unwrap();
    assert_eq!(tree.len(), points.len());
    let queries = queries_for(points, rng);
    for q in &queries {
        for k in [1, 2, 5, 13, 40, points.len(), points.len() + 3] {
            assert_eq!(tree.knn(q, k), brute_knn(points, q, k), "knn k={k} q={q:?}");
        }
        for radius in [0.05f32, 0.1, 0.1000001, 0.15, 0.3] {
            for cap in [None, Some(1), Some(3), Some(10), Some(1000)] {
                assert_eq!(
                    tree.radius(q, radius, cap),
                    brute_radius(points, q, radius, cap),
                    "radius {radius} cap {cap:?} q={q:?}"
                );
            }
            assert_eq!(
                tree.radius_count(q, radius),
                brute_radius(points, q, radius, None).len()
            );
        }
    }
    let batch = tree.radius_batch(&queries, 0.15, Some(12));
    let single: Vec<_> = queries
        .iter()
        .map(|q| tree.radius(q, 0.15, Some(12)))
        .collect();
    assert_eq!(batch, single);
    let batch = tree.knn_batch(&queries, 9);
    let single: Vec<_> = queries.iter().map(|q| tree.knn(q, 9)).collect();
    assert_eq!(batch, single);
}

#[test]
fn kdtree_knn_and_radius_search_match_brute_force_on_a_lattice_with_duplicate_points() {
    let mut rng = StdRng::seed_from_u64(11);
    // 4 copies of every lattice point: 864 points, exact ties in every query.
    check_cloud(&lattice_with_duplicates(4), &mut rng);
}

#[test]
fn kdtree_knn_and_radius_search_match_brute_force_on_many_copies_of_one_point() {
    let mut rng = StdRng::seed_from_u64(12);
    // More identical points than a kiddo leaf holds (32).
    let mut points = vec![[0.3f32, 0.3, 0.3]; 100];
    points.extend(
        random_cloud(&mut rng, 50, 0.6)
            .iter()
            .map(|p| [p[0] + 0.3, p[1] + 0.3, p[2] + 0.3]),
    );
    check_cloud(&points, &mut rng);
}

#[test]
fn kdtree_knn_and_radius_search_match_brute_force_on_a_random_cloud() {
    let mut rng = StdRng::seed_from_u64(13);
    let points: Vec<[f32; 3]> = random_cloud(&mut rng, 1500, 0.6)
        .iter()
        .map(|p| [p[0] + 0.25, p[1] + 0.25, p[2] + 0.25])
        .collect();
    check_cloud(&points, &mut rng);
}

#[test]
fn kdtree_on_tiny_clouds_matches_brute_force_and_returns_all_points_when_k_exceeds_n() {
    let mut rng = StdRng::seed_from_u64(14);
    let empty = KdTree::new(&[]).unwrap();
    assert!(empty.is_empty());
    assert!(empty.knn(&[0.0; 3], 3).is_empty());
    assert!(empty.radius(&[0.0; 3], 1.0, None).is_empty());
    assert_eq!(empty.nearest(&[0.0; 3]), None);
    for n in [1usize, 5] {
        let points = random_cloud(&mut rng, n, 0.2);
        let tree = KdTree::new(&points).unwrap();
        for q in random_cloud(&mut rng, 10, 0.3) {
            let knn = tree.knn(&q, 100);
            assert_eq!(knn.len(), n);
            assert_eq!(knn, brute_knn(&points, &q, 100));
            assert_eq!(
                tree.radius(&q, 0.25, None),
                brute_radius(&points, &q, 0.25, None)
            );
            assert_eq!(tree.nearest(&q), brute_knn(&points, &q, 1).first().copied());
        }
    }
}

#[test]
fn kdtree_radius_search_excludes_points_exactly_at_the_radius() {
    let points = [[0.0f32, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, -0.25, 0.0]];
    let tree = KdTree::new(&points).unwrap();
    let found: Vec<usize> = tree
        .radius(&[0.0; 3], 0.5, None)
        .iter()
        .map(|n| n.index)
        .collect();
    assert_eq!(found, vec![0, 2]);
    let found: Vec<usize> = tree
        .radius(&[0.0; 3], 0.5000001, None)
        .iter()
        .map(|n| n.index)
        .collect();
    assert_eq!(found, vec![0, 2, 1]);
}

#[test]
fn kdtree_queries_with_zero_k_bad_radius_or_nan_find_nothing() {
    let tree = KdTree::new(&[[0.0f32, 0.0, 0.0], [0.1, 0.0, 0.0]]).unwrap();
    assert!(tree.knn(&[0.0; 3], 0).is_empty());
    assert!(tree.knn(&[f32::NAN, 0.0, 0.0], 2).is_empty());
    assert!(tree.radius(&[0.0; 3], 0.0, None).is_empty());
    assert!(tree.radius(&[0.0; 3], f32::NAN, None).is_empty());
    assert!(tree.radius(&[0.0; 3], -1.0, None).is_empty());
    assert!(tree.radius(&[0.0; 3], 1.0, Some(0)).is_empty());
    assert!(
        tree.radius(&[f32::INFINITY, 0.0, 0.0], 1.0, None)
            .is_empty()
    );
}

#[test]
fn kdtree_construction_rejects_nan_and_infinite_points() {
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let err = KdTree::new(&[[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, bad, 0.0]]).unwrap_err();
        assert!(
            matches!(err, CloudError::NonFinitePoint { index: 2, .. }),
            "{err}"
        );
    }
}
