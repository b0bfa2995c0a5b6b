//! Statistics that compare fragments, real against synthetic: point count and extents at the
//! fragment voxel, the share of points on the largest planes, surface variation, how many normals
//! follow one dominant orthogonal frame, and FPFH descriptor statistics.
//!
//! Everything is rotation invariant (extents along principal axes, planes and frames found in the
//! data), so fragments in different sensor conventions compare directly. Random choices (plane
//! RANSAC) come from `seed`.

use nalgebra::{Matrix3, Vector3};
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use rayon::prelude::*;
use se3et_cloud::voxel::{VoxelMode, voxel_subsample_points};
use se3et_registration::fpfh::{FPFH_DIM, FpfhConfig, compute_fpfh};
use se3et_registration::normals::{NeighborSearch, NormalConfig, PointIndex, estimate_normals};
use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};

/// Upper edges of the surface-variation histogram bins (the first bin starts at 0; variation is
/// at most 1/3).
pub const VARIATION_BIN_EDGES: [f64; 8] = [0.005, 0.01, 0.02, 0.04, 0.08, 0.12, 0.2, 1.0 / 3.0];

/// Settings of [`fragment_stats`]. Lengths in metres.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct FragmentStatsConfig {
    /// Voxel the fragment is (re)sampled at before everything but FPFH (0.025, 3DMatch's).
    pub voxel_size_m: f32,
    /// Plane RANSAC inlier distance (0.02).
    pub plane_threshold_m: f64,
    /// Plane RANSAC hypotheses per plane (300).
    pub plane_iterations: usize,
    /// Planes extracted one after the other (5).
    pub num_planes: usize,
    /// Neighbourhood radius of surface variation and normals (0.075, 3 voxels).
    pub variation_radius_m: f64,
    /// A normal follows the dominant frame when within this angle of one of its axes (10 deg).
    pub frame_tolerance_deg: f64,
    /// Voxel of the FPFH statistics (0.05, the FPFH pipeline's; normals at 2 and features at 5
    /// voxels, as `register_fpfh`).
    pub fpfh_voxel_size_m: f32,
    /// Seed of the plane RANSAC (0).
    pub seed: u64,
}

impl Default for FragmentStatsConfig {
    fn default() -> Self {
        Self {
            voxel_size_m: 0.025,
            plane_threshold_m: 0.02,
            plane_iterations: 300,
            num_planes: 5,
            variation_radius_m: 0.075,
            frame_tolerance_deg: 10.0,
            fpfh_voxel_size_m: 0.05,
            seed: 0,
        }
    }
}

/// The statistics of one fragment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FragmentStats {
    /// Points after voxelisation at `voxel_size_m`.
    pub num_points: usize,
    /// 5th-95th percentile spans along the principal axes, largest first (metres).
    pub extents_m: [f64; 3],
    /// Median distance of the points from the fragment origin (the sensor, metres).
    pub median_range_m: f64,
    /// Cumulative share of points on the largest `k` planes, `k = 1..=num_planes`.
    pub plane_shares: Vec<f64>,
    /// Share of points per surface-variation bin ([`VARIATION_BIN_EDGES`]), over points with at
    /// least 5 neighbours.
    pub variation_histogram: Vec<f64>,
    /// Mean surface variation `λ0 / (λ0 + λ1 + λ2)`.
    pub mean_variation: f64,
    /// Share of normals within the tolerance of an axis of the dominant orthogonal frame (the
    /// largest plane's normal, the most common direction orthogonal to it, and their cross).
    pub frame_aligned_share: f64,
    /// Mean FPFH descriptor, each 11-bin block scaled to sum to 1.
    pub fpfh_mean: Vec<f64>,
    /// Mean per-point entropy of the FPFH blocks (bits; at most log2 11 = 3.46).
    pub fpfh_entropy_bits: f64,
    /// Mean L2 distance of the (block-normalised) descriptors to their mean: how varied the local
    /// geometry is.
    pub fpfh_spread: f64,
}

/// Computes [`FragmentStats`] of `points` (metres, in the sensor frame).
///
/// # Errors
/// [`DataError::TooFewPoints`] below 100 points after voxelisation; [`DataError::Cloud`] /
/// [`DataError::Registration`] for non-finite points.
pub fn fragment_stats(points: &[[f32; 3]], config: &FragmentStatsConfig) -> Result<FragmentStats> {
    let points = voxel_subsample_points(points, config.voxel_size_m, VoxelMode::Centroid)?;
    if points.len() < 100 {
        return Err(DataError::TooFewPoints {
            what: "fragment for statistics".into(),
            required: 100,
            actual: points.len(),
        });
    }
    let pts: Vec<Vector3<f64>> = points
        .iter()
        .map(|p| Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])))
        .collect();
    let mut rng = StdRng::seed_from_u64(config.seed);
    let planes = largest_planes(
        &pts,
        config.num_planes,
        config.plane_iterations,
        config.plane_threshold_m,
        &mut rng,
    );
    let n = pts.len() as f64;
    let mut cumulative = 0usize;
    let mut plane_shares: Vec<f64> = planes
        .iter()
        .map(|(_, count)| {
            cumulative += count;
            cumulative as f64 / n
        })
        .collect();
    // Fewer planes than asked (every point taken): the share stays where it is.
    plane_shares.resize(config.num_planes, cumulative as f64 / n);

    let local = local_planes(&points, config.variation_radius_m)?;
    let mut variation_histogram = vec![0.0; VARIATION_BIN_EDGES.len()];
    let valid: Vec<&LocalPlane> = local.iter().flatten().collect();
    for plane in &valid {
        let bin = VARIATION_BIN_EDGES
            .iter()
            .position(|&edge| plane.variation <= edge)
            .unwrap_or(VARIATION_BIN_EDGES.len() - 1);
        variation_histogram[bin] += 1.0;
    }
    let num_valid = valid.len().max(1) as f64;
    variation_histogram.iter_mut().for_each(|h| *h /= num_valid);
    let mean_variation = valid.iter().map(|plane| plane.variation).sum::<f64>() / num_valid;
    let normals: Vec<Vector3<f64>> = valid.iter().map(|plane| plane.normal).collect();
    let frame_aligned_share = planes.first().map_or(0.0, |(normal, _)| {
        frame_aligned_share(normal, &normals, config.frame_tolerance_deg.to_radians())
    });

    let (fpfh_mean, fpfh_entropy_bits, fpfh_spread) = fpfh_statistics(&points, config)?;
    let mut ranges: Vec<f64> = pts.iter().map(Vector3::norm).collect();
    Ok(FragmentStats {
        num_points: points.len(),
        extents_m: principal_extents(&pts),
        median_range_m: median(&mut ranges),
        plane_shares,
        variation_histogram,
        mean_variation,
        frame_aligned_share,
        fpfh_mean,
        fpfh_entropy_bits,
        fpfh_spread,
    })
}

fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

/// Sequential RANSAC: the plane with most inliers among the points not yet taken, `count` times.
/// Returns each plane's unit normal and inlier count.
fn largest_planes(
    pts: &[Vector3<f64>],
    count: usize,
    iterations: usize,
    threshold: f64,
    rng: &mut StdRng,
) -> Vec<(Vector3<f64>, usize)> {
    let mut remaining: Vec<usize> = (0..pts.len()).collect();
    let mut planes = Vec::new();
    for _ in 0..count {
        if remaining.len() < 3 {
            break;
        }
        let mut best: Option<(Vector3<f64>, f64, usize)> = None;
        for _ in 0..iterations {
            let pick = |rng: &mut StdRng| pts[remaining[rng.random_range(0..remaining.len())]];
            let (a, b, c) = (pick(rng), pick(rng), pick(rng));
            let normal = (b - a).cross(&(c - a));
            let norm = normal.norm();
            if norm < 1e-9 {
                continue;
            }
            let normal = normal / norm;
            let offset = normal.dot(&a);
            let inliers = remaining
                .iter()
                .filter(|&&i| (normal.dot(&pts[i]) - offset).abs() < threshold)
                .count();
            if best.is_none_or(|(_, _, n)| inliers > n) {
                best = Some((normal, offset, inliers));
            }
        }
        let Some((normal, offset, inliers)) = best else {
            break;
        };
        remaining.retain(|&i| (normal.dot(&pts[i]) - offset).abs() >= threshold);
        planes.push((normal, inliers));
    }
    planes
}

/// The least-squares plane of a point's neighbourhood.
#[derive(Debug, Clone, Copy)]
pub(crate) struct LocalPlane {
    /// Mean of the neighbourhood.
    pub mean: Vector3<f64>,
    /// Unit normal (smallest-eigenvalue eigenvector of the covariance).
    pub normal: Vector3<f64>,
    /// Surface variation `λ0 / (λ0 + λ1 + λ2)`.
    pub variation: f64,
}

/// [`LocalPlane`] of every point over `radius_m`; `None` below 5 neighbours or for a
/// neighbourhood of one repeated point.
pub(crate) fn local_planes(points: &[[f32; 3]], radius_m: f64) -> Result<Vec<Option<LocalPlane>>> {
    let index = PointIndex::new(points)?;
    let search = NeighborSearch::Radius { radius_m };
    Ok(index
        .points()
        .par_iter()
        .map_init(Vec::new, |neighbors, p| {
            index.search(p, &search, neighbors);
            if neighbors.len() < 5 {
                return None;
            }
            let at = |j: u32| Vector3::from(index.points()[j as usize]);
            let mean = neighbors.iter().map(|&(j, _)| at(j)).sum::<Vector3<f64>>()
                / neighbors.len() as f64;
            let cov = neighbors
                .iter()
                .map(|&(j, _)| (at(j) - mean) * (at(j) - mean).transpose())
                .sum::<Matrix3<f64>>();
            let eigen = cov.symmetric_eigen();
            let total = eigen.eigenvalues.sum();
            if total <= 0.0 {
                return None;
            }
            let smallest = eigen.eigenvalues.imin();
            Some(LocalPlane {
                mean,
                normal: eigen.eigenvectors.column(smallest).normalize(),
                variation: eigen.eigenvalues[smallest] / total,
            })
        })
        .collect())
}

/// Share of `normals` within `tolerance` of `±first`, `±second`, `±first × second`, where
/// `second` is the direction orthogonal to `first` (searched in 1-degree steps) that most normals
/// follow.
fn frame_aligned_share(first: &Vector3<f64>, normals: &[Vector3<f64>], tolerance: f64) -> f64 {
    if normals.is_empty() {
        return 0.0;
    }
    let cos_tol = tolerance.cos();
    let helper = if first.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let a = first.cross(&helper).normalize();
    let b = first.cross(&a);
    let aligned = |axis: &Vector3<f64>| {
        normals
            .iter()
            .filter(|n| n.dot(axis).abs() > cos_tol)
            .count()
    };
    let second = (0..180)
        .map(|deg| {
            let theta = f64::from(deg).to_radians();
            a * theta.cos() + b * theta.sin()
        })
        .max_by_key(aligned)
        .unwrap_or(a);
    let third = first.cross(&second);
    let hits = normals
        .iter()
        .filter(|n| {
            [first, &second, &third]
                .iter()
                .any(|axis| n.dot(axis).abs() > cos_tol)
        })
        .count();
    hits as f64 / normals.len() as f64
}

/// 5th-95th percentile spans along the principal axes, largest first.
fn principal_extents(pts: &[Vector3<f64>]) -> [f64; 3] {
    let mean = pts.iter().sum::<Vector3<f64>>() / pts.len() as f64;
    let cov = pts
        .iter()
        .map(|p| (p - mean) * (p - mean).transpose())
        .sum::<Matrix3<f64>>();
    let eigen = cov.symmetric_eigen();
    let mut spans: Vec<f64> = (0..3)
        .map(|k| {
            let axis = eigen.eigenvectors.column(k).into_owned();
            let mut along: Vec<f64> = pts.iter().map(|p| axis.dot(&(p - mean))).collect();
            along.sort_by(f64::total_cmp);
            let at = |q: f64| along[((along.len() - 1) as f64 * q).round() as usize];
            at(0.95) - at(0.05)
        })
        .collect();
    spans.sort_by(|a, b| b.total_cmp(a));
    [spans[0], spans[1], spans[2]]
}

/// Mean block-normalised FPFH, mean block entropy (bits) and mean distance to the mean, at the
/// FPFH pipeline's voxel and radii.
fn fpfh_statistics(
    points: &[[f32; 3]],
    config: &FragmentStatsConfig,
) -> Result<(Vec<f64>, f64, f64)> {
    let voxel = config.fpfh_voxel_size_m;
    let down = voxel_subsample_points(points, voxel, VoxelMode::Centroid)?;
    let normals = estimate_normals(
        &down,
        &NormalConfig {
            search: NeighborSearch::Hybrid {
                radius_m: 2.0 * f64::from(voxel),
                max_nn: 30,
            },
            ..NormalConfig::default()
        },
    )?;
    let features = compute_fpfh(
        &down,
        &normals,
        &FpfhConfig {
            search: NeighborSearch::Hybrid {
                radius_m: 5.0 * f64::from(voxel),
                max_nn: 100,
            },
        },
    )?;
    let blocks = FPFH_DIM / 11;
    let normalised: Vec<Vec<f64>> = features
        .iter()
        .map(|f| {
            let mut out: Vec<f64> = f.iter().map(|&x| f64::from(x)).collect();
            for block in out.chunks_mut(11) {
                let sum: f64 = block.iter().sum();
                if sum > 0.0 {
                    block.iter_mut().for_each(|x| *x /= sum);
                }
            }
            out
        })
        .collect();
    let n = normalised.len() as f64;
    let mut mean = vec![0.0; FPFH_DIM];
    for f in &normalised {
        mean.iter_mut().zip(f).for_each(|(m, x)| *m += x / n);
    }
    let entropy = normalised
        .iter()
        .map(|f| {
            f.iter()
                .filter(|&&x| x > 0.0)
                .map(|&x| -x * x.log2())
                .sum::<f64>()
                / blocks as f64
        })
        .sum::<f64>()
        / n;
    let spread = normalised
        .iter()
        .map(|f| {
            f.iter()
                .zip(&mean)
                .map(|(x, m)| (x - m).powi(2))
                .sum::<f64>()
                .sqrt()
        })
        .sum::<f64>()
        / n;
    Ok((mean, entropy, spread))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Points on a `w x h` grid of the plane spanned by `u`, `v` through `origin`.
    fn grid(origin: [f64; 3], u: [f64; 3], v: [f64; 3], w: usize, h: usize) -> Vec<[f32; 3]> {
        let mut out = Vec::new();
        for i in 0..w {
            for j in 0..h {
                let (s, t) = (i as f64 * 0.025, j as f64 * 0.025);
                out.push([0, 1, 2].map(|k| (origin[k] + s * u[k] + t * v[k]) as f32));
            }
        }
        out
    }

    #[test]
    fn plane_shares_and_frame_match_a_constructed_corner() {
        // Floor 60x60, wall 60x40, second wall 40x40, pairwise at right angles and 10 cm apart
        // (no neighbourhood spans two planes): 3600 + 2400 + 1600 points, one per voxel.
        let h = 0.0125;
        let mut points = grid([h, h, h], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], 60, 60);
        points.extend(grid(
            [0.1125, h, 0.1125],
            [1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0],
            60,
            40,
        ));
        points.extend(grid(
            [h, 0.1125, 0.1125],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
            40,
            40,
        ));
        let stats = fragment_stats(&points, &FragmentStatsConfig::default()).unwrap();
        assert_eq!(stats.num_points, 7600);
        assert_eq!(stats.plane_shares.len(), 5);
        let expected = [3600.0 / 7600.0, 6000.0 / 7600.0, 1.0, 1.0, 1.0];
        for (share, want) in stats.plane_shares.iter().zip(expected) {
            assert!((share - want).abs() < 1e-9, "{stats:?}");
        }
        assert!(stats.frame_aligned_share > 0.99, "{stats:?}");
        assert!(stats.variation_histogram[0] > 0.99, "{stats:?}");
        assert!(stats.mean_variation < 1e-6, "{stats:?}");
        let spans = stats.extents_m;
        assert!(spans[0] >= spans[1] && spans[1] >= spans[2]);
    }

    #[test]
    fn a_small_sphere_is_curved_off_frame_and_has_no_dominant_plane() {
        // A 12 cm sphere: at a 7.5 cm radius the surface variation is about r^2/(48 R^2) / (r^2/2)
        // = 0.016 (a spherical cap), normals point everywhere, and the 5-95 % span along any
        // axis is 0.9 x 2R (the projection of a sphere's area onto an axis is uniform).
        let radius = 0.12;
        let mut points = Vec::new();
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        for i in 0..3000 {
            let z = 1.0 - 2.0 * (i as f64 + 0.5) / 3000.0;
            let r = (1.0 - z * z).sqrt();
            let phi = golden * i as f64;
            points.push([
                (radius * r * phi.cos()) as f32,
                (radius * r * phi.sin()) as f32,
                (radius * z + 1.5) as f32,
            ]);
        }
        let stats = fragment_stats(&points, &FragmentStatsConfig::default()).unwrap();
        assert!(stats.plane_shares[0] < 0.25, "{stats:?}");
        assert!(stats.frame_aligned_share < 0.2, "{stats:?}");
        assert!(stats.variation_histogram[0] < 0.05, "{stats:?}");
        assert!((stats.mean_variation - 0.016).abs() < 0.008, "{stats:?}");
        assert!((stats.median_range_m - 1.5).abs() < radius);
        let spans = stats.extents_m;
        assert!(spans.iter().all(|s| (s - 0.216).abs() < 0.02), "{spans:?}");
    }

    #[test]
    fn statistics_are_seeded_and_reject_tiny_clouds() {
        let points = grid([0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.3], 40, 40);
        let config = FragmentStatsConfig::default();
        assert_eq!(
            fragment_stats(&points, &config).unwrap(),
            fragment_stats(&points, &config).unwrap()
        );
        assert!(matches!(
            fragment_stats(&points[..50], &config),
            Err(DataError::TooFewPoints { .. })
        ));
    }
}
