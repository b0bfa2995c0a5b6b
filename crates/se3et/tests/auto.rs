//! The `auto` method on real pairs: the demo pair (in the repository) and the 15 real
//! redkitchen pairs of `../shared` (skipped with a message when it is absent).
#![cfg(feature = "network")]

mod common;

use std::path::PathBuf;

use se3et::auto::{AutoConfig, AutoOutcome, register_auto};
use se3et::network::{LoadedNetwork, NetworkOptions};
use se3et::registration::benchmark::read_pairs_csv;
use se3et::registration::metrics::{rre_deg, rte_m};
use se3et::{InputScale, PointCloud, load_fragment};

use common::{demo, se3et};

fn shipped() -> NetworkOptions {
    NetworkOptions {
        model: None,
        config_path: None,
        weights_path: None,
        random_init: false,
        seed: 0,
        profile: false,
        scale: InputScale::Auto,
    }
}

fn success(pose: &nalgebra::Isometry3<f64>, gt: &nalgebra::Isometry3<f64>) -> bool {
    rre_deg(pose, gt) < 15.0 && rte_m(pose, gt) < 0.3
}

/// The record of an outcome: one hypothesis per source, exactly one chosen, the chosen one the
/// answer and the highest-scoring of the plausible ones that `min_agreeing` hypotheses agree on
/// (of the plausible ones, when none has that many; of all, when none is plausible).
fn check_record(outcome: &AutoOutcome, config: &AutoConfig) {
    let result = &outcome.result;
    let sources: Vec<&str> = result
        .hypotheses
        .iter()
        .map(|h| h.source.as_str())
        .collect();
    let mut expected = vec!["fpfh".to_string()];
    expected.extend(config.network_poses.iter().map(|p| format!("se3et/{p}")));
    expected.push("joint".into());
    assert_eq!(sources, expected);
    let chosen: Vec<_> = result.hypotheses.iter().filter(|h| h.chosen).collect();
    assert_eq!(chosen.len(), 1);
    assert_eq!(chosen[0].ref_from_src, result.ref_from_src);
    let any_plausible = result
        .hypotheses
        .iter()
        .any(|h| h.score.plausibility.passed());
    assert_eq!(chosen[0].score.plausibility.passed(), any_plausible);
    let agreed = |h: &se3et::registration::verify::Hypothesis| {
        any_plausible && 1 + h.support.len() >= config.min_agreeing
    };
    let any_agreed = result
        .hypotheses
        .iter()
        .any(|h| h.score.plausibility.passed() && agreed(h));
    assert_eq!(agreed(chosen[0]), any_agreed);
    let best = result
        .hypotheses
        .iter()
        .filter(|h| h.score.plausibility.passed() == any_plausible && agreed(h) == any_agreed)
        .map(|h| h.score.score)
        .fold(f64::NEG_INFINITY, f64::max);
    assert_eq!(chosen[0].score.score, best);
    assert_eq!(outcome.network.len(), config.network_poses.len());
    assert_eq!(
        outcome.fpfh.as_ref().map(|r| r.ref_from_src),
        Some(result.hypotheses[0].ref_from_src),
        "FPFH's hypothesis is its pipeline's answer"
    );
}

#[test]
fn auto_is_right_at_least_as_often_as_either_method_on_the_real_shared_pairs() {
    let shared = std::env::var_os("SE3ET_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| common::workspace().join("../shared"));
    let samples = shared.join("data/3dmatch_test_samples");
    if !samples.join("pairs.csv").is_file() {
        eprintln!(
            "SKIPPED auto_is_right_at_least_as_often_as_either_method_on_the_real_shared_pairs: \
             ../shared not found (needs data/3dmatch_test_samples/pairs.csv)"
        );
        return;
    }
    let pairs = read_pairs_csv(&samples.join("pairs.csv")).unwrap();
    let network = LoadedNetwork::load(&shipped()).unwrap();
    let config = AutoConfig::default();
    let (mut auto, mut fpfh, mut net, mut either, mut flagged, mut flagged_right) =
        (0, 0, 0, 0, 0, 0);
    for pair in &pairs {
        let load = |id| -> PointCloud {
            load_fragment(&samples.join("fragments"), &pair.scene, id)
                .unwrap()
                .unwrap()
        };
        let (ref_, src) = (load(pair.ref_id), load(pair.src_id));
        let outcome = register_auto(&network, &ref_, &src, &shipped(), &config, None).unwrap();
        check_record(&outcome, &config);
        let gt = &pair.ref_from_src;
        let ok_fpfh = success(&outcome.fpfh.as_ref().unwrap().ref_from_src, gt);
        // The network's RANSAC-1000 estimate (the shipped model's estimator).
        let ok_net = success(&outcome.network[1].ref_from_src, gt);
        let ok_auto = success(&outcome.result.ref_from_src, gt);
        auto += usize::from(ok_auto);
        fpfh += usize::from(ok_fpfh);
        net += usize::from(ok_net);
        either += usize::from(ok_fpfh || ok_net);
        flagged += usize::from(outcome.result.reliable);
        flagged_right += usize::from(outcome.result.reliable && ok_auto);
    }
    eprintln!(
        "{} pairs: auto {auto}, FPFH {fpfh}, network {net}, either {either}; reliable {flagged}, \
         {flagged_right} of them right",
        pairs.len()
    );
    assert!(
        auto >= fpfh.max(net),
        "auto {auto}, FPFH {fpfh}, network {net}"
    );
    assert_eq!(flagged, flagged_right, "a reliable answer was wrong");
}

#[test]
fn register_prints_and_writes_the_auto_hypotheses_and_says_which_one_it_renders() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("auto.json");
    let png = dir.path().join("auto.png");
    let (ok, stdout, stderr) = se3et(&[
        "register",
        demo("ref.npy").to_str().unwrap(),
        demo("src.npy").to_str().unwrap(),
        "--gt",
        demo("ref_from_src.txt").to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
        "--render",
        png.to_str().unwrap(),
    ]);
    assert!(ok, "{stderr}");
    let value: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(value["method"], "auto");
    assert!(value["rre_deg"].as_f64().unwrap() < 15.0, "{value}");
    let hypotheses = value["hypotheses"].as_array().unwrap();
    assert_eq!(hypotheses.len(), 5);
    let chosen: Vec<&serde_json::Value> =
        hypotheses.iter().filter(|h| h["chosen"] == true).collect();
    assert_eq!(chosen.len(), 1);
    assert_eq!(chosen[0]["ref_from_src"], value["ref_from_src"]);
    for h in hypotheses {
        assert!(h["score"]["score"].as_f64().is_some(), "{h}");
        assert!(
            h["score"]["plausibility"]["coverage"].as_f64().is_some(),
            "{h}"
        );
    }
    let source = chosen[0]["source"].as_str().unwrap();
    assert!(
        stdout.contains(&format!("chosen hypothesis: {source}")),
        "{stdout}"
    );
    assert!(
        stdout.contains(&format!("the picture shows the `{source}` hypothesis")),
        "{stdout}"
    );
    assert!(png.is_file());
}
