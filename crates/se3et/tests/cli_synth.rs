//! The `se3et synth` command: layout, determinism, and that `se3et eval` reads its output.

mod common;

use std::path::Path;

use common::se3et;

fn synth(out: &Path, seed: &str, extra: &[&str]) -> String {
    let mut args = vec![
        "synth",
        "--out",
        out.to_str().unwrap(),
        "--scenes",
        "2",
        "--seed",
        seed,
    ];
    args.extend_from_slice(extra);
    let (ok, stdout, stderr) = se3et(&args);
    assert!(ok, "{stderr}");
    stdout
}

const SMALL: &[&str] = &[
    "--fragments-per-scene",
    "4",
    "--frames-per-fragment",
    "6",
    "--pixel-stride",
    "32",
];

#[test]
fn synth_indoor_writes_fragments_and_a_pairs_csv_that_eval_reads() {
    let dir = tempfile::tempdir().unwrap();
    let stdout = synth(dir.path(), "3", SMALL);
    assert!(stdout.contains("overlap histogram"), "{stdout}");
    let csv = std::fs::read_to_string(dir.path().join("pairs.csv")).unwrap();
    let header = csv.lines().next().unwrap();
    let reference = "scene,ref_id,src_id,benchmark,overlap_benchmark,overlap_measured_3.75cm,gt_source,t00,t01,t02,t03,t10,t11,t12,t13,t20,t21,t22,t23,t30,t31,t32,t33";
    assert_eq!(header, reference);
    let rows: Vec<&str> = csv.lines().skip(1).collect();
    assert!(!rows.is_empty());
    for row in &rows {
        let cols: Vec<&str> = row.split(',').collect();
        assert_eq!(cols.len(), 23);
        let overlap: f64 = cols[4].parse().unwrap();
        let bench = if overlap > 0.3 {
            "3DMatch"
        } else {
            "3DLoMatch"
        };
        assert!(overlap >= 0.1 - 5e-5);
        if (overlap - 0.3).abs() > 1e-3 {
            assert_eq!(cols[3], bench, "{row}");
        }
        for id in [cols[1], cols[2]] {
            assert!(
                dir.path()
                    .join("fragments")
                    .join(cols[0])
                    .join(format!("cloud_bin_{id}.npy"))
                    .is_file()
            );
        }
    }
    let results = dir.path().join("eval");
    let (ok, stdout, stderr) = se3et(&[
        "eval",
        "--pairs",
        dir.path().join("pairs.csv").to_str().unwrap(),
        "--fragments",
        dir.path().join("fragments").to_str().unwrap(),
        "--limit",
        "2",
        "--output",
        results.to_str().unwrap(),
    ]);
    assert!(ok, "eval failed: {stderr}\n{stdout}");
    assert!(results.join("pairs.csv").is_file());
}

#[test]
fn synth_output_depends_on_the_seed_only() {
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let c = tempfile::tempdir().unwrap();
    synth(a.path(), "5", SMALL);
    synth(b.path(), "5", SMALL);
    synth(c.path(), "6", SMALL);
    let read = |d: &Path, f: &str| std::fs::read(d.join(f)).unwrap();
    assert_eq!(read(a.path(), "pairs.csv"), read(b.path(), "pairs.csv"));
    let frag = "fragments/synth-indoor-0001/cloud_bin_2.npy";
    assert_eq!(read(a.path(), frag), read(b.path(), frag));
    assert_ne!(read(a.path(), frag), read(c.path(), frag));
}

#[test]
fn synth_outdoor_and_bad_arguments() {
    let dir = tempfile::tempdir().unwrap();
    let stdout = synth(
        dir.path(),
        "1",
        &[
            "--kind",
            "outdoor",
            "--fragments-per-scene",
            "6",
            "--azimuth-step-deg",
            "3",
        ],
    );
    assert!(stdout.contains("pairs"), "{stdout}");
    assert!(
        dir.path()
            .join("fragments/synth-outdoor-0000/cloud_bin_0.npy")
            .is_file()
    );
    let (ok, _, stderr) = se3et(&[
        "synth",
        "--out",
        dir.path().to_str().unwrap(),
        "--scenes",
        "0",
    ]);
    assert!(!ok && stderr.contains("--scenes"), "{stderr}");
    let (ok, _, stderr) = se3et(&[
        "synth",
        "--out",
        dir.path().to_str().unwrap(),
        "--fragments-per-scene",
        "1",
    ]);
    assert!(!ok && stderr.contains("num_fragments"), "{stderr}");
}
