//! One training step of SE3ET-I2 (configs/se3et_i2_3dmatch.toml, random weights, seed 7351): the
//! pair's pyramid, `forward_train`, backward and an Adam step, as `se3et train` runs them, on
//! three inputs: a synthetic indoor pair (generator defaults, seed 1) randomly limited to 4,000
//! and to 8,000 points per fragment, and the demo pair (data/demo, all points).
//!
//! Per input, in the same run: the fused inference forward on the same pyramid (the yardstick:
//! a step costs about three forwards of arithmetic), the step on the fast path (fused kernels
//! with hand-written backward passes), the step on the composed burn ops (`host::composed`),
//! the share of the step spent outside the network (the pyramid; a drawn pair costs
//! milliseconds), and each variant's peak RSS.
//!
//! Run: `cargo bench -p se3et-train --bench train_step [-- --runs R] [--no-composed] [--spans]`
//! (prints to stderr; the composed path takes several times longer; `--spans` adds one profiled
//! step per input with the backward's time per fused op).

use std::time::Instant;

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::Device;
use se3et_cloud::pyramid::build_pyramid;
use se3et_data::stream::{PairSource, PairStream, StreamConfig, TrainingPair};
use se3et_data::synth::indoor::IndoorConfig;
use se3et_model::config::Se3etConfig;
use se3et_model::host;
use se3et_model::profile::{profiled, span};
use se3et_model::se3et::{Se3et, Se3etInput, StackedPyramid};

#[path = "../../model/benches/common/mod.rs"]
mod common;
use common::{demo_points, median, peak_rss_mib, reset_peak_rss};

/// Seconds of the phases of one step.
#[derive(Default, Clone, Copy)]
struct Phases {
    pyramid: f64,
    forward: f64,
    backward: f64,
    optimizer: f64,
}

impl Phases {
    fn total(&self) -> f64 {
        self.pyramid + self.forward + self.backward + self.optimizer
    }

    fn median(all: &[Phases]) -> Phases {
        let m = |f: fn(&Phases) -> f64| median(all.iter().map(f).collect());
        Phases {
            pyramid: m(|p| p.pyramid),
            forward: m(|p| p.forward),
            backward: m(|p| p.backward),
            optimizer: m(|p| p.optimizer),
        }
    }
}

/// One step as the trainer's: pyramid, `forward_train`, backward, Adam; returns the updated
/// model and the phase times.
fn step(
    model: Se3et,
    optimizer: &mut ModuleOptimizer,
    pair: &TrainingPair,
    device: &Device,
) -> (Se3et, Phases) {
    let mut phases = Phases::default();
    let start = Instant::now();
    let pyramid = build_pyramid(
        &pair.ref_points,
        &pair.src_points,
        &model.config().pyramid_config(),
    )
    .expect("pyramid");
    let stacked = StackedPyramid::from_pyramid(&pyramid, device).expect("stacked");
    phases.pyramid = start.elapsed().as_secs_f64();
    let start = Instant::now();
    let out = span("forward", || {
        let out = model
            .forward_train(&stacked, &pair.ref_from_src, 1)
            .expect("forward_train");
        let _ = out.loss.clone().into_scalar::<f32>();
        out
    });
    phases.forward = start.elapsed().as_secs_f64();
    let start = Instant::now();
    let grads = span("backward", || {
        GradientsParams::from_grads(out.loss.backward(), &model)
    });
    phases.backward = start.elapsed().as_secs_f64();
    let start = Instant::now();
    let model = optimizer.step(1e-4, model, grads);
    phases.optimizer = start.elapsed().as_secs_f64();
    (model, phases)
}

/// Median phases over `runs` steps after one warm-up, and the peak RSS (MiB).
fn steps(model: &Se3et, pair: &TrainingPair, runs: usize, device: &Device) -> (Phases, f64) {
    reset_peak_rss();
    let mut optimizer = AdamConfig::new().with_epsilon(1e-8).init();
    let mut model = model.clone();
    let mut all = Vec::new();
    for run in 0..=runs {
        let (next, phases) = step(model, &mut optimizer, pair, device);
        model = next;
        if run > 0 {
            all.push(phases);
        }
    }
    (Phases::median(&all), peak_rss_mib())
}

/// The first pair of one synthetic indoor room with at least 30 % overlap, each fragment
/// limited to `points` random points.
fn synthetic_pair(points: usize) -> TrainingPair {
    let stream = PairStream::new(
        PairSource::SyntheticIndoor {
            config: IndoorConfig::default(),
            seed: 1,
            num_scenes: 1,
        },
        StreamConfig {
            shuffle: false,
            point_limit: Some(points),
            ..StreamConfig::default()
        },
    )
    .expect("synthetic stream");
    stream
        .map(|pair| pair.expect("synthetic pair"))
        .find(|pair| pair.overlap.is_some_and(|o| o >= 0.3))
        .expect("a pair with 30 % overlap")
}

fn demo_pair() -> TrainingPair {
    let text = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/demo/ref_from_src.txt"),
    )
    .expect("demo ground truth");
    let m: Vec<f64> = text
        .split_whitespace()
        .map(|v| v.parse().expect("a number"))
        .collect();
    let ref_from_src =
        se3et_geometry::se3::isometry_from_matrix(&nalgebra::Matrix4::from_row_slice(&m[..16]))
            .expect("a rigid transform");
    TrainingPair {
        ref_points: demo_points("ref.npy"),
        src_points: demo_points("src.npy"),
        ref_from_src,
        overlap: None,
        label: "demo".into(),
    }
}

/// One more fast step under [`profiled`]: the backward's time per fused op type (its
/// hand-written backward passes, summed over the calls) and the rest (burn's own backward
/// passes of the composed ops and the graph's bookkeeping).
fn print_backward_spans(model: &Se3et, pair: &TrainingPair, device: &Device) {
    let mut optimizer = AdamConfig::new().with_epsilon(1e-8).init();
    let (_, profile) = profiled(|| step(model.clone(), &mut optimizer, pair, device));
    let total = profile
        .spans
        .iter()
        .find(|s| s.path == "backward")
        .map_or(0.0, |s| s.seconds);
    let mut ops: Vec<_> = profile
        .spans
        .iter()
        .filter(|s| s.path.starts_with("backward/"))
        .collect();
    ops.sort_by(|a, b| b.seconds.total_cmp(&a.seconds));
    eprintln!("  backward {:.3} s, by fused op (calls, ms):", total);
    for op in &ops {
        eprintln!(
            "    {:<28} {:>4} {:>8.1}",
            &op.path["backward/".len()..],
            op.calls,
            1e3 * op.seconds
        );
    }
    let fused: f64 = ops.iter().filter(|s| s.depth == 1).map(|s| s.seconds).sum();
    eprintln!(
        "    {:<28} {:>4} {:>8.1}",
        "the rest (burn's own ops)",
        "",
        1e3 * (total - fused)
    );
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let runs = common::flag(&args, "--runs", 3);
    let composed = !args.iter().any(|a| a == "--no-composed");
    let spans = args.iter().any(|a| a == "--spans");
    let device = Device::flex();
    let autodiff = device.clone().autodiff();
    let config = Se3etConfig::from_file(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../configs/se3et_i2_3dmatch.toml"),
    )
    .expect("SE3ET-I2 config");
    autodiff.seed(7351);
    let trainable = Se3et::init(&config, &autodiff).expect("model");
    let inference = trainable.valid();
    eprintln!(
        "SE3ET-I2 ({} parameters), {runs} run(s) per variant after 1 warm-up, {} rayon threads",
        trainable.num_params(),
        rayon::current_num_threads()
    );
    for (name, pair) in [
        ("synthetic 4k", synthetic_pair(4000)),
        ("synthetic 8k", synthetic_pair(8000)),
        ("demo pair", demo_pair()),
    ] {
        let pyramid = build_pyramid(&pair.ref_points, &pair.src_points, &config.pyramid_config())
            .expect("pyramid");
        let sizes: Vec<usize> = pyramid.lengths.iter().map(|l| l[0] + l[1]).collect();
        reset_peak_rss();
        let mut forward = Vec::new();
        for _ in 0..=runs {
            let stacked = StackedPyramid::from_pyramid(&pyramid, &device).expect("stacked");
            let start = Instant::now();
            inference
                .forward(Se3etInput::Pyramid(Box::new(stacked)), &device)
                .expect("inference forward");
            forward.push(start.elapsed().as_secs_f64());
        }
        let inference_rss = peak_rss_mib();
        let forward = median(forward.split_off(1));
        let (fast, fast_rss) = steps(&trainable, &pair, runs, &autodiff);
        let network = fast.forward + fast.backward + fast.optimizer;
        eprintln!(
            "{name}: {} + {} points, stage sizes {sizes:?}\n  \
             inference forward {forward:.3} s, peak RSS {inference_rss:.0} MiB\n  \
             fast step {:.3} s: pyramid {:.3} + forward {:.3} + backward {:.3} + Adam {:.3}; \
             step / inference forward {:.2} (network only {:.2}); outside the network {:.1} %; \
             peak RSS {fast_rss:.0} MiB",
            pair.ref_points.len(),
            pair.src_points.len(),
            fast.total(),
            fast.pyramid,
            fast.forward,
            fast.backward,
            fast.optimizer,
            fast.total() / forward,
            network / forward,
            100.0 * fast.pyramid / fast.total(),
        );
        if spans {
            print_backward_spans(&trainable, &pair, &autodiff);
        }
        if composed {
            let (slow, slow_rss) = host::composed(|| steps(&trainable, &pair, runs, &autodiff));
            eprintln!(
                "  composed step {:.3} s: forward {:.3} + backward {:.3}; composed / fast {:.2} \
                 (forward {:.2}, backward {:.2}); peak RSS {slow_rss:.0} MiB",
                slow.total(),
                slow.forward,
                slow.backward,
                slow.total() / fast.total(),
                slow.forward / fast.forward,
                slow.backward / fast.backward,
            );
        }
    }
}
