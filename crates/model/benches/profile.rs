//! The SE3ET-I forward against what this machine can do: per backbone block, convolution and
//! transformer layer, its wall time, its arithmetic (the matrix products it ran and the other
//! floating-point work it counted, see `se3et_model::profile`) and the rate it achieved, beside
//! the time the same matrix products take alone on faer in the same run. What a span spends
//! beyond that is not matrix arithmetic: gathers, row sums, norms, memory traffic, allocation.
//!
//! Run: `cargo bench -p se3et-model --bench profile [-- --runs N] [--depth D]` (prints to
//! stderr). Full-size SE3ET-I (3DMatch config, random weights, seed 7351) on the demo pair.

use std::time::Instant;

use burn::tensor::Device;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;
use se3et_model::config::Se3etConfig;
use se3et_model::profile::{Gemm, Profile, profiled};
use se3et_model::se3et::{Se3et, Se3etInput};

mod common;
use common::{demo_points, flag, median, peak_rss_mib, reset_peak_rss};

/// Timed repetitions of each matrix product alone (the fastest counts).
const GEMM_REPEATS: usize = 3;

/// The instruction sets the kernels run with on this CPU.
fn kernels() -> String {
    #[cfg(target_arch = "x86_64")]
    {
        let gemm = if std::arch::is_x86_feature_detected!("avx512f") {
            "AVX-512"
        } else if std::arch::is_x86_feature_detected!("avx2") {
            "AVX2+FMA"
        } else {
            "no AVX2"
        };
        format!(
            "matrix products: {gemm} (faer and burn's gemm choose at run time); \
             our own loops: {} (compiled target)",
            if cfg!(target_feature = "avx512f") {
                "AVX-512"
            } else if cfg!(target_feature = "avx2") {
                "AVX2+FMA"
            } else {
                "SSE2"
            }
        )
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        "not x86-64: the kernels' portable paths".to_string()
    }
}

fn cpu_name() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|n| n.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}

/// Seconds of `count` products of `shape` alone: one product on the pool when `count` is 1,
/// else the `count` products spread over the pool, each on one thread (as batched ones run).
/// The buffers are allocated (and touched) before the clock starts.
fn gemm_alone(gemm: &Gemm) -> f64 {
    let [m, k, n] = gemm.shape;
    let a = vec![0.5f32; m * k];
    let b = vec![0.25f32; k * n];
    let run = |out: &mut [f32], par: Par| {
        faer::linalg::matmul::matmul(
            MatMut::from_row_major_slice_mut(out, m, n),
            Accum::Replace,
            MatRef::from_row_major_slice(&a, m, k),
            MatRef::from_row_major_slice(&b, k, n),
            1.0f32,
            par,
        );
    };
    let threads = rayon::current_num_threads();
    let mut outs = vec![vec![1.0f32; m * n]; threads.min(gemm.count).max(1)];
    let mut best = f64::INFINITY;
    for _ in 0..GEMM_REPEATS {
        let start = Instant::now();
        if gemm.count == 1 && gemm.parallel {
            run(&mut outs[0], Par::rayon(0));
        } else {
            let lanes = outs.len();
            outs.par_iter_mut().enumerate().for_each(|(lane, out)| {
                for _ in (lane..gemm.count).step_by(lanes) {
                    run(out, Par::Seq);
                }
            });
        }
        best = best.min(start.elapsed().as_secs_f64());
    }
    best
}

/// A number of the table, blank when zero.
fn cell(value: f64, decimals: usize) -> String {
    if value > 0.0 {
        format!("{value:.decimals$}")
    } else {
        String::new()
    }
}

/// Rate of one large parallel product, GFLOP/s: the ceiling the spans are measured against.
fn peak_gflops() -> f64 {
    let gemm = Gemm {
        shape: [2048, 2048, 2048],
        parallel: true,
        count: 1,
    };
    gemm.flops() / gemm_alone(&gemm) / 1e9
}

/// Mean of the runs' profiles, span by span (the runs open the same spans in the same order).
fn mean_profile(profiles: &[Profile]) -> Profile {
    let mut mean = profiles[0].clone();
    for (i, span) in mean.spans.iter_mut().enumerate() {
        span.seconds =
            profiles.iter().map(|p| p.spans[i].seconds).sum::<f64>() / profiles.len() as f64;
    }
    mean
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let runs = flag(&args, "--runs", 3).max(1);
    let max_depth = flag(&args, "--depth", 2);
    let (ref_points, src_points) = (demo_points("ref.npy"), demo_points("src.npy"));
    let device = Device::flex();
    device.seed(7351);
    let config = Se3etConfig::se3et_i_3dmatch();
    let model = Se3et::init(&config, &device).expect("valid config");
    let input = || Se3etInput::Clouds {
        ref_points: ref_points.clone(),
        src_points: src_points.clone(),
    };
    eprintln!(
        "{} on {} threads; {}",
        cpu_name(),
        rayon::current_num_threads(),
        kernels()
    );
    let peak = peak_gflops();
    eprintln!("one 2048³ f32 product on faer: {peak:.1} GFLOP/s (the ceiling below)");

    model.forward(input(), &device).expect("warm-up forward");
    reset_peak_rss();
    let mut walls = Vec::new();
    let mut profiles = Vec::new();
    for _ in 0..runs {
        let start = Instant::now();
        let (output, profile) = profiled(|| model.forward(input(), &device));
        output.expect("forward");
        walls.push(start.elapsed().as_secs_f64());
        profiles.push(profile);
    }
    let profile = mean_profile(&profiles);
    let wall = median(walls);
    eprintln!(
        "{}: forward median {:.3} s over {runs} run(s), peak RSS {:.0} MiB; spans are means",
        config.name,
        wall,
        peak_rss_mib()
    );
    eprintln!(
        "{:<44} {:>5} {:>9} {:>9} {:>8} {:>8} {:>8} {:>9} {:>7}",
        "span", "calls", "ms", "self ms", "GEMM GF", "other GF", "GFLOP/s", "GEMM ms", "GEMM %"
    );
    let mut totals = [0.0f64; 3];
    // By the span's own name (`kpconv`, `unary1`, `block0 self_eq`, ...), over the whole tree:
    // self time, matrix products alone, counted work.
    let mut by_kind: Vec<(String, [f64; 3])> = Vec::new();
    for (i, span) in profile.spans.iter().enumerate() {
        let gemm_flops = span.gemm_flops();
        let alone: f64 = span.gemms.iter().map(gemm_alone).sum();
        let self_s = profile.self_seconds(i);
        let kind = span
            .path
            .rsplit('/')
            .next()
            .unwrap_or(&span.path)
            .to_string();
        let kind = match by_kind.iter_mut().find(|(k, _)| *k == kind) {
            Some((_, sums)) => sums,
            None => {
                by_kind.push((kind, [0.0; 3]));
                &mut by_kind.last_mut().expect("just pushed").1
            }
        };
        kind[0] += self_s;
        kind[1] += alone;
        kind[2] += gemm_flops + span.other_flops;
        if span.depth == 0 {
            totals[0] += span.seconds;
        }
        totals[1] += alone;
        totals[2] += gemm_flops + span.other_flops;
        if span.depth > max_depth {
            continue;
        }
        // Rates and shares over the span's own time: its products and counted work are its own.
        let work = gemm_flops + span.other_flops;
        let rate = if self_s > 0.0 {
            work / self_s / 1e9
        } else {
            0.0
        };
        let share = if self_s > 0.0 {
            100.0 * alone / self_s
        } else {
            0.0
        };
        let name = format!(
            "{}{}",
            "  ".repeat(span.depth),
            span.path.rsplit('/').next().unwrap_or(&span.path)
        );
        eprintln!(
            "{name:<44} {:>5} {:>9.1} {:>9.1} {:>8} {:>8} {:>8} {:>9} {:>7}",
            span.calls,
            span.seconds * 1e3,
            self_s * 1e3,
            cell(gemm_flops / 1e9, 2),
            cell(span.other_flops / 1e9, 2),
            cell(rate, 1),
            cell(alone * 1e3, 1),
            cell(share, 0)
        );
    }
    eprintln!(
        "\nby span name, over the whole tree: {:<28} {:>9} {:>9} {:>8}",
        "name", "self ms", "GEMM ms", "GFLOP"
    );
    for (kind, [self_s, alone, work]) in by_kind.iter().filter(|(_, [s, a, _])| *s + *a > 5e-4) {
        eprintln!(
            "{:>34} {kind:<28} {:>9.1} {:>9} {:>8}",
            "",
            self_s * 1e3,
            cell(alone * 1e3, 1),
            cell(work / 1e9, 2)
        );
    }
    let [spanned, alone, flops] = totals;
    eprintln!(
        "all spans: {:.0} ms of the {:.0} ms forward; {:.1} GFLOP counted ({:.1} GFLOP/s, {:.0} % of \
         the ceiling); their matrix products alone take {:.0} ms, so {:.0} % of the spanned time is \
         not matrix arithmetic",
        spanned * 1e3,
        wall * 1e3,
        flops / 1e9,
        flops / spanned / 1e9,
        100.0 * flops / spanned / 1e9 / peak,
        alone * 1e3,
        100.0 * (1.0 - alone / spanned)
    );
}
