//! The SE3ET pipeline, step by step as in the paper (Lin, Zhu, Ghaffari, RA-L 2024, §IV;
//! reference §2, §3, §4, §5): pyramid → E2PN backbone → equivariant transformer → superpoint
//! matching → patches → optimal transport → fine matching → LGR (or RANSAC).
//!
//! ```text
//! ref, src ──pyramid──▶ E2PN ──▶ feats_c (N_L, A, C) ──transformer──▶ f_ref, f_src (N, d)
//!                         └────▶ feats_f (N_1, C_f)                       │ superpoint matching
//!                                   │ patches (K nearest points per node) ◀┘
//!                                   └─▶ scores / √C_f ──OT──▶ mutual top-k ──LGR──▶ ref_from_src
//! ```

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::time::Instant;

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Bool, Device, Int, Tensor, TensorData};
use nalgebra::Isometry3;
use se3et_cloud::pyramid::{Pyramid, build_pyramid};

use crate::ModelError;
use crate::backbone::{BackboneInput, BackboneOutput, E2pn};
use crate::config::{PoseEstimator, Se3etConfig};
use crate::loss::{coarse_matching_loss, fine_matching_loss};
use crate::matching::procrustes::transform_point;
use crate::matching::{
    CoarseMatches, FineMatches, LearnableLogOptimalTransport, NodePartition,
    OptimalTransportConfig, PatchPairs, fine_matching_and_lgr, point_to_node_partition,
    superpoint_matching,
};
use crate::profile::span;
use crate::supervision::{NodeCorrespondences, PatchSet, node_correspondences, training_targets};
use crate::transformer::{GeometricTransformer, TransformerInput, TransformerOutput};
use crate::weights::{
    DerivedTable, DerivedValues, LoadReport, load_module_from_bytes, module_to_bytes,
    verify_derived_tables,
};

/// Prefixes of official KITTI modules that exist in its state dict but are never used in the
/// forward pass (reference §8): accepted and ignored on load, not built, not counted.
pub const UNUSED_OFFICIAL_PREFIXES: [&str; 2] = ["rotation_supervision.", "permutation_invariant."];

/// The SE3ET network. Parameter paths are the official state-dict keys.
#[derive(Module, Debug)]
pub struct Se3et {
    /// The E2PN backbone (`backbone.*`).
    pub backbone: E2pn,
    /// The equivariant transformer (`transformer.*`).
    pub transformer: GeometricTransformer,
    /// The learnable optimal transport (`optimal_transport.alpha`).
    pub optimal_transport: LearnableLogOptimalTransport,
    #[module(skip)]
    config: Se3etConfig,
}

/// A stacked ref+src pyramid with the per-stage cloud lengths.
#[derive(Debug, Clone)]
pub struct StackedPyramid {
    /// What the backbone consumes.
    pub input: BackboneInput,
    /// `[num_ref, num_src]` per stage.
    pub lengths: Vec<[usize; 2]>,
}

impl StackedPyramid {
    /// Wraps a pyramid built by `se3et_cloud::pyramid::build_pyramid`.
    ///
    /// # Errors
    /// [`ModelError::InvalidInput`] if its tables do not fit its stages.
    pub fn from_pyramid(pyramid: &Pyramid, device: &Device) -> Result<Self, ModelError> {
        Self::new(
            BackboneInput::from_pyramid(pyramid, device)?,
            pyramid.lengths.clone(),
        )
    }

    /// Checks the lengths against the stages.
    ///
    /// # Errors
    /// [`ModelError::InvalidInput`] if a stage's lengths do not add up to its points or a cloud
    /// is empty at some stage.
    pub fn new(input: BackboneInput, lengths: Vec<[usize; 2]>) -> Result<Self, ModelError> {
        if lengths.len() != input.num_stages() {
            return Err(ModelError::InvalidInput(format!(
                "{} stage lengths for {} stages",
                lengths.len(),
                input.num_stages()
            )));
        }
        for (stage, (l, points)) in lengths.iter().zip(&input.points).enumerate() {
            if l[0] + l[1] != points.len() || l[0] == 0 || l[1] == 0 {
                return Err(ModelError::InvalidInput(format!(
                    "stage {stage}: lengths {l:?} for {} stacked points (both clouds must be non-empty)",
                    points.len()
                )));
            }
        }
        Ok(Self { input, lengths })
    }
}

/// What [`Se3et::forward`] takes.
#[derive(Debug, Clone)]
pub enum Se3etInput {
    /// Two clouds, already voxelised at `backbone.init_voxel_size`; the pyramid is built here.
    Clouds {
        /// The reference cloud.
        ref_points: Vec<[f32; 3]>,
        /// The source cloud.
        src_points: Vec<[f32; 3]>,
    },
    /// A prebuilt stack-mode pyramid (boxed: it is much larger than two point lists).
    Pyramid(Box<StackedPyramid>),
}

/// What [`Se3et::forward`] returns.
#[derive(Debug, Clone)]
pub struct Se3etOutput {
    /// The estimated transform, `p_ref = ref_from_src · p_src`.
    pub ref_from_src: Isometry3<f64>,
    /// The fine correspondences (points and `exp` OT scores) and the LGR diagnostics.
    pub correspondences: FineMatches,
    /// The selected superpoint pairs.
    pub coarse: CoarseMatches,
    /// The pose estimator that produced `ref_from_src`.
    pub estimator: PoseEstimator,
    /// L2-normalised ref superpoint features `(N, d_out)`.
    pub ref_feats_c: Tensor<2>,
    /// L2-normalised src superpoint features `(M, d_out)`.
    pub src_feats_c: Tensor<2>,
    /// OT log assignment with dustbin of the selected patch pairs `(P, K + 1, K + 1)`.
    pub matching_scores: Tensor<3>,
    /// The backbone outputs (stacked ref+src); the per-stage lists only from
    /// [`Se3et::forward_keeping_stages`].
    pub backbone: BackboneOutput,
    /// The transformer outputs (per block).
    pub transformer: TransformerOutput,
    /// `[num_ref, num_src]` per stage.
    pub lengths: Vec<[usize; 2]>,
    /// Milliseconds per stage: `pyramid`, `backbone`, `transformer`, `matching`, `pose`, `total`.
    pub timings_ms: BTreeMap<String, f64>,
}

fn elapsed_ms(start: Instant) -> f64 {
    start.elapsed().as_secs_f64() * 1e3
}

fn int_tensor(values: &[usize], device: &Device) -> Tensor<1, Int> {
    let values: Vec<i64> = values.iter().map(|&v| v as i64).collect();
    let n = values.len();
    Tensor::from_data(TensorData::new(values, [n]), device)
}

fn points_tensor(points: &[[f32; 3]], device: &Device) -> Tensor<2> {
    let n = points.len();
    Tensor::from_data(
        TensorData::new(
            points.iter().flatten().copied().collect::<Vec<f32>>(),
            [n, 3],
        ),
        device,
    )
}

/// L2-normalises rows (`F.normalize(x, p=2, dim=1)`, eps 1e-12).
fn l2_normalize(x: Tensor<2>) -> Tensor<2> {
    let norm = x.clone().powi_scalar(2).sum_dim(1).sqrt().clamp_min(1e-12);
    x / norm
}

/// The patches of the selected pairs on one side: points, validity and gathered features.
struct PatchSide {
    points: Vec<[f32; 3]>,
    valid: Vec<bool>,
    feats: Tensor<3>,
}

fn gather_patches(
    partition: &NodePartition,
    patches: &PatchSet,
    node_indices: &[usize],
    feats_f: Tensor<2>,
) -> PatchSide {
    let k = partition.point_limit;
    let [n, c] = feats_f.dims();
    let device = feats_f.device();
    let mut indices = Vec::with_capacity(node_indices.len() * k);
    let mut points = Vec::with_capacity(node_indices.len() * k);
    let mut valid = Vec::with_capacity(node_indices.len() * k);
    for &node in node_indices {
        let slots = node * k..(node + 1) * k;
        indices.extend_from_slice(&partition.node_knn_indices[slots.clone()]);
        points.extend_from_slice(&patches.knn_points[slots.clone()]);
        valid.extend_from_slice(&patches.knn_valid[slots]);
    }
    // The sentinel index n is the padded zero feature.
    let padded = Tensor::cat(vec![feats_f, Tensor::zeros([1, c], &device)], 0);
    let feats = padded
        .select(0, int_tensor(&indices, &device))
        .reshape([node_indices.len(), k, c]);
    debug_assert!(indices.iter().all(|&i| i <= n));
    PatchSide {
        points,
        valid,
        feats,
    }
}

/// What the network computes before matching: steps 2-5 of the pipeline for one pair.
struct Encoded {
    backbone: BackboneOutput,
    transformer: TransformerOutput,
    /// L2-normalised superpoint features, `(N, d)` and `(M, d)`.
    ref_feats_c: Tensor<2>,
    src_feats_c: Tensor<2>,
    /// Fine (stage-1) features, `(N_f, C_f)` and `(M_f, C_f)`.
    ref_feats_f: Tensor<2>,
    src_feats_f: Tensor<2>,
    ref_partition: NodePartition,
    src_partition: NodePartition,
    ref_patches: PatchSet,
    src_patches: PatchSet,
}

/// The patch pairs of some superpoint pairs and their OT log assignment with the dustbin.
struct PatchAssignment {
    patches: PatchPairs,
    /// `(P, K + 1, K + 1)`.
    log_assignment: Tensor<3>,
}

impl PatchAssignment {
    /// The log assignment without the dustbin, row-major `[P, K, K]` on the host.
    fn host_scores(&self) -> Result<Vec<f32>, ModelError> {
        let k = self.patches.num_points;
        self.log_assignment
            .clone()
            .slice([0..self.patches.num_pairs(), 0..k, 0..k])
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .map_err(|error| ModelError::InvalidInput(format!("OT output: {error:?}")))
    }
}

/// What [`Se3et::forward_train`] returns.
#[derive(Debug, Clone)]
pub struct TrainOutput {
    /// The total loss `w_c·L_c + w_f·L_f`, shape `[1]`, on the model's device; differentiable
    /// on an autodiff device.
    pub loss: Tensor<1>,
    /// The coarse (circle) loss `L_c`.
    pub coarse_loss: f64,
    /// The fine (point-matching) loss `L_f`; 0 when no GT pair passes the overlap threshold.
    pub fine_loss: f64,
    /// Cheap training metrics.
    pub metrics: TrainMetrics,
}

/// Per-pair training metrics (reference §7, official `Evaluator`), computed without gradients.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TrainMetrics {
    /// GT superpoint pairs (overlap > 0).
    pub num_gt_node_pairs: usize,
    /// GT pairs with overlap > `coarse_matching.overlap_threshold` (training target candidates).
    pub num_positive_pairs: usize,
    /// Patch pairs the fine loss used (at most `coarse_matching.num_targets`).
    pub num_target_pairs: usize,
    /// Patch inlier ratio: the share of the test-time superpoint matches (on this pair's
    /// features) that are GT pairs; 0 without matches.
    pub pir: f64,
    /// Inlier ratio: the share of the fine matches (mutual top-k of the OT scores of the target
    /// patch pairs, as LGR selects them) within [`INLIER_RADIUS`] under the GT transform; 0
    /// without matches.
    pub ir: f64,
    /// Number of those fine matches.
    pub num_fine_matches: usize,
}

/// The inlier radius of [`TrainMetrics::ir`] (official `eval.acceptance_radius`, 3DMatch), metres.
pub const INLIER_RADIUS: f64 = 0.1;

/// Materialises every lazily initialised float parameter (see [`Se3et::init`]).
struct DrawParameters;

impl ModuleVisitor for DrawParameters {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        // Dereferencing a lazy parameter runs its initialiser.
        let _: &Tensor<D> = param;
    }
}

impl Se3et {
    /// Builds the network with random weights (seed the device RNG for reproducibility).
    ///
    /// Every parameter is drawn here, not lazily at its first use as burn would: a draw deferred
    /// to the first forward pass would take whatever the shared device RNG holds by then.
    ///
    /// # Errors
    /// [`ModelError::Config`] if the config is invalid.
    pub fn init(config: &Se3etConfig, device: &Device) -> Result<Self, ModelError> {
        config.validate()?;
        let model = Self {
            backbone: config.backbone.init(device)?,
            transformer: config.geotransformer.init(device)?,
            optimal_transport: OptimalTransportConfig {
                num_iterations: config.model.num_sinkhorn_iterations,
                init_alpha: 1.0,
            }
            .init(device),
            config: config.clone(),
        };
        model.visit(&mut DrawParameters);
        Ok(model)
    }

    /// The configuration the network was built from.
    pub fn config(&self) -> &Se3etConfig {
        &self.config
    }

    /// Builds the network and loads official-key safetensors weights from `path`.
    ///
    /// Every parameter must be present with the right shape; every other key must be a frozen
    /// table (checked against the recomputed one) or one of [`UNUSED_OFFICIAL_PREFIXES`].
    ///
    /// # Errors
    /// [`ModelError::Io`], [`ModelError::Safetensors`], [`ModelError::MissingKeys`],
    /// [`ModelError::ShapeMismatch`], [`ModelError::UnexpectedKeys`],
    /// [`ModelError::DerivedTableMismatch`], or [`ModelError::Config`].
    pub fn load(config: &Se3etConfig, path: &Path, device: &Device) -> Result<Self, ModelError> {
        let bytes = std::fs::read(path).map_err(|source| ModelError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::load_bytes(config, bytes, "", path, device)
    }

    /// [`Se3et::load`] from bytes whose keys carry `prefix` (e.g. `"param."` in the fixtures);
    /// `source` names them in errors.
    ///
    /// # Errors
    /// As [`Se3et::load`].
    pub fn load_bytes(
        config: &Se3etConfig,
        bytes: Vec<u8>,
        prefix: &str,
        source: &Path,
        device: &Device,
    ) -> Result<Self, ModelError> {
        let mut model = Self::init(config, device)?;
        let derived = model.derived_tables();
        let prefixed: Vec<DerivedTable> = derived
            .iter()
            .map(|t| DerivedTable {
                key: format!("{prefix}{}", t.key),
                ..t.clone()
            })
            .collect();
        verify_derived_tables(&bytes, &prefixed, source)?;
        let report: LoadReport = load_module_from_bytes(&mut model, bytes, prefix, source)?;
        let derived_keys: std::collections::BTreeSet<&str> =
            derived.iter().map(|t| t.key.as_str()).collect();
        let unexpected: Vec<String> = report
            .unused_keys
            .into_iter()
            .filter(|key| {
                !derived_keys.contains(key.as_str())
                    && !UNUSED_OFFICIAL_PREFIXES.iter().any(|p| key.starts_with(p))
            })
            .collect();
        if !unexpected.is_empty() {
            return Err(ModelError::UnexpectedKeys {
                path: source.to_path_buf(),
                keys: unexpected,
            });
        }
        Ok(model)
    }

    /// Saves the weights as safetensors under the official keys, frozen tables included.
    ///
    /// # Errors
    /// [`ModelError::Safetensors`] or [`ModelError::Io`].
    pub fn save(&self, path: &Path) -> Result<(), ModelError> {
        let bytes = module_to_bytes(
            self,
            &self.derived_tables(),
            &[("format", "pt"), ("model", self.config.name.as_str())],
        )?;
        std::fs::write(path, bytes).map_err(|source| ModelError::Io {
            path: path.to_path_buf(),
            source,
        })
    }

    /// The official frozen, geometry-derived entries, recomputed from the config: per
    /// convolution `kernel_points`, `anchors`, `quotient_anchors`, `kidx_rot`, `ridx_rot`
    /// (reference §3.2–3.3), then the transformer's (`div_term`, `anchors_wignerD`,
    /// `trace_idx_*`, ...).
    pub fn derived_tables(&self) -> Vec<DerivedTable> {
        let mut out = self.backbone.derived_tables("backbone.");
        for table in self.transformer.frozen_tables() {
            let values = if table.key.contains("trace_idx_") {
                DerivedValues::I64(table.values.iter().map(|&v| v as i64).collect())
            } else {
                DerivedValues::F32(table.values.iter().map(|&v| v as f32).collect())
            };
            out.push(DerivedTable {
                key: format!("transformer.{}", table.key),
                shape: table.shape,
                values,
            });
        }
        out
    }

    /// Registers src to ref. The per-stage backbone features are dropped once the decoder has
    /// used them (`backbone.stage_*` and `backbone.decoder` of the output are empty), so they
    /// do not stay in memory through the transformer; [`Self::forward_keeping_stages`] keeps
    /// them.
    ///
    /// # Errors
    /// [`ModelError::Cloud`] if the pyramid cannot be built (empty cloud, non-finite point),
    /// [`ModelError::InvalidInput`] for inconsistent inputs, [`ModelError::Pose`] if no
    /// correspondence survives fine matching.
    pub fn forward(&self, input: Se3etInput, device: &Device) -> Result<Se3etOutput, ModelError> {
        self.forward_with(input, device, false)
    }

    /// [`Self::forward`], with every backbone stage's equivariant and invariant features and
    /// the decoder outputs kept in `backbone` (e.g. to check equivariance per stage).
    ///
    /// # Errors
    /// As [`Self::forward`].
    pub fn forward_keeping_stages(
        &self,
        input: Se3etInput,
        device: &Device,
    ) -> Result<Se3etOutput, ModelError> {
        self.forward_with(input, device, true)
    }

    fn forward_with(
        &self,
        input: Se3etInput,
        device: &Device,
        keep_stages: bool,
    ) -> Result<Se3etOutput, ModelError> {
        let config = &self.config;
        let total = Instant::now();
        let mut timings_ms = BTreeMap::new();

        // 1. Stack-mode neighbour pyramid (reference §2.1).
        let start = Instant::now();
        let pyramid = span("pyramid", || match input {
            Se3etInput::Clouds {
                ref_points,
                src_points,
            } => {
                let pyramid = build_pyramid(&ref_points, &src_points, &config.pyramid_config())?;
                StackedPyramid::from_pyramid(&pyramid, device)
            }
            Se3etInput::Pyramid(pyramid) => Ok(*pyramid),
        })?;
        timings_ms.insert("pyramid".to_string(), elapsed_ms(start));

        // 2-5. Backbone, transformer, patches.
        let encoded = self.encode(&pyramid, keep_stages, &mut timings_ms)?;

        // 6. Superpoint matching: dual-normalised top-N pairs (paper §IV-C, ref §5 step 2).
        let start = Instant::now();
        let coarse = span("coarse matching", || {
            superpoint_matching(
                &encoded.ref_feats_c,
                &encoded.src_feats_c,
                &encoded.ref_partition.node_valid,
                &encoded.src_partition.node_valid,
                &config.coarse_matching,
            )
        })?;
        if coarse.is_empty() {
            return Err(ModelError::Pose(
                "superpoint matching selected no pair (no non-empty patch in a cloud)".into(),
            ));
        }

        // 7-8. Patch scores and optimal transport.
        let (assignment, log_scores) = span("optimal transport", || {
            let assignment =
                self.assign_patches(&encoded, &coarse.ref_indices, &coarse.src_indices);
            let log_scores = assignment.host_scores()?;
            Ok::<_, ModelError>((assignment, log_scores))
        })?;
        *timings_ms.entry("matching".to_string()).or_default() += elapsed_ms(start);

        // 9. Fine matching (mutual top-k) and LGR, or RANSAC on the top-N (ref §5 steps 5-6).
        let start = Instant::now();
        let (correspondences, ref_from_src) = span("pose", || {
            let correspondences =
                fine_matching_and_lgr(&assignment.patches, &log_scores, &config.fine_matching)?;
            let ref_from_src = match config.pose.estimator {
                PoseEstimator::Lgr => correspondences.ref_from_src,
                PoseEstimator::Ransac => crate::matching::ransac::ransac_on_top_correspondences(
                    &correspondences,
                    &config.pose,
                )?,
            };
            Ok::<_, ModelError>((correspondences, ref_from_src))
        })?;
        timings_ms.insert("pose".to_string(), elapsed_ms(start));
        timings_ms.insert("total".to_string(), elapsed_ms(total));
        tracing::debug!(?timings_ms, "se3et forward");

        Ok(Se3etOutput {
            ref_from_src,
            correspondences,
            coarse,
            estimator: config.pose.estimator,
            ref_feats_c: encoded.ref_feats_c,
            src_feats_c: encoded.src_feats_c,
            matching_scores: assignment.log_assignment,
            backbone: encoded.backbone,
            transformer: encoded.transformer,
            lengths: pyramid.lengths,
            timings_ms,
        })
    }

    /// Steps 2-5: backbone, transformer and the point-to-node partition of both clouds, with
    /// their times in `timings_ms` (`backbone`, `transformer`; the partition counts as
    /// `matching`).
    fn encode(
        &self,
        pyramid: &StackedPyramid,
        keep_stages: bool,
        timings_ms: &mut BTreeMap<String, f64>,
    ) -> Result<Encoded, ModelError> {
        if pyramid.input.num_stages() != self.config.backbone.num_stages {
            return Err(ModelError::InvalidInput(format!(
                "the pyramid has {} stages, the model {}",
                pyramid.input.num_stages(),
                self.config.backbone.num_stages
            )));
        }
        // 2. E2PN backbone: equivariant coarse and invariant fine features (paper §IV-A, ref §3).
        let start = Instant::now();
        let mut backbone = span("backbone", || self.backbone.forward(&pyramid.input))?;
        if !keep_stages {
            backbone.stage_equivariant.clear();
            backbone.stage_invariant.clear();
            backbone.decoder.clear();
        }
        timings_ms.insert("backbone".to_string(), elapsed_ms(start));

        // 3. Superpoints (last stage) and fine points (stage 1), split ref | src (ref §2.2).
        let last = pyramid.lengths.len() - 1;
        let [num_ref_c, num_src_c] = pyramid.lengths[last];
        let [num_ref_f, num_src_f] = pyramid.lengths[1];
        let points_c = &pyramid.input.points[last];
        let points_f = &pyramid.input.points[1];
        let (ref_points_c, src_points_c) = points_c.split_at(num_ref_c);
        let (ref_points_f, src_points_f) = points_f.split_at(num_ref_f);
        let [_, num_anchors, coarse_dim] = backbone.feats_c.dims();
        let [_, fine_dim] = backbone.feats_f.dims();
        let ref_feats_f = backbone.feats_f.clone().slice([0..num_ref_f, 0..fine_dim]);
        let src_feats_f = backbone
            .feats_f
            .clone()
            .slice([num_ref_f..num_ref_f + num_src_f, 0..fine_dim]);

        // 4. Geometric transformer on the equivariant superpoint features (paper §IV-B, ref §4).
        let start = Instant::now();
        let device = backbone.feats_c.device();
        let transformer = span("transformer", || {
            self.transformer.forward(TransformerInput {
                ref_points: points_tensor(ref_points_c, &device),
                src_points: points_tensor(src_points_c, &device),
                ref_feats: backbone.feats_c.clone().slice([
                    0..num_ref_c,
                    0..num_anchors,
                    0..coarse_dim,
                ]),
                src_feats: backbone.feats_c.clone().slice([
                    num_ref_c..num_ref_c + num_src_c,
                    0..num_anchors,
                    0..coarse_dim,
                ]),
            })
        })?;
        let ref_feats_c = l2_normalize(transformer.ref_feats.clone());
        let src_feats_c = l2_normalize(transformer.src_feats.clone());
        timings_ms.insert("transformer".to_string(), elapsed_ms(start));

        // 5. Patches: each fine point joins its nearest superpoint (ref §2.2).
        let start = Instant::now();
        let k = self.config.model.num_points_in_patch;
        let ref_partition = point_to_node_partition(ref_points_f, ref_points_c, k)?;
        let src_partition = point_to_node_partition(src_points_f, src_points_c, k)?;
        let ref_patches = PatchSet::from_partition(ref_points_c, ref_points_f, &ref_partition)?;
        let src_patches = PatchSet::from_partition(src_points_c, src_points_f, &src_partition)?;
        timings_ms.insert("matching".to_string(), elapsed_ms(start));
        Ok(Encoded {
            ref_patches,
            src_patches,
            backbone,
            transformer,
            ref_feats_c,
            src_feats_c,
            ref_feats_f,
            src_feats_f,
            ref_partition,
            src_partition,
        })
    }

    /// Steps 7-8 for the superpoint pairs `(ref_nodes[p], src_nodes[p])`: patch features,
    /// scores / √C_f (ref §5 step 3) and the learnable log-domain OT with a dustbin (step 4).
    fn assign_patches(
        &self,
        encoded: &Encoded,
        ref_nodes: &[usize],
        src_nodes: &[usize],
    ) -> PatchAssignment {
        let ref_side = gather_patches(
            &encoded.ref_partition,
            &encoded.ref_patches,
            ref_nodes,
            encoded.ref_feats_f.clone(),
        );
        let src_side = gather_patches(
            &encoded.src_partition,
            &encoded.src_patches,
            src_nodes,
            encoded.src_feats_f.clone(),
        );
        let [num_pairs, k, fine_dim] = ref_side.feats.dims();
        let device = ref_side.feats.device();
        let scores = span("patch scores", || {
            crate::profile::matmul(
                ref_side.feats.clone(),
                src_side.feats.clone().swap_dims(1, 2),
            )
            .div_scalar((fine_dim as f64).sqrt())
        });
        let mask = |valid: &[bool]| -> Tensor<2, Bool> {
            Tensor::from_data(TensorData::new(valid.to_vec(), [num_pairs, k]), &device)
        };
        let log_assignment = span("sinkhorn", || {
            self.optimal_transport
                .forward(scores, mask(&ref_side.valid), mask(&src_side.valid))
        });
        PatchAssignment {
            patches: PatchPairs {
                num_points: k,
                ref_points: ref_side.points,
                src_points: src_side.points,
                ref_valid: ref_side.valid,
                src_valid: src_side.valid,
            },
            log_assignment,
        }
    }

    /// One training forward (reference §5 step 1 and the training branch of step 2, §6):
    /// backbone and transformer; the GT superpoint correspondences from `ref_from_src`
    /// (`p_ref = ref_from_src · p_src`) within `model.ground_truth_matching_radius`; the coarse
    /// loss over all superpoint pairs; the training target (at most
    /// `coarse_matching.num_targets` GT pairs with overlap > `coarse_matching.overlap_threshold`,
    /// drawn by an RNG seeded with `seed`) in place of superpoint matching; patches and OT on
    /// those pairs; the fine loss. Gradients flow when the module is on an autodiff device.
    ///
    /// # Errors
    /// [`ModelError::InvalidInput`] for a pyramid that does not fit the model.
    pub fn forward_train(
        &self,
        pyramid: &StackedPyramid,
        ref_from_src: &Isometry3<f64>,
        seed: u64,
    ) -> Result<TrainOutput, ModelError> {
        let config = &self.config;
        let encoded = self.encode(pyramid, false, &mut BTreeMap::new())?;
        let gt = node_correspondences(
            &encoded.ref_patches,
            &encoded.src_patches,
            ref_from_src,
            config.model.ground_truth_matching_radius,
        )?;
        let coarse_loss = coarse_matching_loss(
            encoded.ref_feats_c.clone(),
            encoded.src_feats_c.clone(),
            &gt,
            &config.loss,
        )?;
        let targets = training_targets(&gt, &config.coarse_matching, seed);
        let mut metrics = TrainMetrics {
            num_gt_node_pairs: gt.len(),
            num_positive_pairs: gt
                .overlaps
                .iter()
                .filter(|&&o| o > config.coarse_matching.overlap_threshold)
                .count(),
            num_target_pairs: targets.len(),
            pir: self.patch_inlier_ratio(&encoded, &gt)?,
            ..TrainMetrics::default()
        };
        let fine_loss = if targets.is_empty() {
            Tensor::zeros([1], &coarse_loss.device())
        } else {
            let assignment =
                self.assign_patches(&encoded, &targets.ref_indices, &targets.src_indices);
            let fine_loss = fine_matching_loss(
                assignment.log_assignment.clone(),
                &assignment.patches,
                ref_from_src,
                &config.loss,
            )?;
            let log_scores = assignment.host_scores()?;
            match fine_matching_and_lgr(&assignment.patches, &log_scores, &config.fine_matching) {
                Ok(matches) => {
                    metrics.num_fine_matches = matches.scores.len();
                    metrics.ir = inlier_ratio(&matches, ref_from_src);
                }
                // No mutual top-k match above the confidence threshold: IR stays 0.
                Err(ModelError::Pose(_)) => {}
                Err(error) => return Err(error),
            }
            fine_loss
        };
        let scalar = |x: &Tensor<1>| -> Result<f64, ModelError> {
            x.to_data()
                .convert::<f64>()
                .try_into_vec::<f64>()
                .map(|v| v[0])
                .map_err(|error| ModelError::InvalidInput(format!("loss value: {error:?}")))
        };
        Ok(TrainOutput {
            coarse_loss: scalar(&coarse_loss)?,
            fine_loss: scalar(&fine_loss)?,
            loss: coarse_loss.mul_scalar(config.loss.weight_coarse_loss)
                + fine_loss.mul_scalar(config.loss.weight_fine_loss),
            metrics,
        })
    }

    /// The share of the test-time superpoint matches on `encoded`'s features that are GT pairs.
    fn patch_inlier_ratio(
        &self,
        encoded: &Encoded,
        gt: &NodeCorrespondences,
    ) -> Result<f64, ModelError> {
        let coarse = superpoint_matching(
            &encoded.ref_feats_c.clone().detach(),
            &encoded.src_feats_c.clone().detach(),
            &encoded.ref_partition.node_valid,
            &encoded.src_partition.node_valid,
            &self.config.coarse_matching,
        )?;
        if coarse.is_empty() {
            return Ok(0.0);
        }
        let gt_pairs: BTreeSet<(usize, usize)> = gt
            .ref_indices
            .iter()
            .copied()
            .zip(gt.src_indices.iter().copied())
            .collect();
        let hits = coarse
            .ref_indices
            .iter()
            .zip(&coarse.src_indices)
            .filter(|&(&i, &j)| gt_pairs.contains(&(i, j)))
            .count();
        Ok(hits as f64 / coarse.len() as f64)
    }
}

/// The share of `matches` whose src point lies within [`INLIER_RADIUS`] of its ref point under
/// `ref_from_src`.
fn inlier_ratio(matches: &FineMatches, ref_from_src: &Isometry3<f64>) -> f64 {
    let inliers = matches
        .ref_points
        .iter()
        .zip(&matches.src_points)
        .filter(|(r, s)| {
            let aligned = transform_point(ref_from_src, s);
            let residual2: f64 = (0..3).map(|d| (f64::from(r[d]) - aligned[d]).powi(2)).sum();
            residual2 < INLIER_RADIUS * INLIER_RADIUS
        })
        .count();
    inliers as f64 / matches.scores.len().max(1) as f64
}
