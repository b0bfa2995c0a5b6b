//! Full SE3ET forward (pyramid → backbone → transformer → matching → LGR) of the full-size
//! SE3ET-I and SE3ET-E (3DMatch configs, random weights, seed 7351) on the demo pair (data/demo,
//! 18,977 + 15,953 points), on CPU: median time per stage and peak RSS per model.
//!
//! Run: `cargo bench -p se3et-model --bench forward [-- i|e] [--runs N]` (prints to stderr).
//! The official PyTorch SE3ET-I forward takes 11.8–12.4 s and 3.1 GB on the same machine kind
//! (reference §9).

use std::collections::BTreeMap;
use std::time::Instant;

use burn::tensor::Device;
use se3et_model::config::Se3etConfig;
use se3et_model::se3et::{Se3et, Se3etInput};

mod common;
use common::{demo_points, median, peak_rss_mib, reset_peak_rss};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let runs = common::flag(&args, "--runs", 3);
    let wanted: Vec<&str> = args
        .iter()
        .map(String::as_str)
        .filter(|a| matches!(*a, "i" | "e"))
        .collect();
    let ref_points = demo_points("ref.npy");
    let src_points = demo_points("src.npy");
    let device = Device::flex();
    eprintln!(
        "demo pair: {} ref + {} src points, {} run(s) per model after 1 warm-up",
        ref_points.len(),
        src_points.len(),
        runs
    );
    for (key, config) in [
        ("i", Se3etConfig::se3et_i_3dmatch()),
        ("e", Se3etConfig::se3et_e_3dmatch()),
    ] {
        if !wanted.is_empty() && !wanted.contains(&key) {
            continue;
        }
        reset_peak_rss();
        device.seed(7351);
        let model = Se3et::init(&config, &device).expect("valid config");
        let mut stage_ms: BTreeMap<String, Vec<f64>> = BTreeMap::new();
        let mut num_correspondences = 0;
        for run in 0..=runs {
            let start = Instant::now();
            let output = model
                .forward(
                    Se3etInput::Clouds {
                        ref_points: ref_points.clone(),
                        src_points: src_points.clone(),
                    },
                    &device,
                )
                .expect("forward");
            let wall = start.elapsed().as_secs_f64() * 1e3;
            num_correspondences = output.correspondences.scores.len();
            if run == 0 {
                let sizes: Vec<usize> = output.lengths.iter().map(|l| l[0] + l[1]).collect();
                eprintln!("{}: stage sizes {sizes:?}", config.name);
                continue;
            }
            for (stage, ms) in output.timings_ms {
                stage_ms.entry(stage).or_default().push(ms);
            }
            stage_ms.entry("wall".into()).or_default().push(wall);
        }
        let medians: Vec<String> = stage_ms
            .into_iter()
            .map(|(stage, v)| format!("{stage} {:.0} ms", median(v)))
            .collect();
        eprintln!(
            "{}: median {} | {} correspondences | peak RSS {:.0} MiB",
            config.name,
            medians.join(", "),
            num_correspondences,
            peak_rss_mib()
        );
    }
}
