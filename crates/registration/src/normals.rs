//! Normal estimation by PCA over neighbourhoods, as Open3D's `estimate_normals`.
//!
//! Each normal is the eigenvector of the smallest eigenvalue of the covariance of the point's
//! neighbourhood (the point itself included). Neighbourhoods follow Open3D's `KDTreeSearchParam*`
//! (k nearest, radius, or hybrid = the `max_nn` nearest within the radius). Normals are then
//! oriented towards a viewpoint, as `orient_normals_towards_camera_location` (default: the origin).

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use se3et_cloud::grid::RadiusGrid;

use crate::RegistrationError;

/// How the neighbours of a point are gathered (Open3D's `KDTreeSearchParam{KNN,Radius,Hybrid}`).
///
/// The query point itself is part of its own neighbourhood when it belongs to the indexed cloud.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum NeighborSearch {
    /// The `k` nearest points.
    Knn {
        /// Number of neighbours.
        k: usize,
    },
    /// Every point with squared distance below `radius_m²`.
    Radius {
        /// Search radius in metres.
        radius_m: f64,
    },
    /// The `max_nn` nearest points, keeping those with squared distance below `radius_m²`.
    Hybrid {
        /// Search radius in metres.
        radius_m: f64,
        /// Maximum number of neighbours.
        max_nn: usize,
    },
}

/// Rejects a zero `k`/`max_nn` and a non-positive or non-finite radius.
pub(crate) fn validate_search(
    search: &NeighborSearch,
    field: &'static str,
) -> Result<(), RegistrationError> {
    let bad = |reason: String| Err(RegistrationError::InvalidConfig { field, reason });
    match *search {
        NeighborSearch::Knn { k: 0 } => bad("k must be at least 1".into()),
        NeighborSearch::Radius { radius_m } | NeighborSearch::Hybrid { radius_m, .. }
            if !(radius_m.is_finite() && radius_m > 0.0) =>
        {
            bad(format!("radius_m must be finite and > 0, got {radius_m}"))
        }
        NeighborSearch::Hybrid { max_nn: 0, .. } => bad("max_nn must be at least 1".into()),
        _ => Ok(()),
    }
}

/// A KD-tree over a cloud's points (in f64, as Open3D searches) answering [`NeighborSearch`] queries,
/// with a uniform grid beside it for nearest-point searches within a bound when built for one
/// ([`PointIndex::with_grid`]).
pub struct PointIndex {
    tree: ImmutableKdTree<f64, 3>,
    points: Vec<[f64; 3]>,
    grid: Option<RadiusGrid>,
}

impl PointIndex {
    /// Builds the index.
    ///
    /// # Errors
    /// [`RegistrationError::EmptyInput`] when `points` is empty, [`RegistrationError::NonFinite`]
    /// when a coordinate is NaN or infinite.
    pub fn new(points: &[[f32; 3]]) -> Result<Self, RegistrationError> {
        check_points(points, "points")?;
        let points: Vec<[f64; 3]> = points
            .iter()
            .map(|p| [f64::from(p[0]), f64::from(p[1]), f64::from(p[2])])
            .collect();
        let tree =
            ImmutableKdTree::new_from_slice(&points).map_err(|e| RegistrationError::Index {
                reason: e.to_string(),
            })?;
        Ok(Self {
            tree,
            points,
            grid: None,
        })
    }

    /// [`PointIndex::new`] with a grid of cells of `cell_m` (best: the bound of the searches to
    /// come), on which [`PointIndex::nearest_within`] visits the cells around the query instead
    /// of descending the tree: a query far from the cloud costs nothing. (The kNN, radius and
    /// hybrid searches keep the tree: with many points in the radius and a `max_nn` below their
    /// count, the tree's bounded kNN is faster than collecting and sorting the radius.)
    ///
    /// # Errors
    /// Those of [`PointIndex::new`]; [`RegistrationError::Index`] for a cell that is not finite
    /// and positive.
    pub fn with_grid(points: &[[f32; 3]], cell_m: f64) -> Result<Self, RegistrationError> {
        let mut index = Self::new(points)?;
        index.grid =
            Some(
                RadiusGrid::new(points, cell_m as f32).map_err(|e| RegistrationError::Index {
                    reason: e.to_string(),
                })?,
            );
        Ok(index)
    }

    /// The nearest point to `query` (ties by index on the grid) as `(index, squared distance)`,
    /// if its squared distance is below `bound_m²`.
    pub fn nearest_within(&self, query: &[f64; 3], bound_m: f64) -> Option<(u32, f64)> {
        let bound_sq = bound_m * bound_m;
        let Some(grid) = &self.grid else {
            let mut found = Vec::with_capacity(1);
            self.knn(query, 1, &mut found);
            return found.first().copied().filter(|&(_, d2)| d2 < bound_sq);
        };
        let mut best: Option<(u32, f64)> = None;
        grid.visit_near(query, bound_m, |xs, ys, zs, indices| {
            for (((&x, &y), &z), &i) in xs.iter().zip(ys).zip(zs).zip(indices) {
                let d2 = squared_distance(query, &[x, y, z].map(f64::from));
                let closer = match best {
                    None => d2 < bound_sq,
                    Some((j, e)) => d2 < e || (d2 == e && i < j),
                };
                if closer {
                    best = Some((i, d2));
                }
            }
        });
        best
    }

    /// The indexed points, in f64.
    pub fn points(&self) -> &[[f64; 3]] {
        &self.points
    }

    /// Writes the neighbours of `query` into `out` as `(index, squared distance)`, sorted by
    /// distance, ties by index.
    pub fn search(&self, query: &[f64; 3], search: &NeighborSearch, out: &mut Vec<(u32, f64)>) {
        out.clear();
        let n = self.points.len();
        match *search {
            NeighborSearch::Knn { k } => self.knn(query, k.min(n), out),
            NeighborSearch::Hybrid { radius_m, max_nn } => {
                self.knn(query, max_nn.min(n), out);
                // Open3D's SearchHybrid: kNN, then keep d² < r² (a strict bound).
                let r2 = radius_m * radius_m;
                out.retain(|&(_, d2)| d2 < r2);
            }
            NeighborSearch::Radius { radius_m } => {
                let r2 = radius_m * radius_m;
                out.extend(
                    self.tree
                        .query(query)
                        .within::<SquaredEuclidean<f64>>(r2)
                        .execute()
                        .into_iter()
                        .map(|r| {
                            (
                                r.item,
                                squared_distance(query, &self.points[r.item as usize]),
                            )
                        })
                        .filter(|&(_, d2)| d2 < r2),
                );
                sort_neighbors(out);
            }
        }
    }

    fn knn(&self, query: &[f64; 3], k: usize, out: &mut Vec<(u32, f64)>) {
        let Some(k) = NonZeroUsize::new(k) else {
            return;
        };
        out.extend(
            self.tree
                .query(query)
                .nearest_n::<SquaredEuclidean<f64>>(k)
                .execute()
                .into_iter()
                .map(|r| {
                    (
                        r.item,
                        squared_distance(query, &self.points[r.item as usize]),
                    )
                }),
        );
        sort_neighbors(out);
    }
}

fn sort_neighbors(out: &mut [(u32, f64)]) {
    out.sort_unstable_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
}

pub(crate) fn squared_distance(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
}

/// Checks that a cloud is non-empty and finite.
pub(crate) fn check_points(
    points: &[[f32; 3]],
    what: &'static str,
) -> Result<(), RegistrationError> {
    if points.is_empty() {
        return Err(RegistrationError::EmptyInput { what });
    }
    if let Some(index) = points.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
        return Err(RegistrationError::NonFinite { what, index });
    }
    Ok(())
}

/// Which way the normals point once estimated.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum NormalOrientation {
    /// Leave the sign the eigen solver gives (Open3D `estimate_normals` on a cloud without normals).
    None,
    /// Flip each normal so that it points towards `viewpoint` (Open3D
    /// `orient_normals_towards_camera_location`).
    TowardsViewpoint {
        /// The viewpoint in the cloud's frame, metres.
        viewpoint: [f64; 3],
    },
}

impl Default for NormalOrientation {
    fn default() -> Self {
        Self::TowardsViewpoint {
            viewpoint: [0.0; 3],
        }
    }
}

/// Configuration of [`estimate_normals`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct NormalConfig {
    /// Neighbourhood of each point. Default: hybrid, radius 0.1 m, at most 30 neighbours (the
    /// Open3D global-registration tutorial at a 5 cm voxel).
    pub search: NeighborSearch,
    /// Orientation of the normals. Default: towards the origin.
    pub orientation: NormalOrientation,
}

impl Default for NormalConfig {
    fn default() -> Self {
        Self {
            search: NeighborSearch::Hybrid {
                radius_m: 0.1,
                max_nn: 30,
            },
            orientation: NormalOrientation::default(),
        }
    }
}

/// The normal Open3D assigns when a neighbourhood has no defined plane.
const FALLBACK_NORMAL: Vector3<f64> = Vector3::new(0.0, 0.0, 1.0);

/// Estimates one unit normal per point.
///
/// Neighbourhoods with fewer than 3 points or zero covariance (all points equal) get `(0, 0, 1)`,
/// as in Open3D; collinear neighbourhoods get some unit vector orthogonal to the line.
///
/// # Errors
/// [`RegistrationError::EmptyInput`], [`RegistrationError::NonFinite`] for bad input,
/// [`RegistrationError::InvalidConfig`] for a zero `k`/`max_nn` or a non-positive radius.
pub fn estimate_normals(
    points: &[[f32; 3]],
    config: &NormalConfig,
) -> Result<Vec<[f32; 3]>, RegistrationError> {
    validate_search(&config.search, "normals.search")?;
    if let NormalOrientation::TowardsViewpoint { viewpoint } = config.orientation
        && viewpoint.iter().any(|c| !c.is_finite())
    {
        return Err(RegistrationError::InvalidConfig {
            field: "normals.orientation.viewpoint",
            reason: format!("must be finite, got {viewpoint:?}"),
        });
    }
    let index = PointIndex::new(points)?;
    let pts = index.points();
    let normals = pts
        .par_iter()
        .map_init(Vec::new, |neighbors, p| {
            index.search(p, &config.search, neighbors);
            let mut normal = if neighbors.len() >= 3 {
                pca_normal(pts, neighbors)
            } else {
                FALLBACK_NORMAL
            };
            if let NormalOrientation::TowardsViewpoint { viewpoint } = config.orientation {
                let towards = Vector3::new(
                    viewpoint[0] - p[0],
                    viewpoint[1] - p[1],
                    viewpoint[2] - p[2],
                );
                if normal.dot(&towards) < 0.0 {
                    normal = -normal;
                }
            }
            [normal.x as f32, normal.y as f32, normal.z as f32]
        })
        .collect();
    Ok(normals)
}

/// The smallest-eigenvalue eigenvector of the neighbourhood covariance.
fn pca_normal(points: &[[f64; 3]], neighbors: &[(u32, f64)]) -> Vector3<f64> {
    let n = neighbors.len() as f64;
    let mut mean = Vector3::zeros();
    for &(j, _) in neighbors {
        mean += Vector3::from(points[j as usize]);
    }
    mean /= n;
    let mut cov = Matrix3::zeros();
    for &(j, _) in neighbors {
        let d = Vector3::from(points[j as usize]) - mean;
        cov += d * d.transpose();
    }
    cov /= n;
    if cov.amax() == 0.0 {
        return FALLBACK_NORMAL;
    }
    let eigen = cov.symmetric_eigen();
    let smallest = eigen.eigenvalues.imin();
    let normal = eigen.eigenvectors.column(smallest).into_owned();
    let norm = normal.norm();
    if norm.is_finite() && norm > 0.0 {
        normal / norm
    } else {
        FALLBACK_NORMAL
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::{RngExt, SeedableRng};

    fn brute_force(points: &[[f32; 3]], q: usize, search: &NeighborSearch) -> Vec<u32> {
        let pts: Vec<[f64; 3]> = points
            .iter()
            .map(|p| [p[0] as f64, p[1] as f64, p[2] as f64])
            .collect();
        let mut all: Vec<(u32, f64)> = (0..pts.len())
            .map(|j| (j as u32, squared_distance(&pts[q], &pts[j])))
            .collect();
        sort_neighbors(&mut all);
        match *search {
            NeighborSearch::Knn { k } => all.truncate(k),
            NeighborSearch::Radius { radius_m } => all.retain(|a| a.1 < radius_m * radius_m),
            NeighborSearch::Hybrid { radius_m, max_nn } => {
                all.truncate(max_nn);
                all.retain(|a| a.1 < radius_m * radius_m);
            }
        }
        all.into_iter().map(|a| a.0).collect()
    }

    fn random_cloud(n: usize, seed: u64) -> Vec<[f32; 3]> {
        let mut rng = StdRng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                [
                    rng.random::<f32>(),
                    rng.random::<f32>(),
                    rng.random::<f32>(),
                ]
            })
            .collect()
    }

    #[test]
    fn point_index_searches_match_brute_force_on_a_random_cloud() {
        // Every third point snapped to a lattice, so that distances tie; with and without grids
        // (cells at, below and above the bounds).
        let mut points = random_cloud(400, 3);
        for p in points.iter_mut().step_by(3) {
            *p = p.map(|c| (c * 10.0).round() / 10.0);
        }
        for index in [
            PointIndex::new(&points).unwrap(),
            PointIndex::with_grid(&points, 0.12).unwrap(),
            PointIndex::with_grid(&points, 0.05).unwrap(),
            PointIndex::with_grid(&points, 0.4).unwrap(),
        ] {
            check_searches_against_brute_force(&points, &index);
        }
    }

    fn check_searches_against_brute_force(points: &[[f32; 3]], index: &PointIndex) {
        let mut out = Vec::new();
        for search in [
            NeighborSearch::Knn { k: 7 },
            NeighborSearch::Radius { radius_m: 0.15 },
            NeighborSearch::Hybrid {
                radius_m: 0.12,
                max_nn: 10,
            },
            NeighborSearch::Knn { k: 1000 },
        ] {
            for q in (0..points.len()).step_by(13) {
                index.search(&index.points()[q], &search, &mut out);
                let got: Vec<u32> = out.iter().map(|a| a.0).collect();
                assert_eq!(got, brute_force(points, q, &search), "{search:?} query {q}");
            }
        }
        // The nearest within a bound, from queries off the cloud too.
        for (i, q) in random_cloud(200, 4).iter().chain(points).enumerate() {
            let q = q.map(|c| f64::from(c) * 1.2 - 0.1);
            for bound in [0.03, 0.1, 0.3] {
                let brute = index
                    .points()
                    .iter()
                    .enumerate()
                    .map(|(j, p)| (j as u32, squared_distance(&q, p)))
                    .min_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)))
                    .filter(|a| a.1 < bound * bound);
                let got = index.nearest_within(&q, bound);
                // The tree breaks ties its own way; the distance is the same.
                match index.grid {
                    Some(_) => assert_eq!(got, brute, "query {i}, bound {bound}"),
                    None => assert_eq!(got.map(|a| a.1), brute.map(|a| a.1), "query {i}"),
                }
            }
        }
    }

    #[test]
    fn normals_of_a_noisy_plane_match_its_analytic_normal_and_face_the_viewpoint() {
        let mut rng = StdRng::seed_from_u64(7);
        // The plane z = 0.3 x - 0.2 y + 2 sampled on a 40x40 jittered grid, 2 cm spacing.
        let points: Vec<[f32; 3]> = (0..1600)
            .map(|i| {
                let x = (i % 40) as f32 * 0.02 + rng.random::<f32>() * 0.005;
                let y = (i / 40) as f32 * 0.02 + rng.random::<f32>() * 0.005;
                [x, y, 0.3 * x - 0.2 * y + 2.0]
            })
            .collect();
        let truth = Vector3::new(-0.3, 0.2, 1.0).normalize();
        let normals = estimate_normals(&points, &NormalConfig::default()).unwrap();
        for n in &normals {
            let n = Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64);
            assert!((n.norm() - 1.0).abs() < 1e-5);
            // The origin is below the plane, so every normal points down (-truth).
            assert!(n.dot(&-truth) > 0.9999, "normal {n:?}");
        }
    }

    #[test]
    fn normals_of_a_sphere_are_radial_and_point_inwards_towards_its_centre() {
        let mut rng = StdRng::seed_from_u64(11);
        let centre = Vector3::new(0.0, 0.0, 0.0);
        let points: Vec<[f32; 3]> = (0..4000)
            .map(|_| {
                let v = Vector3::new(
                    rng.random::<f64>() - 0.5,
                    rng.random::<f64>() - 0.5,
                    rng.random::<f64>() - 0.5,
                )
                .normalize();
                [v.x as f32, v.y as f32, v.z as f32]
            })
            .collect();
        let config = NormalConfig {
            search: NeighborSearch::Knn { k: 20 },
            ..NormalConfig::default()
        };
        let normals = estimate_normals(&points, &config).unwrap();
        for (p, n) in points.iter().zip(&normals) {
            let radial = (Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) - centre).normalize();
            let n = Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64);
            assert!(n.dot(&-radial) > 0.995, "point {p:?} normal {n:?}");
        }
    }

    #[test]
    fn orientation_none_keeps_the_unoriented_axis_and_viewpoint_flips_it() {
        let points = random_cloud(300, 5)
            .into_iter()
            .map(|p| [p[0], p[1], 1.0])
            .collect::<Vec<_>>();
        let below = NormalConfig {
            orientation: NormalOrientation::TowardsViewpoint {
                viewpoint: [0.5, 0.5, -3.0],
            },
            ..NormalConfig::default()
        };
        let above = NormalConfig {
            orientation: NormalOrientation::TowardsViewpoint {
                viewpoint: [0.5, 0.5, 3.0],
            },
            ..NormalConfig::default()
        };
        let none = NormalConfig {
            orientation: NormalOrientation::None,
            ..NormalConfig::default()
        };
        let b = estimate_normals(&points, &below).unwrap();
        let a = estimate_normals(&points, &above).unwrap();
        let u = estimate_normals(&points, &none).unwrap();
        for i in 0..points.len() {
            assert!(b[i][2] < -0.9999 && a[i][2] > 0.9999);
            assert!(u[i][2].abs() > 0.9999);
        }
    }

    #[test]
    fn degenerate_neighbourhoods_get_the_open3d_fallback_normal() {
        // Isolated points (fewer than 3 neighbours within the radius) and a stack of duplicates.
        let mut points = vec![[0.0, 0.0, 5.0], [10.0, 0.0, 5.0], [0.0, 10.0, 5.0]];
        points.extend(std::iter::repeat_n([3.0f32, 3.0, 3.0], 5));
        let config = NormalConfig {
            orientation: NormalOrientation::None,
            ..NormalConfig::default()
        };
        let normals = estimate_normals(&points, &config).unwrap();
        for n in normals {
            assert_eq!(n, [0.0, 0.0, 1.0]);
        }
    }

    #[test]
    fn collinear_neighbourhoods_give_a_unit_normal_orthogonal_to_the_line() {
        let points: Vec<[f32; 3]> = (0..50).map(|i| [i as f32 * 0.01, 0.0, 0.0]).collect();
        let normals = estimate_normals(&points, &NormalConfig::default()).unwrap();
        for n in normals {
            let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            assert!((len - 1.0).abs() < 1e-5 && n[0].abs() < 1e-5, "{n:?}");
        }
    }

    #[test]
    fn bad_input_gives_typed_errors() {
        let config = NormalConfig::default();
        assert!(matches!(
            estimate_normals(&[], &config),
            Err(RegistrationError::EmptyInput { .. })
        ));
        assert!(matches!(
            estimate_normals(&[[0.0, f32::NAN, 0.0]], &config),
            Err(RegistrationError::NonFinite { index: 0, .. })
        ));
        let zero_k = NormalConfig {
            search: NeighborSearch::Knn { k: 0 },
            ..config
        };
        assert!(matches!(
            estimate_normals(&[[0.0; 3]], &zero_k),
            Err(RegistrationError::InvalidConfig { .. })
        ));
    }
}
