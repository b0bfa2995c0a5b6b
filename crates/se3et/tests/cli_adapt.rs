//! `se3et adapt` end to end on the demo pair (in the repository, so it always runs): one round
//! of 2 steps writes the round's files; `--stop-at 1` then `--resume` gives the weights of an
//! uninterrupted run; `--gt` adds its report and leaves the weights unchanged; a CSV of candidate
//! pairs stands for a scan folder; bad input is refused with a message.
#![cfg(feature = "network")]

mod common;

use std::path::{Path, PathBuf};

use common::{demo, se3et};

const SMOKE: &str = "\
rounds = 1
steps_per_round = 2
point_limit = [3000, 3000]
[validation]
every = 0
num_pairs = 0
[checkpoint]
every = 1
";

/// A scan folder `scans/demo/cloud_bin_{0,1}.npy` and a gt.log layout `gt/demo/gt.log`.
fn layout(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let scene = dir.join("scans/demo");
    std::fs::create_dir_all(&scene).unwrap();
    std::fs::copy(demo("ref.npy"), scene.join("cloud_bin_0.npy")).unwrap();
    std::fs::copy(demo("src.npy"), scene.join("cloud_bin_1.npy")).unwrap();
    let gt = dir.join("gt/demo");
    std::fs::create_dir_all(&gt).unwrap();
    let matrix = std::fs::read_to_string(demo("ref_from_src.txt")).unwrap();
    std::fs::write(gt.join("gt.log"), format!("0 1 2\n{}\n", matrix.trim())).unwrap();
    let config = dir.join("smoke.toml");
    std::fs::write(&config, SMOKE).unwrap();
    (dir.join("scans"), dir.join("gt"), config)
}

fn adapt(args: &[&str]) -> String {
    let (ok, stdout, stderr) = se3et(&[&["adapt"], args].concat());
    assert!(ok, "se3et adapt {args:?}: {stderr}");
    stdout
}

fn weights(run: &Path) -> Vec<u8> {
    std::fs::read(run.join("round_0/train/model.safetensors")).unwrap()
}

#[test]
fn adapt_writes_its_rounds_resumes_exactly_and_gt_does_not_touch_training() {
    let dir = tempfile::tempdir().unwrap();
    let (scans, gt, config) = layout(dir.path());
    let (scans, gt, config) = (
        scans.to_str().unwrap(),
        gt.to_str().unwrap(),
        config.to_str().unwrap(),
    );
    let run_dir = |name: &str| dir.path().join(name);

    // Uninterrupted, without --gt.
    let plain = run_dir("plain");
    let out = adapt(&[scans, "--out", plain.to_str().unwrap(), "--config", config]);
    assert!(out.contains("adapted: --config"), "{out}");
    for file in [
        "adapt.toml",
        "candidates.json",
        "init/model.toml",
        "init/model.safetensors",
        "round_0/labels.jsonl",
        "round_0/pseudo_pairs.csv",
        "round_0/summary.json",
        "round_0/train/model.toml",
        "round_0/train/model.safetensors",
        "round_0/train/log.jsonl",
    ] {
        assert!(plain.join(file).is_file(), "missing {file}");
    }
    assert!(!plain.join("round_0/gt_report.json").exists());
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(plain.join("round_0/summary.json")).unwrap())
            .unwrap();
    assert_eq!(summary["candidates"], 1);
    assert_eq!(summary["answered"], 1);
    let labels = std::fs::read_to_string(plain.join("round_0/labels.jsonl")).unwrap();
    let label: serde_json::Value = serde_json::from_str(labels.lines().next().unwrap()).unwrap();
    let kept = std::fs::read_to_string(plain.join("round_0/pseudo_pairs.csv")).unwrap();
    assert_eq!(
        kept.lines().count() - 1,
        usize::from(label["label"]["reliable"] == true),
        "{kept}"
    );
    assert_eq!(
        summary["kept"], 1,
        "the demo pair is an easy one: {summary}"
    );

    // Stopped after one step, then resumed, with --gt: the same weights.
    let resumed = run_dir("resumed");
    let resumed_str = resumed.to_str().unwrap();
    let out = adapt(&[
        scans,
        "--out",
        resumed_str,
        "--config",
        config,
        "--gt",
        gt,
        "--stop-at",
        "1",
    ]);
    assert!(out.contains("stopped in round 0 after 1 steps"), "{out}");
    let (ok, _, stderr) = se3et(&["adapt", scans, "--out", resumed_str, "--config", config]);
    assert!(!ok && stderr.contains("not empty"), "{stderr}");
    let out = adapt(&["--resume", resumed_str, "--gt", gt]);
    assert!(out.contains("adapted"), "{out}");
    assert_eq!(weights(&plain), weights(&resumed));
    let report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(resumed.join("round_0/gt_report.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(report["kept"], 1, "{report}");
    assert_eq!(report["precision"], 1.0, "{report}");
    let bins = report["bins"].as_array().unwrap();
    assert_eq!(
        bins.iter()
            .map(|b| b["pairs"].as_u64().unwrap())
            .sum::<u64>(),
        1
    );

    // Bad input: a folder without two scans, a resume of nothing.
    let lonely = dir.path().join("lonely");
    std::fs::create_dir_all(&lonely).unwrap();
    std::fs::copy(demo("ref.npy"), lonely.join("a.npy")).unwrap();
    let (ok, _, stderr) = se3et(&[
        "adapt",
        lonely.to_str().unwrap(),
        "--out",
        run_dir("x").to_str().unwrap(),
    ]);
    assert!(
        !ok && stderr.contains("no folder holds two scans"),
        "{stderr}"
    );
    let (ok, _, stderr) = se3et(&["adapt", "--resume", run_dir("nothing").to_str().unwrap()]);
    assert!(!ok && stderr.contains("adapt.toml"), "{stderr}");

    // A CSV of candidate pairs instead of a folder: its pairs as listed, --max-gap refused.
    let csv = dir.path().join("pairs.csv");
    std::fs::write(
        &csv,
        "scene,ref,src\nmine,scans/demo/cloud_bin_1.npy,scans/demo/cloud_bin_0.npy\n",
    )
    .unwrap();
    let csv = csv.to_str().unwrap();
    let listed = run_dir("listed");
    let listed_str = listed.to_str().unwrap();
    let (ok, _, stderr) = se3et(&["adapt", csv, "--out", listed_str, "--max-gap", "1"]);
    assert!(!ok && stderr.contains("lists its pairs itself"), "{stderr}");
    adapt(&[
        csv,
        "--out",
        listed_str,
        "--config",
        config,
        "--stop-at",
        "0",
    ]);
    let candidates: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(listed.join("candidates.json")).unwrap())
            .unwrap();
    let candidates = candidates.as_array().unwrap();
    assert_eq!(candidates.len(), 1);
    assert_eq!(candidates[0]["scene"], "mine");
    assert!(
        candidates[0]["ref_path"]
            .as_str()
            .unwrap()
            .ends_with("cloud_bin_1.npy")
    );
}
