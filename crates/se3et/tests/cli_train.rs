//! `se3et train`: a few steps of the tiny smoke config, `--stop-at` then `--resume`, the run's
//! weights used by `se3et register`, SIGTERM handling, refusing a non-empty run directory, and
//! fine-tuning the shipped model.

#![cfg(feature = "network")]

mod common;

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::{register_demo_se3et, se3et, workspace};

fn tiny_config() -> String {
    workspace()
        .join("configs/train/tiny_synth.toml")
        .to_string_lossy()
        .into_owned()
}

fn step_lines(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("log.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["kind"] == "step")
        .collect()
}

#[test]
fn train_stops_resumes_and_its_weights_register_a_pair() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let run_str = run.to_str().unwrap();
    let config = tiny_config();
    let (ok, stdout, stderr) = se3et(&[
        "train",
        "--config",
        &config,
        "--out",
        run_str,
        "--steps",
        "3",
        "--stop-at",
        "2",
    ]);
    assert!(ok, "{stderr}");
    assert!(stdout.contains("stopped after step 2"), "{stdout}");
    assert_eq!(step_lines(&run).len(), 2);

    let (ok, _, stderr) = se3et(&["train", "--config", &config, "--out", run_str]);
    assert!(!ok);
    assert!(stderr.contains("not empty"), "{stderr}");

    let (ok, stdout, stderr) = se3et(&["train", "--resume", run_str]);
    assert!(ok, "{stderr}");
    assert!(stdout.contains("finished 3 steps"), "{stdout}");
    let steps = step_lines(&run);
    assert_eq!(steps.len(), 3);
    for (k, s) in steps.iter().enumerate() {
        assert_eq!(s["step"], k + 1);
        assert!(s["loss"].as_f64().unwrap().is_finite());
        assert!(s["timings"]["forward_ms"].as_f64().unwrap() > 0.0);
    }
    // The initial weights are validated once (the baseline), then at the end of the budget.
    let validated: Vec<u64> = std::fs::read_to_string(run.join("log.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["kind"] == "validation" && v["set"] == "synthetic")
        .map(|v| v["step"].as_u64().unwrap())
        .collect();
    assert_eq!(validated, [0, 3]);
    let png = std::fs::read(run.join("curves.png")).unwrap();
    assert_eq!(&png[..4], b"\x89PNG");

    let (ok, stdout, stderr) = register_demo_se3et(&[
        "--config",
        run.join("model.toml").to_str().unwrap(),
        "--weights",
        run.join("model.safetensors").to_str().unwrap(),
    ]);
    assert!(ok, "{stderr}");
    assert!(!stdout.is_empty());
}

#[test]
fn sigterm_finishes_the_step_and_writes_a_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let child = Command::new(env!("CARGO_BIN_EXE_se3et"))
        .args(["train", "--config", &tiny_config(), "--out"])
        .arg(&run)
        .args(["--steps", "1000"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let start = Instant::now();
    while step_lines(&run).is_empty() {
        assert!(
            start.elapsed() < Duration::from_secs(240),
            "no step within 240 s"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let status = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("stopped after step"), "{stdout}");
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("checkpoint/state.json")).unwrap()).unwrap();
    let step = state["step"].as_u64().unwrap() as usize;
    assert!((1..1000).contains(&step), "{state}");
    assert_eq!(step_lines(&run).len(), step);
}

/// Fine-tuning the shipped model: `--init-weights` starts the run from its weights (the
/// step-0 checkpoint holds them bit for bit); with a config they do not fit, the error names the
/// weights file and the run directory stays empty for the next try.
#[test]
fn train_with_init_weights_fine_tunes_the_shipped_model() {
    let dir = tempfile::tempdir().unwrap();
    let shipped = workspace().join("models/se3et-i2-synth");
    let weights = shipped.join("model.safetensors");
    let config = dir.path().join("fine_tune.toml");
    let tiny = std::fs::read_to_string(tiny_config()).unwrap();
    let model_line = format!("model = {:?}", shipped.join("model.toml"));
    assert!(tiny.contains("model = \"../tiny.toml\""));
    std::fs::write(
        &config,
        tiny.replace("model = \"../tiny.toml\"", &model_line),
    )
    .unwrap();
    let run = dir.path().join("run");
    let (ok, stdout, stderr) = se3et(&[
        "train",
        "--config",
        config.to_str().unwrap(),
        "--out",
        run.to_str().unwrap(),
        "--init-weights",
        weights.to_str().unwrap(),
        "--stop-at",
        "0",
    ]);
    assert!(ok, "{stderr}");
    assert!(stdout.contains("stopped after step 0"), "{stdout}");
    assert!(
        std::fs::read(run.join("model.safetensors")).unwrap() == std::fs::read(&weights).unwrap(),
        "the run does not start from the shipped weights"
    );

    let wrong = dir.path().join("wrong");
    let (ok, _, stderr) = se3et(&[
        "train",
        "--config",
        &tiny_config(),
        "--out",
        wrong.to_str().unwrap(),
        "--init-weights",
        weights.to_str().unwrap(),
    ]);
    assert!(!ok);
    assert!(
        stderr.contains("se3et-i2-synth/model.safetensors") && stderr.contains("shape"),
        "{stderr}"
    );
    assert!(std::fs::read_dir(&wrong).unwrap().next().is_none());
}
