//! Scale from the data: the point spacing and extent of two clouds, and the FPFH voxel size they
//! imply (`--voxel-size auto`).
//!
//! The FPFH pipeline works in voxels (normals over 2, features over 5, RANSAC at 1.5), so one length
//! fixes all its radii. [`choose_voxel_size`] picks it from both clouds together, on a fixed ladder
//! of round sizes (1, 1.25, 1.5, 2, 2.5, 3, 4, 5, 6, 8 × 10^k m):
//!
//! - **floors**: at least [`AutoVoxelConfig::min_spacings`] × the point spacing (finer voxels keep
//!   every point and only cost time) and at least the extent / [`AutoVoxelConfig::max_extent_voxels`]
//!   (a feature, 5 voxels, then spans at least 1/16 of the scene: on 3DMatch fragments, about 3 m
//!   across, that is 4 cm, near the tutorial's 5 cm; on a LiDAR sweep, 80 m across, 1 m, where
//!   finer voxels match the street's repeated structure wrongly);
//! - **point budget**: from the floor up, the first size at which the two subsampled clouds hold
//!   at most [`AutoVoxelConfig::target_points`] points on average (bounds the time on dense
//!   clouds);
//! - **extent ceiling**: never above the extent / [`AutoVoxelConfig::min_extent_voxels`], so that
//!   a feature sees a part of an object, not the whole of it. The ceiling wins over the floors (a
//!   sparse object scan keeps all its points).
//!
//! Everything is measured on an evenly strided sample of each cloud, so the choice is
//! deterministic; the spacing and extent are rotation invariant, the point counts nearly so (the
//! voxel grid is axis-aligned).

use serde::{Deserialize, Serialize};

use se3et_cloud::neighbors::KdTree;
use se3et_cloud::voxel::voxel_cell;

use crate::RegistrationError;
use crate::normals::check_points;

/// The ladder's mantissas: consecutive sizes differ by at most a third.
const LADDER: [f64; 10] = [1.0, 1.25, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0];

/// How [`choose_voxel_size`] measures the clouds and picks the voxel.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct AutoVoxelConfig {
    /// Points per cloud (evenly strided) on which the spacing and extent are measured. Default 2,000.
    pub sample_points: usize,
    /// Mean number of points per subsampled cloud the voxel aims at (at most). Default 6,000.
    pub target_points: usize,
    /// Lowest voxel, in point spacings. Default 1.
    pub min_spacings: f64,
    /// Most voxels across the extent: the voxel is at least extent / this. Default 80.
    pub max_extent_voxels: f64,
    /// Fewest voxels across the extent: the voxel is at most extent / this. Default 30.
    pub min_extent_voxels: f64,
}

impl Default for AutoVoxelConfig {
    fn default() -> Self {
        Self {
            sample_points: 2000,
            target_points: 6000,
            min_spacings: 1.0,
            max_extent_voxels: 80.0,
            min_extent_voxels: 30.0,
        }
    }
}

/// Size measures of one cloud.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CloudScale {
    /// Number of points.
    pub num_points: usize,
    /// Median distance from a point to its nearest distinct point, metres (0 when all coincide).
    pub spacing_m: f64,
    /// Twice the 90th percentile of the distance to the centroid, metres (an outlier-robust
    /// diameter).
    pub extent_m: f64,
}

/// Which rule fixed the automatic voxel size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VoxelRule {
    /// The spacing floor ([`AutoVoxelConfig::min_spacings`]).
    SpacingFloor,
    /// The extent floor ([`AutoVoxelConfig::max_extent_voxels`]).
    ExtentFloor,
    /// The point budget ([`AutoVoxelConfig::target_points`]).
    PointBudget,
    /// The extent ceiling ([`AutoVoxelConfig::min_extent_voxels`]).
    ExtentCeiling,
}

/// The automatic voxel size and what it was derived from.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct VoxelChoice {
    /// The chosen voxel size, metres.
    pub voxel_size_m: f32,
    /// The rule that fixed it.
    pub rule: VoxelRule,
    /// The reference cloud's measures.
    pub ref_scale: CloudScale,
    /// The source cloud's measures.
    pub src_scale: CloudScale,
}

/// Evenly strided sample of at most `max` points (all of them when fewer).
pub fn strided_sample(points: &[[f32; 3]], max: usize) -> Vec<[f32; 3]> {
    let step = points.len().div_ceil(max.max(1)).max(1);
    points.iter().step_by(step).copied().collect()
}

/// Median of a non-empty slice (the upper median for an even length).
fn median(values: &mut [f64]) -> f64 {
    let mid = values.len() / 2;
    *values.select_nth_unstable_by(mid, f64::total_cmp).1
}

/// Spacing and extent of `points`, measured on a strided sample of `sample_points`.
///
/// # Errors
/// [`RegistrationError::EmptyInput`] / [`RegistrationError::NonFinite`] for an empty or
/// non-finite cloud, [`RegistrationError::TooFewPoints`] for fewer than 2 points,
/// [`RegistrationError::Index`] when the search index fails.
pub fn measure_cloud(
    points: &[[f32; 3]],
    sample_points: usize,
    what: &'static str,
) -> Result<CloudScale, RegistrationError> {
    check_points(points, what)?;
    if points.len() < 2 {
        return Err(RegistrationError::TooFewPoints {
            what,
            got: points.len(),
            need: 2,
        });
    }
    let tree = KdTree::new(points).map_err(|e| RegistrationError::Index {
        reason: e.to_string(),
    })?;
    let sample = strided_sample(points, sample_points);
    // The nearest distinct point: the first neighbour at a non-zero distance among a few (the
    // point itself and its duplicates come first).
    let mut nn: Vec<f64> = sample
        .iter()
        .filter_map(|p| {
            tree.knn(p, 4)
                .iter()
                .find(|n| n.distance_sq > 0.0)
                .map(|n| f64::from(n.distance_sq).sqrt())
        })
        .collect();
    let spacing_m = if nn.is_empty() { 0.0 } else { median(&mut nn) };
    let n = sample.len() as f64;
    let centroid = (0..3).map(|i| sample.iter().map(|p| f64::from(p[i])).sum::<f64>() / n);
    let centroid: Vec<f64> = centroid.collect();
    let mut radii: Vec<f64> = sample
        .iter()
        .map(|p| {
            (0..3)
                .map(|i| (f64::from(p[i]) - centroid[i]).powi(2))
                .sum::<f64>()
                .sqrt()
        })
        .collect();
    radii.sort_by(f64::total_cmp);
    let r90 = radii[(radii.len() * 9 / 10).min(radii.len() - 1)];
    Ok(CloudScale {
        num_points: points.len(),
        spacing_m,
        extent_m: 2.0 * r90,
    })
}

/// Number of occupied cells of a `voxel_size_m` grid.
fn voxel_count(points: &[[f32; 3]], voxel_size_m: f32) -> usize {
    let mut cells: Vec<[i64; 3]> = points.iter().map(|p| voxel_cell(p, voxel_size_m)).collect();
    cells.sort_unstable();
    cells.dedup();
    cells.len()
}

/// The ladder value at or above `x` (`up`) or at or below it.
fn ladder_step(x: f64, up: bool) -> f64 {
    let decade = 10f64.powf(x.log10().floor());
    let candidates = (-1..=1).flat_map(|k| LADDER.map(|m| m * decade * 10f64.powi(k)));
    // Relative slack so that a value already on the ladder maps to itself.
    let slack = 1e-9 * x;
    if up {
        candidates
            .filter(|&c| c >= x - slack)
            .fold(f64::INFINITY, f64::min)
    } else {
        candidates
            .filter(|&c| c <= x + slack)
            .fold(f64::NEG_INFINITY, f64::max)
    }
}

/// The next ladder value above `x` (a value on the ladder).
fn ladder_next(x: f64) -> f64 {
    ladder_step(x * (1.0 + 1e-6), true)
}

/// Chooses the FPFH voxel size from both clouds (see the module documentation).
///
/// # Errors
/// As [`measure_cloud`]; [`RegistrationError::InvalidConfig`] for a zero sample or budget or a
/// non-positive factor; [`RegistrationError::Pipeline`] when all points of a cloud coincide.
pub fn choose_voxel_size(
    ref_points: &[[f32; 3]],
    src_points: &[[f32; 3]],
    config: &AutoVoxelConfig,
) -> Result<VoxelChoice, RegistrationError> {
    let positive = |v: f64| v.is_finite() && v > 0.0;
    for (field, ok) in [
        ("auto_voxel.sample_points", config.sample_points > 0),
        ("auto_voxel.target_points", config.target_points > 0),
        ("auto_voxel.min_spacings", positive(config.min_spacings)),
        (
            "auto_voxel.max_extent_voxels",
            positive(config.max_extent_voxels),
        ),
        (
            "auto_voxel.min_extent_voxels",
            positive(config.min_extent_voxels),
        ),
    ] {
        if !ok {
            return Err(RegistrationError::InvalidConfig {
                field,
                reason: "must be positive".into(),
            });
        }
    }
    let ref_scale = measure_cloud(ref_points, config.sample_points, "ref cloud")?;
    let src_scale = measure_cloud(src_points, config.sample_points, "src cloud")?;
    let extent = ref_scale.extent_m.max(src_scale.extent_m);
    // The sparser cloud sets the floor: below its spacing it keeps every point.
    let spacing = ref_scale.spacing_m.max(src_scale.spacing_m);
    if extent <= 0.0 {
        return Err(RegistrationError::Pipeline {
            stage: "scale",
            reason: "all points of a cloud coincide: no scale to measure".into(),
        });
    }
    // A positive spacing whenever the extent is (duplicates aside, a sample may see none).
    let spacing = spacing.max(extent * 1e-6);
    let ceiling = ladder_step(extent / config.min_extent_voxels, false);
    let spacing_floor = ladder_step(spacing * config.min_spacings, true);
    let extent_floor = ladder_step(extent / config.max_extent_voxels, true);
    let (floor, mut rule) = if extent_floor > spacing_floor {
        (extent_floor, VoxelRule::ExtentFloor)
    } else {
        (spacing_floor, VoxelRule::SpacingFloor)
    };
    if floor > ceiling {
        return Ok(VoxelChoice {
            voxel_size_m: ceiling as f32,
            rule: VoxelRule::ExtentCeiling,
            ref_scale,
            src_scale,
        });
    }
    let mean_count = |v: f64| {
        (voxel_count(ref_points, v as f32) + voxel_count(src_points, v as f32)).div_ceil(2)
    };
    let mut voxel = floor;
    while mean_count(voxel) > config.target_points {
        voxel = ladder_next(voxel);
        rule = VoxelRule::PointBudget;
        if voxel >= ceiling {
            voxel = ceiling;
            rule = VoxelRule::ExtentCeiling;
            break;
        }
    }
    Ok(VoxelChoice {
        voxel_size_m: voxel as f32,
        rule,
        ref_scale,
        src_scale,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A `nx` x `ny` grid of points `step` apart in the z = 0 plane.
    fn grid(nx: usize, ny: usize, step: f32) -> Vec<[f32; 3]> {
        (0..nx * ny)
            .map(|k| [(k % nx) as f32 * step, (k / nx) as f32 * step, 0.0])
            .collect()
    }

    #[test]
    fn ladder_rounds_to_round_sizes() {
        assert!((ladder_step(0.05, true) - 0.05).abs() < 1e-12);
        assert!((ladder_step(0.047, true) - 0.05).abs() < 1e-12);
        assert!((ladder_step(0.047, false) - 0.04).abs() < 1e-12);
        assert!((ladder_step(0.0081, true) - 0.01).abs() < 1e-12);
        assert!((ladder_next(0.05) - 0.06).abs() < 1e-12);
        assert!((ladder_next(0.08) - 0.1).abs() < 1e-12);
    }

    #[test]
    fn spacing_and_extent_of_a_grid_match_their_definitions() {
        let points = grid(50, 50, 0.01);
        let scale = measure_cloud(&points, 10_000, "grid").unwrap();
        assert!((scale.spacing_m - 0.01).abs() < 1e-6, "{scale:?}");
        // Brute force: 2 x the 90th percentile distance from the centroid.
        let c = 0.245f64;
        let mut r: Vec<f64> = points
            .iter()
            .map(|p| (f64::from(p[0]) - c).hypot(f64::from(p[1]) - c))
            .collect();
        r.sort_by(f64::total_cmp);
        assert!((scale.extent_m - 2.0 * r[r.len() * 9 / 10]).abs() < 1e-5);
    }

    #[test]
    fn the_voxel_scales_with_the_cloud() {
        // Three stacked 200 x 200 grids 1 mm apart in-plane, 5 cm between layers: more points
        // than the budget at the floors. The same at 100x the scale: the choice scales by 100.
        let layers: Vec<[f32; 3]> = (0..3)
            .flat_map(|z| {
                grid(200, 200, 0.001)
                    .into_iter()
                    .map(move |p| [p[0], p[1], 0.05 * z as f32])
            })
            .collect();
        let large: Vec<[f32; 3]> = layers.iter().map(|p| p.map(|c| c * 100.0)).collect();
        let config = AutoVoxelConfig::default();
        let a = choose_voxel_size(&layers, &layers, &config).unwrap();
        let b = choose_voxel_size(&large, &large, &config).unwrap();
        assert_eq!(a.rule, VoxelRule::PointBudget);
        assert!(
            (f64::from(b.voxel_size_m) / f64::from(a.voxel_size_m) - 100.0).abs() < 1e-3,
            "{a:?} {b:?}"
        );
        // The budget holds at the choice and not one ladder step below it.
        let v = f64::from(a.voxel_size_m);
        assert!(voxel_count(&layers, v as f32) <= config.target_points);
        assert!(voxel_count(&layers, ladder_step(v * 0.999, false) as f32) > config.target_points);
    }

    #[test]
    fn a_large_scene_gets_a_voxel_of_a_fixed_fraction_of_its_extent() {
        // A 100 m square sampled every 20 cm: the extent floor (extent / 80) decides.
        let scene = grid(500, 500, 0.2);
        let choice = choose_voxel_size(&scene, &scene, &AutoVoxelConfig::default()).unwrap();
        assert_eq!(choice.rule, VoxelRule::ExtentFloor);
        let v = f64::from(choice.voxel_size_m);
        let lower = choice.ref_scale.extent_m / 80.0;
        assert!(v >= lower && v < 1.34 * lower, "{choice:?}");
    }

    #[test]
    fn sparse_clouds_keep_their_points_and_small_objects_keep_many_voxels() {
        // 30 x 30 points 1 cm apart: under the budget, so the spacing floor decides.
        let sparse = grid(30, 30, 0.01);
        let choice = choose_voxel_size(&sparse, &sparse, &AutoVoxelConfig::default()).unwrap();
        assert_eq!(choice.rule, VoxelRule::SpacingFloor);
        assert!((f64::from(choice.voxel_size_m) - 0.01).abs() < 1e-9);
        // 10 x 10 points 1 cm apart: 30 voxels across would be finer than the spacing; the extent wins.
        let tiny = grid(10, 10, 0.01);
        let choice = choose_voxel_size(&tiny, &tiny, &AutoVoxelConfig::default()).unwrap();
        assert_eq!(choice.rule, VoxelRule::ExtentCeiling);
        assert!(f64::from(choice.voxel_size_m) <= choice.ref_scale.extent_m / 30.0);
    }

    #[test]
    fn bad_input_gets_typed_errors() {
        let config = AutoVoxelConfig::default();
        assert!(matches!(
            choose_voxel_size(&[], &grid(3, 3, 1.0), &config),
            Err(RegistrationError::EmptyInput { .. })
        ));
        assert!(matches!(
            choose_voxel_size(&[[0.0, 0.0, 0.0]], &grid(3, 3, 1.0), &config),
            Err(RegistrationError::TooFewPoints { need: 2, .. })
        ));
        let bad = AutoVoxelConfig {
            target_points: 0,
            ..config
        };
        assert!(matches!(
            choose_voxel_size(&grid(3, 3, 1.0), &grid(3, 3, 1.0), &bad),
            Err(RegistrationError::InvalidConfig { .. })
        ));
    }
}
