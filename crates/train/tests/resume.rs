//! Checkpoints and resume: a run stopped at N and resumed ends bit-identical to the same run done
//! in one go; bad checkpoints are typed errors naming the file, never a silent fresh start.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use se3et_data::stream::PairSource;
use se3et_train::checkpoint::{
    MODEL_RECORD_FILE, OPTIMIZER_RECORD_FILE, STATE_FILE, TRAIN_CONFIG_FILE, WEIGHTS_FILE,
};
use se3et_train::log::LogRecord;
use se3et_train::{Quiet, RunOutcome, TrainConfig, TrainError, Trainer};

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The shipped smoke-test config, shrunk: 2 rooms, 600-800 points, no validation set.
fn small_config(steps: usize) -> TrainConfig {
    let mut config =
        TrainConfig::from_file(&workspace().join("configs/train/tiny_synth.toml")).unwrap();
    config.steps = steps;
    config.data.point_limit = Some([600, 800]);
    if let PairSource::SyntheticIndoor { num_scenes, .. } = &mut config.data.source {
        *num_scenes = 2;
    }
    config.calibration.sample_threshold = 300;
    config.validation.num_pairs = 0;
    config.checkpoint.every = 0;
    config.optimizer.grad_clip_norm = Some(1.0);
    config
}

fn losses(trainer: &Trainer) -> Vec<(usize, f64)> {
    trainer
        .log()
        .records
        .iter()
        .filter_map(|r| match r {
            LogRecord::Step(s) => Some((s.step, s.loss)),
            LogRecord::Validation(_) => None,
        })
        .collect()
}

/// Runs `f` on a rayon pool of `threads` workers (burn-flex's parallel kernels use the current
/// pool), so one test can compare runs made with different thread counts.
fn on_threads<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(f)
}

#[test]
fn a_run_stopped_and_resumed_ends_with_the_weights_of_an_uninterrupted_run() {
    let (n, never) = (2, AtomicBool::new(false));
    // The uninterrupted run on one thread, the interrupted one on three: the bits must not
    // depend on the thread count either.
    let straight = tempfile::tempdir().unwrap();
    let a = on_threads(1, || {
        let mut a = Trainer::create(small_config(2 * n), straight.path()).unwrap();
        assert_eq!(
            a.run(None, &never, &mut Quiet).unwrap(),
            RunOutcome::Finished { step: 2 * n }
        );
        a
    });

    let split = tempfile::tempdir().unwrap();
    let b = on_threads(3, || {
        let mut b = Trainer::create(small_config(2 * n), split.path()).unwrap();
        assert_eq!(
            b.run(Some(n), &never, &mut Quiet).unwrap(),
            RunOutcome::Stopped { step: n }
        );
        drop(b);
        let mut b = Trainer::resume(split.path()).unwrap();
        assert_eq!(b.step(), n);
        assert_eq!(
            b.run(None, &never, &mut Quiet).unwrap(),
            RunOutcome::Finished { step: 2 * n }
        );
        b
    });

    let weights = |dir: &Path| std::fs::read(dir.join(WEIGHTS_FILE)).unwrap();
    let (la, lb) = (losses(&a), losses(&b));
    assert_eq!(la.len(), 2 * n);
    assert_eq!(la.len(), lb.len());
    for ((sa, va), (sb, vb)) in la.iter().zip(&lb) {
        assert_eq!(sa, sb);
        assert!(va.to_bits() == vb.to_bits(), "step {sa}: loss {va} vs {vb}");
    }
    let first = weights(straight.path());
    assert!(
        first == weights(split.path()),
        "resumed weights differ from the uninterrupted run's"
    );
    // The weights moved: a resume that silently restarted from step 0 would not pass.
    let fresh = tempfile::tempdir().unwrap();
    Trainer::create(small_config(2 * n), fresh.path()).unwrap();
    assert!(first != weights(fresh.path()));
    // And they load as official-key weights with the run's model config.
    let model_config =
        se3et_model::config::Se3etConfig::from_file(&straight.path().join("model.toml")).unwrap();
    se3et_model::se3et::Se3et::load(
        &model_config,
        &straight.path().join(WEIGHTS_FILE),
        &burn::tensor::Device::flex(),
    )
    .unwrap();
}

#[test]
fn bad_checkpoints_and_run_directories_are_typed_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    Trainer::create(small_config(3), &run).unwrap();

    let err = Trainer::create(small_config(3), &run).err().unwrap();
    assert!(matches!(err, TrainError::RunDirNotEmpty { .. }), "{err}");

    let empty = dir.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let err = Trainer::resume(&empty).err().unwrap();
    assert!(
        matches!(&err, TrainError::NoCheckpoint { path } if path.ends_with(STATE_FILE)),
        "{err}"
    );

    let copy = |name: &str| {
        let to = dir.path().join(name);
        std::fs::create_dir_all(to.join("checkpoint")).unwrap();
        for file in [
            TRAIN_CONFIG_FILE,
            "model.toml",
            WEIGHTS_FILE,
            MODEL_RECORD_FILE,
            OPTIMIZER_RECORD_FILE,
            STATE_FILE,
        ] {
            std::fs::copy(run.join(file), to.join(file)).unwrap();
        }
        to
    };
    Trainer::resume(&copy("intact")).unwrap();

    for file in [MODEL_RECORD_FILE, OPTIMIZER_RECORD_FILE] {
        let truncated = copy("truncated");
        let path = truncated.join(file);
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
        let err = Trainer::resume(&truncated).err().unwrap();
        assert!(
            matches!(&err, TrainError::CorruptCheckpoint { path: p, .. } if *p == path),
            "{file}: {err}"
        );
        assert!(err.to_string().contains(file), "{err}");
        std::fs::remove_dir_all(&truncated).unwrap();
    }

    let edited = copy("edited");
    let path = edited.join(TRAIN_CONFIG_FILE);
    let text = std::fs::read_to_string(&path).unwrap();
    std::fs::write(&path, text.replace("steps = 3", "steps = 4")).unwrap();
    let err = Trainer::resume(&edited).err().unwrap();
    assert!(
        matches!(&err, TrainError::ConfigMismatch { path: p, .. } if *p == path),
        "{err}"
    );

    let foreign = copy("foreign");
    let path = foreign.join(STATE_FILE);
    std::fs::write(&path, r#"{"format": "some-other-trainer", "step": 7}"#).unwrap();
    let err = Trainer::resume(&foreign).err().unwrap();
    assert!(
        matches!(&err, TrainError::ForeignCheckpoint { path: p, .. } if *p == path),
        "{err}"
    );
    std::fs::write(&path, b"\x00\x01 not json").unwrap();
    let err = Trainer::resume(&foreign).err().unwrap();
    assert!(matches!(err, TrainError::ForeignCheckpoint { .. }), "{err}");
}

/// A config named by a relative path stores absolute paths in the run's train.toml, so
/// `--resume` works from any directory.
#[test]
fn a_config_read_through_a_relative_path_resolves_its_paths_absolutely() {
    let config = TrainConfig::from_file(Path::new("../../configs/train/i2_synth.toml")).unwrap();
    match &config.data.source {
        PairSource::SynthDir { dir } => {
            assert!(dir.is_absolute(), "{}", dir.display());
            assert!(dir.ends_with("data/synth-train"), "{}", dir.display());
        }
        other => panic!("i2_synth.toml reads a synth directory, not {other:?}"),
    }
    let text = config.to_toml_string().unwrap();
    let again = TrainConfig::from_toml_str(&text, Path::new("train.toml"), Path::new("/elsewhere"))
        .unwrap();
    assert_eq!(again.data.source, config.data.source);
}

/// `[init] weights`: a fresh run starts from the given weights (here another run's trained
/// ones), not from its seed's draw; weights that do not fit are a typed error naming the file,
/// raised before anything is written to the run directory, so the same directory takes the
/// next try.
#[test]
fn a_run_with_init_weights_starts_from_them_and_bad_ones_leave_the_run_directory_reusable() {
    let never = AtomicBool::new(false);
    let dir = tempfile::tempdir().unwrap();
    let trained = dir.path().join("trained");
    let mut a = Trainer::create(small_config(2), &trained).unwrap();
    a.run(None, &never, &mut Quiet).unwrap();
    drop(a);
    let weights_of = |run: &Path| std::fs::read(run.join(WEIGHTS_FILE)).unwrap();
    let seeded = dir.path().join("seeded");
    Trainer::create(small_config(2), &seeded).unwrap();
    assert!(
        weights_of(&trained) != weights_of(&seeded),
        "training did not move the weights"
    );

    let tuned = dir.path().join("tuned");
    let with_init = |weights: &Path| TrainConfig {
        init: Some(se3et_train::config::InitConfig {
            weights: weights.to_path_buf(),
        }),
        ..small_config(2)
    };
    let garbage = dir.path().join("not-weights.safetensors");
    std::fs::write(&garbage, b"\x08\x00\x00\x00\x00\x00\x00\x00{}").unwrap();
    let wide = dir.path().join("wide.safetensors");
    let mut wide_config = small_config(2).model_config().unwrap().clone();
    wide_config.backbone.init_dim *= 2;
    wide_config.geotransformer.input_dim *= 2;
    se3et_model::se3et::Se3et::init(&wide_config, &burn::tensor::Device::flex())
        .unwrap()
        .save(&wide)
        .unwrap();
    for (bad, absent) in [
        (dir.path().join("absent.safetensors"), true),
        (garbage, false),
        (wide, false),
    ] {
        let err = Trainer::create(with_init(&bad), &tuned).err().unwrap();
        assert!(matches!(err, TrainError::Model(_)), "{err}");
        let name = bad.file_name().unwrap().to_str().unwrap();
        assert!(err.to_string().contains(name), "{name}: {err}");
        assert!(
            std::fs::read_dir(&tuned).map_or(absent, |mut d| d.next().is_none()),
            "{name} left files in the run directory"
        );
    }

    let mut b = Trainer::create(with_init(&trained.join(WEIGHTS_FILE)), &tuned).unwrap();
    assert!(
        weights_of(&tuned) == weights_of(&trained),
        "the step-0 weights are not the init weights"
    );
    assert_eq!(
        b.run(None, &never, &mut Quiet).unwrap(),
        RunOutcome::Finished { step: 2 }
    );
    // The init is part of the run's config, so a resume of it checks out.
    drop(b);
    let text = std::fs::read_to_string(tuned.join(TRAIN_CONFIG_FILE)).unwrap();
    assert!(text.contains("[init]"), "{text}");
    assert_eq!(Trainer::resume(&tuned).unwrap().step(), 2);
}

/// The fine-tuning recipe `configs/train/i2_finetune_3dmatch.toml` names the shipped model's
/// config and weights, and they fit each other (its 3DMatch data is not here: parsing reads no
/// fragment).
#[test]
fn the_fine_tuning_config_names_the_shipped_model_and_its_weights_load() {
    let config =
        TrainConfig::from_file(Path::new("../../configs/train/i2_finetune_3dmatch.toml")).unwrap();
    let weights = &config.init.as_ref().expect("[init] weights").weights;
    assert!(weights.is_absolute(), "{}", weights.display());
    assert!(weights.ends_with("models/se3et-i2-synth/model.safetensors"));
    assert!(matches!(
        &config.data.source,
        PairSource::ThreeDMatch { metadata, .. } if metadata.ends_with("train.pkl")
    ));
    se3et_model::se3et::Se3et::load(
        config.model_config().unwrap(),
        weights,
        &burn::tensor::Device::flex(),
    )
    .unwrap();
}
