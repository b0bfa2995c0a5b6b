//! The `se3et register` and `se3et eval` commands on the demo pair (data/demo).

mod common;

use std::path::{Path, PathBuf};

use common::{demo, register_demo_se3et, se3et, workspace};

fn rre_of(stdout: &str) -> f64 {
    let line = stdout
        .lines()
        .find(|l| l.contains("RRE"))
        .expect("an RRE line");
    line.split("RRE ")
        .nth(1)
        .unwrap()
        .split(' ')
        .next()
        .unwrap()
        .parse()
        .unwrap()
}

#[test]
fn register_prints_the_pose_writes_json_and_the_aligned_cloud_and_scores_against_gt() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("result.json");
    let aligned = dir.path().join("aligned.ply");
    let (ok, stdout, stderr) = se3et(&[
        "register",
        demo("ref.npy").to_str().unwrap(),
        demo("src.npy").to_str().unwrap(),
        "--method",
        "fpfh",
        "--gt",
        demo("ref_from_src.txt").to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
        "--output-aligned",
        aligned.to_str().unwrap(),
    ]);
    assert!(ok, "{stderr}");
    let matrix_rows: Vec<Vec<f64>> = stdout
        .lines()
        .skip(1)
        .take(4)
        .map(|l| l.split_whitespace().map(|t| t.parse().unwrap()).collect())
        .collect();
    assert_eq!(matrix_rows[3], vec![0.0, 0.0, 0.0, 1.0]);
    assert!(rre_of(&stdout) < 3.0, "{stdout}");

    let value: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let rows = value["ref_from_src"].as_array().unwrap();
    assert_eq!(rows.len(), 4);
    for (printed, written) in matrix_rows.iter().zip(rows) {
        for (p, w) in printed.iter().zip(written.as_array().unwrap()) {
            assert!((p - w.as_f64().unwrap()).abs() < 1e-8);
        }
    }
    assert_eq!(value["method"], "fpfh");
    assert!(value["num_correspondences"].as_u64().unwrap() > 100);
    assert!(value["inlier_ratio"].as_f64().unwrap() > 0.0);
    assert!(value["timings_ms"]["total"].as_f64().unwrap() > 0.0);
    assert!(value["rre_deg"].as_f64().unwrap() < 3.0);

    // The aligned src lies on the ref: its points are the src's moved by the printed pose.
    let src = se3et::cloud::io::read(demo("src.npy")).unwrap();
    let moved = se3et::cloud::io::read(&aligned).unwrap();
    assert_eq!(moved.len(), src.len());
    let p = src.points[0].map(f64::from);
    let expect: Vec<f64> = (0..3)
        .map(|i| (0..3).map(|j| matrix_rows[i][j] * p[j]).sum::<f64>() + matrix_rows[i][3])
        .collect();
    for (got, want) in moved.points[0].iter().zip(&expect) {
        assert!((f64::from(*got) - want).abs() < 1e-4);
    }
}

#[test]
fn register_reports_incomplete_network_options_missing_files_and_bad_ground_truth() {
    let (ref_, src) = (demo("ref.npy"), demo("src.npy"));
    // A config without weights is ambiguous (the shipped weights belong to the shipped config).
    let config = workspace().join("configs/tiny.toml");
    let (ok, _, stderr) = register_demo_se3et(&["--config", config.to_str().unwrap()]);
    let expected = if cfg!(feature = "network") {
        "needs weights (--weights FILE, weights=PATH) or random initialisation for smoke tests; \
         leave out both for the shipped model se3et-i2-adapt3dm"
    } else {
        "no network"
    };
    assert!(!ok && stderr.contains(expected), "{stderr}");
    for (flag, value) in [("--voxel-size", "0"), ("--scale", "0")] {
        let (ok, _, stderr) = se3et(&[
            "register",
            ref_.to_str().unwrap(),
            src.to_str().unwrap(),
            flag,
            value,
        ]);
        assert!(
            !ok && stderr.contains("expected `auto` or a positive"),
            "{stderr}"
        );
    }
    let (ok, _, stderr) = se3et(&["register", ref_.to_str().unwrap(), "/nonexistent/cloud.npy"]);
    assert!(!ok && stderr.contains("/nonexistent/cloud.npy"), "{stderr}");
    let dir = tempfile::tempdir().unwrap();
    let bad_gt = dir.path().join("gt.txt");
    std::fs::write(&bad_gt, "1 0 0\n0 1 0\n").unwrap();
    let (ok, _, stderr) = se3et(&[
        "register",
        ref_.to_str().unwrap(),
        src.to_str().unwrap(),
        "--gt",
        bad_gt.to_str().unwrap(),
    ]);
    assert!(!ok && stderr.contains("expected 16 numbers"), "{stderr}");
}

/// The acceptance test of the shipped models: `--method se3et` and nothing else (the default
/// model), or `--model NAME` (each other one), registers the demo pair as given (the benchmark's
/// success: RRE < 15°, RTE < 0.3 m). Their model cards (`models/<name>/MODEL_CARD.md`) have their
/// results on the real benchmark.
#[cfg(feature = "network")]
#[test]
fn every_shipped_model_registers_the_demo_pair_and_the_default_needs_no_model_flag() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("result.json");
    let gt = demo("ref_from_src.txt");
    for model in [None, Some("se3et-i2-synth")] {
        let mut args = vec![
            "--gt",
            gt.to_str().unwrap(),
            "--json",
            json.to_str().unwrap(),
        ];
        if let Some(name) = model {
            args.extend(["--model", name]);
        }
        let (ok, stdout, stderr) = register_demo_se3et(&args);
        assert!(ok, "{model:?}: {stderr}");
        let value: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        assert_eq!(value["method"], "se3et");
        let (rre, rte) = (
            value["rre_deg"].as_f64().unwrap(),
            value["rte_m"].as_f64().unwrap(),
        );
        assert!(
            rre < 15.0 && rte < 0.3,
            "{model:?}: RRE {rre} deg, RTE {rte} m\n{stdout}"
        );
        let warnings = value["warnings"].to_string();
        assert!(!warnings.contains("random"), "{warnings}");
    }
}

/// `se3et models` lists every shipped model, the default marked; an unknown `--model` names
/// the shipped ones, and `--model` with `--config` is refused before anything runs.
#[cfg(feature = "network")]
#[test]
fn models_lists_the_shipped_models_and_a_bad_model_name_says_which_exist() {
    let (ok, stdout, stderr) = se3et(&["models"]);
    assert!(ok, "{stderr}");
    let lines: Vec<&str> = stdout.lines().filter(|l| l.starts_with("se3et-")).collect();
    assert_eq!(lines.len(), 2, "{stdout}");
    assert!(lines[0].starts_with("se3et-i2-adapt3dm ") && lines[0].ends_with("(default)"));
    assert!(lines[1].starts_with("se3et-i2-synth ") && !lines[1].contains("(default)"));
    let (ok, _, stderr) = register_demo_se3et(&["--model", "nope"]);
    assert!(
        !ok && stderr.contains("\"nope\"") && stderr.contains("se3et-i2-synth"),
        "{stderr}"
    );
    let config = workspace().join("configs/tiny.toml");
    let (ok, _, stderr) = register_demo_se3et(&[
        "--model",
        "se3et-i2-synth",
        "--config",
        config.to_str().unwrap(),
    ]);
    assert!(!ok && stderr.contains("cannot be used with"), "{stderr}");
}

/// A benchmark in `dir`: the demo pair as fragments 0 and 6 of `demo-scene`, and a pairs CSV
/// (3DMatch list, the demo ground truth) pairing fragment 0 with each of `src_ids`. Returns the
/// CSV and the fragments root.
fn demo_benchmark(dir: &Path, src_ids: &[usize]) -> (PathBuf, PathBuf) {
    let fragments = dir.join("fragments");
    let scene = fragments.join("demo-scene");
    std::fs::create_dir_all(&scene).unwrap();
    std::fs::copy(demo("ref.npy"), scene.join("cloud_bin_0.npy")).unwrap();
    std::fs::copy(demo("src.npy"), scene.join("cloud_bin_6.npy")).unwrap();
    let gt = std::fs::read_to_string(demo("ref_from_src.txt")).unwrap();
    let gt = gt.split_whitespace().collect::<Vec<_>>().join(",");
    let header = (0..16)
        .map(|k| format!("t{}{}", k / 4, k % 4))
        .collect::<Vec<_>>()
        .join(",");
    let mut csv = format!("scene,ref_id,src_id,benchmark,{header}\n");
    for id in src_ids {
        csv.push_str(&format!("demo-scene,0,{id},3DMatch,{gt}\n"));
    }
    let pairs = dir.join("pairs.csv");
    std::fs::write(&pairs, csv).unwrap();
    (pairs, fragments)
}

#[test]
fn eval_runs_a_pair_csv_with_rotations_skips_absent_fragments_and_writes_tables() {
    let dir = tempfile::tempdir().unwrap();
    // Fragment 9 is absent: its pair is skipped.
    let (pairs, fragments) = demo_benchmark(dir.path(), &[6, 9]);
    // One rotated trial per pair, into `out`.
    let eval = |out: &Path| {
        se3et(&[
            "eval",
            "--pairs",
            pairs.to_str().unwrap(),
            "--fragments",
            fragments.to_str().unwrap(),
            "--rotations",
            "1",
            "--method",
            "fpfh",
            "--output",
            out.to_str().unwrap(),
        ])
    };
    let out = dir.path().join("out");
    let (ok, stdout, stderr) = eval(&out);
    assert!(ok, "{stderr}");
    assert!(stderr.contains("1 skipped"), "{stderr}");
    assert!(
        stdout.contains("| 3DMatch / demo-scene | 1 | 2/2 |"),
        "{stdout}"
    );
    let trials: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("pairs.json")).unwrap()).unwrap();
    let trials = trials.as_array().unwrap();
    assert_eq!(trials.len(), 2);
    // Trial 1 rotated the src: its ground truth differs from the file's by that rotation.
    assert_eq!(
        trials[0]["src_rotation"],
        serde_json::json!([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    );
    assert_ne!(trials[1]["src_rotation"], trials[0]["src_rotation"]);
    for t in trials {
        assert_eq!(t["success"], true, "{t}");
    }
    assert!(out.join("results.md").is_file() && out.join("pairs.csv").is_file());

    // The same command again gives the same rotations (seeded per pair and trial).
    let out2 = dir.path().join("out2");
    let (ok, _, stderr) = eval(&out2);
    assert!(ok, "{stderr}");
    let again: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out2.join("pairs.json")).unwrap()).unwrap();
    assert_eq!(again[1]["src_rotation"], trials[1]["src_rotation"]);
    assert_eq!(again[1]["est_ref_from_src"], trials[1]["est_ref_from_src"]);
}

#[test]
fn eval_with_gt_info_reports_the_covariance_recall_of_the_listed_pairs() {
    let dir = tempfile::tempdir().unwrap();
    let (pairs, fragments) = demo_benchmark(dir.path(), &[6]);
    let gt_logs = dir.path().join("gt_logs");
    let scene = gt_logs.join("3DMatch/demo-scene");
    std::fs::create_dir_all(&scene).unwrap();
    let eval = |record: &str, out: &str| {
        let identity: String = (0..6)
            .map(|r| {
                let row: Vec<&str> = (0..6).map(|c| if r == c { "1" } else { "0" }).collect();
                row.join(" ") + "\n"
            })
            .collect();
        std::fs::write(scene.join("gt.info"), format!("{record}\n{identity}")).unwrap();
        let out = dir.path().join(out);
        let (ok, stdout, stderr) = se3et(&[
            "eval",
            "--pairs",
            pairs.to_str().unwrap(),
            "--fragments",
            fragments.to_str().unwrap(),
            "--gt-info",
            gt_logs.to_str().unwrap(),
            "--method",
            "fpfh",
            "--output",
            out.to_str().unwrap(),
        ]);
        assert!(ok, "{stderr}");
        let trials: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("pairs.json")).unwrap())
                .unwrap();
        (stdout, stderr, trials[0]["covariance_error"].clone())
    };
    // The pair's record: its covariance error is measured and the RR column filled.
    let (stdout, stderr, error) = eval("0 6 10", "out");
    assert!(
        stderr.contains("1 of 1 pairs have a gt.info record"),
        "{stderr}"
    );
    assert!(error.as_f64().is_some_and(|e| e < 0.04), "{error}");
    assert!(
        stdout.contains("| 3DMatch / demo-scene | 1 | 1/1 | 100.0 | 100.0 |"),
        "{stdout}"
    );
    // Another pair's record only: no covariance error, RR left blank.
    let (stdout, stderr, error) = eval("0 7 10", "out2");
    assert!(
        stderr.contains("0 of 1 pairs have a gt.info record"),
        "{stderr}"
    );
    assert!(error.is_null(), "{error}");
    assert!(
        stdout.contains("| 3DMatch / demo-scene | 1 | 1/1 | 100.0 | – |"),
        "{stdout}"
    );
}

#[test]
fn the_facade_registers_with_fpfh_and_reports_the_network_method_as_unavailable() {
    let ref_ = se3et::cloud::io::read(demo("ref.npy")).unwrap();
    let src = se3et::cloud::io::read(demo("src.npy")).unwrap();
    let options = se3et::RegisterOptions::default();
    let result = se3et::register(&ref_, &src, &options).unwrap();
    let gt = std::fs::read_to_string(demo("ref_from_src.txt")).unwrap();
    let gt: Vec<f64> = gt.split_whitespace().map(|t| t.parse().unwrap()).collect();
    let gt = se3et::geometry::se3::isometry_from_matrix(&nalgebra::Matrix4::from_row_slice(&gt))
        .unwrap();
    assert!(se3et::registration::metrics::rre_deg(&result.ref_from_src, &gt) < 3.0);
    let network = se3et::RegisterOptions {
        method: se3et::Method::Se3et,
        ..options
    };
    assert!(matches!(
        se3et::register(&ref_, &src, &network),
        Err(se3et::Error::MethodUnavailable {
            method: "se3et",
            ..
        })
    ));
}

#[cfg(feature = "network")]
#[test]
fn register_with_the_network_and_random_weights_says_so_and_writes_the_profile() {
    let dir = tempfile::tempdir().unwrap();
    let json_path = dir.path().join("result.json");
    let config = workspace().join("configs/tiny.toml");
    let (ok, stdout, stderr) = register_demo_se3et(&[
        "--config",
        config.to_str().unwrap(),
        "--random-init",
        "--seed",
        "3",
        "--profile",
        "--json",
        json_path.to_str().unwrap(),
    ]);
    assert!(ok, "{stderr}");
    assert!(
        stdout.contains("[UNRELIABLE]") && stdout.contains("random weights"),
        "{stdout}"
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json_path).unwrap()).unwrap();
    assert_eq!(json["method"], "se3et");
    assert_eq!(json["ref_from_src"].as_array().unwrap().len(), 4);
    assert!(json["num_correspondences"].as_u64().is_some());
    let timings = json["timings_ms"].as_object().unwrap();
    for key in [
        "backbone",
        "transformer",
        "matching",
        "pose",
        "peak_memory_bytes",
        "total",
    ] {
        assert!(
            timings.contains_key(key),
            "missing timings_ms.{key}: {timings:?}"
        );
    }
}

#[cfg(feature = "network")]
#[test]
fn eval_with_poses_reports_each_estimator_from_one_forward_and_refuses_them_for_fpfh() {
    let dir = tempfile::tempdir().unwrap();
    let (pairs, fragments) = demo_benchmark(dir.path(), &[6]);
    let scene = fragments.join("demo-scene");
    let config = workspace().join("configs/tiny.toml");
    let out = dir.path().join("out");
    let eval = |method: &str, poses: &str| {
        se3et(&[
            "eval",
            "--pairs",
            pairs.to_str().unwrap(),
            "--fragments",
            fragments.to_str().unwrap(),
            "--method",
            method,
            "--config",
            config.to_str().unwrap(),
            "--random-init",
            "--poses",
            poses,
            "--output",
            out.to_str().unwrap(),
        ])
    };
    let (ok, stdout, stderr) = eval("se3et", "ransac-500,lgr");
    assert!(ok, "{stderr}");
    let ransac_at = stdout.find("### `ransac-500`").expect(&stdout);
    let lgr_at = stdout.find("### `lgr`").expect(&stdout);
    assert!(ransac_at < lgr_at, "blocks in the order given: {stdout}");
    assert_eq!(stdout.matches("Reliable flag:").count(), 2, "{stdout}");
    let trials: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("pairs.json")).unwrap()).unwrap();
    let trials = trials.as_array().unwrap();
    assert_eq!(trials.len(), 2);
    assert_eq!(trials[0]["pose"], "ransac-500");
    assert_eq!(trials[1]["pose"], "lgr");
    for t in trials {
        assert_eq!(t["trial"], 0);
        assert!(t["error"].is_null(), "{t}");
        assert_eq!(t["num_correspondences"], trials[0]["num_correspondences"]);
    }
    let csv = std::fs::read_to_string(out.join("pairs.csv")).unwrap();
    assert!(csv.lines().nth(2).unwrap().contains(",0,lgr,"), "{csv}");

    // The sweep's LGR entry is the plain run's estimate, bit for bit: eval loads the network
    // once, its random weights drawn from eval's --seed (0); LGR itself draws nothing.
    let json = dir.path().join("plain.json");
    let (ok, _, stderr) = se3et(&[
        "register",
        scene.join("cloud_bin_0.npy").to_str().unwrap(),
        scene.join("cloud_bin_6.npy").to_str().unwrap(),
        "--method",
        "se3et",
        "--config",
        config.to_str().unwrap(),
        "--random-init",
        "--seed",
        "0",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(ok, "{stderr}");
    let plain: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(plain["ref_from_src"], trials[1]["est_ref_from_src"]);

    let (ok, _, stderr) = eval("fpfh", "lgr");
    assert!(!ok && stderr.contains("needs --method se3et"), "{stderr}");
    let (ok, _, stderr) = eval("se3et", "lgr,ransac-2");
    assert!(!ok && stderr.contains("ransac-N"), "{stderr}");
    let (ok, _, stderr) = eval("se3et", "ransac-500,lgr,ransac-500");
    assert!(!ok && stderr.contains("`ransac-500` twice"), "{stderr}");

    // Weights that do not load stop the run before its first trial, naming the file.
    let absent = dir.path().join("absent.safetensors");
    let (ok, _, stderr) = se3et(&[
        "eval",
        "--pairs",
        pairs.to_str().unwrap(),
        "--fragments",
        fragments.to_str().unwrap(),
        "--method",
        "se3et",
        "--weights",
        absent.to_str().unwrap(),
        "--output",
        dir.path().join("absent-out").to_str().unwrap(),
    ]);
    assert!(!ok && stderr.contains("absent.safetensors"), "{stderr}");
    assert!(!dir.path().join("absent-out").exists());
}

/// `(RRE, RTE, voxel)` of `se3et register --method fpfh` with default flags on `ref`, `src` and
/// `gt`.
fn register_default(dir: &Path, ref_: &Path, src: &Path, gt: &Path) -> (f64, f64, f64) {
    let json = dir.join("result.json");
    let (ok, stdout, stderr) = se3et(&[
        "register",
        ref_.to_str().unwrap(),
        src.to_str().unwrap(),
        "--method",
        "fpfh",
        "--gt",
        gt.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(ok, "{stderr}");
    assert!(stdout.contains("(auto)"), "{stdout}");
    let value: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(value["voxel_size_source"], "auto");
    assert_eq!(value["reliable"], true, "{value}");
    (
        value["rre_deg"].as_f64().unwrap(),
        value["rte_m"].as_f64().unwrap(),
        value["voxel_size_m"].as_f64().unwrap(),
    )
}

/// `(RRE, RTE)` of `se3et register` with all flags at their defaults (the auto method).
fn register_auto(dir: &Path, ref_: &Path, src: &Path, gt: &Path) -> (f64, f64) {
    let json = dir.join("auto.json");
    let (ok, _, stderr) = se3et(&[
        "register",
        ref_.to_str().unwrap(),
        src.to_str().unwrap(),
        "--gt",
        gt.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(ok, "{stderr}");
    let value: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(
        value["method"],
        if cfg!(feature = "network") {
            "auto"
        } else {
            "fpfh"
        }
    );
    (
        value["rre_deg"].as_f64().unwrap(),
        value["rte_m"].as_f64().unwrap(),
    )
}

#[test]
fn register_with_default_flags_handles_the_demo_pair_scaled_by_a_tenth_and_by_ten() {
    let dir = tempfile::tempdir().unwrap();
    let (rre, rte, voxel) = register_default(
        dir.path(),
        &demo("ref.npy"),
        &demo("src.npy"),
        &demo("ref_from_src.txt"),
    );
    let auto = register_auto(
        dir.path(),
        &demo("ref.npy"),
        &demo("src.npy"),
        &demo("ref_from_src.txt"),
    );
    let gt: Vec<f64> = std::fs::read_to_string(demo("ref_from_src.txt"))
        .unwrap()
        .split_whitespace()
        .map(|t| t.parse().unwrap())
        .collect();
    for factor in [0.1f32, 10.0] {
        // Coordinates multiplied by the factor: the ground truth's translation scales with them.
        let sub = dir.path().join(format!("x{factor}"));
        std::fs::create_dir_all(&sub).unwrap();
        for name in ["ref.npy", "src.npy"] {
            let mut cloud = se3et::cloud::io::read(demo(name)).unwrap();
            for p in &mut cloud.points {
                *p = p.map(|c| c * factor);
            }
            se3et::cloud::io::write(sub.join(name), &cloud).unwrap();
        }
        let scaled_gt: Vec<String> = gt
            .iter()
            .enumerate()
            .map(|(k, v)| {
                let v = if k % 4 == 3 && k < 12 {
                    v * f64::from(factor)
                } else {
                    *v
                };
                v.to_string()
            })
            .collect();
        std::fs::write(sub.join("gt.txt"), scaled_gt.join(" ")).unwrap();
        let (rre_s, rte_s, voxel_s) = register_default(
            &sub,
            &sub.join("ref.npy"),
            &sub.join("src.npy"),
            &sub.join("gt.txt"),
        );
        let factor = f64::from(factor);
        eprintln!(
            "x{factor}: RRE {rre_s:.3} deg, RTE {rte_s:.5} m, voxel {voxel_s} m (unscaled: {rre:.3}, {rte:.4}, {voxel})"
        );
        // The voxel follows the scale (within one step of its ladder) ...
        let ratio = voxel_s / (voxel * factor);
        assert!((0.74..=1.34).contains(&ratio), "{voxel_s} vs {voxel}");
        // ... and the pair registers as well as unscaled (errors in units of the scale), by
        // FPFH and by auto, whose network input is rescaled by a power of two.
        assert!(rre_s < rre + 1.0, "RRE {rre_s} vs {rre}");
        assert!(rte_s / factor < rte + 0.02, "RTE {rte_s} vs {rte}");
        let (rre_a, rte_a) = register_auto(
            &sub,
            &sub.join("ref.npy"),
            &sub.join("src.npy"),
            &sub.join("gt.txt"),
        );
        assert!(rre_a < auto.0 + 1.0, "auto RRE {rre_a} vs {}", auto.0);
        assert!(
            rte_a / factor < auto.1 + 0.02,
            "auto RTE {rte_a} vs {}",
            auto.1
        );
    }
}

#[test]
fn an_interrupted_eval_resumes_from_its_journal_and_refuses_to_overwrite_or_mix_settings() {
    let dir = tempfile::tempdir().unwrap();
    let (pairs, fragments) = demo_benchmark(dir.path(), &[6]);
    let eval = |out: &Path, extra: &[&str]| {
        let mut args = vec![
            "eval",
            "--pairs",
            pairs.to_str().unwrap(),
            "--fragments",
            fragments.to_str().unwrap(),
            "--rotations",
            "2",
            "--method",
            "fpfh",
            "--output",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        se3et(&args)
    };
    let records = |out: &Path| -> Vec<serde_json::Value> {
        let text = std::fs::read_to_string(out.join("pairs.json")).unwrap();
        let mut value: serde_json::Value = serde_json::from_str(&text).unwrap();
        let list = value.as_array_mut().unwrap();
        for r in list.iter_mut() {
            r.as_object_mut().unwrap().remove("time_ms");
        }
        list.clone()
    };
    let straight = dir.path().join("straight");
    let (ok, _, stderr) = eval(&straight, &[]);
    assert!(ok, "{stderr}");

    // A run killed during its third trial: two finished lines, then a torn one.
    let out = dir.path().join("out");
    let (ok, _, stderr) = eval(&out, &[]);
    assert!(ok, "{stderr}");
    let journal = out.join("trials.jsonl");
    let text = std::fs::read_to_string(&journal).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 3);
    std::fs::write(
        &journal,
        format!(
            "{}\n{}\n{}",
            lines[0],
            lines[1],
            &lines[2][..lines[2].len() / 2]
        ),
    )
    .unwrap();

    let (ok, _, stderr) = eval(&out, &[]);
    assert!(!ok && stderr.contains("pass --resume"), "{stderr}");
    let (ok, _, stderr) = eval(&out, &["--resume", "--seed", "3"]);
    assert!(!ok && stderr.contains("other settings"), "{stderr}");
    let (ok, _, stderr) = eval(&out, &["--resume"]);
    assert!(ok, "{stderr}");
    assert!(stderr.contains("resuming: 2 records"), "{stderr}");
    assert_eq!(records(&out), records(&straight));
    assert_eq!(
        std::fs::read_to_string(&journal).unwrap().lines().count(),
        3
    );
}
