//! The trainer learns: the tiny model overfits one synthetic pair, its loss falls by at least
//! half and the test-time inlier ratio on that pair rises from 0 to above 0.5.
//!
//! The inlier ratio takes off late and at a chaotic moment: after 300 steps it was 0.49 on one
//! trajectory and 0.92 after scaling one convolution's weight gradient by 1 + 1e-6 (0.24, 0.35,
//! 0.49 at steps 280, 290, 300: still climbing). 400 steps put the test past that knee.

use std::path::Path;
use std::sync::atomic::AtomicBool;

use burn::module::Module;
use se3et_data::stream::{Augmentation, PairSource};
use se3et_data::synth::{indoor, write_layout};
use se3et_train::log::LogRecord;
use se3et_train::validate::{self, PreparedPair};
use se3et_train::{Quiet, RunOutcome, TrainConfig, Trainer};

const STEPS: usize = 400;

#[test]
fn the_tiny_model_overfits_one_synthetic_pair() {
    let dir = tempfile::tempdir().unwrap();
    // One room, its best-overlapping pair, written as a `se3et synth` directory.
    let generator = indoor::IndoorConfig {
        pixel_stride: 40,
        frames_per_fragment: 4,
        num_fragments: 3,
        ..indoor::IndoorConfig::default()
    };
    let mut scene = indoor::generate_scene(&generator, 3, 0).unwrap();
    scene.pairs.sort_by(|a, b| b.overlap.total_cmp(&a.overlap));
    scene.pairs.truncate(1);
    let pair_dir = dir.path().join("pair");
    write_layout(&pair_dir, std::slice::from_ref(&scene), "test").unwrap();

    let workspace = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let mut config =
        TrainConfig::from_file(&workspace.join("configs/train/tiny_synth.toml")).unwrap();
    config.steps = STEPS;
    config.data.source = PairSource::SynthDir { dir: pair_dir };
    config.data.point_limit = None;
    config.data.augmentation = Augmentation::None;
    config.optimizer.lr = 5e-3;
    config.schedule.lr_min = 5e-4;
    config.schedule.warmup_steps = 10;
    config.validation.num_pairs = 0;
    config.checkpoint.every = 0;

    let run = dir.path().join("run");
    let mut trainer = Trainer::create(config, &run).unwrap();
    let pair = se3et_data::stream::PairStream::new(
        trainer.config().data.source.clone(),
        se3et_data::stream::StreamConfig {
            shuffle: false,
            ..Default::default()
        },
    )
    .unwrap()
    .next()
    .unwrap()
    .unwrap();
    let pyramid_config = se3et_model::config::Se3etConfig::from_file(&run.join("model.toml"))
        .unwrap()
        .pyramid_config();
    let prepared: Vec<PreparedPair> = validate::prepare(vec![pair], &pyramid_config).unwrap();
    let device = burn::tensor::Device::flex();
    let before = validate::evaluate(&trainer.model().valid(), &prepared, 1, &device).unwrap();

    assert_eq!(
        trainer
            .run(None, &AtomicBool::new(false), &mut Quiet)
            .unwrap(),
        RunOutcome::Finished { step: STEPS }
    );
    let losses: Vec<f64> = trainer
        .log()
        .records
        .iter()
        .filter_map(|r| match r {
            LogRecord::Step(s) => Some(s.loss),
            LogRecord::Validation(_) => None,
        })
        .collect();
    let after = validate::evaluate(&trainer.model().valid(), &prepared, 1, &device).unwrap();
    let first = losses[0];
    let last: f64 = losses[STEPS - 5..].iter().sum::<f64>() / 5.0;
    assert!(
        last <= 0.5 * first && after.loss <= 0.5 * before.loss,
        "training loss {first:.3} -> {last:.3}, pair loss {:.3} -> {:.3}",
        before.loss,
        after.loss
    );
    assert!(
        after.ir > 0.5 && after.ir > before.ir,
        "inlier ratio {:.3} -> {:.3}",
        before.ir,
        after.ir
    );
}
