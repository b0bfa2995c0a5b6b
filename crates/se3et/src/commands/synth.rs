//! `se3et synth`: synthetic scan pairs with exact ground truth, written in the layout
//! `se3et eval` reads (`<out>/fragments/<scene>/cloud_bin_<k>.npy` + `<out>/pairs.csv`).

use std::io::Write as _;
use std::path::PathBuf;

use anyhow::Context as _;
use rayon::prelude::*;
use se3et_data::synth::{self, SyntheticScene, indoor, outdoor};

/// Which generator to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Kind {
    /// Rooms seen by a Kinect-like depth camera (3DMatch-like, 2.5 cm voxels).
    Indoor,
    /// Streets seen by a 64-beam LiDAR (KITTI-like, 0.3 m voxels).
    Outdoor,
}

/// Arguments of `se3et synth`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Output directory.
    #[arg(long)]
    pub out: PathBuf,
    /// Number of scenes.
    #[arg(long, default_value_t = 10)]
    pub scenes: usize,
    /// Seed: the output depends on it only (not on the thread count).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Generator.
    #[arg(long, value_enum, default_value_t = Kind::Indoor)]
    pub kind: Kind,
    /// Fragments (indoor) or scans (outdoor) per scene; default from the generator's config.
    #[arg(long)]
    pub fragments_per_scene: Option<usize>,
    /// Indoor: depth frames fused per fragment (default 50).
    #[arg(long)]
    pub frames_per_fragment: Option<usize>,
    /// Indoor: cast one ray per N x N pixel block (default 16).
    #[arg(long)]
    pub pixel_stride: Option<usize>,
    /// Outdoor: azimuth step in degrees (default 0.5).
    #[arg(long)]
    pub azimuth_step_deg: Option<f64>,
}

/// Runs `se3et synth`.
///
/// # Errors
/// On an invalid configuration, a failed scene, or unwritable outputs.
pub fn run(args: Args) -> anyhow::Result<()> {
    anyhow::ensure!(args.scenes > 0, "--scenes must be at least 1");
    let progress = indicatif::ProgressBar::new(args.scenes as u64);
    progress.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} scenes, {elapsed} elapsed, eta {eta}",
        )
        .context("progress template")?,
    );
    let (scenes, gt_source, config_json, version): (Vec<SyntheticScene>, &str, String, String) =
        match args.kind {
            Kind::Indoor => {
                let mut config = indoor::IndoorConfig::default();
                if let Some(n) = args.fragments_per_scene {
                    config.num_fragments = n;
                }
                if let Some(n) = args.frames_per_fragment {
                    config.frames_per_fragment = n;
                }
                if let Some(n) = args.pixel_stride {
                    config.pixel_stride = n;
                }
                config.validate()?;
                let scenes = (0..args.scenes)
                    .into_par_iter()
                    .map(|k| {
                        let scene = indoor::generate_scene(&config, args.seed, k);
                        progress.inc(1);
                        scene
                    })
                    .collect::<Result<Vec<_>, _>>()?;
                (
                    scenes,
                    "synthetic indoor (exact)",
                    serde_json::to_string_pretty(&config)?,
                    indoor::INDOOR_GENERATOR_VERSION.to_string(),
                )
            }
            Kind::Outdoor => {
                let mut config = outdoor::OutdoorConfig::default();
                if let Some(n) = args.fragments_per_scene {
                    config.num_scans = n;
                }
                if let Some(step) = args.azimuth_step_deg {
                    config.azimuth_step_deg = step;
                }
                config.validate()?;
                let scenes = (0..args.scenes)
                    .into_par_iter()
                    .map(|k| {
                        let scene = outdoor::generate_scene(&config, args.seed, k);
                        progress.inc(1);
                        scene
                    })
                    .collect::<Result<Vec<_>, _>>()?;
                (
                    scenes,
                    "synthetic outdoor (exact)",
                    serde_json::to_string_pretty(&config)?,
                    "null".to_string(),
                )
            }
        };
    progress.finish_and_clear();
    let csv = synth::write_layout(&args.out, &scenes, gt_source)?;
    let meta = args.out.join("synth.json");
    let meta_text = format!(
        "{{\n  \"kind\": \"{:?}\",\n  \"generator_version\": {version},\n  \"seed\": {},\n  \"scenes\": {},\n  \"config\": {}\n}}\n",
        args.kind, args.seed, args.scenes, config_json
    );
    std::fs::write(&meta, meta_text).with_context(|| format!("writing {}", meta.display()))?;

    let pairs: Vec<&synth::SyntheticPair> = scenes.iter().flat_map(|s| &s.pairs).collect();
    let count = |bench: &str| {
        pairs
            .iter()
            .filter(|p| p.benchmark() == Some(bench))
            .count()
    };
    let mut histogram = [0usize; 10];
    for p in &pairs {
        histogram[((p.overlap * 10.0) as usize).min(9)] += 1;
    }
    let num_fragments: usize = scenes.iter().map(|s| s.fragments.len()).sum();
    let mut out = std::io::stdout().lock();
    writeln!(
        out,
        "{} scenes, {num_fragments} fragments, {} pairs ({} 3DMatch-bin > 30 %, {} 3DLoMatch-bin 10-30 %) -> {}",
        scenes.len(),
        pairs.len(),
        count("3DMatch"),
        count("3DLoMatch"),
        csv.display()
    )?;
    writeln!(
        out,
        "overlap histogram (share of src points within the overlap radius):"
    )?;
    for (b, n) in histogram.iter().enumerate() {
        writeln!(
            out,
            "  [{:.1}, {:.1}) {n}",
            b as f64 / 10.0,
            (b + 1) as f64 / 10.0
        )?;
    }
    Ok(())
}
