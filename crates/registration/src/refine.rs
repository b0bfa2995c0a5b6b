//! Local refinement alone from a guess (what Open3D's `registration_icp` does), with the FPFH
//! pipeline's preparation and checks:
//!
//! 0. the voxel size, from the clouds unless given ([`crate::scale`]);
//! 1. voxel-subsample both clouds;
//! 2. estimate normals (2 voxels, 30 neighbours), oriented towards the origin;
//! 3. point-to-plane ICP from the guess at each correspondence distance in turn, coarse to fine
//!    (1.5 then 0.4 voxels: the first pulls in a guess a few centimetres off, the second
//!    settles it as the FPFH pipeline's ICP does);
//! 4. the plausibility checks on the input clouds ([`crate::plausibility`]).
//!
//! ICP converges to the nearest basin: the result is only as good as the guess, and `reliable`
//! says whether the clouds agree with it.

use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};

use se3et_cloud::PointCloud;
use se3et_cloud::voxel::VoxelMode;

use crate::RegistrationError;
use crate::icp::{Icp, IcpConfig, IcpMethod};
use crate::normals::NormalOrientation;
use crate::pipeline::{
    CloudPreparation, CorrespondencePoints, Prepared, PreparedClouds, RegistrationResult,
    ReliabilityConfig, Stopwatch, VoxelSize, prepare,
};
use crate::plausibility::{PlausibilityConfig, check_plausibility};
use crate::scale::AutoVoxelConfig;

/// Settings of [`refine_icp`]; distances are multiples of the voxel size.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RefineConfig {
    /// Voxel size: `auto` (default, chosen from both clouds) or metres.
    pub voxel_size: VoxelSize,
    /// How the automatic voxel size is chosen.
    pub auto_voxel: AutoVoxelConfig,
    /// Voxel rule. Default: centroid, as Open3D's `voxel_down_sample`.
    pub voxel_mode: VoxelMode,
    /// Normal search radius, in voxels (default 2).
    pub normal_radius_factor: f64,
    /// Normal search neighbour cap (default 30).
    pub normal_max_nn: usize,
    /// Normal orientation (default: towards the origin).
    pub normal_orientation: NormalOrientation,
    /// ICP correspondence distances, coarse to fine, in voxels (default `[1.5, 0.4]`).
    pub icp_distance_factors: Vec<f64>,
    /// ICP iteration cap per distance (default 30).
    pub icp_max_iterations: usize,
    /// Below this many points in a subsampled cloud the voxel is too coarse (default 100).
    pub min_subsampled_points: usize,
    /// The plausibility checks behind `reliable`.
    pub plausibility: PlausibilityConfig,
}

impl Default for RefineConfig {
    fn default() -> Self {
        Self {
            voxel_size: VoxelSize::Auto,
            auto_voxel: AutoVoxelConfig::default(),
            voxel_mode: VoxelMode::Centroid,
            normal_radius_factor: 2.0,
            normal_max_nn: 30,
            normal_orientation: NormalOrientation::default(),
            icp_distance_factors: vec![1.5, 0.4],
            icp_max_iterations: 30,
            min_subsampled_points: 100,
            plausibility: PlausibilityConfig::default(),
        }
    }
}

impl RefineConfig {
    fn validate(&self) -> Result<(), RegistrationError> {
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !positive(self.normal_radius_factor) {
            return Err(RegistrationError::InvalidConfig {
                field: "normal_radius_factor",
                reason: format!("must be finite and > 0, got {}", self.normal_radius_factor),
            });
        }
        if self.icp_distance_factors.is_empty()
            || !self.icp_distance_factors.iter().all(|&f| positive(f))
        {
            return Err(RegistrationError::InvalidConfig {
                field: "icp_distance_factors",
                reason: format!(
                    "must be one or more finite values > 0, got {:?}",
                    self.icp_distance_factors
                ),
            });
        }
        Ok(())
    }
}

/// Refines the guess `init` (`p_ref ≈ init · p_src`) by point-to-plane ICP and checks the
/// answer on the clouds (module documentation). The result's `method` is `"icp"`;
/// `num_correspondences` and `inlier_ratio` are the final ICP stage's matches within its distance
/// and their share of the subsampled src points.
///
/// # Errors
/// [`RegistrationError::EmptyInput`] / [`RegistrationError::NonFinite`] for empty or non-finite
/// clouds or a non-finite guess, [`RegistrationError::TooFewPoints`] when a subsampled cloud keeps
/// fewer than 3 points, [`RegistrationError::InvalidConfig`] for bad settings.
pub fn refine_icp(
    ref_: &PointCloud,
    src: &PointCloud,
    init: &Isometry3<f64>,
    config: &RefineConfig,
) -> Result<RegistrationResult, RegistrationError> {
    config.validate()?;
    if !init.to_homogeneous().iter().all(|v| v.is_finite()) {
        return Err(RegistrationError::NonFinite {
            what: "init (the guess)",
            index: 0,
        });
    }
    let mut clock = Stopwatch::new();
    let preparation = CloudPreparation {
        voxel_size: config.voxel_size,
        auto_voxel: config.auto_voxel,
        voxel_mode: config.voxel_mode,
        normal_radius_factor: config.normal_radius_factor,
        normal_max_nn: config.normal_max_nn,
        normal_orientation: config.normal_orientation,
        min_input_points: ReliabilityConfig::default().min_inliers,
        min_points: 3,
        min_subsampled_points: config.min_subsampled_points,
    };
    // 0.–2. Scale, voxel subsampling, normals.
    let Prepared {
        clouds,
        voxel_size_source,
        coarse_voxel,
        mut warnings,
    } = prepare(ref_, src, &preparation, &mut clock)?;

    // 3. ICP, coarse to fine.
    let (ref_from_src, last) = icp_stages(
        &clouds,
        init,
        &config.icp_distance_factors,
        config.icp_max_iterations,
    )?;
    clock.lap("icp");

    // 4. Plausibility on the input clouds.
    let plausibility = check_plausibility(
        &ref_.points,
        &src.points,
        &ref_from_src,
        clouds.spacing_m,
        &config.plausibility,
    )?;
    clock.lap("plausibility");
    warnings.extend(plausibility.failures.iter().cloned());
    let matched = last.history.last().map_or(0, |h| h.num_correspondences);
    Ok(RegistrationResult {
        ref_from_src,
        method: "icp".into(),
        num_correspondences: matched,
        inlier_ratio: last.fitness,
        timings_ms: clock.finish(),
        reliable: !coarse_voxel && plausibility.passed(),
        warnings,
        fitness: plausibility.fitness,
        inlier_rmse_m: plausibility.inlier_rmse_m,
        voxel_size_m: clouds.voxel_size_m,
        voxel_size_source,
        scale_factor: 1.0,
        plausibility: Some(plausibility),
        correspondences: None::<CorrespondencePoints>,
        hypotheses: Vec::new(),
    })
}

/// Point-to-plane ICP on prepared clouds from `init`, at each of `distance_factors` (voxels) in
/// turn with at most `max_iterations` updates each: the final pose and the last stage's report.
///
/// # Errors
/// [`RegistrationError::InvalidConfig`] for no or non-positive distances, and ICP's errors.
pub fn icp_stages(
    clouds: &PreparedClouds,
    init: &Isometry3<f64>,
    distance_factors: &[f64],
    max_iterations: usize,
) -> Result<(Isometry3<f64>, crate::icp::IcpResult), RegistrationError> {
    let mut pose = *init;
    let mut last = None;
    for &factor in distance_factors {
        let icp = Icp::new(IcpConfig {
            max_correspondence_distance_m: factor * clouds.voxel_size_m,
            max_iterations,
            method: IcpMethod::PointToPlane,
            ..IcpConfig::default()
        })?;
        let result = icp.run(
            &clouds.src_points,
            &clouds.ref_points,
            Some(&clouds.ref_normals),
            &pose,
        )?;
        pose = result.ref_from_src;
        last = Some(result);
    }
    let last = last.ok_or(RegistrationError::InvalidConfig {
        field: "icp_distance_factors",
        reason: "no ICP distance given".into(),
    })?;
    Ok((pose, last))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    /// Three walls and a floor of a 2 m room corner, 2 cm apart: planes in every direction, so
    /// point-to-plane ICP is constrained in all six degrees of freedom.
    fn corner() -> PointCloud {
        // One plane after another (a strided sample of interleaved planes could keep only one).
        let mut points = Vec::new();
        for plane in 0..3 {
            for i in 0..60 {
                for j in 0..60 {
                    let (a, b) = (i as f32 * 0.02 + 0.01, j as f32 * 0.02 + 0.01);
                    points.push(match plane {
                        0 => [a, b, 0.0],
                        1 => [a, 0.0, b],
                        _ => [0.0, a, b],
                    });
                }
            }
        }
        PointCloud::from_points(points)
    }

    fn moved(cloud: &PointCloud, t: &Isometry3<f64>) -> PointCloud {
        PointCloud::from_points(
            cloud
                .points
                .iter()
                .map(|p| {
                    let q = t * nalgebra::Point3::new(
                        f64::from(p[0]),
                        f64::from(p[1]),
                        f64::from(p[2]),
                    );
                    [q.x as f32, q.y as f32, q.z as f32]
                })
                .collect(),
        )
    }

    fn error(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
        let d = a.inverse() * b;
        (d.rotation.angle().to_degrees(), d.translation.vector.norm())
    }

    #[test]
    fn a_guess_a_few_centimetres_and_degrees_off_converges_to_the_true_pose_and_a_far_one_is_flagged()
     {
        let ref_ = corner();
        let truth = Isometry3::from_parts(
            Translation3::new(0.3, -0.2, 0.1),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.4),
        );
        // src = truth⁻¹ · ref, so ref_from_src = truth.
        let src = moved(&ref_, &truth.inverse());
        let off = Isometry3::from_parts(
            Translation3::new(0.04, -0.03, 0.02),
            UnitQuaternion::from_euler_angles(0.03, -0.04, 0.05),
        );
        let guess = off * truth;
        let (rot0, trans0) = error(&guess, &truth);
        assert!(
            rot0 > 3.0 && trans0 > 0.04,
            "the guess is really off: {rot0}° {trans0} m"
        );
        let result = refine_icp(&ref_, &src, &guess, &RefineConfig::default()).unwrap();
        let (rot, trans) = error(&result.ref_from_src, &truth);
        assert!(rot < 0.2 && trans < 0.005, "refined to {rot}° {trans} m");
        assert!(result.reliable, "{:?}", result.warnings);
        assert_eq!(result.method, "icp");
        assert!(result.timings_ms.contains_key("icp"));

        // Half a metre and 60° off: ICP stays in a wrong basin, and the checks say so.
        let far = Isometry3::from_parts(
            Translation3::new(0.5, 0.4, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 1.0),
        ) * truth;
        let wrong = refine_icp(&ref_, &src, &far, &RefineConfig::default()).unwrap();
        let (rot, trans) = error(&wrong.ref_from_src, &truth);
        assert!(
            rot > 10.0 || trans > 0.1,
            "a far guess should not reach the truth: {rot}° {trans} m"
        );
        assert!(!wrong.reliable);
    }

    #[test]
    fn bad_guesses_and_settings_are_typed_errors() {
        let cloud = corner();
        let mut nan = Isometry3::identity();
        nan.translation.vector.x = f64::NAN;
        assert!(matches!(
            refine_icp(&cloud, &cloud, &nan, &RefineConfig::default()),
            Err(RegistrationError::NonFinite { .. })
        ));
        let config = RefineConfig {
            icp_distance_factors: vec![],
            ..RefineConfig::default()
        };
        assert!(matches!(
            refine_icp(&cloud, &cloud, &Isometry3::identity(), &config),
            Err(RegistrationError::InvalidConfig {
                field: "icp_distance_factors",
                ..
            })
        ));
        let config = RefineConfig {
            voxel_size: VoxelSize::Fixed(-1.0),
            ..RefineConfig::default()
        };
        assert!(matches!(
            refine_icp(&cloud, &cloud, &Isometry3::identity(), &config),
            Err(RegistrationError::InvalidConfig {
                field: "voxel_size",
                ..
            })
        ));
        let empty = PointCloud::from_points(vec![]);
        assert!(
            refine_icp(
                &empty,
                &cloud,
                &Isometry3::identity(),
                &RefineConfig::default()
            )
            .is_err()
        );
    }
}
