//! Unit tests of the adaptation rounds: the example config, the loop filter, the journal.

use super::*;
use nalgebra::{Translation3, UnitQuaternion, Vector3};

/// The shipped example config states the built-in defaults (and a gap of 4).
#[test]
fn the_example_config_holds_the_defaults() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/adapt/i2_adapt.toml");
    let config = AdaptConfig::from_file(&path).unwrap();
    assert_eq!(
        config,
        AdaptConfig {
            max_gap: Some(4),
            ..AdaptConfig::default()
        }
    );
    assert!(matches!(
        AdaptConfig::from_file(&path.with_file_name("missing.toml")),
        Err(TrainError::Io { .. })
    ));
}

/// Five scans with known poses, every pair a candidate: one answer wrong, one not reliable,
/// one failed. The wrong one is outvoted by its loops; the list holds the other reliable ones.
#[test]
fn filtering_keeps_reliable_labels_their_loops_confirm() {
    let dir = tempfile::tempdir().unwrap();
    let world: Vec<Isometry3<f64>> = (0..5)
        .map(|k| {
            Isometry3::from_parts(
                Translation3::new(0.5 * k as f64, 0.1, 0.0),
                UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, 0.3 * k as f64)),
            )
        })
        .collect();
    let scene = scans::Scene {
        name: "room".into(),
        scans: (0..5)
            .map(|k| PathBuf::from(format!("/s/room/{k}.ply")))
            .collect(),
    };
    let candidates = scans::candidate_pairs(std::slice::from_ref(&scene), None);
    assert_eq!(candidates.len(), 10);
    let adapter = Adapter {
        run_dir: dir.path().into(),
        run: AdaptRun {
            scans: "/s".into(),
            init_model: "/m/model.toml".into(),
            init_weights: "/m/model.safetensors".into(),
            config: AdaptConfig::default(),
        },
        candidates: candidates.clone(),
    };
    std::fs::create_dir_all(adapter.round_dir(0)).unwrap();
    let records: Vec<LabelRecord> = candidates
        .iter()
        .enumerate()
        .map(|(index, c)| {
            let mut pose = world[c.ref_index].inverse() * world[c.src_index];
            if (c.ref_index, c.src_index) == (0, 2) {
                pose = Isometry3::translation(1.0, 0.0, 0.0) * pose;
            }
            let failed = (c.ref_index, c.src_index) == (1, 4);
            LabelRecord {
                index,
                label: (!failed).then(|| {
                    PseudoLabel::new(
                        &pose,
                        (c.ref_index, c.src_index) != (0, 4),
                        Some(1.0),
                        Some(0.4),
                        "fpfh".into(),
                    )
                }),
                error: failed.then(|| "no estimate".into()),
                time_ms: 10.0 * (index + 1) as f64,
            }
        })
        .collect();
    let summary = adapter.filter_round(0, &records).unwrap();
    assert_eq!(
        (
            summary.answered,
            summary.reliable,
            summary.dropped_by_cycles,
            summary.kept
        ),
        (9, 8, 1, 7)
    );
    assert_eq!(summary.median_label_ms, 60.0);
    let kept = se3et_data::pair_list::read_pair_list(&adapter.round_dir(0).join(PSEUDO_PAIRS_FILE))
        .unwrap();
    let pairs: Vec<(String, String)> = kept
        .iter()
        .map(|p| {
            let name = |p: &Path| p.file_stem().unwrap().to_string_lossy().into_owned();
            (name(&p.ref_path), name(&p.src_path))
        })
        .collect();
    let expected = [
        ("0", "1"),
        ("0", "3"),
        ("1", "2"),
        ("1", "3"),
        ("2", "3"),
        ("2", "4"),
        ("3", "4"),
    ];
    assert_eq!(pairs, expected.map(|(a, b)| (a.to_string(), b.to_string())));
    // The journal round trip: a torn last line is dropped, a foreign line is an error.
    let path = adapter.round_dir(0).join(LABELS_FILE);
    let mut text: String = records
        .iter()
        .map(|r| serde_json::to_string(r).unwrap() + "\n")
        .collect();
    text.push_str("{\"index\": 6, \"lab");
    std::fs::write(&path, &text).unwrap();
    let back = adapter.read_labels(&path).unwrap();
    assert_eq!(back.len(), records.len());
    for (a, b) in records.iter().zip(&back) {
        assert_eq!((a.index, &a.error), (b.index, &b.error));
        if let (Some(a), Some(b)) = (&a.label, &b.label) {
            let d = se3::matrix_from_isometry(&a.pose().unwrap())
                - se3::matrix_from_isometry(&b.pose().unwrap());
            assert!(d.amax() < 1e-12 && a.reliable == b.reliable);
        }
    }
    std::fs::write(&path, text.replacen("\"index\":1", "\"index\":7", 1)).unwrap();
    assert!(matches!(
        adapter.read_labels(&path),
        Err(TrainError::Record { .. })
    ));
}
