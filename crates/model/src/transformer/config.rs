//! The transformer's settings ([`TransformerConfig`], the official block names) and the plan
//! of its block loop that they validate to.

use serde::{Deserialize, Serialize};

use crate::ModelError;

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

    pub(super) fn plan(&self) -> Result<Vec<Step>, ModelError> {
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
pub(super) enum Step {
    SelfEq { pool: bool },
    CrossEquivariantValues,
    Cross,
    AnchorSoft,
    RotationSoft { compress: bool },
    SelfInvariant,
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
