//! Forward time and peak memory of the full-size SE3ET-I backbone (3DMatch widths) on the demo
//! pair (data/demo, 18,977 + 15,953 points, neighbour limits [38, 36, 36, 38]), for both weight
//! parametrisations in the same run.
//!
//! Run: `cargo bench -p se3et-model --bench backbone` (prints to stderr).

use std::time::Instant;

use burn::prelude::*;
use se3et_cloud::pyramid::{PyramidConfig, build_pyramid};
use se3et_model::backbone::{BackboneConfig, BackboneInput, WeightParametrization};

const RUNS: usize = 3;

fn demo_points(name: &str) -> Vec<[f32; 3]> {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../data/demo")
        .join(name);
    se3et_cloud::io::read(&path).expect("demo cloud").points
}

/// Peak resident set size of this process since the last reset, MiB (`VmHWM`).
fn peak_rss_mib() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

/// Resets `VmHWM` to the current RSS (Linux `clear_refs` 5), so each variant reports its own peak.
fn reset_peak_rss() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let device = Device::flex();
    device.seed(0);
    let (ref_points, src_points) = (demo_points("ref.npy"), demo_points("src.npy"));
    let start = Instant::now();
    let pyramid =
        build_pyramid(&ref_points, &src_points, &PyramidConfig::three_dmatch()).expect("pyramid");
    let pyramid_s = start.elapsed().as_secs_f64();
    let input = BackboneInput::from_pyramid(&pyramid, &device).expect("input");
    let sizes: Vec<usize> = input.points.iter().map(Vec::len).collect();
    let limits: Vec<usize> = input.neighbors.iter().map(|t| t.num_cols).collect();
    eprintln!(
        "stage sizes {sizes:?}, neighbour columns {limits:?}, pyramid build {pyramid_s:.3} s"
    );
    let baseline_mib = peak_rss_mib();
    let mut medians = Vec::new();
    for parametrization in [
        WeightParametrization::Equivariant,
        WeightParametrization::Reference,
    ] {
        let backbone = BackboneConfig::se3et_3dmatch()
            .with_parametrization(parametrization)
            .init(&device)
            .expect("config");
        let params = burn::module::Module::num_params(&backbone);
        reset_peak_rss();
        let before = peak_rss_mib();
        let mut times = Vec::new();
        for _ in 0..=RUNS {
            let start = Instant::now();
            let out = backbone.forward(&input).expect("forward");
            let _ = out.feats_f.to_data();
            times.push(start.elapsed().as_secs_f64());
        }
        let warm = times.split_off(1);
        let med = median(warm.clone());
        medians.push(med);
        eprintln!(
            "{parametrization:?}: {params} params; forward median {med:.3} s over {RUNS} runs {warm:.3?} (first {:.3} s); \
             peak RSS {:.0} MiB (RSS before the runs {before:.0} MiB, after loading the pyramid {baseline_mib:.0} MiB)",
            times[0],
            peak_rss_mib()
        );
    }
    eprintln!(
        "Reference / Equivariant forward time: {:.2}",
        medians[1] / medians[0]
    );
}
