//! Forward time and peak memory of the full-size SE3ET-I backbone (3DMatch widths) on the demo
//! pair (data/demo, 18,977 + 15,953 points, neighbour limits [38, 36, 36, 38]), for both weight
//! parametrisations in the same run; and, as the peer, the same equivariant backbone on the
//! composed burn ops (Flex with autodiff, the path training runs) against the fused CPU kernels.
//!
//! Run: `cargo bench -p se3et-model --bench backbone` (prints to stderr).

use std::time::Instant;

use burn::module::Module;
use burn::prelude::*;
use se3et_cloud::pyramid::{PyramidConfig, build_pyramid};
use se3et_model::backbone::{BackboneConfig, BackboneInput, WeightParametrization};

mod common;
use common::{demo_points, median, peak_rss_mib, reset_peak_rss};

const RUNS: usize = 3;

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
        let params = backbone.num_params();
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

    device.seed(0);
    let backbone = BackboneConfig::se3et_3dmatch()
        .init(&device)
        .expect("config");
    let autodiff = device.clone().autodiff();
    let composed = backbone.to_device(&autodiff);
    let input = BackboneInput::from_pyramid(&pyramid, &autodiff).expect("input");
    let mut times = Vec::new();
    for _ in 0..2 {
        let start = Instant::now();
        let out = composed.forward(&input).expect("forward");
        let _ = out.feats_f.to_data();
        times.push(start.elapsed().as_secs_f64());
    }
    eprintln!(
        "Equivariant on composed ops (autodiff): forward {:.3} s (first {:.3} s); composed / fused: {:.2}",
        times[1],
        times[0],
        times[1] / medians[0]
    );
}
