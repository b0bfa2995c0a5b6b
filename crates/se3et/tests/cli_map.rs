//! `se3et map` on a folder made of the demo pair and a moved copy of its source scan.

mod common;

use std::path::Path;

use common::{demo, se3et};
use nalgebra::{Isometry3, Matrix4, Translation3, UnitQuaternion, Vector3};

fn write_info(path: &Path, pose: &Isometry3<f64>) {
    let m = pose.to_homogeneous();
    let mut text = String::from("demo\t seq-01\t 0\t 49\t\n");
    for r in 0..4 {
        let row: Vec<String> = (0..4).map(|c| format!("{:.12}", m[(r, c)])).collect();
        text.push_str(&row.join("\t"));
        text.push('\n');
    }
    std::fs::write(path, text).unwrap();
}

fn demo_truth() -> Isometry3<f64> {
    let text = std::fs::read_to_string(demo("ref_from_src.txt")).unwrap();
    let v: Vec<f64> = text
        .split_whitespace()
        .map(|t| t.parse().unwrap())
        .collect();
    se3et::geometry::se3::isometry_from_matrix(&Matrix4::from_row_slice(&v)).unwrap()
}

/// Scans 0 and 1 are the demo pair; scan 2 is scan 1 turned 90° and moved. Each has the
/// `.info.txt` of the 3DMatch test set with its pose in scan 0's frame.
fn scans_folder(dir: &Path) {
    let truth = demo_truth();
    let moved = Isometry3::from_parts(
        Translation3::new(2.0, -1.0, 0.5),
        UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, std::f64::consts::FRAC_PI_2)),
    );
    let src = se3et::cloud::io::read(demo("src.npy")).unwrap();
    let turned =
        se3et::PointCloud::from_points(se3et::geometry::se3::transform_points(&moved, &src.points));
    std::fs::copy(demo("ref.npy"), dir.join("scan_0.npy")).unwrap();
    std::fs::copy(demo("src.npy"), dir.join("scan_1.npy")).unwrap();
    se3et::cloud::io::write(dir.join("scan_2.npy"), &turned).unwrap();
    write_info(&dir.join("scan_0.info.txt"), &Isometry3::identity());
    write_info(&dir.join("scan_1.info.txt"), &truth);
    write_info(&dir.join("scan_2.info.txt"), &(truth * moved.inverse()));
}

/// Runs `se3et map FOLDER --out OUT --method fpfh` with `extra` flags.
fn map_fpfh(folder: &Path, out: &Path, extra: &[&str]) -> (bool, String, String) {
    let mut args = vec![
        "map",
        folder.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--method",
        "fpfh",
    ];
    args.extend_from_slice(extra);
    se3et(&args)
}

#[test]
fn three_scans_are_placed_as_their_true_poses_say_and_every_output_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let scans = dir.path().join("scans");
    std::fs::create_dir(&scans).unwrap();
    scans_folder(&scans);
    let out = dir.path().join("map");
    let map = |flag: &str| map_fpfh(&scans, &out, &[flag]);
    let (ok, stdout, stderr) = map("--gt-info");
    assert!(ok, "{stderr}");
    assert!(stdout.contains("3/3 scans placed"), "{stdout}");
    assert!(
        stdout.contains("against the .info.txt poses: 3/3 scans within 15° and 0.3 m"),
        "{stdout}"
    );
    // Window 2 over three scans: every pair, all sequence edges, none rejected.
    let edges = std::fs::read_to_string(out.join("edges.csv")).unwrap();
    let rows: Vec<&str> = edges.lines().skip(1).collect();
    assert_eq!(rows.len(), 3, "{edges}");
    assert!(
        rows[0].starts_with("0,1,scan_0.npy,scan_1.npy,sequence,true,"),
        "{edges}"
    );
    assert!(rows.iter().all(|r| r.contains(",true,")), "{edges}");
    // poses.log: three entries of a header and four rows; scan 1's pose is the demo truth.
    let log = std::fs::read_to_string(out.join("poses.log")).unwrap();
    let lines: Vec<&str> = log.lines().collect();
    assert_eq!(lines.len(), 15, "{log}");
    assert_eq!(
        lines[5].split_whitespace().collect::<Vec<_>>(),
        ["1", "1", "3"]
    );
    let values: Vec<f64> = lines[6..10]
        .iter()
        .flat_map(|l| l.split_whitespace().map(|v| v.parse::<f64>().unwrap()))
        .collect();
    let pose =
        se3et::geometry::se3::isometry_from_matrix(&Matrix4::from_row_slice(&values)).unwrap();
    let truth = demo_truth();
    assert!(se3et::geometry::se3::isometry_rotation_error_deg(&pose, &truth) < 2.0);
    assert!(se3et::geometry::se3::translation_error(&pose, &truth) < 0.1);
    let tum = std::fs::read_to_string(out.join("poses.tum")).unwrap();
    assert_eq!(tum.lines().filter(|l| !l.starts_with('#')).count(), 3);
    let merged = se3et::cloud::io::read(out.join("map.ply")).unwrap();
    let ref_points = se3et::cloud::io::read(demo("ref.npy")).unwrap().len();
    assert!(
        merged.len() > 1000 && merged.len() < 3 * ref_points,
        "{}",
        merged.len()
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["placed_within_15deg_0.3m"], 3);
    assert_eq!(summary["edges_kept"], 3);

    // --resume reuses every answer of pairs.jsonl: the same poses, nothing registered again.
    let journal = std::fs::read_to_string(out.join("pairs.jsonl")).unwrap();
    assert_eq!(journal.lines().count(), 3);
    let (ok, _, stderr) = map("--resume");
    assert!(
        ok && stderr.contains("resuming: 3 pairwise answers"),
        "{stderr}"
    );
    assert_eq!(std::fs::read_to_string(out.join("poses.log")).unwrap(), log);
    assert_eq!(
        std::fs::read_to_string(out.join("pairs.jsonl")).unwrap(),
        journal
    );
    // Without --resume, an earlier run's answers are not overwritten.
    let (ok, _, stderr) = map("--gt-info");
    assert!(!ok && stderr.contains("--resume reuses them"), "{stderr}");
    // A journal of other scans is refused rather than silently reused.
    std::fs::rename(scans.join("scan_2.npy"), scans.join("scan_3.npy")).unwrap();
    std::fs::copy(scans.join("scan_1.npy"), scans.join("scan_2.npy")).unwrap();
    std::fs::rename(scans.join("scan_0.npy"), scans.join("scan_00a.npy")).unwrap();
    let (ok, _, stderr) = map("--resume");
    assert!(
        !ok && stderr.contains("not the scans of this folder"),
        "{stderr}"
    );
}

#[test]
fn a_folder_without_two_scans_a_missing_folder_and_a_missing_pose_file_are_named() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(demo("ref.npy"), dir.path().join("only.npy")).unwrap();
    let out = dir.path().join("out");
    let run = |folder: &Path, extra: &[&str]| map_fpfh(folder, &out, extra);
    let (ok, _, stderr) = run(dir.path(), &[]);
    assert!(
        !ok && stderr.contains("needs at least two scans"),
        "{stderr}"
    );
    let (ok, _, stderr) = run(&dir.path().join("missing"), &[]);
    assert!(!ok && stderr.contains("cannot read the folder"), "{stderr}");
    std::fs::copy(demo("src.npy"), dir.path().join("other.npy")).unwrap();
    let (ok, _, stderr) = run(dir.path(), &["--gt-info"]);
    assert!(!ok && stderr.contains("only.info.txt"), "{stderr}");
    assert!(
        !out.exists(),
        "nothing is written before the inputs are checked"
    );
}
