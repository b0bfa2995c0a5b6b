//! Every official 3DMatch/3DLoMatch ground-truth matrix (`gt.log` under ../shared/data) must be accepted by
//! `isometry_from_matrix` and change by no more than its rounding when projected. Skips when ../shared is absent.

use std::path::{Path, PathBuf};

use nalgebra::Matrix4;
use se3et_geometry::se3::{ORTHOGONALITY_TOLERANCE, isometry_from_matrix, matrix_from_isometry};

/// `<workspace>/../shared`, or `$SE3ET_SHARED`, if it exists.
fn shared_dir() -> Option<PathBuf> {
    let dir = match std::env::var_os("SE3ET_SHARED") {
        Some(d) => PathBuf::from(d),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared"),
    };
    dir.is_dir().then_some(dir)
}

fn find_gt_logs(dir: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("reading {}: {e}", dir.display()))
        .map(|e| e.expect("directory entry").path())
        .collect();
    entries.sort();
    for path in entries {
        if path.is_dir() {
            find_gt_logs(&path, out);
        } else if path.file_name().is_some_and(|n| n == "gt.log") {
            out.push(path);
        }
    }
}

#[test]
fn every_official_3dmatch_ground_truth_matrix_is_a_valid_rigid_transform() {
    let Some(shared) = shared_dir() else {
        eprintln!(
            "SKIPPED every_official_3dmatch_ground_truth_matrix_is_a_valid_rigid_transform: ../shared not found \
             (needs data/3dmatch_test_samples/**/gt.log)"
        );
        return;
    };
    let mut logs = Vec::new();
    find_gt_logs(&shared.join("data"), &mut logs);
    assert!(
        !logs.is_empty(),
        "no gt.log under {}",
        shared.join("data").display()
    );
    let mut num_matrices = 0;
    for log in &logs {
        let text = std::fs::read_to_string(log)
            .unwrap_or_else(|e| panic!("reading {}: {e}", log.display()));
        let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
        assert_eq!(lines.len() % 5, 0, "{}: 5 lines per pair", log.display());
        for (pair, chunk) in lines.chunks(5).enumerate() {
            let values: Vec<f64> = chunk[1..]
                .iter()
                .flat_map(|l| l.split_whitespace())
                .map(|x| {
                    x.parse()
                        .unwrap_or_else(|_| panic!("{}: bad number {x:?}", log.display()))
                })
                .collect();
            assert_eq!(values.len(), 16, "{} pair {pair}", log.display());
            let m = Matrix4::from_row_slice(&values);
            let t = isometry_from_matrix(&m)
                .unwrap_or_else(|e| panic!("{} pair {pair} ({}): {e}", log.display(), chunk[0]));
            // Projection moves entries by about the rotation block's own orthogonality error.
            assert!((matrix_from_isometry(&t) - m).amax() < ORTHOGONALITY_TOLERANCE);
            num_matrices += 1;
        }
    }
    assert!(num_matrices > 1000, "only {num_matrices} matrices found");
}
