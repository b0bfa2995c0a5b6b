//! The optimal transport of the fine matching (100 Sinkhorn iterations over 128 patch pairs of
//! 64 points, about a fifth of the rows and columns masked, as in a training step): the
//! inference kernel, and forward + backward of the training node against its composed twin
//! (burn's autodiff of the log-domain loop), in the same run.
//!
//! Run: `cargo bench -p se3et-model --bench optimal_transport [-- --runs R]` (prints to stderr).

use std::time::Instant;

use burn::prelude::*;
use se3et_model::host;
use se3et_model::matching::optimal_transport::{
    LearnableLogOptimalTransport, OptimalTransportConfig,
};

mod common;
use common::median;

const BATCH: usize = 128;
const POINTS: usize = 64;

struct Inputs {
    scores: Vec<f32>,
    row_valid: Vec<bool>,
    col_valid: Vec<bool>,
    weights: Vec<f32>,
}

fn inputs() -> Inputs {
    let values = |count, seed| se3et_model::test_util::uniform_values(count, seed);
    let valid = |seed| -> Vec<bool> {
        values(BATCH * POINTS, seed)
            .into_iter()
            .map(|v| v > -0.6)
            .collect()
    };
    Inputs {
        scores: values(BATCH * POINTS * POINTS, 1)
            .into_iter()
            .map(|v| 4.0 * v as f32)
            .collect(),
        row_valid: valid(2),
        col_valid: valid(3),
        weights: values(BATCH * (POINTS + 1) * (POINTS + 1), 4)
            .into_iter()
            .map(|v| v as f32)
            .collect(),
    }
}

/// The transport of `inputs` on `device`; with `backward`, also the gradient of a weighted sum
/// of the log assignment's valid entries.
fn run(ot: &LearnableLogOptimalTransport, inputs: &Inputs, device: &Device, backward: bool) {
    let mut scores = Tensor::<3>::from_data(
        TensorData::new(inputs.scores.clone(), [BATCH, POINTS, POINTS]),
        device,
    );
    if backward {
        scores = scores.require_grad();
    }
    let mask = |values: &[bool]| {
        Tensor::<2, Bool>::from_data(TensorData::new(values.to_vec(), [BATCH, POINTS]), device)
    };
    let out = ot.forward(
        scores.clone(),
        mask(&inputs.row_valid),
        mask(&inputs.col_valid),
    );
    if backward {
        let w = Tensor::<3>::from_data(
            TensorData::new(inputs.weights.clone(), [BATCH, POINTS + 1, POINTS + 1]),
            device,
        );
        let valid = out.clone().greater_elem(-1e6).float();
        let grads = (out * valid * w).sum().backward();
        let grad = scores.grad(&grads).expect("score gradient");
        let _ = grad.into_data();
    } else {
        let _ = out.into_data();
    }
}

fn time(runs: usize, mut f: impl FnMut()) -> f64 {
    f();
    median(
        (0..runs)
            .map(|_| {
                let start = Instant::now();
                f();
                start.elapsed().as_secs_f64()
            })
            .collect(),
    )
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let runs = common::flag(&args, "--runs", 5);
    let inputs = inputs();
    let config = OptimalTransportConfig {
        num_iterations: 100,
        init_alpha: 1.0,
    };
    let flex = Device::flex();
    let autodiff = flex.clone().autodiff();
    eprintln!(
        "optimal transport, [{BATCH}, {}, {}] padded, 100 iterations, {} rayon threads, median of {runs}",
        POINTS + 1,
        POINTS + 1,
        rayon::current_num_threads()
    );
    let ot = config.init(&flex);
    let inference = time(runs, || run(&ot, &inputs, &flex, false));
    let ot = config.init(&autodiff);
    let fused = time(runs, || run(&ot, &inputs, &autodiff, true));
    let composed = host::composed(|| time(runs, || run(&ot, &inputs, &autodiff, true)));
    eprintln!("  inference kernel: {:.1} ms", 1e3 * inference);
    eprintln!("  training node, forward + backward: {:.1} ms", 1e3 * fused);
    eprintln!(
        "  composed twin, forward + backward: {:.1} ms ({:.1}x the node)",
        1e3 * composed,
        composed / fused
    );
}
