//! Realism of the synthetic indoor pairs, side by side with the real 3DMatch fragments and pairs
//! in `../shared` (or the demo pair in `data/demo` when `../shared` is absent):
//! - fragment statistics ([`se3et_data::synth::realism`]): point count and extents at 2.5 cm,
//!   share of points on the largest 1/3/5 planes, the surface-variation histogram, the share of
//!   normals on one dominant orthogonal frame, FPFH entropy, spread and mean descriptor;
//! - FPFH + RANSAC success rates (RRE < 15 deg, RTE < 0.3 m) per overlap bin;
//! - generation time per scene.
//!
//! `cargo run -p se3et-data --release --example realism -- [PAIRS_PER_BIN] [SEED] [BUDGET_S] [STATS_SCENES]`

// A reporting binary prints its table on stdout.
#![allow(clippy::print_stdout)]

use std::path::Path;
use std::time::Instant;

use se3et_cloud::PointCloud;
use se3et_data::synth::indoor;
use se3et_data::synth::realism::{
    FragmentStats, FragmentStatsConfig, VARIATION_BIN_EDGES, fragment_stats,
};
use se3et_registration::benchmark::read_pairs_csv;
use se3et_registration::metrics::{rre_deg, rte_m};
use se3et_registration::pipeline::{FpfhPipelineConfig, register_fpfh};

fn success(
    ref_points: &[[f32; 3]],
    src_points: &[[f32; 3]],
    gt: &nalgebra::Isometry3<f64>,
    config: &FpfhPipelineConfig,
) -> (bool, f64, f64) {
    let cloud = |p: &[[f32; 3]]| PointCloud {
        points: p.to_vec(),
        ..Default::default()
    };
    match register_fpfh(&cloud(ref_points), &cloud(src_points), config) {
        Ok(result) => {
            let (rre, rte) = (
                rre_deg(&result.ref_from_src, gt),
                rte_m(&result.ref_from_src, gt),
            );
            (rre < 15.0 && rte < 0.3, rre, rte)
        }
        Err(_) => (false, f64::NAN, f64::NAN),
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let per_bin: usize = args.first().and_then(|a| a.parse().ok()).unwrap_or(200);
    let seed: u64 = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(2024);
    let budget_s: f64 = args.get(2).and_then(|a| a.parse().ok()).unwrap_or(1200.0);
    let stats_scenes: usize = args.get(3).and_then(|a| a.parse().ok()).unwrap_or(3);
    let config = FpfhPipelineConfig::default();
    let stats_config = FragmentStatsConfig::default();
    let start = Instant::now();

    // Real pairs first (few), so they are always reported.
    let shared =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/3dmatch_test_samples");
    let mut real = [(0usize, 0usize); 2];
    // (overlap, success) of every registered pair, for the success-by-overlap table.
    let mut real_by_overlap = Vec::new();
    let mut synthetic_by_overlap = Vec::new();
    match read_pairs_csv(&shared.join("pairs.csv")) {
        Ok(pairs) => {
            for p in pairs {
                let bin = match p.benchmark.as_deref() {
                    Some("3DMatch") => 0,
                    Some("3DLoMatch") => 1,
                    _ => continue,
                };
                let frag = |id: usize| {
                    se3et_data::threedmatch::read_fragment(
                        &shared.join(format!("fragments/{}/cloud_bin_{id}.npy", p.scene)),
                    )
                };
                let (Ok(r), Ok(s)) = (frag(p.ref_id), frag(p.src_id)) else {
                    continue;
                };
                let (ok, rre, rte) = success(&r, &s, &p.ref_from_src, &config);
                println!(
                    "real {} {}-{} overlap {:?}: RRE {rre:.2} RTE {rte:.3} {}",
                    p.benchmark.as_deref().unwrap_or(""),
                    p.ref_id,
                    p.src_id,
                    p.overlap,
                    if ok { "ok" } else { "FAIL" }
                );
                real[bin].1 += 1;
                real[bin].0 += usize::from(ok);
                real_by_overlap.push((p.overlap.unwrap_or(0.0), ok));
            }
        }
        Err(e) => println!("real pairs not available: {e}"),
    }

    let real_stats = real_fragment_stats(&shared, &stats_config);

    // Synthetic pairs, scene by scene, until each bin has `per_bin` pairs or the budget is spent.
    let indoor_config = indoor::IndoorConfig::default();
    let mut synthetic = [(0usize, 0usize); 2];
    let mut histogram = [0usize; 10];
    let mut scene_index = 0;
    let mut overlaps = [Vec::new(), Vec::new()];
    let mut synthetic_stats = Vec::new();
    let mut generation_s = 0.0;
    'scenes: while (synthetic[0].1 < per_bin
        || synthetic[1].1 < per_bin
        || scene_index < stats_scenes)
        && scene_index < 200
    {
        let generation = Instant::now();
        let scene = indoor::generate_scene(&indoor_config, seed, scene_index).expect("scene");
        generation_s += generation.elapsed().as_secs_f64();
        scene_index += 1;
        if scene_index <= stats_scenes {
            for fragment in &scene.fragments {
                synthetic_stats.push(fragment_stats(fragment, &stats_config).expect("stats"));
            }
        }
        for pair in &scene.pairs {
            histogram[((pair.overlap * 10.0) as usize).min(9)] += 1;
        }
        for pair in &scene.pairs {
            let bin = match pair.benchmark() {
                Some("3DMatch") => 0,
                Some("3DLoMatch") => 1,
                _ => continue,
            };
            if synthetic[bin].1 >= per_bin {
                continue;
            }
            if start.elapsed().as_secs_f64() > budget_s {
                println!("time budget of {budget_s} s spent");
                break 'scenes;
            }
            let (ok, _, _) = success(
                &scene.fragments[pair.ref_id],
                &scene.fragments[pair.src_id],
                &pair.ref_from_src,
                &config,
            );
            synthetic[bin].1 += 1;
            synthetic[bin].0 += usize::from(ok);
            overlaps[bin].push(pair.overlap);
            synthetic_by_overlap.push((pair.overlap, ok));
        }
    }
    let rate = |(ok, n): (usize, usize)| {
        if n == 0 {
            f64::NAN
        } else {
            100.0 * ok as f64 / n as f64
        }
    };
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    println!(
        "\nFPFH baseline (register_fpfh defaults, voxel {} m), success = RRE < 15 deg and RTE < 0.3 m, seed {seed}, {scene_index} scenes, {:.0} s",
        config.voxel_size,
        start.elapsed().as_secs_f64()
    );
    println!(
        "| bin | real pairs | real success % | synthetic pairs | synthetic success % | synthetic mean overlap |"
    );
    println!("| --- | --- | --- | --- | --- | --- |");
    for (b, name) in ["3DMatch (> 30 %)", "3DLoMatch (10-30 %)"]
        .iter()
        .enumerate()
    {
        println!(
            "| {name} | {} | {:.1} | {} | {:.1} | {:.3} |",
            real[b].1,
            rate(real[b]),
            synthetic[b].1,
            rate(synthetic[b]),
            mean(&overlaps[b])
        );
    }
    println!(
        "\ngeneration: {scene_index} scenes in {generation_s:.1} s = {:.2} s/scene ({} threads); generator version {}",
        generation_s / scene_index.max(1) as f64,
        rayon::current_num_threads(),
        indoor::INDOOR_GENERATOR_VERSION
    );
    print_by_overlap(&real_by_overlap, &synthetic_by_overlap);
    print_stats_table(&real_stats, &synthetic_stats);
    println!(
        "\noverlap histogram of all generated pairs (share of src points within {} m, {scene_index} scenes):",
        se3et_data::synth::OVERLAP_RADIUS_3DMATCH_M
    );
    for (b, n) in histogram.iter().enumerate() {
        println!(
            "  [{:.1}, {:.1}) {n}",
            b as f64 / 10.0,
            (b + 1) as f64 / 10.0
        );
    }
}

/// Statistics of the real redkitchen fragments, or of the demo pair when `../shared` is absent.
fn real_fragment_stats(shared: &Path, config: &FragmentStatsConfig) -> Vec<FragmentStats> {
    let fragments = shared.join("fragments/7-scenes-redkitchen");
    let mut paths: Vec<_> = std::fs::read_dir(&fragments)
        .map(|dir| dir.flatten().map(|e| e.path()).collect())
        .unwrap_or_default();
    if paths.is_empty() {
        let demo = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/demo");
        println!(
            "{} not found: real statistics from {}",
            fragments.display(),
            demo.display()
        );
        paths = vec![demo.join("ref.npy"), demo.join("src.npy")];
    }
    paths.sort();
    paths
        .iter()
        .filter_map(|p| se3et_data::threedmatch::read_fragment(p).ok())
        .map(|points| fragment_stats(&points, config).expect("stats of a real fragment"))
        .collect()
}

/// Mean, min and max of `f` over `stats`, as `mean [min, max]`.
fn summary(stats: &[FragmentStats], f: impl Fn(&FragmentStats) -> f64) -> String {
    if stats.is_empty() {
        return "-".into();
    }
    let values: Vec<f64> = stats.iter().map(f).collect();
    let mean = values.iter().sum::<f64>() / values.len() as f64;
    let lo = values.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let digits = if mean.abs() >= 100.0 { 0 } else { 3 };
    format!("{mean:.digits$} [{lo:.digits$}, {hi:.digits$}]")
}

fn mean_descriptor(stats: &[FragmentStats]) -> Vec<f64> {
    let mut mean = vec![0.0; stats.first().map_or(0, |s| s.fpfh_mean.len())];
    for s in stats {
        for (m, x) in mean.iter_mut().zip(&s.fpfh_mean) {
            *m += x / stats.len() as f64;
        }
    }
    mean
}

fn l1(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).sum()
}

fn print_stats_table(real: &[FragmentStats], synthetic: &[FragmentStats]) {
    println!(
        "\nfragment statistics (FragmentStatsConfig defaults), mean [min, max] over {} real and {} synthetic fragments",
        real.len(),
        synthetic.len()
    );
    println!("| statistic | real | synthetic |");
    println!("| --- | --- | --- |");
    let row = |name: &str, f: &dyn Fn(&FragmentStats) -> f64| {
        println!(
            "| {name} | {} | {} |",
            summary(real, f),
            summary(synthetic, f)
        );
    };
    row("points at 2.5 cm", &|s| s.num_points as f64);
    for k in 0..3 {
        row(&format!("extent {} (m)", k + 1), &|s| s.extents_m[k]);
    }
    row("median range (m)", &|s| s.median_range_m);
    for k in [1, 3, 5] {
        row(&format!("share on largest {k} planes"), &|s| {
            s.plane_shares[k - 1]
        });
    }
    let mut lower = 0.0;
    for (b, edge) in VARIATION_BIN_EDGES.iter().enumerate() {
        row(&format!("variation in ({lower:.3}, {edge:.3}]"), &|s| {
            s.variation_histogram[b]
        });
        lower = *edge;
    }
    row("mean surface variation", &|s| s.mean_variation);
    row("normals on the dominant frame", &|s| s.frame_aligned_share);
    row("FPFH entropy (bits)", &|s| s.fpfh_entropy_bits);
    row("FPFH spread", &|s| s.fpfh_spread);
    let real_mean = mean_descriptor(real);
    row("FPFH mean: L1 to the real mean", &|s| {
        l1(&s.fpfh_mean, &real_mean)
    });
}

/// FPFH success per measured-overlap band: the bins mix easy and hard pairs in different shares.
fn print_by_overlap(real: &[(f64, bool)], synthetic: &[(f64, bool)]) {
    println!(
        "\nFPFH success by overlap (real: the benchmark list's; synthetic: share of src points within 3.75 cm)"
    );
    println!("| overlap | real ok/pairs | synthetic ok/pairs | synthetic success % |");
    println!("| --- | --- | --- | --- |");
    let bands = [0.1, 0.15, 0.2, 0.3, 0.5, 1.01];
    for w in bands.windows(2) {
        let count = |pairs: &[(f64, bool)]| {
            let inside: Vec<bool> = pairs
                .iter()
                .filter(|(o, _)| (w[0]..w[1]).contains(o))
                .map(|(_, ok)| *ok)
                .collect();
            (inside.iter().filter(|&&ok| ok).count(), inside.len())
        };
        let (r, s) = (count(real), count(synthetic));
        println!(
            "| [{:.2}, {:.2}) | {}/{} | {}/{} | {:.1} |",
            w[0],
            w[1].min(1.0),
            r.0,
            r.1,
            s.0,
            s.1,
            100.0 * s.0 as f64 / s.1.max(1) as f64
        );
    }
}
