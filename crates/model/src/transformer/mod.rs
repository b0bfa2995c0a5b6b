//! The equivariant transformer (paper §IV-B, reference §4): geometric structure embedding,
//! `in_proj`, the block loop of `RPEConditionalTransformer` and `out_proj`.
//!
//! ```text
//! ref/src superpoints ──► GeometricStructureEmbedding ──► E (N,N,d) [+ EQ (A,N,N,4) for E]
//! ref/src coarse feats (N,A,C_in) ─► in_proj ─► (A,N,d) ─► blocks ─► invariant (N,d) ─► out_proj
//! SE3ET-I: ESA → ICA → ESA → ICA → ESA → ICA            (max over anchors before each ICA)
//! SE3ET-E: ESA → ACA → ESA → RCA → RotCompress → (SA, CA)×3
//! ```
//!
//! Each cross block updates ref first and then src with the *already updated* ref, with the same
//! layer (shared weights) for both directions (reference §4.4). Features are batch-free:
//! equivariant `(A, N, d)`, invariant `(N, d)`.

pub mod anchors;
pub mod attention;
pub mod embedding;
mod rpe_training;

use crate::layers::linear;
use crate::profile::span;
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::ModelError;
use anchors::AnchorTables;
use attention::{
    RotCompressOutput, TransformerLayer, TransformerLayerConfig, align_by_rotation_weights,
};
use embedding::{EmbeddingConfig, GeometricStructureEmbedding};

/// One block of the block list (official names).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum BlockKind {
    /// `'self_eq'`: ESA, equivariant self-attention.
    #[serde(rename = "self_eq")]
    SelfEq,
    /// `'cross'`: ICA when equivariant values are available and needed, else vanilla CA.
    #[serde(rename = "cross")]
    Cross,
    /// `'cross_a_soft'`: ACA, anchor-soft cross-attention.
    #[serde(rename = "cross_a_soft")]
    CrossAnchorSoft,
    /// `'cross_r_soft'`: RCA, rotation-soft cross-attention.
    #[serde(rename = "cross_r_soft")]
    CrossRotationSoft,
    /// `'self'`: SA, GeoTransformer geometric self-attention on invariant features.
    #[serde(rename = "self")]
    SelfAttention,
}

impl BlockKind {
    /// The official name.
    pub fn name(self) -> &'static str {
        match self {
            Self::SelfEq => "self_eq",
            Self::Cross => "cross",
            Self::CrossAnchorSoft => "cross_a_soft",
            Self::CrossRotationSoft => "cross_r_soft",
            Self::SelfAttention => "self",
        }
    }
}

impl std::str::FromStr for BlockKind {
    type Err = ModelError;

    fn from_str(name: &str) -> Result<Self, ModelError> {
        [
            Self::SelfEq,
            Self::Cross,
            Self::CrossAnchorSoft,
            Self::CrossRotationSoft,
            Self::SelfAttention,
        ]
        .into_iter()
        .find(|kind| kind.name() == name)
        .ok_or_else(|| {
            ModelError::Config(format!(
                "unknown transformer block '{name}' (expected self_eq, cross, cross_a_soft, \
                 cross_r_soft or self)"
            ))
        })
    }
}

/// Reduction of the `angle_k` angle embeddings (`reduction_a`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AngleReduction {
    /// Element-wise maximum (every shipped config).
    #[default]
    Max,
    /// Mean.
    Mean,
}

/// The non-negative map `φ` of the anchor/rotation-soft global weights (`attn_r_positive`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum PositiveMap {
    /// `'sq'`: `x²` (the official default, used by SE3ET-E).
    #[default]
    #[serde(rename = "sq")]
    Square,
    /// `'softplus'`: `ln(1 + eˣ)` (set by the I configs, where it has no effect).
    #[serde(rename = "softplus")]
    Softplus,
}

/// Configuration of the [`GeometricTransformer`] (official `geotransformer.*` keys).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransformerConfig {
    /// Channels `C_in` of the backbone coarse features (3DMatch 1024, I2/E2 512, KITTI 2048).
    pub input_dim: usize,
    /// Width `d` (256; 128 for I2/E2/KITTI); even and divisible by `num_heads`.
    pub hidden_dim: usize,
    /// Width of `out_proj` (256).
    pub output_dim: usize,
    /// Heads `H` (4).
    pub num_heads: usize,
    /// The block list.
    pub blocks: Vec<BlockKind>,
    /// Distance temperature in metres (0.2; KITTI 4.8).
    pub sigma_d: f64,
    /// Angle temperature in degrees (15).
    pub sigma_a: f64,
    /// Neighbours of the angular embedding (3).
    pub angle_k: usize,
    /// Reduction over the angle embeddings (default `max`).
    #[serde(default)]
    pub reduction_a: AngleReduction,
    /// Degrees of the equivariant embedding: 0 (I, default) or 2 (E); 1 keeps only `Y0`.
    #[serde(default)]
    pub n_level_equiv: usize,
    /// `φ` of ACA/RCA (default `sq`, the official `GeometricTransformer` default).
    #[serde(default)]
    pub attn_r_positive: PositiveMap,
    /// Not an official key: step of the interpolation table of the angle embedding
    /// `proj_a(emb(a))`, in angle-index units (default [`DEFAULT_ANGLE_TABLE_STEP`]; 0 = exact,
    /// one `d × d` projection per (n, m, j) triplet as officially). The table holds the values
    /// and the exact slopes, for cubic Hermite interpolation: error ≲ step⁴ / 384 · |f⁗|; at
    /// the default the tests hold the embedding within 1e-6 of the exact one.
    #[serde(default = "default_angle_table_step")]
    pub angle_table_step: f64,
    /// Not an official key: step of the interpolation table of the distance embedding
    /// `proj_d(emb(d))`, in distance-index units (multiples of `sigma_d`; default
    /// [`DEFAULT_DISTANCE_TABLE_STEP`]; 0 = exact, one projection per pair as officially),
    /// Hermite-interpolated like the angle table. The table spans each cloud's largest
    /// distance, up to 16,384 rows; a wider cloud is embedded exactly.
    #[serde(default = "default_distance_table_step")]
    pub distance_table_step: f64,
}

/// Default [`TransformerConfig::angle_table_step`].
pub const DEFAULT_ANGLE_TABLE_STEP: f64 = 0.05;

fn default_angle_table_step() -> f64 {
    DEFAULT_ANGLE_TABLE_STEP
}

/// Default [`TransformerConfig::distance_table_step`] (1 cm at `sigma_d` = 0.2 m): the
/// interpolation error is ≲ step⁴ / 384 · |f⁗|, the fastest frequency being 1 per index unit.
pub const DEFAULT_DISTANCE_TABLE_STEP: f64 = 0.05;

fn default_distance_table_step() -> f64 {
    DEFAULT_DISTANCE_TABLE_STEP
}

impl Default for TransformerConfig {
    fn default() -> Self {
        Self::se3et_i_3dmatch()
    }
}

/// Number of anchors `A` of the octahedral group.
pub const NUM_ANCHORS: usize = 6;

impl TransformerConfig {
    /// SE3ET-I on 3DMatch (`experiments/se3eti.3dmatch/config.py`).
    pub fn se3et_i_3dmatch() -> Self {
        use BlockKind::{Cross, SelfEq};
        Self {
            input_dim: 1024,
            hidden_dim: 256,
            output_dim: 256,
            num_heads: 4,
            blocks: vec![SelfEq, Cross, SelfEq, Cross, SelfEq, Cross],
            sigma_d: 0.2,
            sigma_a: 15.0,
            angle_k: 3,
            reduction_a: AngleReduction::Max,
            n_level_equiv: 0,
            attn_r_positive: PositiveMap::Softplus,
            angle_table_step: DEFAULT_ANGLE_TABLE_STEP,
            distance_table_step: DEFAULT_DISTANCE_TABLE_STEP,
        }
    }

    /// SE3ET-E on 3DMatch (`experiments/se3ete.3dmatch/config.py`; `attn_r_positive` unset → `sq`).
    pub fn se3et_e_3dmatch() -> Self {
        use BlockKind::{Cross, CrossAnchorSoft, CrossRotationSoft, SelfAttention, SelfEq};
        Self {
            blocks: vec![
                SelfEq,
                CrossAnchorSoft,
                SelfEq,
                CrossRotationSoft,
                SelfAttention,
                Cross,
                SelfAttention,
                Cross,
                SelfAttention,
                Cross,
            ],
            n_level_equiv: 2,
            attn_r_positive: PositiveMap::Square,
            ..Self::se3et_i_3dmatch()
        }
    }

    /// Checks every field and the block sequence once.
    ///
    /// # Errors
    /// [`ModelError::Config`] naming the offending field, or the block index and why the block
    /// cannot follow the previous ones (e.g. `cross_a_soft` after pooling to invariant features).
    pub fn validate(&self) -> Result<(), ModelError> {
        self.plan().map(|_| ())
    }

    fn plan(&self) -> Result<Vec<Step>, ModelError> {
        let fail = |message: String| Err(ModelError::Config(format!("transformer: {message}")));
        for (name, value) in [
            ("input_dim", self.input_dim),
            ("hidden_dim", self.hidden_dim),
            ("output_dim", self.output_dim),
            ("num_heads", self.num_heads),
            ("angle_k", self.angle_k),
        ] {
            if value == 0 {
                return fail(format!("{name} must be positive"));
            }
        }
        if !self.hidden_dim.is_multiple_of(self.num_heads) {
            return fail(format!(
                "hidden_dim {} is not divisible by num_heads {}",
                self.hidden_dim, self.num_heads
            ));
        }
        if !self.hidden_dim.is_multiple_of(2) {
            return fail(format!(
                "hidden_dim {} must be even (sinusoidal embedding)",
                self.hidden_dim
            ));
        }
        for (name, value) in [("sigma_d", self.sigma_d), ("sigma_a", self.sigma_a)] {
            if !(value.is_finite() && value > 0.0) {
                return fail(format!("{name} must be positive and finite, got {value}"));
            }
        }
        for (name, step) in [
            ("angle_table_step", self.angle_table_step),
            ("distance_table_step", self.distance_table_step),
        ] {
            if !(step.is_finite() && (0.0..=0.1).contains(&step)) {
                return fail(format!(
                    "{name} must be in [0, 0.1] (0 = exact), got {step}"
                ));
            }
        }
        if self.n_level_equiv > 2 {
            return fail(format!(
                "n_level_equiv {} is not supported (0, 1 or 2: spherical harmonics up to l = 1)",
                self.n_level_equiv
            ));
        }
        if self.blocks.is_empty() {
            return fail("blocks is empty".to_string());
        }
        let mut state = StateKind::Equivariant;
        let mut steps = Vec::with_capacity(self.blocks.len());
        for (i, &kind) in self.blocks.iter().enumerate() {
            let previous = i.checked_sub(1).map(|p| self.blocks[p]);
            let next = self.blocks.get(i + 1).copied();
            let (step, after) = match (kind, state) {
                (BlockKind::SelfEq, StateKind::Equivariant | StateKind::Pooled) => {
                    let pool = next == Some(BlockKind::Cross);
                    (
                        Step::SelfEq { pool },
                        if pool {
                            StateKind::Pooled
                        } else {
                            StateKind::Equivariant
                        },
                    )
                }
                (BlockKind::Cross, StateKind::Pooled)
                    if next == Some(BlockKind::SelfEq)
                        || (next.is_none() && previous == Some(BlockKind::SelfEq)) =>
                {
                    (Step::CrossEquivariantValues, StateKind::Pooled)
                }
                (BlockKind::Cross, StateKind::Pooled | StateKind::Invariant) => {
                    (Step::Cross, StateKind::Invariant)
                }
                (BlockKind::CrossAnchorSoft, StateKind::Equivariant) => {
                    (Step::AnchorSoft, StateKind::Equivariant)
                }
                (BlockKind::CrossRotationSoft, StateKind::Equivariant) => {
                    let compress =
                        matches!(next, Some(BlockKind::Cross | BlockKind::SelfAttention));
                    (
                        Step::RotationSoft { compress },
                        if compress {
                            StateKind::Invariant
                        } else {
                            StateKind::Equivariant
                        },
                    )
                }
                (BlockKind::SelfAttention, StateKind::Pooled | StateKind::Invariant) => {
                    (Step::SelfInvariant, StateKind::Invariant)
                }
                (kind, state) => {
                    return fail(format!(
                        "block {i} ('{}') cannot take {} features (blocks {:?})",
                        kind.name(),
                        state.describe(),
                        self.blocks.iter().map(|b| b.name()).collect::<Vec<_>>()
                    ));
                }
            };
            steps.push(step);
            state = after;
        }
        if state == StateKind::Equivariant {
            return fail(format!(
                "the block list ends with equivariant features; it must end invariant (pooled by \
                 self_eq → cross, or compressed after cross_r_soft), blocks {:?}",
                self.blocks.iter().map(|b| b.name()).collect::<Vec<_>>()
            ));
        }
        Ok(steps)
    }

    /// Validates and builds the transformer with random weights (burn's default init).
    ///
    /// # Errors
    /// As [`TransformerConfig::validate`].
    pub fn init(&self, device: &Device) -> Result<GeometricTransformer, ModelError> {
        let steps = self.plan()?;
        let tables = AnchorTables::octahedral();
        let embedding = EmbeddingConfig {
            hidden_dim: self.hidden_dim,
            sigma_d: self.sigma_d,
            sigma_a: self.sigma_a,
            angle_k: self.angle_k,
            reduction_a: self.reduction_a,
            n_level_equiv: self.n_level_equiv,
            angle_table_step: self.angle_table_step,
            distance_table_step: self.distance_table_step,
        };
        let layers = self
            .blocks
            .iter()
            .map(|&kind| {
                TransformerLayerConfig {
                    d_model: self.hidden_dim,
                    num_heads: self.num_heads,
                    kind,
                    d_equiv_embed: embedding.d_equiv_embed(),
                    attn_r_positive: self.attn_r_positive,
                }
                .init(device)
            })
            .collect();
        let rotcompress = self
            .blocks
            .contains(&BlockKind::CrossRotationSoft)
            .then(|| RotCompressOutput::new(self.hidden_dim, tables.num_anchors(), device));
        Ok(GeometricTransformer {
            embedding: embedding.init(tables.sections.clone(), device),
            in_proj: LinearConfig::new(self.input_dim, self.hidden_dim).init(device),
            transformer: ConditionalTransformer {
                layers,
                rotcompress,
            },
            out_proj: LinearConfig::new(self.hidden_dim, self.output_dim).init(device),
            config: self.clone(),
            steps,
            tables,
        })
    }
}

/// What the features are between blocks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum StateKind {
    /// `(A, N, d)` only.
    Equivariant,
    /// Invariant `(N, d)` = max over anchors, with the equivariant `(A, N, d)` kept for ICA values.
    Pooled,
    /// `(N, d)` only.
    Invariant,
}

impl StateKind {
    fn describe(self) -> &'static str {
        match self {
            Self::Equivariant => "equivariant",
            Self::Pooled => "anchor-pooled",
            Self::Invariant => "invariant",
        }
    }
}

/// One planned block of the loop (reference §4.4).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Step {
    SelfEq { pool: bool },
    CrossEquivariantValues,
    Cross,
    AnchorSoft,
    RotationSoft { compress: bool },
    SelfInvariant,
}

/// An official frozen, geometry-derived entry, recomputed (not loaded), for writing into and
/// verifying against a checkpoint.
#[derive(Debug, Clone, PartialEq)]
pub struct FrozenTable {
    /// The official key relative to the module that reports it.
    pub key: String,
    /// Its shape.
    pub shape: Vec<usize>,
    /// Its values, row-major (integer tables as exact floats).
    pub values: Vec<f64>,
}

/// The block layers and the eq → inv compression (official `transformer.transformer`).
#[derive(Module, Debug)]
pub struct ConditionalTransformer {
    /// One layer per block, official `layers.{i}`.
    pub layers: Vec<TransformerLayer>,
    /// Present when the block list has `cross_r_soft`.
    pub rotcompress: Option<RotCompressOutput>,
}

/// The geometric transformer (official `GeometricTransformer`, state-dict prefix `transformer.`).
#[derive(Module, Debug)]
pub struct GeometricTransformer {
    /// The geometric structure embedding.
    pub embedding: GeometricStructureEmbedding,
    /// `C_in → d`, applied per anchor.
    pub in_proj: Linear,
    /// The blocks.
    pub transformer: ConditionalTransformer,
    /// `d → d_out` on the final invariant features.
    pub out_proj: Linear,
    #[module(skip)]
    config: TransformerConfig,
    #[module(skip)]
    steps: Vec<Step>,
    #[module(skip)]
    tables: AnchorTables,
}

/// The inputs of [`GeometricTransformer::forward`].
#[derive(Debug, Clone)]
pub struct TransformerInput {
    /// Ref superpoints `(N, 3)`.
    pub ref_points: Tensor<2>,
    /// Src superpoints `(M, 3)`.
    pub src_points: Tensor<2>,
    /// Ref coarse backbone features `(N, A, C_in)`, as the backbone gives them.
    pub ref_feats: Tensor<3>,
    /// Src coarse backbone features `(M, A, C_in)`.
    pub src_feats: Tensor<3>,
}

/// The features after one block (what the block leaves for the next one).
#[derive(Debug, Clone)]
pub struct BlockOutput {
    /// The block.
    pub kind: BlockKind,
    /// Ref equivariant features `(A, N, d)`, when the block leaves some.
    pub ref_equivariant: Option<Tensor<3>>,
    /// Src equivariant features `(A, M, d)`.
    pub src_equivariant: Option<Tensor<3>>,
    /// Ref invariant features `(N, d)`, when the block leaves (or pools to) some.
    pub ref_invariant: Option<Tensor<2>>,
    /// Src invariant features `(M, d)`.
    pub src_invariant: Option<Tensor<2>>,
    /// ACA: the ref-query anchor weights `W (A, A)`; RCA: the rotation weights `w (1, G)`.
    pub ref_weights: Option<Tensor<2>>,
    /// The same for the src-query call.
    pub src_weights: Option<Tensor<2>>,
}

/// The outputs of [`GeometricTransformer::forward`].
#[derive(Debug, Clone)]
pub struct TransformerOutput {
    /// `out_proj` of the final invariant ref features `(N, d_out)`, not L2-normalised.
    pub ref_feats: Tensor<2>,
    /// The same for src `(M, d_out)`.
    pub src_feats: Tensor<2>,
    /// The features after every block, in order.
    pub blocks: Vec<BlockOutput>,
}

/// Features of both clouds between blocks (one value per forward pass, so not boxed).
#[allow(clippy::large_enum_variant)]
enum State {
    Equivariant(Tensor<3>, Tensor<3>),
    Pooled {
        ref_eq: Tensor<3>,
        src_eq: Tensor<3>,
        ref_inv: Tensor<2>,
        src_inv: Tensor<2>,
    },
    Invariant(Tensor<2>, Tensor<2>),
}

/// Max over anchors, `(A, N, d) → (N, d)`.
fn max_over_anchors(x: Tensor<3>) -> Tensor<2> {
    let [_, n, d] = x.dims();
    x.max_dim(0).reshape([n, d])
}

fn host_points(points: &Tensor<2>, what: &str) -> Result<Vec<[f32; 3]>, ModelError> {
    let [_, three] = points.dims();
    if three != 3 {
        return Err(ModelError::InvalidInput(format!(
            "{what} must be (N, 3), got {:?}",
            points.dims()
        )));
    }
    let values = points
        .to_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .map_err(|error| ModelError::InvalidInput(format!("{what}: {error:?}")))?;
    Ok(values.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
}

impl GeometricTransformer {
    /// The configuration it was built from.
    pub fn config(&self) -> &TransformerConfig {
        &self.config
    }

    /// The anchor tables it uses.
    pub fn anchor_tables(&self) -> &AnchorTables {
        &self.tables
    }

    /// The official frozen, geometry-derived entries, recomputed (never loaded), keys relative
    /// to `transformer.`: `embedding.embedding.div_term`, `embedding.anchors_wignerD.{0,1}` (E)
    /// and, per ACA/RCA layer `i`, `transformer.layers.{i}.attention.attention.{anchors,
    /// trace_idx_ori, trace_idx_rot}` (the `trace_idx_*` are int64 officially).
    pub fn frozen_tables(&self) -> Vec<FrozenTable> {
        let mut tables: Vec<FrozenTable> = self
            .embedding
            .frozen_tables()
            .into_iter()
            .map(|table| FrozenTable {
                key: format!("embedding.{}", table.key),
                ..table
            })
            .collect();
        let g = self.tables.num_rotations();
        let a = self.tables.num_anchors();
        let as_f64 = |perms: &[Vec<usize>]| perms.iter().flatten().map(|&i| i as f64).collect();
        for (i, kind) in self.config.blocks.iter().enumerate() {
            if !matches!(
                kind,
                BlockKind::CrossAnchorSoft | BlockKind::CrossRotationSoft
            ) {
                continue;
            }
            let layer = format!("transformer.layers.{i}.attention.attention");
            tables.push(FrozenTable {
                key: format!("{layer}.anchors"),
                shape: vec![g, 3, 3],
                values: self
                    .tables
                    .rotations
                    .iter()
                    .flatten()
                    .flatten()
                    .copied()
                    .collect(),
            });
            tables.push(FrozenTable {
                key: format!("{layer}.trace_idx_ori"),
                shape: vec![g, a],
                values: as_f64(&self.tables.permutations),
            });
            tables.push(FrozenTable {
                key: format!("{layer}.trace_idx_rot"),
                shape: vec![g, a],
                values: as_f64(&self.tables.inverse_permutations),
            });
        }
        tables
    }

    fn check_input(&self, input: &TransformerInput) -> Result<(), ModelError> {
        let expected_anchors = self.tables.num_anchors();
        for (what, points, feats) in [
            ("ref", &input.ref_points, &input.ref_feats),
            ("src", &input.src_points, &input.src_feats),
        ] {
            let [n, _] = points.dims();
            let [nf, a, c] = feats.dims();
            if nf != n || a != expected_anchors || c != self.config.input_dim {
                return Err(ModelError::InvalidInput(format!(
                    "{what}_feats must be ({n}, {expected_anchors}, {}) for {n} {what} points, got {:?}",
                    self.config.input_dim,
                    feats.dims()
                )));
            }
            let finite: bool = feats.clone().is_finite().all().into_scalar();
            if !finite {
                return Err(ModelError::InvalidInput(format!(
                    "{what}_feats holds NaN or infinite values"
                )));
            }
        }
        Ok(())
    }

    /// Runs the transformer on one pair.
    ///
    /// # Shapes
    /// - `ref_points (N, 3)`, `src_points (M, 3)`, `ref_feats (N, A, C_in)`, `src_feats (M, A, C_in)`
    /// - output: `ref_feats (N, d_out)`, `src_feats (M, d_out)` and the per-block features
    ///
    /// # Errors
    /// [`ModelError::InvalidInput`] for inconsistent shapes, fewer than `angle_k + 1` points in a
    /// cloud, or non-finite points or features.
    pub fn forward(&self, input: TransformerInput) -> Result<TransformerOutput, ModelError> {
        self.check_input(&input)?;
        let ref_points = host_points(&input.ref_points, "ref_points")?;
        let src_points = host_points(&input.src_points, "src_points")?;
        let ref_embedding = span("embedding", || self.embedding.forward(&ref_points))?;
        let src_embedding = span("embedding", || self.embedding.forward(&src_points))?;
        let (ref_e, ref_eq) = (ref_embedding.embeddings, ref_embedding.equivariant);
        let (src_e, src_eq) = (src_embedding.embeddings, src_embedding.equivariant);

        // (N, A, C_in) → (A, N, C_in) → (A, N, d)
        let mut state = State::Equivariant(
            linear(&self.in_proj, input.ref_feats.swap_dims(0, 1)),
            linear(&self.in_proj, input.src_feats.swap_dims(0, 1)),
        );
        let mut blocks = Vec::with_capacity(self.steps.len());
        for (index, ((step, layer), &kind)) in self
            .steps
            .iter()
            .zip(&self.transformer.layers)
            .zip(&self.config.blocks)
            .enumerate()
        {
            let mut record = BlockOutput {
                kind,
                ref_equivariant: None,
                src_equivariant: None,
                ref_invariant: None,
                src_invariant: None,
                ref_weights: None,
                src_weights: None,
            };
            let name = format!("block{index} {}", kind.name());
            state = span(&name, || match (*step, state) {
                (
                    Step::SelfEq { pool },
                    State::Equivariant(x0, x1)
                    | State::Pooled {
                        ref_eq: x0,
                        src_eq: x1,
                        ..
                    },
                ) => {
                    let (x0, _) = layer.forward_self_eq(x0, ref_e.clone(), ref_eq.clone());
                    let (x1, _) = layer.forward_self_eq(x1, src_e.clone(), src_eq.clone());
                    if pool {
                        State::Pooled {
                            ref_inv: max_over_anchors(x0.clone()),
                            src_inv: max_over_anchors(x1.clone()),
                            ref_eq: x0,
                            src_eq: x1,
                        }
                    } else {
                        State::Equivariant(x0, x1)
                    }
                }
                (
                    Step::CrossEquivariantValues,
                    State::Pooled {
                        ref_eq: _,
                        src_eq,
                        ref_inv,
                        src_inv,
                    },
                ) => {
                    let (x0, _) =
                        layer.forward_cross_equivariant_values(ref_inv, src_inv.clone(), src_eq);
                    let f0 = max_over_anchors(x0.clone());
                    let (x1, _) =
                        layer.forward_cross_equivariant_values(src_inv, f0.clone(), x0.clone());
                    State::Pooled {
                        src_inv: max_over_anchors(x1.clone()),
                        ref_inv: f0,
                        ref_eq: x0,
                        src_eq: x1,
                    }
                }
                (
                    Step::Cross,
                    State::Invariant(f0, f1)
                    | State::Pooled {
                        ref_inv: f0,
                        src_inv: f1,
                        ..
                    },
                ) => {
                    let (f0, _) = layer.forward_cross(f0, f1.clone());
                    let (f1, _) = layer.forward_cross(f1, f0.clone());
                    State::Invariant(f0, f1)
                }
                (Step::AnchorSoft, State::Equivariant(x0, x1)) => {
                    let (x0, w0) = layer.forward_anchor_soft(x0, x1.clone());
                    let (x1, w1) = layer.forward_anchor_soft(x1, x0.clone());
                    record.ref_weights = Some(w0);
                    record.src_weights = Some(w1);
                    State::Equivariant(x0, x1)
                }
                (Step::RotationSoft { compress }, State::Equivariant(x0, x1)) => {
                    let (x0, w0) = layer.forward_rotation_soft(x0, x1.clone());
                    let (x1, w1) = layer.forward_rotation_soft(x1, x0.clone());
                    record.ref_weights = Some(w0.clone());
                    record.src_weights = Some(w1);
                    if compress {
                        let rotcompress = self
                            .transformer
                            .rotcompress
                            .as_ref()
                            .expect("built with rotcompress when the blocks have cross_r_soft");
                        // eq → inv (align mode '0'): src aligned by the ref-query weights w0.
                        record.ref_equivariant = Some(x0.clone());
                        record.src_equivariant = Some(x1.clone());
                        let aligned = align_by_rotation_weights(x1, w0, &self.tables);
                        State::Invariant(rotcompress.forward(x0), rotcompress.forward(aligned))
                    } else {
                        State::Equivariant(x0, x1)
                    }
                }
                (
                    Step::SelfInvariant,
                    State::Invariant(f0, f1)
                    | State::Pooled {
                        ref_inv: f0,
                        src_inv: f1,
                        ..
                    },
                ) => {
                    let (f0, _) = layer.forward_self(f0, ref_e.clone());
                    let (f1, _) = layer.forward_self(f1, src_e.clone());
                    State::Invariant(f0, f1)
                }
                _ => unreachable!("TransformerConfig::plan admits only consistent block sequences"),
            });
            match &state {
                State::Equivariant(x0, x1) => {
                    record.ref_equivariant = Some(x0.clone());
                    record.src_equivariant = Some(x1.clone());
                }
                State::Pooled {
                    ref_eq,
                    src_eq,
                    ref_inv,
                    src_inv,
                } => {
                    record.ref_equivariant = Some(ref_eq.clone());
                    record.src_equivariant = Some(src_eq.clone());
                    record.ref_invariant = Some(ref_inv.clone());
                    record.src_invariant = Some(src_inv.clone());
                }
                State::Invariant(f0, f1) => {
                    record.ref_invariant = Some(f0.clone());
                    record.src_invariant = Some(f1.clone());
                }
            }
            blocks.push(record);
        }
        let (f0, f1) = match state {
            State::Pooled {
                ref_inv, src_inv, ..
            } => (ref_inv, src_inv),
            State::Invariant(f0, f1) => (f0, f1),
            State::Equivariant(..) => {
                unreachable!("TransformerConfig::plan rejects lists that end equivariant")
            }
        };
        Ok(TransformerOutput {
            ref_feats: linear(&self.out_proj, f0),
            src_feats: linear(&self.out_proj, f1),
            blocks,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn official_configs_validate() {
        TransformerConfig::se3et_i_3dmatch().validate().unwrap();
        TransformerConfig::se3et_e_3dmatch().validate().unwrap();
    }

    #[test]
    fn config_rejects_hidden_dim_not_divisible_by_heads() {
        let config = TransformerConfig {
            hidden_dim: 30,
            num_heads: 4,
            ..TransformerConfig::se3et_i_3dmatch()
        };
        let error = config.validate().unwrap_err().to_string();
        assert!(
            error.contains("hidden_dim 30 is not divisible by num_heads 4"),
            "{error}"
        );
    }

    #[test]
    fn config_rejects_unknown_block_names_when_parsed() {
        let text = r#"{"input_dim": 8, "hidden_dim": 8, "output_dim": 8, "num_heads": 2,
            "blocks": ["self_eq", "crosss"], "sigma_d": 0.2, "sigma_a": 15, "angle_k": 3}"#;
        let error = serde_json::from_str::<TransformerConfig>(text)
            .unwrap_err()
            .to_string();
        assert!(error.contains("crosss"), "{error}");
        assert!("crosss".parse::<BlockKind>().is_err());
        assert_eq!(
            "cross_r_soft".parse::<BlockKind>().unwrap(),
            BlockKind::CrossRotationSoft
        );
    }

    #[test]
    fn config_rejects_block_sequences_the_loop_cannot_run() {
        use BlockKind::{Cross, CrossAnchorSoft, SelfAttention, SelfEq};
        let with = |blocks: Vec<BlockKind>| TransformerConfig {
            blocks,
            ..TransformerConfig::se3et_i_3dmatch()
        };
        // ACA after pooling, SA on equivariant features, and an equivariant ending.
        for (blocks, needle) in [
            (
                vec![SelfEq, Cross, CrossAnchorSoft, SelfEq, Cross],
                "block 2 ('cross_a_soft')",
            ),
            (vec![SelfAttention, Cross], "block 0 ('self')"),
            (vec![SelfEq, CrossAnchorSoft], "ends with equivariant"),
        ] {
            let error = with(blocks).validate().unwrap_err().to_string();
            assert!(error.contains(needle), "{error}");
        }
    }

    #[test]
    fn config_round_trips_through_toml_with_official_keys() {
        let config = TransformerConfig::se3et_e_3dmatch();
        let text = toml::to_string(&config).unwrap();
        assert!(
            text.contains("cross_r_soft") && text.contains("attn_r_positive = \"sq\""),
            "{text}"
        );
        let back: TransformerConfig = toml::from_str(&text).unwrap();
        assert_eq!(back, config);
    }
}
