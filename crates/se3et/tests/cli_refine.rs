//! `se3et refine` (ICP alone from a guess) and `se3et register --init` on the demo pair.

mod common;

use std::path::Path;

use common::{demo, se3et};

/// The demo pair's ground truth composed with a rotation of `degrees` about (1, 1, 0) and a shift
/// of `shift` metres along x, written as a 4x4 text file.
fn perturbed_truth(dir: &Path, name: &str, degrees: f64, shift: f64) -> std::path::PathBuf {
    let text = std::fs::read_to_string(demo("ref_from_src.txt")).unwrap();
    let v: Vec<f64> = text
        .split_whitespace()
        .map(|t| t.parse().unwrap())
        .collect();
    let gt = nalgebra::Matrix4::from_row_slice(&v);
    let axis = nalgebra::Unit::new_normalize(nalgebra::Vector3::new(1.0, 1.0, 0.0));
    let off = nalgebra::Isometry3::from_parts(
        nalgebra::Translation3::new(shift, 0.0, 0.0),
        nalgebra::UnitQuaternion::from_axis_angle(&axis, degrees.to_radians()),
    );
    let m = off.to_homogeneous() * gt;
    let rows: Vec<String> = (0..4)
        .map(|i| {
            (0..4)
                .map(|j| format!("{:.12}", m[(i, j)]))
                .collect::<Vec<_>>()
                .join(" ")
        })
        .collect();
    let path = dir.join(name);
    std::fs::write(&path, rows.join("\n") + "\n").unwrap();
    path
}

fn json_of(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn refine_pulls_a_guess_a_few_degrees_off_to_the_truth_and_flags_one_that_is_far_off() {
    let dir = tempfile::tempdir().unwrap();
    let (ref_, src, gt) = (demo("ref.npy"), demo("src.npy"), demo("ref_from_src.txt"));
    let refine = |init: &Path, json: &Path| {
        se3et(&[
            "refine",
            ref_.to_str().unwrap(),
            src.to_str().unwrap(),
            "--init",
            init.to_str().unwrap(),
            "--gt",
            gt.to_str().unwrap(),
            "--json",
            json.to_str().unwrap(),
        ])
    };
    let near = perturbed_truth(dir.path(), "near.txt", 4.0, 0.05);
    let json = dir.path().join("near.json");
    let (ok, stdout, stderr) = refine(&near, &json);
    assert!(ok, "{stderr}");
    let value = json_of(&json);
    assert_eq!(value["method"], "icp", "{stdout}");
    // The guess starts 4° and 5 cm off; the clouds' best fit (where FPFH lands too) is 0.66° and
    // 8.2 cm from this pair's ground truth.
    let (rre, rte) = (
        value["rre_deg"].as_f64().unwrap(),
        value["rte_m"].as_f64().unwrap(),
    );
    assert!(
        rre < 1.5 && rte < 0.1,
        "refined to {rre}° {rte} m\n{stdout}"
    );
    assert_eq!(value["reliable"], true, "{stdout}");

    let far = perturbed_truth(dir.path(), "far.txt", 60.0, 1.0);
    let json = dir.path().join("far.json");
    let (ok, stdout, stderr) = refine(&far, &json);
    assert!(ok, "{stderr}");
    let value = json_of(&json);
    assert!(value["rre_deg"].as_f64().unwrap() > 15.0, "{stdout}");
    assert_eq!(
        value["reliable"], false,
        "a far guess stays wrong and says so\n{stdout}"
    );
    assert!(stdout.contains("[UNRELIABLE]"), "{stdout}");

    // A guess that is no rigid transform, and a missing one, name their file.
    let bad = dir.path().join("bad.txt");
    std::fs::write(&bad, "1 0 0 0\n0 2 0 0\n0 0 1 0\n0 0 0 1\n").unwrap();
    let (ok, _, stderr) = refine(&bad, &dir.path().join("bad.json"));
    assert!(
        !ok && stderr.contains("bad.txt") && stderr.contains("rigid"),
        "{stderr}"
    );
    let (ok, _, stderr) = refine(&dir.path().join("absent.txt"), &dir.path().join("x.json"));
    assert!(!ok && stderr.contains("absent.txt"), "{stderr}");
}

/// Without the network, `--init` (verified against the answer as `auto` verifies its
/// hypotheses) says so and points to `se3et refine`.
#[cfg(not(feature = "network"))]
#[test]
fn register_init_without_the_network_says_to_refine_instead() {
    let (ref_, src) = (demo("ref.npy"), demo("src.npy"));
    let (ok, _, stderr) = se3et(&[
        "register",
        ref_.to_str().unwrap(),
        src.to_str().unwrap(),
        "--init",
        demo("ref_from_src.txt").to_str().unwrap(),
    ]);
    assert!(!ok && stderr.contains("se3et refine"), "{stderr}");
}

#[cfg(feature = "network")]
#[test]
fn register_init_is_one_more_hypothesis_that_a_wrong_guess_loses_and_a_right_guess_can_win() {
    let dir = tempfile::tempdir().unwrap();
    let (ref_, src, gt) = (demo("ref.npy"), demo("src.npy"), demo("ref_from_src.txt"));
    let register = |init: Option<&Path>, json: &Path| {
        let mut args = vec![
            "register",
            ref_.to_str().unwrap(),
            src.to_str().unwrap(),
            "--method",
            "fpfh",
            "--gt",
            gt.to_str().unwrap(),
            "--json",
            json.to_str().unwrap(),
        ];
        if let Some(init) = init {
            args.extend(["--init", init.to_str().unwrap()]);
        }
        let (ok, stdout, stderr) = se3et(&args);
        assert!(ok, "{stderr}");
        (stdout, json_of(json))
    };
    let (_, plain) = register(None, &dir.path().join("plain.json"));
    assert!(plain["rre_deg"].as_f64().unwrap() < 3.0);

    // A wrong guess: listed, scored, and not chosen; the FPFH answer is returned unchanged.
    let far = perturbed_truth(dir.path(), "far.txt", 60.0, 1.0);
    let (stdout, wrong) = register(Some(&far), &dir.path().join("wrong.json"));
    assert_eq!(wrong["ref_from_src"], plain["ref_from_src"], "{stdout}");
    let hypotheses = wrong["hypotheses"].as_array().unwrap();
    let sources: Vec<&str> = hypotheses
        .iter()
        .map(|h| h["source"].as_str().unwrap())
        .collect();
    assert_eq!(sources, ["fpfh", "init"]);
    assert_eq!(hypotheses[0]["chosen"], true);
    assert!(stdout.contains("chosen hypothesis: fpfh"), "{stdout}");

    // A right guess is refined to the same basin as FPFH's answer: whichever wins is right.
    let near = perturbed_truth(dir.path(), "near.txt", 3.0, 0.03);
    let (stdout, right) = register(Some(&near), &dir.path().join("right.json"));
    assert!(right["rre_deg"].as_f64().unwrap() < 3.0, "{stdout}");
    let init = &right["hypotheses"][1];
    assert_eq!(init["source"], "init");
    assert_eq!(init["refined"], true);
    assert!(
        init["support"]
            .as_array()
            .unwrap()
            .iter()
            .any(|s| s == "fpfh"),
        "{stdout}"
    );
}
