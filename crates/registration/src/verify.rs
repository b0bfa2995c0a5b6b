//! Verification of pose hypotheses on the clouds themselves, so that estimates from different
//! sources (FPFH RANSAC, the network's LGR or RANSAC, a joint RANSAC) compete on one score.
//!
//! A correspondence-based score (RANSAC's inlier count, LGR's) only compares hypotheses drawn
//! from the same correspondences; the verifier asks instead how well the two clouds agree under
//! each hypothesis, on an evenly strided sample of the src cloud moved by it:
//!
//! - **overlap** at a few distances (`distances_spacings`, in point spacings): the share of sampled
//!   src points with a ref point that near. A correct pose puts the overlap's points at the
//!   sensor noise (about one spacing); a wrong one that lays a wall on a wall gets points near,
//!   but spread evenly up to any distance;
//! - **normal agreement** on the clouds with normals (the FPFH pipeline's subsampled clouds): the
//!   share of src points with a ref point within `normal_distance_voxels` whose normal, both
//!   oriented towards their sensor, points the same way within `max_normal_angle_deg`. A pose
//!   that flips or tilts a surface onto another fails here even when the points coincide;
//! - **plausibility**: the checks behind `reliable` ([`crate::plausibility`]) on the same index.
//!
//! The score is `normal_fit + overlap_weight × overlap[0]`: the normal agreement with the share
//! of points within one spacing, which favours the sharper of two nearly equal alignments. It
//! was designed on the ADAPT half of the 3DMatch test set only (a rotated sample of 472 of its
//! pairs; see the README): ranked by this score alone, the hypotheses of FPFH, the network and
//! the joint RANSAC gave 200 of 211 3DMatch-list and 153 of 261 3DLoMatch-list trials; ranking
//! the plausible hypotheses first (what `auto` does) gave 200 and 159, and no weighting of the
//! coverage or of the overlap at 2–3 spacings moved the total by more than one trial. On
//! low-overlap pairs a wrong pose that lays a wall on a wall can cover more points than the
//! true one: the plausibility checks (RMSE, coverage of the overlap) catch many of those.

use nalgebra::{Isometry3, Point3, Vector3};
use serde::{Deserialize, Serialize};

use crate::RegistrationError;
use crate::normals::PointIndex;
use crate::plausibility::{Plausibility, PlausibilityConfig, plausibility_on_index};
use crate::scale::strided_sample;

/// Settings of [`Verifier`] (module documentation).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct VerifyConfig {
    /// Distances of the overlap shares, in point spacings. Default `[1, 2, 3]`.
    pub distances_spacings: [f64; 3],
    /// Src points sampled for the overlap shares (evenly strided). Default 5,000.
    pub sample_points: usize,
    /// Src points with normals sampled for the normal agreement. Default 3,000.
    pub normal_sample_points: usize,
    /// Largest distance of a normal match, in voxels of the clouds with normals. Default 1.
    pub normal_distance_voxels: f64,
    /// Largest angle between agreeing normals, degrees. Default 30.
    pub max_normal_angle_deg: f64,
    /// Weight of `overlap[0]` in the score. Default 0.5.
    pub overlap_weight: f64,
    /// The plausibility checks of every hypothesis.
    pub plausibility: PlausibilityConfig,
}

impl Default for VerifyConfig {
    fn default() -> Self {
        Self {
            distances_spacings: [1.0, 2.0, 3.0],
            sample_points: 5000,
            normal_sample_points: 3000,
            normal_distance_voxels: 1.0,
            max_normal_angle_deg: 30.0,
            overlap_weight: 0.5,
            plausibility: PlausibilityConfig::default(),
        }
    }
}

/// How well the two clouds agree under one hypothesis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HypothesisScore {
    /// The verification score (module documentation); higher is better.
    pub score: f64,
    /// Share of sampled src points within each of `distances_spacings` of ref.
    pub overlap: [f64; 3],
    /// Share of sampled src points with normals that meet a ref point with an agreeing normal.
    pub normal_fit: f64,
    /// The plausibility checks (those behind `reliable`).
    pub plausibility: Plausibility,
}

/// One candidate pose of a registration and its verification.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Hypothesis {
    /// Where it comes from: `fpfh`, `se3et/lgr`, `se3et/ransac-1000`, `joint`, ...
    pub source: String,
    /// The pose, `p_ref = ref_from_src · p_src`; serialised as 4 rows of 4.
    #[serde(with = "crate::pose_rows::isometry_rows")]
    pub ref_from_src: Isometry3<f64>,
    /// Whether `ref_from_src` was refined by ICP before it was scored.
    pub refined: bool,
    /// Its verification.
    pub score: HypothesisScore,
    /// The sources of the other hypotheses that agree with this one (the `auto` method's
    /// agreement tolerance): independent methods that agree are evidence for the pose.
    #[serde(default)]
    pub support: Vec<String>,
    /// Whether the registration returned it.
    pub chosen: bool,
}

/// A cloud subsampled with unit normals (the FPFH pipeline's clouds).
#[derive(Debug, Clone, Copy)]
pub struct CloudWithNormals<'a> {
    /// Points, `(N, 3)`.
    pub points: &'a [[f32; 3]],
    /// Unit normals, `(N, 3)`, oriented towards the sensor.
    pub normals: &'a [[f32; 3]],
    /// The voxel they were subsampled at, metres.
    pub voxel_size_m: f64,
}

/// Scores hypotheses for one pair; the search indices are built once.
pub struct Verifier<'a> {
    config: VerifyConfig,
    spacing_m: f64,
    ref_points: &'a [[f32; 3]],
    ref_index: PointIndex,
    src_points: &'a [[f32; 3]],
    src_sample: Vec<[f32; 3]>,
    ref_normal_cloud: CloudWithNormals<'a>,
    ref_normal_index: PointIndex,
    src_normal_sample: Vec<([f32; 3], [f32; 3])>,
}

impl<'a> Verifier<'a> {
    /// Indexes `ref_points` and `ref_with_normals` and samples both src clouds; `spacing_m` is
    /// the clouds' point spacing (the larger of the two).
    ///
    /// # Errors
    /// [`RegistrationError::EmptyInput`] / [`RegistrationError::NonFinite`] for bad clouds,
    /// [`RegistrationError::LengthMismatch`] for normals that do not match their points,
    /// [`RegistrationError::InvalidConfig`] for a non-positive spacing or setting.
    pub fn new(
        ref_points: &'a [[f32; 3]],
        src_points: &'a [[f32; 3]],
        ref_with_normals: CloudWithNormals<'a>,
        src_with_normals: CloudWithNormals<'a>,
        spacing_m: f64,
        config: &VerifyConfig,
    ) -> Result<Self, RegistrationError> {
        let positive = |v: f64| v.is_finite() && v > 0.0;
        for (field, value) in [
            ("spacing_m", spacing_m),
            (
                "verify.normal_distance_voxels",
                config.normal_distance_voxels,
            ),
            ("verify.sample_points", config.sample_points as f64),
            (
                "verify.normal_sample_points",
                config.normal_sample_points as f64,
            ),
            ("ref voxel_size_m", ref_with_normals.voxel_size_m),
        ]
        .into_iter()
        .chain(
            config
                .distances_spacings
                .iter()
                .map(|&d| ("verify.distances_spacings", d)),
        ) {
            if !positive(value) {
                return Err(RegistrationError::InvalidConfig {
                    field,
                    reason: format!("must be finite and > 0, got {value}"),
                });
            }
        }
        for (what, cloud) in [
            ("ref normals vs points", ref_with_normals),
            ("src normals vs points", src_with_normals),
        ] {
            if cloud.points.len() != cloud.normals.len() {
                return Err(RegistrationError::LengthMismatch {
                    what,
                    left: cloud.normals.len(),
                    right: cloud.points.len(),
                });
            }
        }
        let step = src_with_normals
            .points
            .len()
            .div_ceil(config.normal_sample_points)
            .max(1);
        // Grids sized to the bounded searches of `score`: the overlap's largest distance and the
        // normal check's; the plausibility check's wider one keeps the tree.
        let overlap_bound_m = Self::overlap_bound_m(config, spacing_m);
        let normal_bound_m = config.normal_distance_voxels * ref_with_normals.voxel_size_m;
        Ok(Self {
            config: config.clone(),
            spacing_m,
            ref_points,
            ref_index: PointIndex::with_grid(ref_points, overlap_bound_m)?,
            src_points,
            src_sample: strided_sample(src_points, config.sample_points),
            ref_normal_cloud: ref_with_normals,
            ref_normal_index: PointIndex::with_grid(ref_with_normals.points, normal_bound_m)?,
            src_normal_sample: src_with_normals
                .points
                .iter()
                .zip(src_with_normals.normals)
                .step_by(step)
                .map(|(p, n)| (*p, *n))
                .collect(),
        })
    }

    /// The largest distance the overlap counts, metres.
    fn overlap_bound_m(config: &VerifyConfig, spacing_m: f64) -> f64 {
        config.distances_spacings.into_iter().fold(0.0, f64::max) * spacing_m
    }

    /// The verification of `ref_from_src`.
    ///
    /// # Errors
    /// Those of the plausibility checks (none for a verifier that was built).
    pub fn score(
        &self,
        ref_from_src: &Isometry3<f64>,
    ) -> Result<HypothesisScore, RegistrationError> {
        let config = &self.config;
        let limits = config
            .distances_spacings
            .map(|d| (d * self.spacing_m).powi(2));
        let overlap_bound_m = Self::overlap_bound_m(config, self.spacing_m);
        let mut within = [0usize; 3];
        for p in &self.src_sample {
            let q = ref_from_src * to_point(p);
            if let Some((_, d2)) = self
                .ref_index
                .nearest_within(&[q.x, q.y, q.z], overlap_bound_m)
            {
                for (count, limit) in within.iter_mut().zip(limits) {
                    *count += usize::from(d2 < limit);
                }
            }
        }
        let n = self.src_sample.len().max(1) as f64;
        let overlap = within.map(|c| c as f64 / n);

        let max_d = config.normal_distance_voxels * self.ref_normal_cloud.voxel_size_m;
        let min_cos = config.max_normal_angle_deg.to_radians().cos();
        let mut agreeing = 0usize;
        for (p, normal) in &self.src_normal_sample {
            let q = ref_from_src * to_point(p);
            let Some((index, _)) = self
                .ref_normal_index
                .nearest_within(&[q.x, q.y, q.z], max_d)
            else {
                continue;
            };
            let moved = ref_from_src.rotation * to_vector(normal);
            let ref_normal = to_vector(&self.ref_normal_cloud.normals[index as usize]);
            agreeing += usize::from(moved.dot(&ref_normal) >= min_cos);
        }
        let normal_fit = agreeing as f64 / self.src_normal_sample.len().max(1) as f64;
        let plausibility = plausibility_on_index(
            &self.ref_index,
            self.ref_points,
            self.src_points,
            ref_from_src,
            self.spacing_m,
            &config.plausibility,
        )?;
        Ok(HypothesisScore {
            score: normal_fit + config.overlap_weight * overlap[0],
            overlap,
            normal_fit,
            plausibility,
        })
    }
}

fn to_point(p: &[f32; 3]) -> Point3<f64> {
    Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]))
}

fn to_vector(p: &[f32; 3]) -> Vector3<f64> {
    Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    /// The floor and two walls of a room corner, points `step` apart, with normals pointing
    /// into the room (towards a sensor inside it).
    fn corner(n: usize, step: f32) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
        let mut points = Vec::new();
        let mut normals = Vec::new();
        for i in 0..n {
            for j in 0..n {
                let (a, b) = (i as f32 * step, j as f32 * step);
                points.extend([[a, b, 0.0], [a, 0.0, b + step], [0.0, a + step, b + step]]);
                normals.extend([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]);
            }
        }
        (points, normals)
    }

    #[test]
    fn the_true_pose_outscores_a_shifted_and_a_flipped_one_and_measures_match_a_brute_force_count()
    {
        let (points, normals) = corner(20, 0.05);
        let cloud = CloudWithNormals {
            points: &points,
            normals: &normals,
            voxel_size_m: 0.05,
        };
        let config = VerifyConfig::default();
        let verifier = Verifier::new(&points, &points, cloud, cloud, 0.05, &config).unwrap();
        let truth = verifier.score(&Isometry3::identity()).unwrap();
        assert_eq!(truth.overlap, [1.0; 3]);
        assert_eq!(truth.normal_fit, 1.0);
        assert!(truth.plausibility.passed(), "{truth:?}");
        assert_eq!(truth.score, 1.0 + config.overlap_weight);

        // One and a half steps along x: the floor and the x-wall slide within themselves, the
        // other wall moves off its plane by more than a spacing. Brute force over the sample for
        // overlap[0].
        let shift = Isometry3::from_parts(
            Translation3::new(0.075, 0.0, 0.0),
            UnitQuaternion::identity(),
        );
        let shifted = verifier.score(&shift).unwrap();
        let sample = strided_sample(&points, config.sample_points);
        let brute = sample
            .iter()
            .filter(|p| {
                let q = shift * to_point(p);
                points
                    .iter()
                    .any(|r| (to_point(r) - q).norm_squared() < 0.05 * 0.05)
            })
            .count() as f64
            / sample.len() as f64;
        assert_eq!(shifted.overlap[0], brute);
        assert!(brute < 1.0, "the moved wall must leave the overlap");
        assert!(shifted.score < truth.score, "{shifted:?}");

        // A half turn about the corner's diagonal through the floor: points can land near
        // points, but normals point out of the room.
        let flip = Isometry3::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
        );
        let flipped = verifier.score(&flip).unwrap();
        assert!(
            flipped.normal_fit < 0.5 && flipped.score < shifted.score,
            "{flipped:?}"
        );
    }

    #[test]
    fn bad_settings_and_mismatched_normals_are_typed_errors() {
        let (points, normals) = corner(5, 0.05);
        let cloud = CloudWithNormals {
            points: &points,
            normals: &normals,
            voxel_size_m: 0.05,
        };
        let bad_spacing = Verifier::new(
            &points,
            &points,
            cloud,
            cloud,
            0.0,
            &VerifyConfig::default(),
        );
        assert!(matches!(
            bad_spacing,
            Err(RegistrationError::InvalidConfig {
                field: "spacing_m",
                ..
            })
        ));
        let short = CloudWithNormals {
            normals: &normals[1..],
            ..cloud
        };
        let mismatch = Verifier::new(
            &points,
            &points,
            short,
            cloud,
            0.05,
            &VerifyConfig::default(),
        );
        assert!(matches!(
            mismatch,
            Err(RegistrationError::LengthMismatch { .. })
        ));
    }
}
