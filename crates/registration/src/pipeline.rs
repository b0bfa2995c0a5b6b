//! The global FPFH pipeline (the Open3D global-registration tutorial, with our own stages):
//!
//! 0. the voxel size, from the clouds unless given ([`crate::scale`]; 5 cm on 3DMatch fragments);
//! 1. voxel-subsample both clouds;
//! 2. estimate normals (hybrid search, 2 voxels, 30 neighbours), oriented towards the origin;
//! 3. FPFH (hybrid search, 5 voxels, 100 neighbours);
//! 4. mutual nearest neighbours in feature space;
//! 5. correspondence RANSAC (1.5 voxels, edge-length and distance checkers, 100k iterations,
//!    confidence 0.999);
//! 6. point-to-plane ICP on the subsampled clouds (0.4 voxels);
//! 7. the plausibility checks on the input clouds ([`crate::plausibility`]).
//!
//! The result is a [`RegistrationResult`], the struct every registration method returns.

use std::collections::BTreeMap;
use std::time::Instant;

use nalgebra::{Isometry3, Point3};
use serde::{Deserialize, Serialize};

use se3et_cloud::PointCloud;
use se3et_cloud::neighbors::KdTree;
use se3et_cloud::voxel::{VoxelMode, voxel_subsample_points};

use crate::RegistrationError;
use crate::fpfh::{FpfhConfig, compute_fpfh};
use crate::icp::{Icp, IcpConfig, IcpMethod};
use crate::matching::{MatchConfig, match_features};
use crate::normals::{
    NeighborSearch, NormalConfig, NormalOrientation, check_points, estimate_normals,
};
use crate::plausibility::{Plausibility, PlausibilityConfig, check_plausibility};
use crate::ransac::{CorrespondenceRansac, RansacConfig};
use crate::scale::{AutoVoxelConfig, VoxelChoice, choose_voxel_size, measure_cloud};

/// The outcome of a registration, whatever the method (FPFH pipeline or the SE3ET network).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegistrationResult {
    /// The estimate, `p_ref = ref_from_src · p_src`; serialised as 4 rows of 4.
    #[serde(with = "crate::pose_rows::isometry_rows")]
    pub ref_from_src: Isometry3<f64>,
    /// The method that produced it (`"fpfh"`, `"se3et"`).
    pub method: String,
    /// Number of putative correspondences given to the robust estimator.
    pub num_correspondences: usize,
    /// Share of those correspondences with residual below the inlier threshold under `ref_from_src`.
    pub inlier_ratio: f64,
    /// Wall-clock milliseconds per stage, plus `"total"`.
    pub timings_ms: BTreeMap<String, f64>,
    /// False when the estimate should not be trusted (see `warnings`).
    pub reliable: bool,
    /// Why the result may be unreliable, or what the pipeline had to work around.
    pub warnings: Vec<String>,
    /// Share of src points with a ref point within the inlier threshold under `ref_from_src`
    /// (Open3D's `fitness`); for the FPFH pipeline that of [`Plausibility`], on the input clouds
    /// at a threshold tied to their point spacing.
    pub fitness: f64,
    /// RMSE of those nearest-neighbour distances, metres (Open3D's `inlier_rmse`).
    pub inlier_rmse_m: f64,
    /// The voxel size the method worked at, in the input's units (metres for metric clouds, as
    /// the name says; millimetres for a scan in millimetres) (FPFH: its voxel; SE3ET: the model's
    /// first voxel divided by `scale_factor`).
    #[serde(default)]
    pub voxel_size_m: f64,
    /// Where `voxel_size_m` came from.
    #[serde(default)]
    pub voxel_size_source: VoxelSource,
    /// The factor the input coordinates were multiplied by before the method ran (1 when not
    /// rescaled); `ref_from_src` is mapped back to the input's units.
    #[serde(default = "unit_scale")]
    pub scale_factor: f64,
    /// The plausibility checks behind `reliable` (FPFH pipeline).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plausibility: Option<Plausibility>,
    /// The putative correspondences as points (for IR/FMR against a ground truth); not
    /// serialised, `None` when the method does not expose them.
    #[serde(skip)]
    pub correspondences: Option<CorrespondencePoints>,
    /// The candidate poses a method chose among, each with its source and verification (the
    /// `auto` method); empty for a method with one estimate.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub hypotheses: Vec<crate::verify::Hypothesis>,
}

fn unit_scale() -> f64 {
    1.0
}

/// Where a result's voxel size came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VoxelSource {
    /// Chosen from the clouds ([`crate::scale`]).
    #[default]
    Auto,
    /// Given by the user.
    User,
    /// The model's configuration (SE3ET), after rescaling the input.
    Model,
}

impl VoxelSource {
    /// The name used in results: `auto`, `user` or `model`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Auto => "auto",
            Self::User => "user",
            Self::Model => "model",
        }
    }
}

/// The voxel size of the FPFH pipeline: chosen from the clouds, or given in metres.
///
/// Serialised as `"auto"` or a number of metres.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(try_from = "VoxelSizeRepr", into = "VoxelSizeRepr")]
pub enum VoxelSize {
    /// Chosen from both clouds by [`choose_voxel_size`].
    #[default]
    Auto,
    /// This many metres.
    Fixed(f32),
}

#[derive(Serialize, Deserialize)]
#[serde(untagged)]
enum VoxelSizeRepr {
    Metres(f32),
    Word(String),
}

impl TryFrom<VoxelSizeRepr> for VoxelSize {
    type Error = String;

    fn try_from(repr: VoxelSizeRepr) -> Result<Self, String> {
        match repr {
            VoxelSizeRepr::Metres(m) => Ok(Self::Fixed(m)),
            VoxelSizeRepr::Word(w) if w == "auto" => Ok(Self::Auto),
            VoxelSizeRepr::Word(w) => {
                Err(format!("voxel size must be \"auto\" or metres, got `{w}`"))
            }
        }
    }
}

impl From<VoxelSize> for VoxelSizeRepr {
    fn from(v: VoxelSize) -> Self {
        match v {
            VoxelSize::Auto => Self::Word("auto".into()),
            VoxelSize::Fixed(m) => Self::Metres(m),
        }
    }
}

impl std::str::FromStr for VoxelSize {
    type Err = String;

    /// `auto` or a positive number of metres.
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "auto" {
            return Ok(Self::Auto);
        }
        match s.parse::<f32>() {
            Ok(m) if m.is_finite() && m > 0.0 => Ok(Self::Fixed(m)),
            _ => Err(format!(
                "expected `auto` or a positive number of metres, got `{s}`"
            )),
        }
    }
}

impl std::fmt::Display for VoxelSize {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Auto => f.write_str("auto"),
            Self::Fixed(m) => write!(f, "{m}"),
        }
    }
}

/// Putative correspondences as point pairs: row `i` of both is one correspondence.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CorrespondencePoints {
    /// Reference side, in the ref frame.
    pub ref_points: Vec<[f32; 3]>,
    /// Source side, in the src frame.
    pub src_points: Vec<[f32; 3]>,
}

impl CorrespondencePoints {
    /// Each correspondence as `[ref_index, src_index]`: the nearest point of `ref_cloud` to its
    /// ref side and of `src_cloud` to its src side (smallest index on a tie). The methods match
    /// subsampled points (voxel centroids, the network's points), so an index names the input
    /// point nearest a matched point. Open3D's `correspondence_set` holds `[source, target]`,
    /// the columns swapped.
    ///
    /// # Errors
    /// [`RegistrationError::TooFewPoints`] when there are correspondences but a cloud is empty;
    /// [`RegistrationError::Index`] when a cloud has a non-finite point.
    pub fn nearest_indices(
        &self,
        ref_cloud: &[[f32; 3]],
        src_cloud: &[[f32; 3]],
    ) -> Result<Vec<[usize; 2]>, RegistrationError> {
        if self.ref_points.is_empty() {
            return Ok(Vec::new());
        }
        let nearest = |cloud: &[[f32; 3]], what, queries: &[[f32; 3]]| {
            if cloud.is_empty() {
                return Err(RegistrationError::TooFewPoints {
                    what,
                    got: 0,
                    need: 1,
                });
            }
            let tree = KdTree::new(cloud).map_err(|e| RegistrationError::Index {
                reason: format!("{what}: {e}"),
            })?;
            Ok(queries
                .iter()
                .map(|q| tree.nearest(q).map_or(0, |n| n.index))
                .collect::<Vec<_>>())
        };
        let refs = nearest(ref_cloud, "ref cloud", &self.ref_points)?;
        let srcs = nearest(src_cloud, "src cloud", &self.src_points)?;
        Ok(refs.into_iter().zip(srcs).map(|(r, s)| [r, s]).collect())
    }
}

/// When a pipeline result is flagged unreliable (besides [`PlausibilityConfig`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ReliabilityConfig {
    /// Fewest RANSAC inliers for a trusted estimate. Default 12.
    pub min_inliers: usize,
    /// Fewest points of a subsampled cloud: fewer means the voxel is too coarse for the cloud.
    /// Default 100.
    pub min_subsampled_points: usize,
}

impl Default for ReliabilityConfig {
    fn default() -> Self {
        Self {
            min_inliers: 12,
            min_subsampled_points: 100,
        }
    }
}

/// Settings of [`register_fpfh`]; radii and thresholds are multiples of the voxel size.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct FpfhPipelineConfig {
    /// Voxel size: `auto` (default, chosen from both clouds by `auto_voxel`) or metres (3DMatch:
    /// 0.05, what auto chooses on its fragments).
    pub voxel_size: VoxelSize,
    /// How the automatic voxel size is chosen.
    pub auto_voxel: AutoVoxelConfig,
    /// Voxel rule. Default: centroid, as Open3D's `voxel_down_sample`.
    pub voxel_mode: VoxelMode,
    /// Normal search radius, in voxels (default 2).
    pub normal_radius_factor: f64,
    /// Normal search neighbour cap (default 30).
    pub normal_max_nn: usize,
    /// Normal orientation (default: towards the origin, the sensor of a 3DMatch fragment).
    pub normal_orientation: NormalOrientation,
    /// FPFH search radius, in voxels (default 5).
    pub feature_radius_factor: f64,
    /// FPFH search neighbour cap (default 100).
    pub feature_max_nn: usize,
    /// RANSAC inlier threshold, in voxels (default 1.5); also the threshold of `inlier_ratio`.
    pub distance_threshold_factor: f64,
    /// Feature matching (default: mutual, KD-tree, one-way fallback below 9 mutual pairs).
    pub matching: MatchConfig,
    /// Correspondence RANSAC. Its `distance_threshold_m` and `seed` are replaced by
    /// `distance_threshold_factor` × the voxel size and `seed`. Default: the Open3D tutorial's
    /// 3 points, 100,000 iterations, confidence 0.999, edge-length checker 0.9, distance checker.
    pub ransac: RansacConfig,
    /// Refine with point-to-plane ICP on the subsampled clouds (default true).
    pub icp_refine: bool,
    /// ICP correspondence distance, in voxels (default 0.4, the Open3D tutorial).
    pub icp_distance_factor: f64,
    /// ICP iteration cap (default 30).
    pub icp_max_iterations: usize,
    /// Seed of every random choice (RANSAC sampling).
    pub seed: u64,
    /// When the result is flagged unreliable.
    pub reliability: ReliabilityConfig,
    /// The plausibility checks on the input clouds.
    pub plausibility: PlausibilityConfig,
}

impl Default for FpfhPipelineConfig {
    fn default() -> Self {
        Self {
            voxel_size: VoxelSize::Auto,
            auto_voxel: AutoVoxelConfig::default(),
            voxel_mode: VoxelMode::Centroid,
            normal_radius_factor: 2.0,
            normal_max_nn: 30,
            normal_orientation: NormalOrientation::default(),
            feature_radius_factor: 5.0,
            feature_max_nn: 100,
            distance_threshold_factor: 1.5,
            matching: MatchConfig::default(),
            ransac: RansacConfig {
                max_iterations: 100_000,
                confidence: Some(0.999),
                edge_length_checker: Some(0.9),
                distance_checker: true,
                ..RansacConfig::three_d_match()
            },
            icp_refine: true,
            icp_distance_factor: 0.4,
            icp_max_iterations: 30,
            seed: 0,
            reliability: ReliabilityConfig::default(),
            plausibility: PlausibilityConfig::default(),
        }
    }
}

impl FpfhPipelineConfig {
    /// Steps 0–2 of the pipeline as [`prepare_clouds`] runs them.
    #[must_use]
    pub fn preparation(&self) -> CloudPreparation {
        CloudPreparation {
            voxel_size: self.voxel_size,
            auto_voxel: self.auto_voxel,
            voxel_mode: self.voxel_mode,
            normal_radius_factor: self.normal_radius_factor,
            normal_max_nn: self.normal_max_nn,
            normal_orientation: self.normal_orientation,
            min_input_points: self.reliability.min_inliers,
            min_points: self.ransac.ransac_n,
            min_subsampled_points: self.reliability.min_subsampled_points,
        }
    }

    fn validate(&self) -> Result<(), RegistrationError> {
        let invalid = |field, value: f64| {
            Err(RegistrationError::InvalidConfig {
                field,
                reason: format!("must be finite and > 0, got {value}"),
            })
        };
        let positive = |v: f64| v.is_finite() && v > 0.0;
        for (field, value) in [
            ("normal_radius_factor", self.normal_radius_factor),
            ("feature_radius_factor", self.feature_radius_factor),
            ("distance_threshold_factor", self.distance_threshold_factor),
            ("icp_distance_factor", self.icp_distance_factor),
        ] {
            if !positive(value) {
                return invalid(field, value);
            }
        }
        Ok(())
    }
}

/// Stage timer that fills `timings_ms`.
pub(crate) struct Stopwatch {
    start: Instant,
    last: Instant,
    timings_ms: BTreeMap<String, f64>,
}

impl Stopwatch {
    pub(crate) fn new() -> Self {
        let now = Instant::now();
        Self {
            start: now,
            last: now,
            timings_ms: BTreeMap::new(),
        }
    }

    pub(crate) fn lap(&mut self, stage: &str) {
        let now = Instant::now();
        self.timings_ms
            .insert(stage.to_string(), (now - self.last).as_secs_f64() * 1e3);
        self.last = now;
    }

    pub(crate) fn finish(mut self) -> BTreeMap<String, f64> {
        self.timings_ms
            .insert("total".into(), self.start.elapsed().as_secs_f64() * 1e3);
        self.timings_ms
    }
}

/// Registers `src` onto `ref_` with the global FPFH pipeline.
///
/// Returns a result with `reliable: false` and warnings when RANSAC found too few inliers, the
/// voxel is too coarse for the clouds, or the estimate fails a plausibility check
/// ([`crate::plausibility`]); it never returns an identity it did not estimate.
///
/// # Errors
/// [`RegistrationError::EmptyInput`] / [`RegistrationError::NonFinite`] for empty or non-finite
/// clouds, [`RegistrationError::TooFewPoints`] when a subsampled cloud has fewer points than a
/// RANSAC sample, [`RegistrationError::InvalidConfig`] for bad settings,
/// [`RegistrationError::Pipeline`] when a stage fails.
pub fn register_fpfh(
    ref_: &PointCloud,
    src: &PointCloud,
    config: &FpfhPipelineConfig,
) -> Result<RegistrationResult, RegistrationError> {
    Ok(register_fpfh_with_clouds(ref_, src, config)?.0)
}

/// The two clouds as the classical methods work on them: subsampled at one voxel, with normals
/// (the FPFH pipeline, [`crate::refine`], and the `auto` method, which refines and verifies
/// other hypotheses on the same clouds).
#[derive(Debug, Clone, PartialEq)]
pub struct PreparedClouds {
    /// The subsampled ref cloud, `(M, 3)`.
    pub ref_points: Vec<[f32; 3]>,
    /// Its unit normals, `(M, 3)`, oriented as configured.
    pub ref_normals: Vec<[f32; 3]>,
    /// The subsampled src cloud, `(N, 3)`.
    pub src_points: Vec<[f32; 3]>,
    /// Its unit normals, `(N, 3)`.
    pub src_normals: Vec<[f32; 3]>,
    /// The FPFH feature matches, `(C, 2)` as `[src_index, ref_index]`; empty when no features
    /// were matched ([`prepare_clouds`]).
    pub pairs: Vec<[usize; 2]>,
    /// The voxel size, metres.
    pub voxel_size_m: f64,
    /// The point spacing of the input clouds (the larger of the two), metres.
    pub spacing_m: f64,
}

/// How [`prepare_clouds`] subsamples and estimates normals; radii are multiples of the voxel.
#[derive(Debug, Clone, PartialEq)]
pub struct CloudPreparation {
    /// Voxel size: `auto` (chosen from both clouds by `auto_voxel`) or metres.
    pub voxel_size: VoxelSize,
    /// How the automatic voxel size is chosen.
    pub auto_voxel: AutoVoxelConfig,
    /// Voxel rule.
    pub voxel_mode: VoxelMode,
    /// Normal search radius, in voxels.
    pub normal_radius_factor: f64,
    /// Normal search neighbour cap.
    pub normal_max_nn: usize,
    /// Normal orientation.
    pub normal_orientation: NormalOrientation,
    /// Fewest points an input cloud must have (fewer is an error): no answer on fewer points
    /// than a reliable one needs inliers can be trusted.
    pub min_input_points: usize,
    /// Fewest points a subsampled cloud must keep (fewer is an error).
    pub min_points: usize,
    /// Below this many points in a subsampled cloud the voxel is too coarse (a warning, and
    /// the result is not reliable).
    pub min_subsampled_points: usize,
}

/// What [`prepare`] returns besides the clouds.
pub(crate) struct Prepared {
    pub(crate) clouds: PreparedClouds,
    pub(crate) voxel_size_source: VoxelSource,
    pub(crate) coarse_voxel: bool,
    pub(crate) warnings: Vec<String>,
}

/// Subsamples both clouds at one voxel and estimates their normals (steps 0–2 of the FPFH
/// pipeline, which [`crate::refine`] shares).
///
/// # Errors
/// As [`register_fpfh`] for bad clouds, a bad voxel size or too few points.
pub fn prepare_clouds(
    ref_: &PointCloud,
    src: &PointCloud,
    preparation: &CloudPreparation,
) -> Result<PreparedClouds, RegistrationError> {
    Ok(prepare(ref_, src, preparation, &mut Stopwatch::new())?.clouds)
}

pub(crate) fn prepare(
    ref_: &PointCloud,
    src: &PointCloud,
    preparation: &CloudPreparation,
    clock: &mut Stopwatch,
) -> Result<Prepared, RegistrationError> {
    for (cloud, what) in [(ref_, "ref cloud"), (src, "src cloud")] {
        check_points(&cloud.points, what)?;
        if cloud.points.len() < preparation.min_input_points {
            return Err(RegistrationError::TooFewPoints {
                what,
                got: cloud.points.len(),
                need: preparation.min_input_points,
            });
        }
    }
    if let VoxelSize::Fixed(m) = preparation.voxel_size
        && !(m.is_finite() && m > 0.0)
    {
        return Err(RegistrationError::InvalidConfig {
            field: "voxel_size",
            reason: format!("must be finite and > 0, got {m}"),
        });
    }
    let mut warnings = Vec::new();
    if ref_.points == src.points {
        // Not an error (the identity is exact), but never a silent identity.
        warnings.push("ref and src are the same cloud: the estimate is the identity".to_owned());
    }

    // 0. Scale: the voxel size and the point spacing the plausibility checks are tied to.
    let (voxel_size_m, voxel_size_source, ref_scale, src_scale) = match preparation.voxel_size {
        VoxelSize::Auto => {
            let VoxelChoice {
                voxel_size_m,
                ref_scale,
                src_scale,
                ..
            } = choose_voxel_size(&ref_.points, &src.points, &preparation.auto_voxel)?;
            (voxel_size_m, VoxelSource::Auto, ref_scale, src_scale)
        }
        VoxelSize::Fixed(m) => {
            let sample = preparation.auto_voxel.sample_points;
            (
                m,
                VoxelSource::User,
                measure_cloud(&ref_.points, sample, "ref cloud")?,
                measure_cloud(&src.points, sample, "src cloud")?,
            )
        }
    };
    let spacing = ref_scale.spacing_m.max(src_scale.spacing_m);
    let voxel = f64::from(voxel_size_m);
    clock.lap("scale");

    // 1. Voxel subsampling.
    let subsample = |cloud: &PointCloud, what: &'static str| {
        let points = voxel_subsample_points(&cloud.points, voxel_size_m, preparation.voxel_mode)
            .map_err(|e| RegistrationError::Pipeline {
                stage: "voxel",
                reason: format!("{what}: {e}"),
            })?;
        if points.len() < preparation.min_points {
            return Err(RegistrationError::TooFewPoints {
                what,
                got: points.len(),
                need: preparation.min_points,
            });
        }
        Ok(points)
    };
    let ref_points = subsample(ref_, "ref cloud after voxel subsampling")?;
    let src_points = subsample(src, "src cloud after voxel subsampling")?;
    clock.lap("voxel");
    let fewest = ref_points.len().min(src_points.len());
    let coarse_voxel = fewest < preparation.min_subsampled_points;
    if coarse_voxel {
        warnings.push(format!(
            "the voxel ({voxel_size_m} m) is too coarse for these clouds: one keeps only {fewest} \
             points (fewer than {}; extent {:.3} m, point spacing {:.4} m); try --voxel-size auto",
            preparation.min_subsampled_points,
            ref_scale.extent_m.max(src_scale.extent_m),
            spacing
        ));
    }

    // 2. Normals.
    let normal_config = NormalConfig {
        search: NeighborSearch::Hybrid {
            radius_m: preparation.normal_radius_factor * voxel,
            max_nn: preparation.normal_max_nn,
        },
        orientation: preparation.normal_orientation,
    };
    let ref_normals = estimate_normals(&ref_points, &normal_config)?;
    let src_normals = estimate_normals(&src_points, &normal_config)?;
    clock.lap("normals");
    Ok(Prepared {
        clouds: PreparedClouds {
            ref_points,
            ref_normals,
            src_points,
            src_normals,
            pairs: Vec::new(),
            voxel_size_m: voxel,
            spacing_m: spacing,
        },
        voxel_size_source,
        coarse_voxel,
        warnings,
    })
}

/// [`register_fpfh`], also returning its subsampled clouds, normals and matches.
///
/// # Errors
/// As [`register_fpfh`].
pub fn register_fpfh_with_clouds(
    ref_: &PointCloud,
    src: &PointCloud,
    config: &FpfhPipelineConfig,
) -> Result<(RegistrationResult, PreparedClouds), RegistrationError> {
    config.validate()?;
    let mut clock = Stopwatch::new();
    // 0.–2. Scale, voxel subsampling, normals.
    let Prepared {
        clouds,
        voxel_size_source,
        coarse_voxel,
        mut warnings,
    } = prepare(ref_, src, &config.preparation(), &mut clock)?;
    let PreparedClouds {
        ref_points,
        ref_normals,
        src_points,
        src_normals,
        voxel_size_m: voxel,
        spacing_m: spacing,
        ..
    } = clouds;
    let threshold = config.distance_threshold_factor * voxel;

    // 3. FPFH.
    let fpfh_config = FpfhConfig {
        search: NeighborSearch::Hybrid {
            radius_m: config.feature_radius_factor * voxel,
            max_nn: config.feature_max_nn,
        },
    };
    let ref_feats = compute_fpfh(&ref_points, &ref_normals, &fpfh_config)?;
    let src_feats = compute_fpfh(&src_points, &src_normals, &fpfh_config)?;
    clock.lap("fpfh");

    // 4. Mutual matching in feature space.
    let matches = match_features(&ref_feats, &src_feats, &config.matching)?;
    if matches.fell_back_to_one_way {
        warnings.push(format!(
            "fewer than {} mutual feature matches: used the {} one-way matches",
            config.matching.mutual_fallback_below,
            matches.pairs.len()
        ));
    }
    clock.lap("matching");

    // 5. Correspondence RANSAC.
    let ransac = CorrespondenceRansac::new(RansacConfig {
        distance_threshold_m: threshold,
        seed: config.seed,
        ..config.ransac.clone()
    })?;
    let coarse = ransac.run_indexed(&src_points, &ref_points, &matches.pairs)?;
    clock.lap("ransac");
    if coarse.num_inliers < config.reliability.min_inliers {
        warnings.push(format!(
            "RANSAC found {} inliers among {} correspondences (fewer than {}): the clouds may not overlap",
            coarse.num_inliers,
            matches.pairs.len(),
            config.reliability.min_inliers
        ));
    }

    // 6. ICP refinement.
    let mut ref_from_src = coarse.ref_from_src;
    if config.icp_refine && coarse.num_inliers > 0 {
        let icp = Icp::new(IcpConfig {
            max_correspondence_distance_m: config.icp_distance_factor * voxel,
            max_iterations: config.icp_max_iterations,
            method: IcpMethod::PointToPlane,
            ..IcpConfig::default()
        })?;
        match icp.run(&src_points, &ref_points, Some(&ref_normals), &ref_from_src) {
            Ok(refined) => ref_from_src = refined.ref_from_src,
            Err(e) => warnings.push(format!(
                "ICP refinement failed, kept the RANSAC estimate: {e}"
            )),
        }
        clock.lap("icp");
    }

    let inlier_ratio = correspondence_inlier_ratio(
        &ref_points,
        &src_points,
        &matches.pairs,
        &ref_from_src,
        threshold,
    );
    let plausibility = check_plausibility(
        &ref_.points,
        &src.points,
        &ref_from_src,
        spacing,
        &config.plausibility,
    )?;
    clock.lap("plausibility");
    warnings.extend(plausibility.failures.iter().cloned());
    let reliable = coarse.num_inliers >= config.reliability.min_inliers
        && !coarse_voxel
        && plausibility.passed();
    for w in &warnings {
        tracing::warn!("register_fpfh: {w}");
    }
    let correspondences = CorrespondencePoints {
        ref_points: matches.pairs.iter().map(|p| ref_points[p[1]]).collect(),
        src_points: matches.pairs.iter().map(|p| src_points[p[0]]).collect(),
    };
    let result = RegistrationResult {
        ref_from_src,
        method: "fpfh".into(),
        num_correspondences: matches.pairs.len(),
        inlier_ratio,
        timings_ms: clock.finish(),
        reliable,
        warnings,
        fitness: plausibility.fitness,
        inlier_rmse_m: plausibility.inlier_rmse_m,
        voxel_size_m: voxel,
        voxel_size_source,
        scale_factor: 1.0,
        plausibility: Some(plausibility),
        correspondences: Some(correspondences),
        hypotheses: Vec::new(),
    };
    let clouds = PreparedClouds {
        ref_points,
        ref_normals,
        src_points,
        src_normals,
        pairs: matches.pairs,
        voxel_size_m: voxel,
        spacing_m: spacing,
    };
    Ok((result, clouds))
}

fn apply(t: &Isometry3<f64>, p: &[f32; 3]) -> Point3<f64> {
    t * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]))
}

fn to_point(p: &[f32; 3]) -> Point3<f64> {
    Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]))
}

/// Share of `[src, ref]` pairs with `|T src - ref| < threshold`.
fn correspondence_inlier_ratio(
    ref_points: &[[f32; 3]],
    src_points: &[[f32; 3]],
    pairs: &[[usize; 2]],
    ref_from_src: &Isometry3<f64>,
    threshold: f64,
) -> f64 {
    if pairs.is_empty() {
        return 0.0;
    }
    let inliers = pairs
        .iter()
        .filter(|[s, r]| {
            (apply(ref_from_src, &src_points[*s]) - to_point(&ref_points[*r])).norm() < threshold
        })
        .count();
    inliers as f64 / pairs.len() as f64
}
