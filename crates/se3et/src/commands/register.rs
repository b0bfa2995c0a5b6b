//! `se3et register`: register two clouds and print `ref_from_src`.

use std::fmt::Write as _;
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use nalgebra::{Isometry3, Matrix4};
use se3et::registration::metrics::{rre_deg, rte_m};
use se3et::{
    FpfhPipelineConfig, InputScale, Method, PointCloud, PoseChoice, RegisterOptions,
    RegistrationResult, VoxelSize,
};

/// Registration methods on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum MethodArg {
    /// Both methods on the pair, every hypothesis verified on the clouds, the best one returned
    /// (needs the `network` feature; the network flags apply to its network).
    Auto,
    /// Classical global pipeline: voxel, normals, FPFH, mutual matching, RANSAC, point-to-plane ICP.
    Fpfh,
    /// The SE3ET network: the shipped model unless --config/--weights name another (needs the
    /// `network` feature; uses --config, --weights, --random-init, --profile).
    Se3et,
}

/// The default method: `auto`, or in a build without the network the one method it has.
const DEFAULT_METHOD: MethodArg = if cfg!(feature = "network") {
    MethodArg::Auto
} else {
    MethodArg::Fpfh
};

/// Method flags shared by `register` and `eval`.
#[derive(Debug, Clone, clap::Args)]
pub struct MethodArgs {
    /// Registration method (`fpfh` by default in a build without the `network` feature).
    #[arg(long, value_enum, default_value_t = DEFAULT_METHOD)]
    pub method: MethodArg,
    /// Voxel size of the FPFH pipeline: `auto` (chosen from the two clouds' point spacing,
    /// extent and point count) or metres; its radii and thresholds scale with it.
    #[arg(long, default_value = "auto")]
    pub voxel_size: VoxelSize,
    /// (--method se3et) factor the input coordinates are multiplied by to match the model's scale:
    /// `auto` (from the clouds' point spacing against the model's first voxel) or a number
    /// (`1` turns rescaling off); the pose is mapped back to the input's units.
    #[arg(long, default_value = "auto")]
    pub scale: InputScale,
    /// Seed of every random choice (RANSAC sampling).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Skip the ICP refinement of the FPFH pipeline (RANSAC estimate only).
    #[arg(long)]
    pub no_icp: bool,
    /// (--method se3et, auto) the shipped model to run (`se3et models` lists them); default:
    /// se3et-i2-adapt3dm. With --weights, its config with those weights.
    #[arg(long, value_name = "NAME", conflicts_with = "config")]
    pub model: Option<String>,
    /// (--method se3et) model configuration file (TOML), with --weights or --random-init;
    /// default: the shipped model's.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// (--method se3et) network weights (safetensors or an official checkpoint); default: the
    /// shipped model's.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// (--method se3et) run with randomly initialised weights (for timing and smoke tests).
    #[arg(long)]
    pub random_init: bool,
    /// (--method se3et) add peak memory and per-stage network timings to the JSON `timings_ms`.
    #[arg(long)]
    pub profile: bool,
}

impl MethodArgs {
    /// The FPFH pipeline settings these flags select.
    pub fn fpfh_config(&self) -> FpfhPipelineConfig {
        FpfhPipelineConfig {
            voxel_size: self.voxel_size,
            seed: self.seed,
            icp_refine: !self.no_icp,
            ..FpfhPipelineConfig::default()
        }
    }

    /// Registers `src` onto `ref_` with the selected method; `seed` overrides `--seed`. A guess
    /// `init` of `ref_from_src` is one more hypothesis of `auto`; for the other methods it
    /// competes with their answer on the clouds ([`se3et::guess::with_guess`]).
    ///
    /// # Errors
    /// When the method fails or is not available.
    pub fn register(
        &self,
        ref_: &PointCloud,
        src: &PointCloud,
        seed: u64,
        init: Option<&Isometry3<f64>>,
    ) -> anyhow::Result<RegistrationResult> {
        let mut results =
            self.register_labelled(&Prepared::Nothing, ref_, src, seed, None, init)?;
        let answer = results.remove(0).1.map_err(anyhow::Error::msg)?;
        match init {
            None => Ok(answer),
            Some(_) if self.method == MethodArg::Auto => Ok(answer),
            #[cfg(feature = "network")]
            Some(guess) => {
                let mut config = self.auto_config();
                config.fpfh.seed = seed;
                se3et::guess::with_guess(ref_, src, answer, guess, &config)
            }
            #[cfg(not(feature = "network"))]
            Some(_) => anyhow::bail!(
                "this build of se3et has no network, whose verification --init uses: rebuild \
                 with the default `network` feature, or refine the guess alone with `se3et refine`"
            ),
        }
    }

    /// The labels of [`Self::register_labelled`]'s results, in order: `None` for a method's
    /// own estimate alone; with `poses`, the estimators; for `auto`, `auto` then the FPFH
    /// pipeline's and the network's estimators' own results (`fpfh`, `se3et/lgr`, ...).
    pub fn labels(&self, poses: Option<&[PoseChoice]>) -> Vec<Option<String>> {
        match (self.method, poses) {
            (MethodArg::Auto, _) => {
                #[cfg(feature = "network")]
                let network = poses.map_or_else(|| self.auto_config().network_poses, <[_]>::to_vec);
                #[cfg(not(feature = "network"))]
                let network = poses.map_or_else(Vec::new, <[_]>::to_vec);
                ["auto".to_string(), "fpfh".to_string()]
                    .into_iter()
                    .chain(network.iter().map(|p| format!("se3et/{p}")))
                    .map(Some)
                    .collect()
            }
            (_, Some(poses)) => poses.iter().map(|p| Some(p.to_string())).collect(),
            (_, None) => vec![None],
        }
    }

    #[cfg(feature = "network")]
    /// The `auto` method's settings these flags select (its FPFH pipeline's as `--voxel-size`,
    /// `--no-icp` and `--seed` say).
    pub fn auto_config(&self) -> se3et::auto::AutoConfig {
        se3et::auto::AutoConfig {
            fpfh: self.fpfh_config(),
            ..se3et::auto::AutoConfig::default()
        }
    }

    /// [`Self::register_poses`] with one labelled outcome per entry of [`Self::labels`]; for
    /// `auto`, a component that failed while the answer did not is an `Err` of its own, and
    /// `init` (a guess of `ref_from_src`) one more hypothesis.
    ///
    /// # Errors
    /// When the method fails as a whole.
    pub fn register_labelled(
        &self,
        prepared: &Prepared,
        ref_: &PointCloud,
        src: &PointCloud,
        seed: u64,
        poses: Option<&[PoseChoice]>,
        init: Option<&Isometry3<f64>>,
    ) -> anyhow::Result<Labelled> {
        let labels = self.labels(poses);
        if self.method != MethodArg::Auto {
            let results = self.register_poses(prepared, ref_, src, seed, poses)?;
            return Ok(labels
                .into_iter()
                .zip(results.into_iter().map(Ok))
                .collect());
        }
        #[cfg(feature = "network")]
        {
            let loaded;
            let network = match prepared {
                Prepared::Network(network) => network.as_ref(),
                Prepared::Nothing => {
                    loaded = se3et::network::LoadedNetwork::load(&self.network_options(self.seed))?;
                    &loaded
                }
            };
            let mut config = self.auto_config();
            config.fpfh.seed = seed;
            if let Some(poses) = poses {
                config.network_poses = poses.to_vec();
            }
            let outcome = se3et::auto::register_auto(
                network,
                ref_,
                src,
                &self.network_options(self.seed),
                &config,
                init,
            )?;
            let failed = |what: &str| {
                Err(format!(
                    "{what} gave no estimate (see the auto result's warnings)"
                ))
            };
            let mut outcomes = vec![
                Ok(outcome.result),
                outcome.fpfh.ok_or(()).or_else(|()| failed("FPFH")),
            ];
            let mut network = outcome.network.into_iter();
            outcomes.extend(
                (2..labels.len())
                    .map(|_| network.next().ok_or(()).or_else(|()| failed("the network"))),
            );
            Ok(labels.into_iter().zip(outcomes).collect())
        }
        #[cfg(not(feature = "network"))]
        let _ = init;
        #[cfg(not(feature = "network"))]
        anyhow::bail!(
            "this build of se3et has no network, which --method auto needs: rebuild with the \
             default `network` feature, or use --method fpfh"
        )
    }

    /// What to load once before registering many pairs: the network of `--method se3et` (with
    /// `--random-init`, weights drawn from `--seed`, the same for every pair).
    ///
    /// # Errors
    /// A bad config or weights file.
    pub fn prepare(&self) -> anyhow::Result<Prepared> {
        match self.method {
            #[cfg(feature = "network")]
            MethodArg::Se3et | MethodArg::Auto => Ok(Prepared::Network(Box::new(
                se3et::network::LoadedNetwork::load(&self.network_options(self.seed))?,
            ))),
            _ => Ok(Prepared::Nothing),
        }
    }

    #[cfg(feature = "network")]
    fn network_options(&self, seed: u64) -> se3et::network::NetworkOptions {
        se3et::network::NetworkOptions {
            model: self.model.clone(),
            config_path: self.config.clone(),
            weights_path: self.weights.clone(),
            random_init: self.random_init,
            seed,
            profile: self.profile,
            scale: self.scale,
        }
    }

    /// One result per pose estimator of `poses` (the learned method only: one forward, then
    /// each estimator on its correspondences); `None` gives the method's own estimate alone.
    /// The network is `prepared`'s when it holds one ([`Self::prepare`]), else loaded for this
    /// call (its `timings_ms` then have `load`). `auto` goes through [`Self::register_labelled`],
    /// the one method dispatch of the command line.
    ///
    /// # Errors
    /// When the method fails or is not available, or `poses` is given for FPFH.
    // Without the network, nothing is prepared.
    #[cfg_attr(not(feature = "network"), allow(unused_variables))]
    fn register_poses(
        &self,
        prepared: &Prepared,
        ref_: &PointCloud,
        src: &PointCloud,
        seed: u64,
        poses: Option<&[PoseChoice]>,
    ) -> anyhow::Result<Vec<RegistrationResult>> {
        match self.method {
            MethodArg::Auto => {
                anyhow::bail!("the auto method has labelled results: register_labelled runs it")
            }
            MethodArg::Fpfh => {
                anyhow::ensure!(
                    poses.is_none(),
                    "--poses chooses among the learned method's estimators: it needs --method se3et"
                );
                let options = RegisterOptions {
                    method: Method::Fpfh,
                    fpfh: FpfhPipelineConfig {
                        seed,
                        ..self.fpfh_config()
                    },
                };
                Ok(vec![se3et::register(ref_, src, &options)?])
            }
            #[cfg(feature = "network")]
            MethodArg::Se3et => match prepared {
                // The seed its weights were drawn from: the network draws nothing per pair.
                Prepared::Network(network) => {
                    network.register_poses(ref_, src, &self.network_options(self.seed), poses)
                }
                Prepared::Nothing => se3et::network::register_se3et_poses(
                    ref_,
                    src,
                    &self.network_options(seed),
                    poses,
                ),
            },
            #[cfg(not(feature = "network"))]
            MethodArg::Se3et => anyhow::bail!(
                "this build of se3et has no network: rebuild with the default `network` feature, \
                 or use --method fpfh"
            ),
        }
    }
}

/// The outcomes of [`MethodArgs::register_labelled`]: a label (see [`MethodArgs::labels`]) and
/// the result, or why that component gave none.
pub type Labelled = Vec<(Option<String>, Result<RegistrationResult, String>)>;

/// What a command loads once for many registrations ([`MethodArgs::prepare`]).
pub enum Prepared {
    /// Nothing to load (FPFH).
    Nothing,
    /// The loaded network.
    #[cfg(feature = "network")]
    Network(Box<se3et::network::LoadedNetwork>),
}

/// Arguments of `se3et register`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Reference cloud (PLY, PCD, NPY, XYZ or KITTI .bin, by extension).
    pub ref_path: PathBuf,
    /// Source cloud, registered onto the reference.
    pub src_path: PathBuf,
    /// Method flags.
    #[command(flatten)]
    pub method: MethodArgs,
    /// A guess of `ref_from_src` as a 4x4 text file (4 rows of 4 numbers): refined by ICP and
    /// verified against the method's hypotheses; it is returned only when it verifies better.
    #[arg(long, value_name = "FILE")]
    pub init: Option<PathBuf>,
    /// What to write and print.
    #[command(flatten)]
    pub outputs: Outputs,
}

/// The outputs of `register` and `refine`.
#[derive(Debug, Clone, clap::Args)]
pub struct Outputs {
    /// Write the result as JSON (ref_from_src rows, method, correspondences, timings, ...).
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Write the source cloud transformed into the reference frame (format by extension).
    #[arg(long)]
    pub output_aligned: Option<PathBuf>,
    /// Ground truth `ref_from_src` as a 4x4 text file (4 rows of 4 numbers); prints RRE and RTE.
    #[arg(long)]
    pub gt: Option<PathBuf>,
    /// Draw the pair before and after alignment, from two viewpoints, into this PNG.
    #[arg(long)]
    pub render: Option<PathBuf>,
    /// With --render: leave the correspondences out of the picture.
    #[arg(long)]
    pub render_no_correspondences: bool,
}

/// Reads a 4x4 transform written as 4 rows of 4 whitespace- or comma-separated numbers.
///
/// # Errors
/// When the file is missing, malformed, or not a rigid transform.
pub fn read_matrix_file(path: &Path) -> anyhow::Result<Isometry3<f64>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let values: Vec<f64> = text
        .split(|c: char| c.is_whitespace() || c == ',')
        .filter(|t| !t.is_empty())
        .map(|t| {
            t.parse::<f64>()
                .with_context(|| format!("{}: `{t}` is not a number", path.display()))
        })
        .collect::<anyhow::Result<_>>()?;
    anyhow::ensure!(
        values.len() == 16,
        "{}: expected 16 numbers (a 4x4 matrix), found {}",
        path.display(),
        values.len()
    );
    let m = Matrix4::from_row_slice(&values);
    se3et::geometry::se3::isometry_from_matrix(&m)
        .with_context(|| format!("{}: not a rigid transform", path.display()))
}

/// Reads a cloud, naming the file in errors.
///
/// # Errors
/// When the file cannot be read or parsed.
pub fn read_cloud(path: &Path) -> anyhow::Result<PointCloud> {
    se3et::read_cloud(path).map_err(|e| {
        // The readers' errors name the file already; say it once.
        let shown = path.display().to_string();
        if e.to_string().contains(&shown) {
            anyhow::Error::from(e).context("cannot read cloud")
        } else {
            anyhow::Error::from(e).context(format!("cannot read cloud {shown}"))
        }
    })
}

/// `cloud` with points (and normals) moved by `t`.
pub fn transform_cloud(cloud: &PointCloud, t: &Isometry3<f64>) -> PointCloud {
    let rotate = |n: &[f32; 3]| {
        let v =
            t.rotation * nalgebra::Vector3::new(f64::from(n[0]), f64::from(n[1]), f64::from(n[2]));
        [v.x as f32, v.y as f32, v.z as f32]
    };
    PointCloud {
        points: se3et::geometry::se3::transform_points(t, &cloud.points),
        normals: cloud
            .normals
            .as_ref()
            .map(|n| n.iter().map(rotate).collect()),
        colors: cloud.colors.clone(),
        intensity: cloud.intensity.clone(),
    }
}

/// One-line summary of a result.
pub fn summary_line(result: &RegistrationResult) -> String {
    let total = result.timings_ms.get("total").copied().unwrap_or(f64::NAN);
    let mut line = format!(
        "method {}: {} correspondences, inlier ratio {:.3}, fitness {:.3}, inlier rmse {:.4} m, {total:.1} ms",
        result.method,
        result.num_correspondences,
        result.inlier_ratio,
        result.fitness,
        result.inlier_rmse_m
    );
    let _ = write!(
        line,
        "; voxel {:.4} m ({})",
        result.voxel_size_m,
        result.voxel_size_source.name()
    );
    if result.scale_factor != 1.0 {
        let _ = write!(line, ", input scaled by {}", result.scale_factor);
    }
    if !result.reliable {
        line.push_str(" [UNRELIABLE]");
    }
    line
}

/// Runs `se3et register`.
///
/// # Errors
/// On unreadable inputs, a failing registration, or unwritable outputs.
pub fn run(args: Args) -> anyhow::Result<()> {
    let ref_cloud = read_cloud(&args.ref_path)?;
    let src_cloud = read_cloud(&args.src_path)?;
    let gt = args
        .outputs
        .gt
        .as_deref()
        .map(read_matrix_file)
        .transpose()?;
    let init = args.init.as_deref().map(read_matrix_file).transpose()?;
    let result = args
        .method
        .register(&ref_cloud, &src_cloud, args.method.seed, init.as_ref())
        .with_context(|| {
            format!(
                "registering {} onto {}",
                args.src_path.display(),
                args.ref_path.display()
            )
        })?;
    let clouds = [(&args.ref_path, &ref_cloud), (&args.src_path, &src_cloud)];
    report(&result, clouds, gt.as_ref(), &args.outputs)
}

/// Prints `result` (the matrix, a summary, the hypotheses, the warnings, the errors against
/// `gt`) and writes the outputs; `clouds` are the ref and src files and clouds.
///
/// # Errors
/// When an output cannot be written.
pub fn report(
    result: &RegistrationResult,
    [(ref_path, ref_cloud), (src_path, src_cloud)]: [(&PathBuf, &PointCloud); 2],
    gt: Option<&Isometry3<f64>>,
    outputs: &Outputs,
) -> anyhow::Result<()> {
    let mut out = std::io::stdout().lock();
    writeln!(out, "ref_from_src (p_ref = T p_src):")?;
    for row in se3et::registration::pose_rows::matrix_rows(&result.ref_from_src) {
        writeln!(
            out,
            "{:>14.9} {:>14.9} {:>14.9} {:>14.9}",
            row[0], row[1], row[2], row[3]
        )?;
    }
    writeln!(out, "{}", summary_line(result))?;
    if let Some(chosen) = result.hypotheses.iter().find(|h| h.chosen) {
        writeln!(
            out,
            "chosen hypothesis: {} (score {:.3}); all, by score:",
            chosen.source, chosen.score.score
        )?;
        let mut ranked: Vec<_> = result.hypotheses.iter().collect();
        ranked.sort_by(|a, b| b.score.score.total_cmp(&a.score.score));
        for h in ranked {
            writeln!(
                out,
                "  {:<20} score {:.3}  normals {:.3}  overlap@1/2/3 spacings {:.3}/{:.3}/{:.3}  coverage {:.2}{}",
                h.source,
                h.score.score,
                h.score.normal_fit,
                h.score.overlap[0],
                h.score.overlap[1],
                h.score.overlap[2],
                h.score.plausibility.coverage,
                if h.score.plausibility.passed() {
                    ""
                } else {
                    "  [implausible]"
                }
            )?;
        }
    }
    for w in &result.warnings {
        writeln!(out, "warning: {w}")?;
    }
    let mut json = serde_json::to_value(result)?;
    if let Some(gt) = gt {
        let (rre, rte) = (
            rre_deg(&result.ref_from_src, gt),
            rte_m(&result.ref_from_src, gt),
        );
        writeln!(
            out,
            "against ground truth: RRE {rre:.3} deg, RTE {rte:.4} m"
        )?;
        json["rre_deg"] = rre.into();
        json["rte_m"] = rte.into();
    }
    if let Some(path) = &outputs.json {
        json["ref"] = ref_path.display().to_string().into();
        json["src"] = src_path.display().to_string().into();
        std::fs::write(path, serde_json::to_string_pretty(&json)? + "\n")
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    if let Some(path) = &outputs.output_aligned {
        se3et::cloud::io::write(path, &transform_cloud(src_cloud, &result.ref_from_src))
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    if let Some(path) = &outputs.render {
        let config = se3et::render::RenderConfig {
            correspondences: !outputs.render_no_correspondences,
            ..se3et::render::RenderConfig::default()
        };
        let caption = se3et::render::caption(result, gt);
        let drawing = se3et::render::Drawing {
            ref_points: &ref_cloud.points,
            src_points: &src_cloud.points,
            ref_from_src: &result.ref_from_src,
            correspondences: result.correspondences.as_ref(),
            caption: &caption,
        };
        se3et::render::render_registration(&drawing, &config, path)?;
        if let Some(chosen) = result.hypotheses.iter().find(|h| h.chosen) {
            writeln!(
                out,
                "the picture shows the `{}` hypothesis (the auto answer)",
                chosen.source
            )?;
        }
    }
    Ok(())
}
