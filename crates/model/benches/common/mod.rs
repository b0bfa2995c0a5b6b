//! Setup shared by the model benches: the demo pair, peak-memory readings, medians.

// Each bench compiles this module on its own and uses only part of it.
#![allow(dead_code)]

/// The se3et binary's allocator, so that the benches measure what the CLI runs.
#[cfg(not(target_env = "msvc"))]
#[global_allocator]
static GLOBAL: tikv_jemallocator::Jemalloc = tikv_jemallocator::Jemalloc;

/// A cloud of the demo pair shipped in `data/demo` (`ref.npy` or `src.npy`).
pub fn demo_points(name: &str) -> Vec<[f32; 3]> {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../data/demo")
        .join(name);
    se3et_cloud::io::read(&path).expect("demo cloud").points
}

/// Peak resident set size of this process since the last reset, MiB (`VmHWM`; NaN if unreadable).
pub fn peak_rss_mib() -> f64 {
    se3et_model::peak_memory_bytes().map_or(f64::NAN, |bytes| bytes as f64 / (1024.0 * 1024.0))
}

/// Resets `VmHWM` to the current RSS (Linux `clear_refs` 5), so each variant reports its own peak.
pub fn reset_peak_rss() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

/// The count after `name` on the command line (`--runs 3`), else `default`.
///
/// # Panics
/// If `name` is followed by something other than a count.
pub fn flag(args: &[String], name: &str, default: usize) -> usize {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .map_or(default, |v| {
            v.parse()
                .unwrap_or_else(|_| panic!("{name} takes a count, got {v:?}"))
        })
}

/// The median of `v` (the upper one for an even count).
///
/// # Panics
/// If `v` is empty.
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}
