//! Synthetic pair generation throughput: `cargo bench -p se3et-data --bench synth [-- SCENES]`.
//!
//! Reports indoor and outdoor pairs per second and, as the peer measured in the same run, the
//! share of the time spent ray casting + fusing versus measuring overlaps.

// A benchmark binary reports on stdout.
#![allow(clippy::print_stdout)]

use std::time::Instant;

use se3et_data::synth::{self, indoor, outdoor};

fn main() {
    let scenes: usize = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(6);
    let threads = rayon::current_num_threads();
    let config = indoor::IndoorConfig::default();
    // Warm-up (page faults, thread pool).
    indoor::generate_scene(&config, 999, 0).expect("indoor scene");
    let start = Instant::now();
    let mut pairs = 0;
    let mut bins = [0usize; 2];
    let mut fragments = Vec::new();
    for k in 0..scenes {
        let scene = indoor::generate_scene(&config, 1, k).expect("indoor scene");
        pairs += scene.pairs.len();
        bins[0] += scene
            .pairs
            .iter()
            .filter(|p| p.benchmark() == Some("3DMatch"))
            .count();
        bins[1] += scene
            .pairs
            .iter()
            .filter(|p| p.benchmark() == Some("3DLoMatch"))
            .count();
        fragments.push((scene.fragments, scene.world_from_fragment));
    }
    let total = start.elapsed().as_secs_f64();
    // Peer: the overlap measurement alone on the same fragments.
    let start = Instant::now();
    for (frags, poses) in &fragments {
        synth::measure_pairs(
            frags,
            poses,
            synth::OVERLAP_RADIUS_3DMATCH_M,
            synth::THREEDLOMATCH_MIN_OVERLAP,
            None,
        )
        .expect("overlap");
    }
    let overlap_s = start.elapsed().as_secs_f64();
    let points: usize = fragments
        .iter()
        .flat_map(|(f, _)| f.iter().map(Vec::len))
        .sum();
    let num_frags: usize = fragments.iter().map(|(f, _)| f.len()).sum();
    println!(
        "indoor ({threads} threads): {scenes} scenes, {num_frags} fragments ({:.0} points each), {pairs} pairs ({} 3DMatch-bin, {} 3DLoMatch-bin) in {total:.2} s = {:.2} pairs/s, {:.3} s/scene; overlap measurement {:.2} s = {:.0} % of the time",
        points as f64 / num_frags as f64,
        bins[0],
        bins[1],
        pairs as f64 / total,
        total / scenes as f64,
        overlap_s,
        100.0 * overlap_s / total
    );
    let config = outdoor::OutdoorConfig::default();
    let start = Instant::now();
    let mut pairs = 0;
    let n_out = scenes.div_ceil(3);
    for k in 0..n_out {
        pairs += outdoor::generate_scene(&config, 1, k)
            .expect("outdoor scene")
            .pairs
            .len();
    }
    let total = start.elapsed().as_secs_f64();
    println!(
        "outdoor ({threads} threads): {n_out} streets, {pairs} pairs in {total:.2} s = {:.2} pairs/s",
        pairs as f64 / total
    );
}
