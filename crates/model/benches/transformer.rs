//! Forward time and peak memory of the full-size transformer (3DMatch widths: C_in 1024, d 256,
//! H 4, A 6) on random superpoints, SE3ET-I at N = M ≈ 350 and 700 and SE3ET-E at ≈ 350, with
//! the geometric embedding timed on its own; and, as the peer in the same run, the geometric
//! score term of one ESA layer computed the official way (materialising `proj_p(E)`, N² d) vs the
//! `(q W_p)·E` used here (`attention::geometric_scores`, on CPU the fused host kernel).
//!
//! Run: `cargo bench -p se3et-model --bench transformer` (prints to stderr).

use std::time::Instant;

use burn::prelude::*;
use se3et_model::transformer::attention::geometric_scores;
use se3et_model::transformer::{TransformerConfig, TransformerInput};

mod common;
use common::{median, peak_rss_mib, reset_peak_rss};

const RUNS: usize = 3;

/// Deterministic values in [-1, 1).
fn values(count: usize, seed: u64) -> Vec<f32> {
    se3et_model::test_util::uniform_values(count, seed)
        .into_iter()
        .map(|v| v as f32)
        .collect()
}

/// Superpoints spread over a 3 m room-sized box, as 3DMatch fragments are.
fn input(n: usize, m: usize, device: &Device) -> TransformerInput {
    let points = |count: usize, seed| {
        let data: Vec<f32> = values(3 * count, seed)
            .into_iter()
            .map(|v| 1.5 * v)
            .collect();
        Tensor::<2>::from_data(TensorData::new(data, [count, 3]), device)
    };
    let feats = |count: usize, seed| {
        Tensor::<3>::from_data(
            TensorData::new(values(count * 6 * 1024, seed), [count, 6, 1024]),
            device,
        )
    };
    TransformerInput {
        ref_points: points(n, 1),
        src_points: points(m, 2),
        ref_feats: feats(n, 3),
        src_feats: feats(m, 4),
    }
}

fn host_points(points: &Tensor<2>) -> Vec<[f32; 3]> {
    let flat = points
        .to_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("f32");
    flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
}

fn time_model(name: &str, config: &TransformerConfig, n: usize, device: &Device) {
    let model = config.init(device).expect("config");
    let input = input(n, n + 10, device);
    let ref_points = host_points(&input.ref_points);
    reset_peak_rss();
    let before = peak_rss_mib();
    let mut times = Vec::new();
    for _ in 0..=RUNS {
        let start = Instant::now();
        let out = model.forward(input.clone()).expect("forward");
        let _ = out.src_feats.to_data();
        times.push(start.elapsed().as_secs_f64());
    }
    let peak = peak_rss_mib();
    let warm = times.split_off(1);
    let mut embedding_times = Vec::new();
    for _ in 0..RUNS {
        let start = Instant::now();
        let e = model.embedding.forward(&ref_points).expect("embedding");
        let _ = e.embeddings.to_data();
        embedding_times.push(start.elapsed().as_secs_f64());
    }
    eprintln!(
        "{name} N={n} M={}: forward median {:.3} s over {RUNS} runs {warm:.3?} (first {:.3} s); \
         embedding of one cloud {:.3} s; peak RSS {peak:.0} MiB (before {before:.0} MiB)",
        n + 10,
        median(warm.clone()),
        times[0],
        median(embedding_times),
    );
}

/// The ESA geometric term both ways: official `q·proj_p(E)` with `proj_p(E)` materialised
/// `(N, N, d)`, and the fused `(q W_p)·E`; returns (materialised s, fused s, max |diff|).
fn geometric_term_peer(n: usize, device: &Device) -> (f64, f64, f32) {
    let (a, h, d) = (6, 4, 256);
    let c = d / h;
    let model = TransformerConfig::se3et_i_3dmatch()
        .init(device)
        .expect("config");
    let proj_p = model.transformer.layers[0]
        .attention
        .attention
        .proj_p
        .as_ref()
        .expect("ESA");
    let e = Tensor::<3>::from_data(TensorData::new(values(n * n * d, 5), [n, n, d]), device);
    let q = Tensor::<4>::from_data(
        TensorData::new(values(a * h * n * c, 6), [a, h, n, c]),
        device,
    );
    let mut materialised = Vec::new();
    let mut fused = Vec::new();
    let mut diff = 0.0;
    for _ in 0..=RUNS {
        let start = Instant::now();
        // (N, N, d) → (N, H, c, M); q → (N, H, A, c); batched over (n, h).
        let p = proj_p
            .forward(e.clone())
            .reshape([n, n, h, c])
            .permute([0, 2, 3, 1]);
        let s_official = q
            .clone()
            .permute([2, 1, 0, 3])
            .matmul(p)
            .permute([2, 1, 0, 3]);
        let official = s_official
            .to_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .expect("f32");
        materialised.push(start.elapsed().as_secs_f64());

        let start = Instant::now();
        let bias = proj_p
            .bias
            .as_ref()
            .expect("bias")
            .val()
            .reshape([1, h, 1, c]);
        let s_fused = geometric_scores(&q, proj_p, &e) + (q.clone() * bias).sum_dim(3);
        let ours = s_fused
            .to_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .expect("f32");
        fused.push(start.elapsed().as_secs_f64());
        diff = official
            .iter()
            .zip(&ours)
            .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
    }
    (
        median(materialised.split_off(1)),
        median(fused.split_off(1)),
        diff,
    )
}

fn main() {
    let device = Device::flex();
    device.seed(0);
    eprintln!("rayon threads: {}", rayon::current_num_threads());
    let (materialised, fused, diff) = geometric_term_peer(350, &device);
    eprintln!(
        "ESA geometric term, N=350, A=6, d=256: materialised proj_p(E) {materialised:.3} s, fused \
         {fused:.3} s, ratio {:.1}x, max |diff| {diff:e}",
        materialised / fused
    );
    let i = TransformerConfig::se3et_i_3dmatch();
    time_model("SE3ET-I", &i, 350, &device);
    time_model("SE3ET-I", &i, 700, &device);
    time_model(
        "SE3ET-E",
        &TransformerConfig::se3et_e_3dmatch(),
        350,
        &device,
    );
}
