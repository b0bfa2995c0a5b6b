//! Model configuration: one TOML file per model, with the section and key names of the
//! official experiment configs (reference §1.2): `backbone.*`, `geotransformer.*`,
//! `coarse_matching.*`, `fine_matching.*`, `model.*`, `epn.*`, plus `neighbors.*` (the
//! calibrated neighbour limits, which the official code computes at run time), `pose.*`
//! (LGR or RANSAC at inference) and `loss.*` (the official `coarse_loss.*`, `fine_loss.*` and
//! `loss.*` training keys in one section).
//!
//! The shipped files are `configs/*.toml` in the repository; [`Se3etConfig`] has a constructor
//! for each, and a test keeps the two identical.

use std::path::Path;

use se3et_cloud::pyramid::PyramidConfig;
use serde::{Deserialize, Serialize};

use crate::ModelError;
use crate::backbone::{BackboneConfig, WeightParametrization};
use crate::loss::LossConfig;
use crate::matching::{CoarseMatchingConfig, FineMatchingConfig};
use crate::transformer::{BlockKind, PositiveMap, TransformerConfig};

/// `model.*`: patch and Sinkhorn settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelSection {
    /// Radius of the GT patch overlap (metres; 0.05, KITTI 0.6). Training and evaluation only.
    pub ground_truth_matching_radius: f32,
    /// Points per patch `K` (64, KITTI 128).
    pub num_points_in_patch: usize,
    /// Sinkhorn iterations of the optimal transport (100).
    pub num_sinkhorn_iterations: usize,
}

impl Default for ModelSection {
    fn default() -> Self {
        Self {
            ground_truth_matching_radius: 0.05,
            num_points_in_patch: 64,
            num_sinkhorn_iterations: 100,
        }
    }
}

/// `epn.*`: the E2PN group settings that matter. Only the official values are implemented
/// (octahedral quotient: 6 anchors, C4 stabiliser, 15 kernel points); others are rejected.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EpnSection {
    /// Anchors `A` (6).
    pub kanchor: usize,
    /// Stabiliser order (4).
    pub quotient_factor: usize,
    /// Kernel points (15).
    pub num_kernel_points: usize,
}

impl Default for EpnSection {
    fn default() -> Self {
        Self {
            kanchor: 6,
            quotient_factor: 4,
            num_kernel_points: 15,
        }
    }
}

/// `neighbors.*`: the stack-mode pyramid settings that are not in `backbone.*`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NeighborSection {
    /// Neighbour limit per stage (the official code calibrates them at run time: 80th percentile
    /// of the neighbour counts on the training set; 3DMatch demo value `[38, 36, 36, 38]`).
    pub neighbor_limits: Vec<usize>,
    /// Cap on the last-stage points per cloud (2000; SE3ET addition).
    pub last_stage_max_points: Option<usize>,
}

impl Default for NeighborSection {
    fn default() -> Self {
        Self {
            neighbor_limits: vec![38, 36, 36, 38],
            last_stage_max_points: Some(2000),
        }
    }
}

/// How the final pose is estimated from the fine correspondences.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum PoseEstimator {
    /// Local-to-global registration (the official default, `--method=lgr`).
    #[default]
    Lgr,
    /// Correspondence RANSAC on the top-N correspondences (`--method=ransac --num_corr=N`).
    Ransac,
}

/// `pose.*`: the pose estimator at inference.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PoseSection {
    /// LGR or RANSAC.
    pub estimator: PoseEstimator,
    /// RANSAC: how many top-scoring correspondences to use (official sweep 250..5000).
    pub ransac_num_correspondences: usize,
    /// RANSAC inlier distance, metres (0.05; KITTI 0.3).
    pub ransac_distance_threshold: f64,
    /// RANSAC sample size (3; KITTI 4).
    pub ransac_n: usize,
    /// RANSAC iterations (50 000).
    pub ransac_max_iterations: usize,
    /// RANSAC seed.
    pub ransac_seed: u64,
}

impl Default for PoseSection {
    fn default() -> Self {
        Self {
            estimator: PoseEstimator::Lgr,
            ransac_num_correspondences: 5000,
            ransac_distance_threshold: 0.05,
            ransac_n: 3,
            ransac_max_iterations: 50_000,
            ransac_seed: 7351,
        }
    }
}

/// The whole model: what `configs/<name>.toml` holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Se3etConfig {
    /// Model name (e.g. `se3et_i_3dmatch`), for logs and weight metadata.
    #[serde(default)]
    pub name: String,
    /// The E2PN backbone.
    pub backbone: BackboneConfig,
    /// The equivariant transformer.
    pub geotransformer: TransformerConfig,
    /// Superpoint matching.
    #[serde(default)]
    pub coarse_matching: CoarseMatchingConfig,
    /// Fine matching and LGR.
    #[serde(default)]
    pub fine_matching: FineMatchingConfig,
    /// Patches and optimal transport.
    #[serde(default)]
    pub model: ModelSection,
    /// E2PN group settings.
    #[serde(default)]
    pub epn: EpnSection,
    /// Neighbour limits and the last-stage cap.
    #[serde(default)]
    pub neighbors: NeighborSection,
    /// Pose estimator.
    #[serde(default)]
    pub pose: PoseSection,
    /// Training losses (official `coarse_loss.*`, `fine_loss.*`, `loss.*`).
    #[serde(default)]
    pub loss: LossConfig,
}

impl Se3etConfig {
    /// SE3ET-I on 3DMatch (`experiments/se3eti.3dmatch/config.py`), with the exactly equivariant
    /// weight tying; [`Self::with_reference_weights`] gives the official weight layout.
    pub fn se3et_i_3dmatch() -> Self {
        Self {
            name: "se3et_i_3dmatch".into(),
            backbone: BackboneConfig::se3et_3dmatch(),
            geotransformer: TransformerConfig {
                attn_r_positive: PositiveMap::Softplus,
                ..TransformerConfig::se3et_i_3dmatch()
            },
            coarse_matching: CoarseMatchingConfig::default(),
            fine_matching: FineMatchingConfig::default(),
            model: ModelSection::default(),
            epn: EpnSection::default(),
            neighbors: NeighborSection::default(),
            pose: PoseSection::default(),
            loss: LossConfig::default(),
        }
    }

    /// The same model with the official `(6, 6, Cin, Cout)` convolution weight layout
    /// (`backbone.parametrization = "reference"`): loads official checkpoints and matches the
    /// official parameter counts, but is exactly equivariant only in its first layer (reference §3.4).
    pub fn with_reference_weights(mut self) -> Self {
        self.backbone.parametrization = WeightParametrization::Reference;
        self
    }

    /// SE3ET-E on 3DMatch (`experiments/se3ete.3dmatch/config.py`; `attn_r_positive` unset
    /// there, so the `GeometricTransformer` default `sq` applies).
    pub fn se3et_e_3dmatch() -> Self {
        Self {
            name: "se3et_e_3dmatch".into(),
            geotransformer: TransformerConfig {
                attn_r_positive: PositiveMap::Square,
                ..TransformerConfig::se3et_e_3dmatch()
            },
            ..Self::se3et_i_3dmatch()
        }
    }

    /// SE3ET-I2 on 3DMatch: half widths (backbone 1/32/128, GN 16; transformer 512/128/128).
    pub fn se3et_i2_3dmatch() -> Self {
        let base = Self::se3et_i_3dmatch();
        Self {
            name: "se3et_i2_3dmatch".into(),
            backbone: BackboneConfig::se3et2_3dmatch(),
            geotransformer: TransformerConfig {
                input_dim: 512,
                hidden_dim: 128,
                output_dim: 128,
                ..base.geotransformer.clone()
            },
            ..base
        }
    }

    /// SE3ET-E2 on 3DMatch: the E block list at half widths.
    pub fn se3et_e2_3dmatch() -> Self {
        let e = Self::se3et_e_3dmatch();
        Self {
            name: "se3et_e2_3dmatch".into(),
            geotransformer: TransformerConfig {
                blocks: e.geotransformer.blocks.clone(),
                n_level_equiv: 2,
                attn_r_positive: PositiveMap::Square,
                ..Self::se3et_i2_3dmatch().geotransformer
            },
            ..Self::se3et_i2_3dmatch()
        }
    }

    /// SE3ET-I on KITTI (`experiments/se3eti.kitti/config.py`): 5 stages, voxel 0.3 m,
    /// transformer 2048/128/256, sigma_d 4.8 m, 128-point patches, top-2, LGR radius 0.6 m.
    ///
    /// The official neighbour limits are calibrated at run time and not published; these are
    /// the limits the reference measurements used for the KITTI model (reference §9).
    pub fn se3et_i_kitti() -> Self {
        let base = Self::se3et_i_3dmatch();
        Self {
            name: "se3et_i_kitti".into(),
            backbone: BackboneConfig::se3et_kitti(),
            geotransformer: TransformerConfig {
                input_dim: 2048,
                hidden_dim: 128,
                output_dim: 256,
                sigma_d: 4.8,
                ..base.geotransformer.clone()
            },
            fine_matching: FineMatchingConfig {
                topk: 2,
                acceptance_radius: 0.6,
                ..FineMatchingConfig::default()
            },
            model: ModelSection {
                ground_truth_matching_radius: 0.6,
                num_points_in_patch: 128,
                num_sinkhorn_iterations: 100,
            },
            neighbors: NeighborSection {
                neighbor_limits: vec![38, 36, 36, 38, 38],
                last_stage_max_points: Some(2000),
            },
            pose: PoseSection {
                ransac_distance_threshold: 0.3,
                ransac_n: 4,
                ..PoseSection::default()
            },
            loss: LossConfig::kitti(),
            ..base
        }
    }

    /// A tiny model for tests (`configs/tiny.toml`): 4 stages of widths 8..64, a 2-block I
    /// transformer of width 16, 16-point patches, 32 coarse pairs, 20 Sinkhorn iterations.
    pub fn tiny() -> Self {
        let base = Self::se3et_i_3dmatch();
        Self {
            name: "tiny".into(),
            backbone: BackboneConfig {
                group_norm: 2,
                init_dim: 8,
                output_dim: 16,
                ..base.backbone.clone()
            },
            geotransformer: TransformerConfig {
                input_dim: 128,
                hidden_dim: 16,
                output_dim: 16,
                num_heads: 4,
                blocks: vec![BlockKind::SelfEq, BlockKind::Cross],
                ..base.geotransformer.clone()
            },
            coarse_matching: CoarseMatchingConfig {
                num_correspondences: 32,
                ..CoarseMatchingConfig::default()
            },
            model: ModelSection {
                num_points_in_patch: 16,
                num_sinkhorn_iterations: 20,
                ..ModelSection::default()
            },
            ..base
        }
    }

    /// The built-in config called `name` (`se3et_i_3dmatch`, `se3et_e_3dmatch`,
    /// `se3et_i2_3dmatch`, `se3et_e2_3dmatch`, `se3et_i_kitti`, `tiny`).
    pub fn builtin(name: &str) -> Option<Self> {
        match name {
            "se3et_i_3dmatch" => Some(Self::se3et_i_3dmatch()),
            "se3et_e_3dmatch" => Some(Self::se3et_e_3dmatch()),
            "se3et_i2_3dmatch" => Some(Self::se3et_i2_3dmatch()),
            "se3et_e2_3dmatch" => Some(Self::se3et_e2_3dmatch()),
            "se3et_i_kitti" => Some(Self::se3et_i_kitti()),
            "tiny" => Some(Self::tiny()),
            _ => None,
        }
    }

    /// Parses and validates TOML text; `source` names it in errors.
    ///
    /// # Errors
    /// [`ModelError::ConfigFile`] for TOML/unknown-key errors, [`ModelError::Config`] from
    /// [`Se3etConfig::validate`].
    pub fn from_toml_str(text: &str, source: &Path) -> Result<Self, ModelError> {
        let config: Self = toml::from_str(text).map_err(|error| ModelError::ConfigFile {
            path: source.to_path_buf(),
            message: error.to_string(),
        })?;
        config.validate().map_err(|error| ModelError::ConfigFile {
            path: source.to_path_buf(),
            message: error.to_string(),
        })?;
        Ok(config)
    }

    /// Reads, parses and validates a TOML config file.
    ///
    /// # Errors
    /// [`ModelError::Io`] if the file cannot be read, otherwise as [`Se3etConfig::from_toml_str`].
    pub fn from_file(path: &Path) -> Result<Self, ModelError> {
        let text = std::fs::read_to_string(path).map_err(|source| ModelError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_toml_str(&text, path)
    }

    /// The config as TOML.
    ///
    /// # Errors
    /// [`ModelError::Config`] if serialisation fails.
    pub fn to_toml_string(&self) -> Result<String, ModelError> {
        toml::to_string(self).map_err(|error| ModelError::Config(error.to_string()))
    }

    /// Checks every section and their consistency, once, with errors naming the key.
    ///
    /// # Errors
    /// [`ModelError::Config`].
    pub fn validate(&self) -> Result<(), ModelError> {
        let bad = |message: String| Err(ModelError::Config(message));
        self.backbone.validate()?;
        self.geotransformer.validate()?;
        self.loss.validate()?;
        let epn = &self.epn;
        if (epn.kanchor, epn.quotient_factor, epn.num_kernel_points) != (6, 4, 15) {
            return bad(format!(
                "epn: only the octahedral quotient (kanchor 6, quotient_factor 4, num_kernel_points 15) is \
                 implemented, got ({}, {}, {})",
                epn.kanchor, epn.quotient_factor, epn.num_kernel_points
            ));
        }
        let limits = &self.neighbors.neighbor_limits;
        if limits.len() != self.backbone.num_stages {
            return bad(format!(
                "neighbors.neighbor_limits has {} entries but backbone.num_stages = {}",
                limits.len(),
                self.backbone.num_stages
            ));
        }
        let coarse_dim = self.backbone.stage_dim(self.backbone.num_stages - 1);
        if self.geotransformer.input_dim != coarse_dim {
            return bad(format!(
                "geotransformer.input_dim = {} but the backbone's coarse features have width {coarse_dim} \
                 (backbone.init_dim {} x 2^{})",
                self.geotransformer.input_dim, self.backbone.init_dim, self.backbone.num_stages
            ));
        }
        if let Some(stage) = limits.iter().position(|&l| l == 0) {
            return bad(format!(
                "neighbors.neighbor_limits[{stage}] must be positive"
            ));
        }
        if self.neighbors.last_stage_max_points == Some(0) {
            return bad("neighbors.last_stage_max_points must be positive (or absent)".into());
        }
        if self.model.num_points_in_patch == 0 {
            return bad("model.num_points_in_patch must be positive".into());
        }
        if self.model.num_sinkhorn_iterations == 0 {
            return bad("model.num_sinkhorn_iterations must be positive".into());
        }
        if self.coarse_matching.num_correspondences == 0 {
            return bad("coarse_matching.num_correspondences must be positive".into());
        }
        let fine = &self.fine_matching;
        if fine.topk == 0 || fine.topk > self.model.num_points_in_patch {
            return bad(format!(
                "fine_matching.topk = {} must be in 1..=model.num_points_in_patch ({})",
                fine.topk, self.model.num_points_in_patch
            ));
        }
        if !(fine.acceptance_radius.is_finite() && fine.acceptance_radius > 0.0) {
            return bad(format!(
                "fine_matching.acceptance_radius = {} must be positive",
                fine.acceptance_radius
            ));
        }
        if !(0.0..1.0).contains(&fine.confidence_threshold) {
            return bad(format!(
                "fine_matching.confidence_threshold = {} must be in [0, 1)",
                fine.confidence_threshold
            ));
        }
        if fine.num_refinement_steps == 0 {
            return bad("fine_matching.num_refinement_steps must be positive".into());
        }
        if fine.use_dustbin || fine.use_global_score {
            return bad(
                "fine_matching.use_dustbin / use_global_score = true are not implemented (every official config has them off)"
                    .into(),
            );
        }
        let pose = &self.pose;
        if pose.estimator == PoseEstimator::Ransac
            && (pose.ransac_n < 3
                || pose.ransac_max_iterations == 0
                || pose.ransac_num_correspondences < pose.ransac_n
                || pose.ransac_distance_threshold.is_nan()
                || pose.ransac_distance_threshold <= 0.0)
        {
            return bad(format!(
                "pose: RANSAC needs ransac_n >= 3, ransac_num_correspondences >= ransac_n, positive \
                 iterations and distance (got n {}, top-N {}, iterations {}, distance {})",
                pose.ransac_n,
                pose.ransac_num_correspondences,
                pose.ransac_max_iterations,
                pose.ransac_distance_threshold
            ));
        }
        Ok(())
    }

    /// The neighbour-pyramid settings for `se3et_cloud::pyramid::build_pyramid`.
    pub fn pyramid_config(&self) -> PyramidConfig {
        PyramidConfig {
            num_stages: self.backbone.num_stages,
            init_voxel_size_m: self.backbone.init_voxel_size as f32,
            init_radius_m: self.backbone.init_radius as f32,
            neighbor_limits: self.neighbors.neighbor_limits.clone(),
            last_stage_max_points: self.neighbors.last_stage_max_points,
            ..PyramidConfig::default()
        }
    }
}
