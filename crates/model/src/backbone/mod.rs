//! The E2PN backbone (reference §3): an octahedral-group (A = 6 anchors, stabiliser C4)
//! quotient-space KPConv encoder with ResNet bottleneck blocks and an invariant nearest-upsampling
//! decoder, as ported in SE3ET (`experiments/*/backbone.py`).
//!
//! ```text
//! ones (N0, 1) -lift-> (N0, 6, 1) -encoder1_x-> (N0, 6, 2d) -encoder2_x-> (N1, 6, 4d) -> ...
//!     -> (N_L, 6, 2^L d) = feats_c (equivariant)
//! decoder: max over anchors, nearest upsampling, cat [up, skip], UnaryBlock / LastUnaryBlock
//!     -> (N1, output_dim) = feats_f (invariant)
//! ```
//!
//! The convolution has two weight parametrisations ([`WeightParametrization`]): the official one
//! (loads checkpoints, equivariant only in the first layer) and an exactly equivariant tying over
//! the 27 joint C4 orbits of (kernel point, anchor) pairs (the derivation is in [`tables`]).
//!
//! Shapes: `N_i` stacked ref+src points of stage i, `A` = 6 anchors, `C` channels, `n` neighbours.

mod backward;
pub mod blocks;
pub mod conv;
pub mod geometry;
pub mod host;
pub mod irrep_conv;
pub mod irreps;
pub mod tables;

use burn::prelude::*;
use burn::tensor::{Int, TensorData};
use serde::{Deserialize, Serialize};

pub use blocks::KpConvInterSo3Block;
pub use blocks::{
    GroupNormEpn, GroupNormParams, LastUnaryBlock, ResnetBottleneckBlockEpn, SimpleBlockEpn,
    UnaryBlock, UnaryBlockEpn, max_over_anchors, max_pool, nearest_upsample, residual_join,
};
pub use conv::{KpConvInterSo3, KpConvInterSo3Config, WeightParametrization};
pub use geometry::{ConvGeometry, NeighborIndices};

use crate::ModelError;
use crate::profile::span;

/// Backbone configuration with the official key names (`backbone.*` of the experiment configs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BackboneConfig {
    /// Number of pyramid stages: 4 (3DMatch) or 5 (KITTI).
    pub num_stages: usize,
    /// Voxel size of stage 0, metres (used by the pyramid, not by the network).
    pub init_voxel_size: f64,
    /// Convolution radius of stage 0, metres; doubles per stage.
    pub init_radius: f64,
    /// Kernel-point influence extent of stage 0, metres; doubles per stage.
    pub init_sigma: f64,
    /// Number of GroupNorm groups.
    pub group_norm: usize,
    /// Input feature width (1: the ones feature).
    pub input_dim: usize,
    /// Width of `encoder1_1`; stage i has `2^i · init_dim` channels.
    pub init_dim: usize,
    /// Width of the fine invariant output `feats_f`.
    pub output_dim: usize,
    /// Convolution weight parametrisation (not an official key; default `equivariant`).
    #[serde(default)]
    pub parametrization: WeightParametrization,
}

impl BackboneConfig {
    /// SE3ET-E/I on 3DMatch: 4 stages, voxel 2.5 cm, radius 6.25 cm, sigma 5 cm, GN 32, 1/64/256.
    pub fn se3et_3dmatch() -> Self {
        Self {
            num_stages: 4,
            init_voxel_size: 0.025,
            init_radius: 0.0625,
            init_sigma: 0.05,
            group_norm: 32,
            input_dim: 1,
            init_dim: 64,
            output_dim: 256,
            parametrization: WeightParametrization::default(),
        }
    }

    /// SE3ET-E2/I2 on 3DMatch: half widths (1/32/128), GN 16.
    pub fn se3et2_3dmatch() -> Self {
        Self {
            group_norm: 16,
            init_dim: 32,
            output_dim: 128,
            ..Self::se3et_3dmatch()
        }
    }

    /// SE3ET-I on KITTI: 5 stages, voxel 0.3 m, radius 1.275 m, sigma 0.6 m, GN 32, 1/64/256.
    pub fn se3et_kitti() -> Self {
        Self {
            num_stages: 5,
            init_voxel_size: 0.3,
            init_radius: 1.275,
            init_sigma: 0.6,
            ..Self::se3et_3dmatch()
        }
    }

    /// Returns the config with another parametrisation.
    pub fn with_parametrization(self, parametrization: WeightParametrization) -> Self {
        Self {
            parametrization,
            ..self
        }
    }

    /// Convolution radius of stage `i` (0-based), metres.
    pub fn radius(&self, stage: usize) -> f64 {
        self.init_radius * f64::powi(2.0, stage as i32)
    }

    /// Kernel influence extent of stage `i` (0-based), metres.
    pub fn sigma(&self, stage: usize) -> f64 {
        self.init_sigma * f64::powi(2.0, stage as i32)
    }

    /// Equivariant width at the end of stage `i` (0-based): `2^(i+1) · init_dim`.
    pub fn stage_dim(&self, stage: usize) -> usize {
        self.init_dim << (stage + 1)
    }

    /// Checks the values.
    ///
    /// # Errors
    /// [`ModelError::Config`] naming the offending key.
    pub fn validate(&self) -> Result<(), ModelError> {
        if !(4..=5).contains(&self.num_stages) {
            return Err(ModelError::Config(format!(
                "backbone.num_stages = {} (supported: 4, 5)",
                self.num_stages
            )));
        }
        for (key, v) in [
            ("init_voxel_size", self.init_voxel_size),
            ("init_radius", self.init_radius),
            ("init_sigma", self.init_sigma),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(ModelError::Config(format!(
                    "backbone.{key} = {v} must be positive"
                )));
            }
        }
        for (key, v) in [
            ("input_dim", self.input_dim),
            ("init_dim", self.init_dim),
            ("output_dim", self.output_dim),
            ("group_norm", self.group_norm),
        ] {
            if v == 0 {
                return Err(ModelError::Config(format!(
                    "backbone.{key} must be positive"
                )));
            }
        }
        // Every normalised width (init_dim, the bottleneck mids 2^i·init_dim/4 and the decoder
        // widths) must split into `group_norm` groups.
        let mids = (0..self.num_stages).map(|i| self.stage_dim(i) / 4);
        if let Some(bad) = std::iter::once(self.init_dim)
            .chain(mids)
            .find(|w| w % self.group_norm != 0 || *w == 0)
        {
            return Err(ModelError::Config(format!(
                "backbone.group_norm = {} does not divide the width {bad} (init_dim = {})",
                self.group_norm, self.init_dim
            )));
        }
        Ok(())
    }

    /// Builds the backbone with random weights (kaiming-uniform convolutions, PyTorch-default
    /// linears, unit GroupNorms).
    ///
    /// # Errors
    /// [`ModelError::Config`] when [`BackboneConfig::validate`] fails.
    pub fn init(&self, device: &Device) -> Result<E2pn, ModelError> {
        self.validate()?;
        let g = self.group_norm;
        let p = self.parametrization;
        let d = |i: usize| self.stage_dim(i);
        let resb = |i: usize, o: usize, strided: bool| {
            ResnetBottleneckBlockEpn::new(i, o, g, strided, p, device)
        };
        let five = self.num_stages == 5;
        Ok(E2pn {
            encoder1_1: SimpleBlockEpn::new(self.input_dim, self.init_dim, g, p, device),
            encoder1_2: resb(self.init_dim, d(0), false),
            encoder2_1: resb(d(0), d(0), true),
            encoder2_2: resb(d(0), d(1), false),
            encoder2_3: resb(d(1), d(1), false),
            encoder3_1: resb(d(1), d(1), true),
            encoder3_2: resb(d(1), d(2), false),
            encoder3_3: resb(d(2), d(2), false),
            encoder4_1: resb(d(2), d(2), true),
            encoder4_2: resb(d(2), d(3), false),
            encoder4_3: resb(d(3), d(3), false),
            encoder5_1: five.then(|| resb(d(3), d(3), true)),
            encoder5_2: five.then(|| resb(d(3), d(4), false)),
            encoder5_3: five.then(|| resb(d(4), d(4), false)),
            decoder4: five.then(|| UnaryBlock::new(d(4) + d(3), d(3), g, device)),
            decoder3: UnaryBlock::new(d(3) + d(2), d(2), g, device),
            decoder2: LastUnaryBlock::new(d(2) + d(1), self.output_dim, device),
            config: self.clone(),
        })
    }
}

/// The stacked ref+src pyramid the backbone consumes (reference §2.1), stage 0 first.
#[derive(Debug, Clone)]
pub struct BackboneInput {
    /// Points of every stage, `(N_i, 3)`.
    pub points: Vec<Vec<[f32; 3]>>,
    /// Radius neighbours of stage i in stage i (`N_i` rows).
    pub neighbors: Vec<NeighborIndices>,
    /// Neighbours of stage i+1 in stage i (`N_{i+1}` rows, sentinel `N_i`).
    pub subsampling: Vec<NeighborIndices>,
    /// Neighbours of stage i in stage i+1 (`N_i` rows, sentinel `N_{i+1}`); column 0 is used.
    pub upsampling: Vec<NeighborIndices>,
    /// Input features of stage 0, `(N_0, input_dim)` (the official `ones`).
    pub features: Tensor<2>,
}

impl BackboneInput {
    /// Assembles the input with the official `ones (N_0, 1)` features.
    ///
    /// # Errors
    /// [`ModelError::InvalidInput`] when a stage is empty or a table does not fit its stages.
    pub fn new(
        points: Vec<Vec<[f32; 3]>>,
        neighbors: Vec<NeighborIndices>,
        subsampling: Vec<NeighborIndices>,
        upsampling: Vec<NeighborIndices>,
        device: &Device,
    ) -> Result<Self, ModelError> {
        let n0 = points.first().map_or(0, Vec::len);
        let input = Self {
            features: Tensor::ones([n0, 1], device),
            points,
            neighbors,
            subsampling,
            upsampling,
        };
        input.validate()?;
        Ok(input)
    }

    /// Builds the input from a neighbour pyramid of `se3et_cloud`.
    ///
    /// # Errors
    /// As [`BackboneInput::new`].
    pub fn from_pyramid(
        pyramid: &se3et_cloud::pyramid::Pyramid,
        device: &Device,
    ) -> Result<Self, ModelError> {
        let table = |t: &se3et_cloud::pyramid::NeighborTable| NeighborIndices {
            num_rows: t.num_rows,
            num_cols: t.num_cols,
            indices: t.indices.clone(),
            sentinel: t.sentinel,
        };
        Self::new(
            pyramid.points.clone(),
            pyramid.neighbors.iter().map(table).collect(),
            pyramid.subsampling.iter().map(table).collect(),
            pyramid.upsampling.iter().map(table).collect(),
            device,
        )
    }

    /// Number of stages.
    pub fn num_stages(&self) -> usize {
        self.points.len()
    }

    /// Checks that every table fits its stages.
    ///
    /// # Errors
    /// [`ModelError::InvalidInput`] naming the offending stage and table.
    pub fn validate(&self) -> Result<(), ModelError> {
        let s = self.points.len();
        if s == 0
            || self.neighbors.len() != s
            || self.subsampling.len() + 1 != s
            || self.upsampling.len() + 1 != s
        {
            return Err(ModelError::InvalidInput(format!(
                "pyramid has {s} point stages, {} neighbour, {} subsampling and {} upsampling tables",
                self.neighbors.len(),
                self.subsampling.len(),
                self.upsampling.len()
            )));
        }
        if let Some(i) = self.points.iter().position(Vec::is_empty) {
            return Err(ModelError::InvalidInput(format!(
                "pyramid stage {i} has no points"
            )));
        }
        let len = |i: usize| self.points[i].len();
        for i in 0..s {
            self.neighbors[i].validate(&format!("neighbors[{i}]"), len(i), len(i))?;
            if i + 1 < s {
                self.subsampling[i].validate(&format!("subsampling[{i}]"), len(i + 1), len(i))?;
                self.upsampling[i].validate(&format!("upsampling[{i}]"), len(i), len(i + 1))?;
            }
        }
        let [n0, _] = self.features.dims();
        if n0 != len(0) {
            return Err(ModelError::InvalidInput(format!(
                "features have {n0} rows, stage 0 has {} points",
                len(0)
            )));
        }
        Ok(())
    }
}

/// What the backbone returns.
#[derive(Debug, Clone)]
pub struct BackboneOutput {
    /// Invariant fine features at stage 1, `(N_1, output_dim)` (`feats_list[0]`).
    pub feats_f: Tensor<2>,
    /// Equivariant coarse features at the last stage, `(N_L, 6, C_L)` (`feats_list[-1]`).
    pub feats_c: Tensor<3>,
    /// Equivariant features at the end of every encoder stage, `(N_i, 6, C_i)`.
    pub stage_equivariant: Vec<Tensor<3>>,
    /// Their max over anchors, `(N_i, C_i)`.
    pub stage_invariant: Vec<Tensor<2>>,
    /// Decoder outputs from fine to coarse: `[latent at stage 1 (= feats_f), stage 2, ...]`.
    pub decoder: Vec<Tensor<2>>,
}

fn matrix_rows(m: &nalgebra::Matrix3<f64>) -> [f32; 9] {
    std::array::from_fn(|i| m[(i / 3, i % 3)] as f32)
}

/// The E2PN backbone; field names follow the official state-dict keys (`backbone.encoder1_1...`).
#[derive(Module, Debug)]
#[allow(missing_docs)]
pub struct E2pn {
    pub encoder1_1: SimpleBlockEpn,
    pub encoder1_2: ResnetBottleneckBlockEpn,
    pub encoder2_1: ResnetBottleneckBlockEpn,
    pub encoder2_2: ResnetBottleneckBlockEpn,
    pub encoder2_3: ResnetBottleneckBlockEpn,
    pub encoder3_1: ResnetBottleneckBlockEpn,
    pub encoder3_2: ResnetBottleneckBlockEpn,
    pub encoder3_3: ResnetBottleneckBlockEpn,
    pub encoder4_1: ResnetBottleneckBlockEpn,
    pub encoder4_2: ResnetBottleneckBlockEpn,
    pub encoder4_3: ResnetBottleneckBlockEpn,
    /// KITTI only.
    pub encoder5_1: Option<ResnetBottleneckBlockEpn>,
    /// KITTI only.
    pub encoder5_2: Option<ResnetBottleneckBlockEpn>,
    /// KITTI only.
    pub encoder5_3: Option<ResnetBottleneckBlockEpn>,
    /// KITTI only.
    pub decoder4: Option<UnaryBlock>,
    pub decoder3: UnaryBlock,
    pub decoder2: LastUnaryBlock,
    /// The configuration it was built from.
    #[module(skip)]
    pub config: BackboneConfig,
}

impl E2pn {
    /// The convolution blocks with their official key prefixes and kernel radii.
    fn conv_blocks(&self) -> Vec<(String, f64)> {
        let cfg = &self.config;
        let mut out = vec![
            ("encoder1_1".to_string(), cfg.radius(0)),
            ("encoder1_2".to_string(), cfg.radius(0)),
        ];
        for stage in 2..=cfg.num_stages {
            // The strided block convolves the finer stage's support with its radius.
            out.push((format!("encoder{stage}_1"), cfg.radius(stage - 2)));
            out.push((format!("encoder{stage}_2"), cfg.radius(stage - 1)));
            out.push((format!("encoder{stage}_3"), cfg.radius(stage - 1)));
        }
        out
    }

    /// The frozen, geometry-derived entries of the official state dict (`…interso3.conv.{kernel_points,
    /// anchors, quotient_anchors, kidx_rot, ridx_rot}` of every convolution), recomputed, with keys
    /// `prefix + official key` (e.g. prefix `"backbone."`), in the official shapes and dtypes
    /// (the index buffers materialised from their stride-0 views).
    pub fn derived_tables(&self, prefix: &str) -> Vec<crate::weights::DerivedTable> {
        use crate::weights::{DerivedTable, DerivedValues};
        use tables::{NUM_ANCHORS as A, NUM_KERNEL_POINTS as K};
        let kidx = &tables::e2pn().kidx_rot;
        let ridx = &tables::e2pn().ridx_rot;
        let kidx_full: Vec<i64> = (0..K * A * A)
            .map(|i| kidx[i / (A * A)][i % A] as i64)
            .collect();
        let ridx_full: Vec<i64> = (0..K * A * A)
            .map(|i| ridx[(i / A) % A][i % A] as i64)
            .collect();
        let anchors: Vec<f32> = tables::sections().iter().flat_map(matrix_rows).collect();
        let quotient: Vec<f32> = tables::quotient_anchors_f32().concat();
        let mut out = Vec::new();
        for (block, radius) in self.conv_blocks() {
            let key = |name: &str| format!("{prefix}{block}.interso3.conv.{name}");
            let kernel: Vec<f32> = tables::kernel_points_f32(radius).concat();
            out.push(DerivedTable {
                key: key("kernel_points"),
                shape: vec![K, 3],
                values: DerivedValues::F32(kernel),
            });
            out.push(DerivedTable {
                key: key("quotient_anchors"),
                shape: vec![4, 3, 3],
                values: DerivedValues::F32(quotient.clone()),
            });
            out.push(DerivedTable {
                key: key("anchors"),
                shape: vec![A, 3, 3],
                values: DerivedValues::F32(anchors.clone()),
            });
            out.push(DerivedTable {
                key: key("kidx_rot"),
                shape: vec![K, A, A],
                values: DerivedValues::I64(kidx_full.clone()),
            });
            out.push(DerivedTable {
                key: key("ridx_rot"),
                shape: vec![K, A, A],
                values: DerivedValues::I64(ridx_full.clone()),
            });
        }
        out
    }

    /// Computes the convolution geometry of every stage: `(same-stage, strided-into-stage)`.
    ///
    /// # Errors
    /// [`ModelError::InvalidInput`] for tables that do not fit or non-finite points.
    pub fn geometry(
        &self,
        input: &BackboneInput,
    ) -> Result<Vec<(ConvGeometry, Option<ConvGeometry>)>, ModelError> {
        let cfg = &self.config;
        let device = input.features.device();
        (0..input.num_stages())
            .map(|i| {
                let p = &input.points[i];
                let same = ConvGeometry::new(
                    p,
                    p,
                    &input.neighbors[i],
                    cfg.radius(i),
                    cfg.sigma(i),
                    &device,
                )?;
                let strided = if i == 0 {
                    None
                } else {
                    Some(ConvGeometry::new(
                        p,
                        &input.points[i - 1],
                        &input.subsampling[i - 1],
                        cfg.radius(i - 1),
                        cfg.sigma(i - 1),
                        &device,
                    )?)
                };
                Ok((same, strided))
            })
            .collect()
    }

    /// Runs the backbone (reference §3.5).
    ///
    /// # Errors
    /// [`ModelError::InvalidInput`] when the pyramid does not have `num_stages` stages, a table
    /// does not fit, a point is not finite or the features have the wrong width.
    pub fn forward(&self, input: &BackboneInput) -> Result<BackboneOutput, ModelError> {
        input.validate()?;
        let cfg = &self.config;
        if input.num_stages() != cfg.num_stages {
            return Err(ModelError::InvalidInput(format!(
                "pyramid has {} stages, the backbone {}",
                input.num_stages(),
                cfg.num_stages
            )));
        }
        let [n0, width] = input.features.dims();
        if width != cfg.input_dim {
            return Err(ModelError::InvalidInput(format!(
                "features are {width} wide, input_dim is {}",
                cfg.input_dim
            )));
        }
        let geometry = span("geometry", || self.geometry(input))?;
        let device = input.features.device();

        // LiftBlockEPN: broadcast the input features to the 6 anchors.
        let x = input
            .features
            .clone()
            .reshape([n0, 1, width])
            .repeat_dim(1, tables::NUM_ANCHORS);
        let (g0, _) = &geometry[0];
        let x = span("encoder1_1", || self.encoder1_1.forward(x, g0));
        let mut x = span("encoder1_2", || self.encoder1_2.forward(x, g0));
        let mut stage_equivariant = vec![x.clone()];
        let mut stages = vec![
            [&self.encoder2_1, &self.encoder2_2, &self.encoder2_3],
            [&self.encoder3_1, &self.encoder3_2, &self.encoder3_3],
            [&self.encoder4_1, &self.encoder4_2, &self.encoder4_3],
        ];
        if let (Some(a), Some(b), Some(c)) = (&self.encoder5_1, &self.encoder5_2, &self.encoder5_3)
        {
            stages.push([a, b, c]);
        }
        for (i, [strided, second, third]) in stages.into_iter().enumerate() {
            let (same, into) = &geometry[i + 1];
            let into = into
                .as_ref()
                .expect("stages after the first have a strided geometry");
            let name = |block: usize| format!("encoder{}_{block}", i + 2);
            x = span(&name(1), || strided.forward(x, into));
            x = span(&name(2), || second.forward(x, same));
            x = span(&name(3), || third.forward(x, same));
            stage_equivariant.push(x.clone());
        }
        let stage_invariant: Vec<Tensor<2>> = stage_equivariant
            .iter()
            .cloned()
            .map(max_over_anchors)
            .collect();

        // Decoder: coarse to fine, [upsampled, skip].
        let nearest = |i: usize| -> Tensor<1, Int> {
            let col: Vec<i64> = input.upsampling[i]
                .first_column()
                .into_iter()
                .map(|v| v as i64)
                .collect();
            let len = col.len();
            Tensor::from_data(TensorData::new(col, [len]), &device)
        };
        let last = cfg.num_stages - 1;
        let mut latent = stage_invariant[last].clone();
        let mut decoder = Vec::new();
        if let Some(decoder4) = &self.decoder4 {
            let up = nearest_upsample(latent, nearest(3));
            latent = span("decoder4", || {
                decoder4.forward(crate::host::cat_columns(vec![
                    up,
                    stage_invariant[3].clone(),
                ]))
            });
            decoder.push(latent.clone());
        }
        let up = nearest_upsample(latent, nearest(2));
        latent = span("decoder3", || {
            self.decoder3.forward(crate::host::cat_columns(vec![
                up,
                stage_invariant[2].clone(),
            ]))
        });
        decoder.push(latent.clone());
        let up = nearest_upsample(latent, nearest(1));
        let feats_f = span("decoder2", || {
            self.decoder2.forward(crate::host::cat_columns(vec![
                up,
                stage_invariant[1].clone(),
            ]))
        });
        decoder.push(feats_f.clone());
        decoder.reverse();
        Ok(BackboneOutput {
            feats_f,
            feats_c: x,
            stage_equivariant,
            stage_invariant,
            decoder,
        })
    }
}
