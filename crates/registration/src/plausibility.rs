//! Plausibility of an estimated pose, before a result is called reliable.
//!
//! Every check works on the input clouds themselves (not on the method's subsampled clouds) at a
//! distance tied to their point spacing, so a voxel that is far too coarse for the data cannot make
//! a wrong pose look right. On an evenly strided sample of the src cloud, moved by the estimate:
//!
//! - **inliers**: the sampled src points with a ref point within `threshold_spacings` × the point
//!   spacing (the larger of the two clouds' spacings); `fitness` is their share and `inlier_rmse_m`
//!   the RMSE of their distances;
//! - **fit**: two surfaces that truly coincide put most near points much nearer than the threshold,
//!   while surfaces that merely cross or run side by side spread them evenly up to it, so the RMSE
//!   must stay below `max_rmse_ratio` × the threshold;
//! - **coverage**: cells of `coverage_cell_thresholds` × the threshold that hold a src point within
//!   `coverage_cell_thresholds` thresholds of ref make up the overlap; the share of them that hold
//!   an inlier must reach `min_coverage` (inliers all in one corner of the overlap do not count);
//! - **degeneracy**: a line or a plane alone does not fix a pose: for each cloud and for the
//!   inliers, the square roots of the covariance's eigenvalues, `σ1 ≥ σ2 ≥ σ3`, must have `σ2/σ1`
//!   and `σ3/σ1` above `min_thickness`.

use nalgebra::{Isometry3, Matrix3, Point3, Vector3};
use serde::{Deserialize, Serialize};

use crate::RegistrationError;
use crate::normals::{NeighborSearch, PointIndex};
use crate::scale::strided_sample;

/// Thresholds of [`check_plausibility`] (module documentation).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PlausibilityConfig {
    /// Inlier distance, in point spacings. Default 3.
    pub threshold_spacings: f64,
    /// Src points sampled (evenly strided). Default 5,000.
    pub sample_points: usize,
    /// Lowest share of sampled src points that are inliers. Default 0.1.
    pub min_fitness: f64,
    /// Fewest inliers among the sampled src points. Default 30.
    pub min_inliers: usize,
    /// Highest inlier RMSE, as a share of the inlier distance. Default 0.55 (distances spread
    /// evenly up to the threshold give 0.58).
    pub max_rmse_ratio: f64,
    /// Coverage cell size and overlap distance, in inlier distances. Default 4.
    pub coverage_cell_thresholds: f64,
    /// Lowest share of overlap cells holding an inlier. Default 0.74, calibrated on `se3et eval`
    /// of the 15 3DMatch redkitchen pairs x 9 rotations: correct FPFH estimates reach 0.74-0.92
    /// (one of 98 at 0.738), most wrong ones 0.3-0.7; at 0.74 FPFH's flag is right 93 times in
    /// 94 and the learned method's (LGR) 32 in 32, against 94 in 96 and 32 in 34 at 0.7.
    pub min_coverage: f64,
    /// Lowest `σ2/σ1` and `σ3/σ1` of each cloud and of the inlier set. Default 0.03.
    pub min_thickness: f64,
}

impl Default for PlausibilityConfig {
    fn default() -> Self {
        Self {
            threshold_spacings: 3.0,
            sample_points: 5000,
            min_fitness: 0.1,
            min_inliers: 30,
            max_rmse_ratio: 0.55,
            coverage_cell_thresholds: 4.0,
            min_coverage: 0.74,
            min_thickness: 0.03,
        }
    }
}

/// The measured plausibility of an estimate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plausibility {
    /// The point spacing the checks are tied to, metres.
    pub spacing_m: f64,
    /// The inlier distance, metres.
    pub threshold_m: f64,
    /// Number of sampled src points.
    pub num_sampled: usize,
    /// Number of them within `threshold_m` of ref.
    pub num_inliers: usize,
    /// `num_inliers / num_sampled`.
    pub fitness: f64,
    /// RMSE of the inliers' distances, metres.
    pub inlier_rmse_m: f64,
    /// Share of overlap cells that hold an inlier.
    pub coverage: f64,
    /// `σ2/σ1` and `σ3/σ1` of the inlier set (0 without inliers; the clouds' own are checked but
    /// not kept).
    pub thickness: [f64; 2],
    /// Why the estimate is implausible; empty when it passes.
    pub failures: Vec<String>,
}

impl Plausibility {
    /// True when every check passed.
    pub fn passed(&self) -> bool {
        self.failures.is_empty()
    }
}

/// Checks the estimate `ref_from_src` of two clouds whose point spacing is `spacing_m` (see the
/// module documentation).
///
/// # Errors
/// [`RegistrationError::EmptyInput`] / [`RegistrationError::NonFinite`] for bad clouds,
/// [`RegistrationError::InvalidConfig`] for a non-positive spacing or setting.
pub fn check_plausibility(
    ref_points: &[[f32; 3]],
    src_points: &[[f32; 3]],
    ref_from_src: &Isometry3<f64>,
    spacing_m: f64,
    config: &PlausibilityConfig,
) -> Result<Plausibility, RegistrationError> {
    plausibility_on_index(
        &PointIndex::new(ref_points)?,
        ref_points,
        src_points,
        ref_from_src,
        spacing_m,
        config,
    )
}

/// [`check_plausibility`] with the ref cloud's search index built by the caller (who checks
/// many estimates of one pair); `index` must index `ref_points`.
///
/// # Errors
/// [`RegistrationError::InvalidConfig`] for a non-positive spacing or setting.
pub fn plausibility_on_index(
    index: &PointIndex,
    ref_points: &[[f32; 3]],
    src_points: &[[f32; 3]],
    ref_from_src: &Isometry3<f64>,
    spacing_m: f64,
    config: &PlausibilityConfig,
) -> Result<Plausibility, RegistrationError> {
    let positive = |v: f64| v.is_finite() && v > 0.0;
    for (field, value) in [
        ("spacing_m", spacing_m),
        ("plausibility.threshold_spacings", config.threshold_spacings),
        (
            "plausibility.coverage_cell_thresholds",
            config.coverage_cell_thresholds,
        ),
        ("plausibility.sample_points", config.sample_points as f64),
    ] {
        if !positive(value) {
            return Err(RegistrationError::InvalidConfig {
                field,
                reason: format!("must be finite and > 0, got {value}"),
            });
        }
    }
    let threshold = config.threshold_spacings * spacing_m;
    let loose = config.coverage_cell_thresholds * threshold;
    let sample = strided_sample(src_points, config.sample_points);
    let search = NeighborSearch::Knn { k: 1 };
    let mut found = Vec::new();
    let mut inliers: Vec<Vector3<f64>> = Vec::new();
    let mut sum_sq = 0.0;
    let mut overlap_cells = Vec::new();
    let mut inlier_cells = Vec::new();
    for p in &sample {
        let q = ref_from_src * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        index.search(&[q.x, q.y, q.z], &search, &mut found);
        let Some(&(_, d2)) = found.first() else {
            continue;
        };
        let cell = q.coords.map(|c| (c / loose).floor() as i64);
        let cell = [cell.x, cell.y, cell.z];
        if d2 < loose * loose {
            overlap_cells.push(cell);
        }
        if d2 < threshold * threshold {
            inliers.push(q.coords);
            inlier_cells.push(cell);
            sum_sq += d2;
        }
    }
    let count_distinct = |cells: &mut Vec<[i64; 3]>| {
        cells.sort_unstable();
        cells.dedup();
        cells.len()
    };
    let num_overlap_cells = count_distinct(&mut overlap_cells);
    let coverage = if num_overlap_cells == 0 {
        0.0
    } else {
        count_distinct(&mut inlier_cells) as f64 / num_overlap_cells as f64
    };
    let num_inliers = inliers.len();
    let fitness = num_inliers as f64 / sample.len() as f64;
    let inlier_rmse_m = if num_inliers > 0 {
        (sum_sq / num_inliers as f64).sqrt()
    } else {
        0.0
    };
    let thickness = thickness_of(&inliers);

    let mut failures = Vec::new();
    if num_inliers < config.min_inliers || fitness < config.min_fitness {
        failures.push(format!(
            "only {num_inliers} of {} sampled src points ({:.1}%) lie within {threshold:.4} m \
             ({} point spacings) of ref under the estimate: the clouds may not overlap",
            sample.len(),
            100.0 * fitness,
            config.threshold_spacings
        ));
    } else {
        if inlier_rmse_m > config.max_rmse_ratio * threshold {
            failures.push(format!(
                "the inlier RMSE ({inlier_rmse_m:.4} m) is {:.1}% of the inlier distance \
                 {threshold:.4} m (at most {:.1}%): the surfaces cross rather than coincide",
                100.0 * inlier_rmse_m / threshold,
                100.0 * config.max_rmse_ratio
            ));
        }
        if coverage < config.min_coverage {
            failures.push(format!(
                "the inliers cover {:.1}% of the overlap (at least {:.1}% needed): they sit in \
                 one part of it",
                // Rounded down: 73.96% must not print as the 74% it falls short of.
                (1000.0 * coverage).floor() / 10.0,
                100.0 * config.min_coverage
            ));
        }
    }
    // A line or plane alone fixes no pose, whether it is a whole cloud or the overlap.
    let to_vectors = |points: &[[f32; 3]]| -> Vec<Vector3<f64>> {
        points
            .iter()
            .map(|p| Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])))
            .collect()
    };
    let ref_sample = strided_sample(ref_points, config.sample_points);
    let degenerate = [
        ("the ref cloud", thickness_of(&to_vectors(&ref_sample))),
        ("the src cloud", thickness_of(&to_vectors(&sample))),
        ("the inliers", thickness),
    ]
    .into_iter()
    .filter(|(what, _)| *what != "the inliers" || num_inliers >= config.min_inliers)
    .find_map(|(what, t)| degeneracy(what, t, config.min_thickness));
    failures.extend(degenerate);
    Ok(Plausibility {
        spacing_m,
        threshold_m: threshold,
        num_sampled: sample.len(),
        num_inliers,
        fitness,
        inlier_rmse_m,
        coverage,
        thickness,
        failures,
    })
}

/// The warning for a point set that is a line or a plane (`thickness` below `min`), if it is.
fn degeneracy(what: &str, thickness: [f64; 2], min: f64) -> Option<String> {
    if thickness[0] < min {
        Some(format!(
            "degenerate ({what}): the points lie along a line (σ2/σ1 = {:.3}), which fixes \
             neither the rotation about it nor the translation along it",
            thickness[0]
        ))
    } else if thickness[1] < min {
        Some(format!(
            "degenerate ({what}): the points lie in a plane (σ3/σ1 = {:.3}), which fixes \
             neither the translation within it nor the rotation about its normal",
            thickness[1]
        ))
    } else {
        None
    }
}

/// `[σ2/σ1, σ3/σ1]` of a point set (square roots of its covariance's eigenvalues, descending);
/// zeros for fewer than 2 points or all points equal.
fn thickness_of(points: &[Vector3<f64>]) -> [f64; 2] {
    if points.len() < 2 {
        return [0.0; 2];
    }
    let n = points.len() as f64;
    let mean = points.iter().sum::<Vector3<f64>>() / n;
    let cov = points
        .iter()
        .map(|p| (p - mean) * (p - mean).transpose())
        .sum::<Matrix3<f64>>()
        / n;
    let mut sigma: Vec<f64> = cov
        .symmetric_eigen()
        .eigenvalues
        .iter()
        .map(|l| l.max(0.0).sqrt())
        .collect();
    sigma.sort_by(|a, b| b.total_cmp(a));
    if sigma[0] == 0.0 {
        return [0.0; 2];
    }
    [sigma[1] / sigma[0], sigma[2] / sigma[0]]
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    /// A solid `n` x `n` x `n` lattice block, points `step` apart.
    fn block(n: usize, step: f32) -> Vec<[f32; 3]> {
        (0..n * n * n)
            .map(|k| {
                [
                    (k % n) as f32 * step,
                    (k / n % n) as f32 * step,
                    (k / n / n) as f32 * step,
                ]
            })
            .collect()
    }

    #[test]
    fn the_true_pose_passes_and_its_measures_match_a_brute_force_count() {
        let points = block(12, 0.1);
        let p = check_plausibility(
            &points,
            &points,
            &Isometry3::identity(),
            0.1,
            &PlausibilityConfig::default(),
        )
        .unwrap();
        assert!(p.passed(), "{p:?}");
        assert_eq!(p.num_inliers, points.len());
        assert!(p.fitness == 1.0 && p.inlier_rmse_m == 0.0 && p.coverage == 1.0);
        assert!((p.threshold_m - 0.3).abs() < 1e-12);
        // A shift by one lattice step: the points land on their neighbours (distance 0) but for
        // the last layer, one step (a third of the inlier distance) beyond the block.
        let shift =
            Isometry3::from_parts(Translation3::new(0.1, 0.0, 0.0), UnitQuaternion::identity());
        let p = check_plausibility(
            &points,
            &points,
            &shift,
            0.1,
            &PlausibilityConfig::default(),
        )
        .unwrap();
        assert_eq!(p.num_inliers, points.len());
        let last_layer = points.iter().filter(|q| q[0] > 1.05).count();
        assert_eq!(last_layer, 144);
        let rmse = (last_layer as f64 * 0.01 / points.len() as f64).sqrt();
        assert!((p.inlier_rmse_m - rmse).abs() < 1e-6, "{p:?} {rmse}");
    }

    #[test]
    fn a_line_and_a_plane_are_degenerate() {
        let line: Vec<[f32; 3]> = (0..500).map(|i| [i as f32 * 0.01, 0.0, 0.0]).collect();
        let p = check_plausibility(
            &line,
            &line,
            &Isometry3::identity(),
            0.01,
            &PlausibilityConfig::default(),
        )
        .unwrap();
        assert!(!p.passed() && p.failures[0].contains("line"), "{p:?}");
        let plane: Vec<[f32; 3]> = (0..2500)
            .map(|i| [(i % 50) as f32 * 0.01, (i / 50) as f32 * 0.01, 0.0])
            .collect();
        let p = check_plausibility(
            &plane,
            &plane,
            &Isometry3::identity(),
            0.01,
            &PlausibilityConfig::default(),
        )
        .unwrap();
        assert_eq!(p.failures.len(), 1, "{p:?}");
        assert!(p.failures[0].contains("plane"), "{p:?}");
    }

    #[test]
    fn far_apart_clouds_have_no_inliers() {
        let points = block(8, 0.1);
        let away =
            Isometry3::from_parts(Translation3::new(5.0, 0.0, 0.0), UnitQuaternion::identity());
        let p = check_plausibility(&points, &points, &away, 0.1, &PlausibilityConfig::default())
            .unwrap();
        assert_eq!(p.num_inliers, 0);
        assert!(p.failures[0].contains("may not overlap"), "{p:?}");
    }

    #[test]
    fn a_bad_spacing_is_a_typed_error() {
        let points = block(3, 0.1);
        let result = check_plausibility(
            &points,
            &points,
            &Isometry3::identity(),
            0.0,
            &PlausibilityConfig::default(),
        );
        assert!(matches!(
            result,
            Err(RegistrationError::InvalidConfig { .. })
        ));
    }
}
