//! Forward + backward of the SE3ET-I2 backbone (3DMatch half widths, random weights) with a
//! sum-of-outputs loss, on the fused training path (fused kernels with hand-written backward
//! passes on `Autodiff<Flex>`) against the composed burn ops (`host::composed`, the path every
//! op took before), in the same run; and the fused inference forward on the same input as the
//! yardstick. Inputs: the `N` points of each demo cloud nearest its centroid (data/demo), for
//! N = 4000 and 8000 per fragment.
//!
//! Run: `cargo bench -p se3et-model --bench backbone_backward [-- --runs R]` (prints to stderr).

use std::time::Instant;

use burn::module::Module;
use burn::prelude::*;
use se3et_cloud::pyramid::{PyramidConfig, build_pyramid};
use se3et_model::backbone::{BackboneConfig, BackboneInput, E2pn};
use se3et_model::host;
use se3et_model::test_util::demo_crop;

mod common;
use common::{median, peak_rss_mib, reset_peak_rss};

/// Forward and backward seconds of one training step.
fn step(backbone: &E2pn, input: &BackboneInput) -> (f64, f64) {
    let start = Instant::now();
    let out = backbone.forward(input).expect("forward");
    let loss = out.feats_f.sum() + out.feats_c.sum();
    let _ = loss.clone().into_data();
    let forward = start.elapsed().as_secs_f64();
    let start = Instant::now();
    let grads = loss.backward();
    let first = backbone
        .encoder1_1
        .interso3
        .conv
        .weights
        .val()
        .grad(&grads)
        .expect("gradient");
    let _ = first.into_data();
    (forward, start.elapsed().as_secs_f64())
}

/// Median forward and backward seconds over `runs` steps after one warm-up, and the peak RSS.
fn steps(backbone: &E2pn, input: &BackboneInput, runs: usize) -> (f64, f64, f64) {
    reset_peak_rss();
    step(backbone, input);
    let (forward, backward): (Vec<f64>, Vec<f64>) =
        (0..runs).map(|_| step(backbone, input)).unzip();
    (median(forward), median(backward), peak_rss_mib())
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let runs = common::flag(&args, "--runs", 3);
    let device = Device::flex();
    for points in [4000, 8000] {
        let pyramid = build_pyramid(
            &demo_crop("ref.npy", points),
            &demo_crop("src.npy", points),
            &PyramidConfig::three_dmatch(),
        )
        .expect("pyramid");
        let autodiff = device.clone().autodiff();
        autodiff.seed(0);
        let trainable = BackboneConfig::se3et2_3dmatch()
            .init(&autodiff)
            .expect("config");
        let backbone = trainable.valid();
        let input = BackboneInput::from_pyramid(&pyramid, &device).expect("input");
        let sizes: Vec<usize> = input.points.iter().map(Vec::len).collect();
        let mut inference = Vec::new();
        for _ in 0..=runs {
            let start = Instant::now();
            let out = backbone.forward(&input).expect("forward");
            let _ = out.feats_f.into_data();
            inference.push(start.elapsed().as_secs_f64());
        }
        let inference = median(inference.split_off(1));

        let input = BackboneInput::from_pyramid(&pyramid, &autodiff).expect("input");
        let (fwd, bwd, fused_rss) = steps(&trainable, &input, runs);
        let (cfwd, cbwd, composed_rss) = host::composed(|| steps(&trainable, &input, runs));
        eprintln!(
            "{points} points per fragment, stage sizes {sizes:?}: inference forward {inference:.3} s\n  \
             fused training:    forward {fwd:.3} s + backward {bwd:.3} s = {:.3} s (backward / forward {:.2}; \
             step / inference forward {:.2}); peak RSS {fused_rss:.0} MiB\n  \
             composed training: forward {cfwd:.3} s + backward {cbwd:.3} s = {:.3} s (backward / forward {:.2}); \
             peak RSS {composed_rss:.0} MiB\n  composed / fused step: {:.2} (forward {:.2}, backward {:.2})",
            fwd + bwd,
            bwd / fwd,
            (fwd + bwd) / inference,
            cfwd + cbwd,
            cbwd / cfwd,
            (cfwd + cbwd) / (fwd + bwd),
            cfwd / fwd,
            cbwd / bwd,
        );
    }
}
