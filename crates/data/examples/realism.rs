//! Realism of the synthetic indoor pairs: FPFH + RANSAC success rates (RRE < 15 deg, RTE < 0.3 m)
//! per overlap bin on synthetic pairs, side by side with the real 3DMatch pairs in `../shared`.
//!
//! `cargo run -p se3et-data --release --example realism -- [PAIRS_PER_BIN] [SEED] [BUDGET_S]`

// A reporting binary prints its table on stdout.
#![allow(clippy::print_stdout)]

use std::path::Path;
use std::time::Instant;

use se3et_cloud::PointCloud;
use se3et_data::synth::indoor;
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
    let config = FpfhPipelineConfig::default();
    let start = Instant::now();

    // Real pairs first (few), so they are always reported.
    let shared =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/3dmatch_test_samples");
    let mut real = [(0usize, 0usize); 2];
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
            }
        }
        Err(e) => println!("real pairs not available: {e}"),
    }

    // Synthetic pairs, scene by scene, until each bin has `per_bin` pairs or the budget is spent.
    let indoor_config = indoor::IndoorConfig::default();
    let mut synthetic = [(0usize, 0usize); 2];
    let mut histogram = [0usize; 10];
    let mut scene_index = 0;
    let mut overlaps = [Vec::new(), Vec::new()];
    'scenes: while (synthetic[0].1 < per_bin || synthetic[1].1 < per_bin) && scene_index < 200 {
        let scene = indoor::generate_scene(&indoor_config, seed, scene_index).expect("scene");
        scene_index += 1;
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
