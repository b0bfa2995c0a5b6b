//! The learned SE3ET method: [`register_se3et`] loads a model (config + weights, by default the
//! shipped one) and registers two clouds with it, returning the same [`RegistrationResult`] as
//! the classical pipeline.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use se3et_cloud::PointCloud;
use se3et_cloud::voxel::{VoxelMode, voxel_subsample_points};
use se3et_model::burn::tensor::Device;
use se3et_model::config::{PoseEstimator, PoseSection, Se3etConfig};
use se3et_model::matching::ransac::{ransac_on_top_correspondences, top_correspondences};
pub use se3et_model::peak_memory_bytes;
use se3et_model::se3et::{Se3et, Se3etInput, StackedPyramid};
use se3et_model::test_util::tensor_values;
use se3et_registration::pipeline::{CorrespondencePoints, RegistrationResult, VoxelSource};
use se3et_registration::plausibility::{PlausibilityConfig, check_plausibility};
use se3et_registration::scale::{AutoVoxelConfig, measure_cloud};

use crate::models::{DEFAULT_MODEL, shipped_model};
use crate::{InputScale, PoseChoice};

/// How [`register_se3et`] obtains and runs the model.
///
/// With neither `config_path` nor `weights_path` nor `random_init` it runs the shipped model
/// `model` ([`DEFAULT_MODEL`] when `None`); `weights_path` alone gives those weights with that
/// model's config.
#[derive(Debug, Clone, PartialEq)]
pub struct NetworkOptions {
    /// The shipped model by name ([`crate::models::SHIPPED_MODELS`]); `None`: [`DEFAULT_MODEL`].
    pub model: Option<String>,
    /// The model config (TOML, `configs/*.toml`); `None`: the shipped model's.
    pub config_path: Option<PathBuf>,
    /// Safetensors weights with the official keys; required with `config_path` unless
    /// `random_init`; `None` without `config_path`: the shipped model's weights.
    pub weights_path: Option<PathBuf>,
    /// Use randomly initialised weights (for timing and smoke tests; the estimate is meaningless).
    pub random_init: bool,
    /// Seed of the random initialisation.
    pub seed: u64,
    /// Add `peak_memory_bytes` (process VmHWM) and the network stages to `timings_ms`.
    pub profile: bool,
    /// How the input is brought to the model's scale (default: auto).
    pub scale: InputScale,
}

/// Median point spacing of a cloud voxel-sampled at the model's first voxel, in those voxels:
/// the density the model is trained for. Measured on the 3DMatch test fragments, which are
/// voxelised at the 2.5 cm of the indoor configs (median nearest-neighbour distance 1.2 cm).
pub const TRAINED_SPACING_PER_VOXEL: f64 = 0.48;

/// The factor that brings `ref_` and `src` to the model's scale: `scale` itself when given, else
/// the power of two nearest (in log) to `TRAINED_SPACING_PER_VOXEL × init_voxel_size_m / s`,
/// where `s` is the larger point spacing of the two clouds ([`measure_cloud`]).
///
/// A power of two makes the rescaling exact in floating point: a cloud scaled by 2^k registers
/// to exactly the pose of the unscaled one, mapped back. The spacing tells the scale of clouds
/// sampled like the model's training data (voxelised); a cloud much denser than that is taken
/// as smaller than it is: voxelise it first or give the factor.
///
/// # Errors
/// A factor that is not finite and positive, or clouds whose spacing cannot be measured.
pub fn input_scale_factor(
    ref_: &PointCloud,
    src: &PointCloud,
    init_voxel_size_m: f64,
    scale: InputScale,
) -> anyhow::Result<f64> {
    match scale {
        InputScale::Factor(f) => {
            anyhow::ensure!(
                f.is_finite() && f > 0.0,
                "--scale must be `auto` or a positive factor, got {f}"
            );
            Ok(f)
        }
        InputScale::Auto => {
            let sample = AutoVoxelConfig::default().sample_points;
            let spacing = measure_cloud(&ref_.points, sample, "ref cloud")?
                .spacing_m
                .max(measure_cloud(&src.points, sample, "src cloud")?.spacing_m);
            anyhow::ensure!(
                spacing > 0.0,
                "--scale auto: all points coincide, no spacing to measure"
            );
            let ratio = TRAINED_SPACING_PER_VOXEL * init_voxel_size_m / spacing;
            Ok(2f64.powi(ratio.log2().round() as i32))
        }
    }
}

/// `points` multiplied by `factor`.
fn scaled(points: &[[f32; 3]], factor: f64) -> Vec<[f32; 3]> {
    let f = factor as f32;
    points.iter().map(|p| p.map(|c| c * f)).collect()
}

/// Loads the model of `options` on `device`: weights from `weights_path`, the shipped model when
/// no file is named, or random weights (seeded) when `random_init` is set, with a warning.
///
/// # Errors
/// A bad config or weights file, an unknown model name, both weights and `random_init`, both a
/// model name and a config, or a config without weights.
pub fn load_model(options: &NetworkOptions, device: &Device) -> anyhow::Result<Se3et> {
    options.validate()?;
    let shipped = shipped_model(options.model.as_deref())?;
    let config = match &options.config_path {
        Some(path) => Se3etConfig::from_file(path)?,
        None => shipped.config()?,
    };
    match (&options.weights_path, options.random_init) {
        (Some(path), _) => Se3et::load(&config, path, device)
            .with_context(|| format!("loading weights {}", path.display())),
        (None, true) => {
            tracing::warn!(
                seed = options.seed,
                "SE3ET runs with RANDOM weights (--random-init): the estimate is meaningless"
            );
            device.seed(options.seed);
            Ok(Se3et::init(&config, device)?)
        }
        (None, false) => Ok(Se3et::load_bytes(
            &config,
            shipped.weights().to_vec(),
            "",
            &shipped.source("model.safetensors"),
            device,
        )?),
    }
}

impl NetworkOptions {
    /// Checks that the options name one model, before anything is loaded.
    ///
    /// # Errors
    /// Both weights and `random_init`, a config without weights (the shipped weights belong to
    /// their shipped config only), or both a model name and a config.
    pub fn validate(&self) -> anyhow::Result<()> {
        if let (Some(name), Some(config)) = (&self.model, &self.config_path) {
            anyhow::bail!(
                "give either a shipped model (--model {name}, model=) or a model config \
                 (--config {}, config=), not both",
                config.display()
            );
        }
        match (&self.config_path, &self.weights_path, self.random_init) {
            (_, Some(_), true) => anyhow::bail!(
                "give either weights (--weights, weights=) or random initialisation \
                 (--random-init, random_init=True), not both"
            ),
            (Some(config), None, false) => anyhow::bail!(
                "the model config {} needs weights (--weights FILE, weights=PATH) or random \
                 initialisation for smoke tests; leave out both for the shipped model \
                 {DEFAULT_MODEL}",
                config.display()
            ),
            _ => Ok(()),
        }
    }
}

/// The (rescaled) points voxelised at the model's input voxel size (the network expects inputs
/// at `backbone.init_voxel_size`; already voxelised clouds are kept nearly unchanged).
fn network_input(
    points: &[[f32; 3]],
    voxel_size_m: f32,
    what: &str,
) -> anyhow::Result<Vec<[f32; 3]>> {
    voxel_subsample_points(points, voxel_size_m, VoxelMode::NearestToCentroid)
        .with_context(|| format!("voxelising the {what} cloud"))
}

/// Registers `src` onto `ref_` with the SE3ET network (reference §5: LGR or RANSAC as the config
/// says), loading the model of `options` first.
///
/// # Errors
/// Unreadable config or weights, a config/weights mismatch, clouds too small for the pyramid,
/// or no correspondence surviving fine matching.
pub fn register_se3et(
    ref_: &PointCloud,
    src: &PointCloud,
    options: &NetworkOptions,
) -> anyhow::Result<RegistrationResult> {
    let mut results = register_se3et_poses(ref_, src, options, None)?;
    Ok(results.remove(0))
}

/// [`register_se3et`] with one result per estimator of `poses` ([`register_with_model_poses`]),
/// or the config's estimator alone when `poses` is `None`; each result's `timings_ms` has the
/// model's `load` and a `total` that includes it.
///
/// # Errors
/// As [`register_se3et`] and [`register_with_model_poses`].
pub fn register_se3et_poses(
    ref_: &PointCloud,
    src: &PointCloud,
    options: &NetworkOptions,
    poses: Option<&[PoseChoice]>,
) -> anyhow::Result<Vec<RegistrationResult>> {
    let start = Instant::now();
    let network = LoadedNetwork::load(options)?;
    let load_ms = start.elapsed().as_secs_f64() * 1e3;
    let mut results = network.register_poses(ref_, src, options, poses)?;
    for result in &mut results {
        result.timings_ms.insert("load".to_string(), load_ms);
        *result.timings_ms.entry("total".to_string()).or_default() += load_ms;
    }
    Ok(results)
}

/// A network loaded once ([`load_model`]) on the default device, for many registrations.
pub struct LoadedNetwork {
    /// The network.
    pub model: Se3et,
    /// The device it runs on.
    pub device: Device,
}

impl LoadedNetwork {
    /// Loads the model of `options` (its `seed` draws the weights of `random_init`).
    ///
    /// # Errors
    /// As [`load_model`].
    pub fn load(options: &NetworkOptions) -> anyhow::Result<Self> {
        let device = se3et_model::default_device();
        let model = load_model(options, &device)?;
        Ok(Self { model, device })
    }

    /// [`register_with_model_poses`] on this network, or with its config's estimator alone
    /// when `poses` is `None`; of `options` only the input scale, profiling and the seed named
    /// in a random-weights warning are read (the model is this one), and `timings_ms` has no
    /// `load`.
    ///
    /// # Errors
    /// As [`register_with_model_poses`].
    pub fn register_poses(
        &self,
        ref_: &PointCloud,
        src: &PointCloud,
        options: &NetworkOptions,
        poses: Option<&[PoseChoice]>,
    ) -> anyhow::Result<Vec<RegistrationResult>> {
        let config_choice = [PoseChoice::of_config(&self.model.config().pose)];
        let poses = poses.unwrap_or(&config_choice);
        register_with_model_poses(&self.model, &self.device, ref_, src, options, poses)
    }

    /// [`register_se3et`] on this network: the config's estimator, `timings_ms` without
    /// `load` (`total` is this call's).
    ///
    /// # Errors
    /// Clouds too small for the pyramid, or no correspondence surviving fine matching.
    pub fn register(
        &self,
        ref_: &PointCloud,
        src: &PointCloud,
        options: &NetworkOptions,
    ) -> anyhow::Result<RegistrationResult> {
        Ok(self.register_poses(ref_, src, options, None)?.remove(0))
    }
}

impl PoseChoice {
    /// The estimator a model config selects (`pose.estimator`, `pose.ransac_num_correspondences`).
    pub fn of_config(pose: &PoseSection) -> Self {
        match pose.estimator {
            PoseEstimator::Lgr => Self::Lgr,
            PoseEstimator::Ransac => Self::Ransac(pose.ransac_num_correspondences),
        }
    }
}

/// One network forward on a pair ([`forward_pair`]): the model's output in its own (rescaled)
/// units, and what it takes to map it back.
pub struct NetworkForward {
    /// The model's output, in the rescaled units.
    pub output: se3et_model::se3et::Se3etOutput,
    /// The factor the input was multiplied by ([`input_scale_factor`]).
    pub factor: f64,
    /// The forward's wall-clock time without its own pose step, ms.
    pub forward_ms: f64,
    /// The input clouds' point spacing (the larger of the two), metres, input units.
    pub spacing_m: f64,
}

impl NetworkForward {
    /// The `num` highest-scoring fine correspondences (best first, [`top_correspondences`]) in
    /// the input's units.
    pub fn top_correspondences(&self, num: usize) -> CorrespondencePoints {
        let matches = &self.output.correspondences;
        let top = top_correspondences(&matches.scores, num);
        let unscale = 1.0 / self.factor;
        let pick = |points: &[[f32; 3]]| {
            scaled(&top.iter().map(|&i| points[i]).collect::<Vec<_>>(), unscale)
        };
        CorrespondencePoints {
            ref_points: pick(&matches.ref_points),
            src_points: pick(&matches.src_points),
        }
    }
}

/// The network forward of [`register_with_model_poses`] (reference §3–§5: input at the model's
/// scale and voxel, pyramid, backbone, transformer, matching, the config's pose estimator).
///
/// # Errors
/// Clouds too small for the pyramid, or no correspondence surviving fine matching.
pub fn forward_pair(
    model: &Se3et,
    device: &Device,
    ref_: &PointCloud,
    src: &PointCloud,
    options: &NetworkOptions,
) -> anyhow::Result<NetworkForward> {
    let total = Instant::now();
    let config = model.config();
    let factor = input_scale_factor(ref_, src, config.backbone.init_voxel_size, options.scale)?;
    let voxel = config.backbone.init_voxel_size as f32;
    let ref_points = network_input(&scaled(&ref_.points, factor), voxel, "ref")?;
    let src_points = network_input(&scaled(&src.points, factor), voxel, "src")?;
    let output = model
        .forward(
            Se3etInput::Clouds {
                ref_points,
                src_points,
            },
            device,
        )
        .context("SE3ET forward")?;
    // The forward's time without its own pose step; each estimator adds its own.
    let forward_ms =
        total.elapsed().as_secs_f64() * 1e3 - output.timings_ms.get("pose").copied().unwrap_or(0.0);
    let sample = AutoVoxelConfig::default().sample_points;
    let spacing_m = measure_cloud(&ref_.points, sample, "ref cloud")?
        .spacing_m
        .max(measure_cloud(&src.points, sample, "src cloud")?.spacing_m);
    Ok(NetworkForward {
        output,
        factor,
        forward_ms,
        spacing_m,
    })
}

/// One network forward, then one result per estimator of `poses` on its fine correspondences
/// (in that order): the official sweep of LGR and RANSAC on the top-N correspondences, without
/// running the network again ([`forward_pair`], then [`results_of_forward`]).
///
/// # Errors
/// As [`forward_pair`] and [`results_of_forward`].
pub fn register_with_model_poses(
    model: &Se3et,
    device: &Device,
    ref_: &PointCloud,
    src: &PointCloud,
    options: &NetworkOptions,
    poses: &[PoseChoice],
) -> anyhow::Result<Vec<RegistrationResult>> {
    anyhow::ensure!(!poses.is_empty(), "no pose estimator given");
    let forward = forward_pair(model, device, ref_, src, options)?;
    results_of_forward(model.config(), &forward, ref_, src, options, poses)
}

/// One result per estimator of `poses` on the correspondences of `forward`. Each result's
/// `timings_ms.pose` is its estimator's, and `total` the forward's plus that.
///
/// `reliable` is the FPFH pipeline's rule applied to the estimate: at least 3 correspondences
/// agree with it, LGR did not fall back to a fit on all correspondences, and it passes the
/// plausibility checks on the clouds as given ([`check_plausibility`]: inliers, RMSE, overlap
/// coverage, no degenerate overlap).
///
/// # Errors
/// No estimator given, or RANSAC with fewer than 3 correspondences.
pub fn results_of_forward(
    config: &Se3etConfig,
    forward: &NetworkForward,
    ref_: &PointCloud,
    src: &PointCloud,
    options: &NetworkOptions,
    poses: &[PoseChoice],
) -> anyhow::Result<Vec<RegistrationResult>> {
    anyhow::ensure!(!poses.is_empty(), "no pose estimator given");
    let NetworkForward {
        output,
        factor,
        forward_ms,
        spacing_m: spacing,
    } = forward;
    let (factor, forward_ms, spacing) = (*factor, *forward_ms, *spacing);
    let correspondences = &output.correspondences;
    let radius = config.fine_matching.acceptance_radius;
    let num_correspondences = correspondences.scores.len();
    let config_choice = PoseChoice::of_config(&config.pose);
    let unscale = |points: &[[f32; 3]]| scaled(points, 1.0 / factor);
    let mut results = Vec::with_capacity(poses.len());
    for &choice in poses {
        let start = Instant::now();
        // The forward already ran the config's estimator, and always LGR.
        let scaled_pose = match choice {
            PoseChoice::Lgr => correspondences.ref_from_src,
            _ if choice == config_choice => output.ref_from_src,
            PoseChoice::Ransac(n) => ransac_on_top_correspondences(
                correspondences,
                &PoseSection {
                    estimator: PoseEstimator::Ransac,
                    ransac_num_correspondences: n,
                    ..config.pose.clone()
                },
            )
            .with_context(|| format!("pose by {choice}"))?,
        };
        let pose_ms = if choice == config_choice {
            output.timings_ms.get("pose").copied().unwrap_or(0.0)
        } else {
            start.elapsed().as_secs_f64() * 1e3
        };
        let num_inliers = correspondences
            .ref_points
            .iter()
            .zip(&correspondences.src_points)
            .filter(|(r, s)| {
                let a = se3et_geometry::se3::transform_point(&scaled_pose, s);
                se3et_cloud::neighbors::squared_distance(r, &a) < radius * radius
            })
            .count();
        let inlier_ratio = num_inliers as f64 / num_correspondences.max(1) as f64;
        // p_ref f = R (p_src f) + t, so in the input's units p_ref = R p_src + t / f.
        let mut ref_from_src = scaled_pose;
        ref_from_src.translation.vector /= factor;
        let plausibility = check_plausibility(
            &ref_.points,
            &src.points,
            &ref_from_src,
            spacing,
            &PlausibilityConfig::default(),
        )?;

        let mut warnings = Vec::new();
        if factor != 1.0 {
            warnings.push(format!(
                "input scaled by {factor} to the model's scale (first voxel {} m); the pose is \
                 mapped back",
                config.backbone.init_voxel_size
            ));
        }
        if options.random_init {
            warnings.push(format!(
                "random weights (--random-init, seed {}): the estimate is meaningless",
                options.seed
            ));
        }
        let fell_back = choice == PoseChoice::Lgr && correspondences.used_fallback;
        if fell_back {
            warnings.push(
                "no patch pair had 3 fine correspondences: LGR started from a fit on all of them"
                    .into(),
            );
        }
        if num_inliers < 3 {
            warnings.push(format!(
                "only {num_inliers} correspondences agree with the estimate"
            ));
        }
        warnings.extend(plausibility.failures.iter().cloned());

        let mut timings_ms = std::collections::BTreeMap::new();
        if options.profile {
            for stage in ["pyramid", "backbone", "transformer", "matching"] {
                if let Some(&ms) = output.timings_ms.get(stage) {
                    timings_ms.insert(stage.to_string(), ms);
                }
            }
            timings_ms.insert("pose".to_string(), pose_ms);
            if let Some(bytes) = peak_memory_bytes() {
                // Not a time: the process's peak resident memory, in bytes.
                timings_ms.insert("peak_memory_bytes".to_string(), bytes as f64);
            }
        } else if let Some(&ms) = output.timings_ms.get("total") {
            timings_ms.insert("network".to_string(), ms);
        }
        timings_ms.insert("total".to_string(), forward_ms + pose_ms);

        results.push(RegistrationResult {
            ref_from_src,
            method: "se3et".to_string(),
            num_correspondences,
            inlier_ratio,
            timings_ms,
            reliable: !options.random_init
                && num_inliers >= 3
                && !fell_back
                && plausibility.passed(),
            warnings,
            fitness: plausibility.fitness,
            inlier_rmse_m: plausibility.inlier_rmse_m,
            voxel_size_m: config.backbone.init_voxel_size / factor,
            voxel_size_source: VoxelSource::Model,
            scale_factor: factor,
            plausibility: Some(plausibility),
            correspondences: Some(CorrespondencePoints {
                ref_points: unscale(&correspondences.ref_points),
                src_points: unscale(&correspondences.src_points),
            }),
            hypotheses: Vec::new(),
        });
    }
    Ok(results)
}

/// Per-point features of one cloud from the model's backbone.
#[derive(Debug, Clone, PartialEq)]
pub struct CloudFeatures {
    /// The fine points (pyramid stage 1), `(N_f, 3)`.
    pub points_f: Vec<[f32; 3]>,
    /// Their invariant features, row-major `(N_f, dim_f)`.
    pub feats_f: Vec<f32>,
    /// Width of a fine feature.
    pub dim_f: usize,
    /// The superpoints (last stage), `(N_c, 3)`.
    pub points_c: Vec<[f32; 3]>,
    /// Their equivariant features' maximum over the anchors (invariant), row-major `(N_c, dim_c)`.
    pub feats_c: Vec<f32>,
    /// Width of a superpoint feature.
    pub dim_c: usize,
}

/// The backbone features of `cloud` alone, voxelised at the model's input voxel size. The
/// backbone sees each cloud of a pair separately, so these are the features the network would
/// compute for the cloud in any pair (before the transformer mixes the two clouds).
///
/// # Errors
/// A cloud too small for the pyramid.
pub fn cloud_features(
    model: &Se3et,
    device: &Device,
    cloud: &PointCloud,
) -> anyhow::Result<CloudFeatures> {
    let config = model.config();
    let points = network_input(
        &cloud.points,
        config.backbone.init_voxel_size as f32,
        "input",
    )?;
    // The pyramid is built for a pair: the cloud is given as both, and its ref half kept.
    let pyramid = se3et_cloud::pyramid::build_pyramid(&points, &points, &config.pyramid_config())
        .context("building the neighbour pyramid")?;
    let stacked = StackedPyramid::from_pyramid(&pyramid, device)?;
    let backbone = model.backbone.forward(&stacked.input)?;
    let last = pyramid.lengths.len() - 1;
    let (num_f, num_c) = (pyramid.lengths[1][0], pyramid.lengths[last][0]);
    let [_, dim_f] = backbone.feats_f.dims();
    let [_, num_anchors, dim_c] = backbone.feats_c.dims();
    let mut feats_f = tensor_values(&backbone.feats_f);
    feats_f.truncate(num_f * dim_f);
    let equivariant = tensor_values(&backbone.feats_c);
    let feats_c = (0..num_c * dim_c)
        .map(|i| {
            let (row, channel) = (i / dim_c, i % dim_c);
            (0..num_anchors)
                .map(|a| equivariant[(row * num_anchors + a) * dim_c + channel])
                .fold(f32::NEG_INFINITY, f32::max)
        })
        .collect();
    Ok(CloudFeatures {
        points_f: pyramid.points[1][..num_f].to_vec(),
        feats_f,
        dim_f,
        points_c: pyramid.points[last][..num_c].to_vec(),
        feats_c,
        dim_c,
    })
}

#[cfg(test)]
mod tests;
