//! Training SE3ET on the CPU (reference §5 step 1, §6, §7): a TOML [`config::TrainConfig`], the
//! pair of every step drawn deterministically from the seed ([`data`]), Adam with a warm-up +
//! cosine schedule ([`schedule`]), global-norm clipping and gradient accumulation
//! ([`trainer`]), atomic checkpoints with an exact resume ([`checkpoint`]), validation
//! ([`validate`]), a JSONL log ([`log`]) and PNG curves ([`plot`]).
//!
//! ```text
//! Trainer::create(config, RUN_DIR)   calibrate neighbour limits → model.toml, init, checkpoint 0
//! Trainer::resume(RUN_DIR)           state.json → check every file → weights + Adam moments
//! trainer.run(stop_at, &stop, &mut observer)
//!     per step: draw → pyramid → forward_train → backward → clip → Adam → log.jsonl
//!     every M steps: validate → log.jsonl + curves.png;  every K steps: checkpoint
//! ```

pub mod adapt;
pub mod checkpoint;
pub mod config;
pub mod data;
pub mod error;
pub mod log;
pub mod plot;
pub mod schedule;
pub mod trainer;
pub mod validate;

pub use config::TrainConfig;
pub use error::{Result, TrainError};
pub use trainer::{Quiet, RunOutcome, TrainObserver, Trainer};

use rand::Rng as _;

/// A seed for one `(seed, parts...)` address (the data crate's SplitMix64 addressing).
pub(crate) fn derive_seed(seed: u64, parts: &[u64]) -> u64 {
    se3et_data::synth::sub_rng(seed, parts).next_u64()
}

/// The training metrics of one pair by name, for the log.
pub(crate) fn train_metrics(m: &se3et_model::se3et::TrainMetrics) -> [(&'static str, f64); 6] {
    [
        ("pir", m.pir),
        ("ir", m.ir),
        ("num_gt_node_pairs", m.num_gt_node_pairs as f64),
        ("num_positive_pairs", m.num_positive_pairs as f64),
        ("num_target_pairs", m.num_target_pairs as f64),
        ("num_fine_matches", m.num_fine_matches as f64),
    ]
}
