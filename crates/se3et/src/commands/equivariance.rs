//! `se3et equivariance`: rotate the input by each of the 24 octahedral rotations and measure how
//! far the network is from equivariance, stage by stage, and how far the rotated pose estimate is
//! from the rotation-composed original.
//!
//! The pyramid is built once and its points are rotated in place (the rotations have entries in
//! {-1, 0, 1}, so this is exact in f32 and the neighbour tables stay valid): the numbers measure
//! the network, not the voxel grid. Equivariant features are compared after the anchor
//! permutation of the rotation (`rotated[:, perm_g] = original`), invariant ones directly; both as
//! `max |a - b| / max |b|`.

use std::path::PathBuf;

/// Arguments of `se3et equivariance`.
#[derive(clap::Args)]
pub struct Args {
    /// The shipped model to test (`se3et models` lists them); default: se3et-i2-adapt3dm.
    #[arg(long, value_name = "NAME", conflicts_with = "config")]
    pub model: Option<String>,
    /// Model configuration (TOML, e.g. configs/tiny.toml); default: the shipped model's.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Network weights (safetensors with the official keys); default: the shipped model's.
    #[arg(long, conflicts_with = "random_init")]
    pub weights: Option<PathBuf>,
    /// Use random weights (seeded by --seed).
    #[arg(long)]
    pub random_init: bool,
    /// Seed of --random-init.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// The reference cloud.
    pub cloud: PathBuf,
    /// The source cloud (default: the reference cloud again).
    pub src: Option<PathBuf>,
    /// Write the report as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

#[cfg(feature = "network")]
mod imp {
    use super::Args;
    use anyhow::Context;
    use nalgebra::{Isometry3, Matrix3, Rotation3, UnitQuaternion};
    use se3et::network::{NetworkOptions, load_model};
    use serde::Serialize;
    use std::path::PathBuf;
    /// Errors of one stage under one rotation.
    #[derive(Debug, Clone, Serialize)]
    struct StageError {
        stage: String,
        equivariant_rel_error: Option<f64>,
        invariant_rel_error: Option<f64>,
    }

    /// Errors under one rotation.
    #[derive(Debug, Clone, Serialize)]
    struct RotationReport {
        rotation: usize,
        stages: Vec<StageError>,
        pose_rre_deg: f64,
        pose_rte_m: f64,
    }

    /// The whole report.
    #[derive(Debug, Clone, Serialize)]
    struct Report {
        config: String,
        random_init: bool,
        num_rotations: usize,
        rotations: Vec<RotationReport>,
        max_equivariant_rel_error: f64,
        max_invariant_rel_error: f64,
        max_rel_error: f64,
        max_pose_rre_deg: f64,
    }

    use se3et::model::backbone::tables::{anchor_permutation, octahedral_rotations};
    use se3et::model::burn::tensor::{Device, Int, Tensor, TensorData};
    use se3et::model::se3et::{Se3etInput, Se3etOutput, StackedPyramid};
    use se3et::model::test_util::tensor_values;

    fn relative_error(a: &[f32], b: &[f32]) -> f64 {
        let scale = b.iter().fold(0.0f64, |m, v| m.max(f64::from(v.abs())));
        let diff = a
            .iter()
            .zip(b)
            .fold(0.0f64, |m, (x, y)| m.max(f64::from((x - y).abs())));
        if scale > 0.0 { diff / scale } else { diff }
    }

    fn rotate(points: &[[f32; 3]], m: &Matrix3<f64>) -> Vec<[f32; 3]> {
        points
            .iter()
            .map(|p| std::array::from_fn(|i| (0..3).map(|j| m[(i, j)] as f32 * p[j]).sum::<f32>()))
            .collect()
    }

    /// `x` with the anchor axis `dim` read in the order `perm`.
    fn permuted<const D: usize>(x: &Tensor<D>, dim: usize, perm: &[usize; 6]) -> Vec<f32> {
        let idx: Vec<i64> = perm.iter().map(|&p| p as i64).collect();
        let idx = Tensor::<1, Int>::from_data(TensorData::new(idx, [6]), &x.device());
        tensor_values(&x.clone().select(dim, idx))
    }

    fn stage_errors(
        rotated: &Se3etOutput,
        base: &Se3etOutput,
        perm: &[usize; 6],
    ) -> Vec<StageError> {
        let mut out = Vec::new();
        let (rb, bb) = (&rotated.backbone, &base.backbone);
        for (i, (r, b)) in rb
            .stage_equivariant
            .iter()
            .zip(&bb.stage_equivariant)
            .enumerate()
        {
            let inv = rb
                .stage_invariant
                .get(i)
                .zip(bb.stage_invariant.get(i))
                .map(|(r, b)| relative_error(&tensor_values(r), &tensor_values(b)));
            out.push(StageError {
                stage: format!("backbone.stage{}", i + 1),
                equivariant_rel_error: Some(relative_error(
                    &permuted(r, 1, perm),
                    &tensor_values(b),
                )),
                invariant_rel_error: inv,
            });
        }
        out.push(StageError {
            stage: "backbone.feats_f".into(),
            equivariant_rel_error: None,
            invariant_rel_error: Some(relative_error(
                &tensor_values(&rb.feats_f),
                &tensor_values(&bb.feats_f),
            )),
        });
        for (i, (r, b)) in rotated
            .transformer
            .blocks
            .iter()
            .zip(&base.transformer.blocks)
            .enumerate()
        {
            let eq = [
                (&r.ref_equivariant, &b.ref_equivariant),
                (&r.src_equivariant, &b.src_equivariant),
            ]
            .into_iter()
            .filter_map(|(r, b)| {
                Some(relative_error(
                    &permuted(r.as_ref()?, 0, perm),
                    &tensor_values(b.as_ref()?),
                ))
            })
            .reduce(f64::max);
            let inv = [
                (&r.ref_invariant, &b.ref_invariant),
                (&r.src_invariant, &b.src_invariant),
            ]
            .into_iter()
            .filter_map(|(r, b)| {
                Some(relative_error(
                    &tensor_values(r.as_ref()?),
                    &tensor_values(b.as_ref()?),
                ))
            })
            .reduce(f64::max);
            out.push(StageError {
                stage: format!("transformer.layers.{i}({})", r.kind.name()),
                equivariant_rel_error: eq,
                invariant_rel_error: inv,
            });
        }
        out.push(StageError {
            stage: "transformer.output".into(),
            equivariant_rel_error: None,
            invariant_rel_error: Some(
                relative_error(
                    &tensor_values(&rotated.ref_feats_c),
                    &tensor_values(&base.ref_feats_c),
                )
                .max(relative_error(
                    &tensor_values(&rotated.src_feats_c),
                    &tensor_values(&base.src_feats_c),
                )),
            ),
        });
        out
    }

    pub(super) fn run(args: Args) -> anyhow::Result<()> {
        let device = se3et::model::default_device();
        let options = NetworkOptions {
            model: args.model.clone(),
            config_path: args.config.clone(),
            weights_path: args.weights.clone(),
            random_init: args.random_init,
            seed: args.seed,
            profile: false,
            scale: se3et::InputScale::Factor(1.0),
        };
        let model = load_model(&options, &device)?;
        let config = model.config().clone();
        let read = |path: &PathBuf| -> anyhow::Result<Vec<[f32; 3]>> {
            let cloud = se3et::cloud::io::read(path)
                .with_context(|| format!("reading {}", path.display()))?;
            Ok(se3et::cloud::voxel::voxel_subsample_points(
                &cloud.points,
                config.backbone.init_voxel_size as f32,
                se3et::cloud::voxel::VoxelMode::NearestToCentroid,
            )?)
        };
        let ref_points = read(&args.cloud)?;
        let src_points = match &args.src {
            Some(path) => read(path)?,
            None => ref_points.clone(),
        };
        let pyramid = se3et::cloud::pyramid::build_pyramid(
            &ref_points,
            &src_points,
            &config.pyramid_config(),
        )?;
        let pyramid = StackedPyramid::from_pyramid(&pyramid, &device)?;
        let forward = |p: StackedPyramid, device: &Device| {
            model.forward_keeping_stages(Se3etInput::Pyramid(Box::new(p)), device)
        };
        let base = forward(pyramid.clone(), &device)?;

        let mut rotations = Vec::new();
        for (g, m) in octahedral_rotations().iter().enumerate() {
            let perm = anchor_permutation(m);
            let mut rotated_input = pyramid.input.clone();
            rotated_input.points = rotated_input.points.iter().map(|p| rotate(p, m)).collect();
            let rotated = forward(
                StackedPyramid::new(rotated_input, pyramid.lengths.clone())?,
                &device,
            )?;
            // Both clouds rotated by R: the estimate should be R · T · Rᵀ.
            let r = Isometry3::from_parts(
                nalgebra::Translation3::identity(),
                UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*m)),
            );
            let expected = r * base.ref_from_src * r.inverse();
            rotations.push(RotationReport {
                rotation: g,
                stages: stage_errors(&rotated, &base, &perm),
                pose_rre_deg: se3et::registration::metrics::rre_deg(
                    &rotated.ref_from_src,
                    &expected,
                ),
                pose_rte_m: se3et::registration::metrics::rte_m(&rotated.ref_from_src, &expected),
            });
        }
        let fold = |pick: &dyn Fn(&StageError) -> Option<f64>| {
            rotations
                .iter()
                .flat_map(|r| r.stages.iter().filter_map(pick))
                .fold(0.0, f64::max)
        };
        let max_eq = fold(&|s| s.equivariant_rel_error);
        let max_inv = fold(&|s| s.invariant_rel_error);
        let report = Report {
            config: args.config.as_ref().map_or_else(
                || {
                    let name = args.model.as_deref();
                    format!("shipped {}", name.unwrap_or(se3et::models::DEFAULT_MODEL))
                },
                |path| path.display().to_string(),
            ),
            random_init: args.random_init,
            num_rotations: rotations.len(),
            max_pose_rre_deg: rotations.iter().map(|r| r.pose_rre_deg).fold(0.0, f64::max),
            rotations,
            max_equivariant_rel_error: max_eq,
            max_invariant_rel_error: max_inv,
            max_rel_error: max_eq.max(max_inv),
        };
        let mut stdout = std::io::stdout().lock();
        use std::io::Write;
        writeln!(
            stdout,
            "{:<40} {:>14} {:>14}",
            "stage (max over 24 rotations)", "equivariant", "invariant"
        )?;
        let stages: Vec<String> = report.rotations[0]
            .stages
            .iter()
            .map(|s| s.stage.clone())
            .collect();
        for (i, stage) in stages.iter().enumerate() {
            let col = |pick: &dyn Fn(&StageError) -> Option<f64>| {
                report
                    .rotations
                    .iter()
                    .filter_map(|r| pick(&r.stages[i]))
                    .reduce(f64::max)
                    .map_or("-".to_string(), |v| format!("{v:.3e}"))
            };
            writeln!(
                stdout,
                "{stage:<40} {:>14} {:>14}",
                col(&|s| s.equivariant_rel_error),
                col(&|s| s.invariant_rel_error)
            )?;
        }
        writeln!(
            stdout,
            "max_rel_error {:.3e}  max_pose_rre_deg {:.4}",
            report.max_rel_error, report.max_pose_rre_deg
        )?;
        if let Some(path) = &args.json {
            std::fs::write(path, serde_json::to_string_pretty(&report)?)
                .with_context(|| format!("writing {}", path.display()))?;
        }
        Ok(())
    }
}

/// Runs `se3et equivariance`.
///
/// # Errors
/// Unreadable inputs, a bad config or weights, or a failing forward pass.
pub fn run(args: Args) -> anyhow::Result<()> {
    #[cfg(feature = "network")]
    {
        imp::run(args)
    }
    #[cfg(not(feature = "network"))]
    {
        let _ = args;
        anyhow::bail!("`se3et equivariance` needs the `network` feature")
    }
}
