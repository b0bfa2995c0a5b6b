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
mod config;
pub mod embedding;
mod rpe_training;
mod sinusoid;

use crate::layers::linear;
use crate::profile::span;
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Tensor};

use crate::ModelError;
use anchors::AnchorTables;
use attention::{
    RotCompressOutput, TransformerLayer, TransformerLayerConfig, align_by_rotation_weights,
};
use config::Step;
pub use config::{
    AngleReduction, BlockKind, DEFAULT_ANGLE_TABLE_STEP, DEFAULT_DISTANCE_TABLE_STEP, NUM_ANCHORS,
    PositiveMap, TransformerConfig,
};
pub use embedding::FrozenTable;
use embedding::{EmbeddingConfig, GeometricStructureEmbedding};

impl TransformerConfig {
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
