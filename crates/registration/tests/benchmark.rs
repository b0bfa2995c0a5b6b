//! Ground-truth readers on the real benchmark files (skipped without ../shared) and on
//! malformed temp files.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;

use se3et_registration::RegistrationError;
use se3et_registration::benchmark::{
    attach_gt_info, read_benchmark_dir, read_gt_info, read_gt_log, read_gt_overlap, read_pairs_csv,
    read_scene_dir,
};
use se3et_registration::metrics::{covariance_error, rre_deg, rte_m};

/// `<workspace>/../shared`, or `SE3ET_SHARED`.
fn shared_dir() -> Option<PathBuf> {
    let dir = std::env::var_os("SE3ET_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared"));
    dir.is_dir().then_some(dir)
}

fn samples(test: &str, needs: &str) -> Option<PathBuf> {
    let dir = shared_dir().map(|d| d.join("data/3dmatch_test_samples"));
    match dir {
        Some(d) if d.join(needs).exists() => Some(d),
        _ => {
            eprintln!(
                "SKIPPED {test}: ../shared not found (needs data/3dmatch_test_samples/{needs})"
            );
            None
        }
    }
}

#[test]
fn gt_logs_hold_1623_and_1781_pairs_in_8_scenes_with_information_and_overlap() {
    let Some(dir) = samples(
        "gt_logs_hold_1623_and_1781_pairs_in_8_scenes_with_information_and_overlap",
        "benchmark_lists/gt_logs",
    ) else {
        return;
    };
    for (bench, expected) in [("3DMatch", 1623), ("3DLoMatch", 1781)] {
        let pairs = read_benchmark_dir(&dir.join("benchmark_lists/gt_logs").join(bench)).unwrap();
        assert_eq!(pairs.len(), expected, "{bench}");
        let scenes: std::collections::BTreeSet<&str> =
            pairs.iter().map(|p| p.scene.as_str()).collect();
        assert_eq!(scenes.len(), 8);
        assert!(scenes.contains("7-scenes-redkitchen"));
        for p in &pairs {
            let info = p.information.unwrap();
            assert!(info[(0, 0)] > 0.0);
            assert!((info - info.transpose()).amax() <= 1e-6 * info.amax());
            assert!(p.overlap.is_some_and(|o| (0.0..=1.0).contains(&o)));
            assert!(p.src_id > p.ref_id);
            // The estimate equal to the GT has zero covariance error.
            assert!(covariance_error(&p.ref_from_src, &p.ref_from_src_matrix, &info) < 1e-6);
        }
    }
}

#[test]
fn gt_log_and_pair_csv_agree_on_every_transform() {
    let Some(dir) = samples(
        "gt_log_and_pair_csv_agree_on_every_transform",
        "benchmark_lists/3DMatch_pairs.csv",
    ) else {
        return;
    };
    for bench in ["3DMatch", "3DLoMatch"] {
        let csv = read_pairs_csv(&dir.join(format!("benchmark_lists/{bench}_pairs.csv"))).unwrap();
        let logs = read_benchmark_dir(&dir.join("benchmark_lists/gt_logs").join(bench)).unwrap();
        assert_eq!(csv.len(), logs.len());
        let by_key: BTreeMap<(String, usize, usize), _> = logs
            .iter()
            .map(|p| ((p.scene.clone(), p.ref_id, p.src_id), p))
            .collect();
        let (mut max_rre, mut max_rte) = (0.0f64, 0.0f64);
        for c in &csv {
            let l = by_key[&(c.scene.clone(), c.ref_id, c.src_id)];
            max_rre = max_rre.max(rre_deg(&c.ref_from_src, &l.ref_from_src));
            max_rte = max_rte.max(rte_m(&c.ref_from_src, &l.ref_from_src));
            // Both overlaps are ratios of the same pair; they are computed differently upstream.
            assert!((c.overlap.unwrap() - l.overlap.unwrap()).abs() < 0.05);
        }
        // Measured: 3DMatch max 2.1e-6 deg / 1.25 mm (the pkl translations differ from gt.log's
        // printed ones by up to ~1 mm).
        assert!(
            max_rre < 1e-3 && max_rte < 2e-3,
            "{bench}: max RRE {max_rre} deg, RTE {max_rte} m"
        );
    }
}

#[test]
fn sample_pairs_and_kitti_lists_parse_with_their_own_headers() {
    let Some(dir) = samples(
        "sample_pairs_and_kitti_lists_parse_with_their_own_headers",
        "pairs.csv",
    ) else {
        return;
    };
    let pairs = read_pairs_csv(&dir.join("pairs.csv")).unwrap();
    assert_eq!(pairs.len(), 15);
    let count = |b: &str| {
        pairs
            .iter()
            .filter(|p| p.benchmark.as_deref() == Some(b))
            .count()
    };
    assert_eq!(
        (count("3DMatch"), count("3DLoMatch"), count("none")),
        (8, 5, 2)
    );
    // pairs.csv rotations are SVD-orthonormalised: the projected and raw matrices agree.
    for p in &pairs {
        assert!((p.ref_from_src.to_homogeneous() - p.ref_from_src_matrix).amax() < 1e-6);
    }
    // The sample pair 0-4 matches its gt.log record.
    let log =
        read_scene_dir(&dir.join("benchmark_lists/gt_logs/3DMatch/7-scenes-redkitchen")).unwrap();
    let l = log.iter().find(|p| (p.ref_id, p.src_id) == (0, 4)).unwrap();
    let s = pairs
        .iter()
        .find(|p| (p.ref_id, p.src_id) == (0, 4))
        .unwrap();
    assert!(rre_deg(&s.ref_from_src, &l.ref_from_src) < 0.01);

    let kitti = read_pairs_csv(&dir.join("benchmark_lists/KITTI_test_pairs.csv")).unwrap();
    assert_eq!(kitti.len(), 555);
    let seqs: std::collections::BTreeSet<&str> = kitti.iter().map(|p| p.scene.as_str()).collect();
    assert_eq!(seqs.into_iter().collect::<Vec<_>>(), ["10", "8", "9"]);
    assert!(
        kitti
            .iter()
            .all(|p| p.overlap.is_none() && p.information.is_none())
    );
}

#[test]
fn pair_csv_takes_each_listed_pairs_information_from_its_lists_gt_info() {
    let Some(dir) = samples(
        "pair_csv_takes_each_listed_pairs_information_from_its_lists_gt_info",
        "benchmark_lists/gt_logs",
    ) else {
        return;
    };
    let gt_logs = dir.join("benchmark_lists/gt_logs");
    let mut pairs = read_pairs_csv(&dir.join("pairs.csv")).unwrap();
    assert!(pairs.iter().all(|p| p.information.is_none()));
    // 8 pairs on the 3DMatch list and 5 on 3DLoMatch; the 2 on neither keep none.
    assert_eq!(attach_gt_info(&mut pairs, &gt_logs).unwrap(), 13);
    for p in &pairs {
        let list = p.benchmark.as_deref().unwrap();
        assert_eq!(p.information.is_some(), list != "none", "{list} {p:?}");
        if list == "none" {
            continue;
        }
        let scene = read_scene_dir(&gt_logs.join(list).join(&p.scene)).unwrap();
        let record = scene
            .iter()
            .find(|r| (r.ref_id, r.src_id) == (p.ref_id, p.src_id))
            .unwrap();
        assert_eq!(
            p.information, record.information,
            "{list} {}-{}",
            p.ref_id, p.src_id
        );
    }

    // A listed pair whose list has no gt.info for its scene: an error naming that file.
    let mut renamed = pairs.clone();
    renamed[0].scene = "no-such-scene".into();
    match attach_gt_info(&mut renamed, &gt_logs) {
        Err(RegistrationError::Io { path, .. }) => {
            assert!(
                path.ends_with("3DMatch/no-such-scene/gt.info"),
                "{}",
                path.display()
            );
        }
        other => panic!("expected an I/O error, got {other:?}"),
    }
}

fn temp_file(name: &str, contents: &str) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(name);
    std::fs::File::create(&path)
        .unwrap()
        .write_all(contents.as_bytes())
        .unwrap();
    (dir, path)
}

const GOOD_LOG: &str = "0\t 2\t 10\n1 0 0 0.5\n0 1 0 0\n0 0 1 0\n0 0 0 1\n";

#[test]
fn readers_parse_a_minimal_well_formed_record() {
    let (_d, path) = temp_file("gt.log", GOOD_LOG);
    let log = read_gt_log(&path).unwrap();
    assert_eq!(
        (log[0].ref_id, log[0].src_id, log[0].num_fragments),
        (0, 2, 10)
    );
    assert_eq!(log[0].ref_from_src.translation.vector.x, 0.5);
    let info_text = format!(
        "0 2 10\n{}",
        "1 0 0 0 0 0\n0 1 0 0 0 0\n0 0 1 0 0 0\n0 0 0 1 0 0\n0 0 0 0 1 0\n0 0 0 0 0 2\n"
    );
    let (_d2, path) = temp_file("gt.info", &info_text);
    assert_eq!(read_gt_info(&path).unwrap()[0].information[(5, 5)], 2.0);
    let (_d3, path) = temp_file("gt_overlap.log", "0,2,0.25\n\n");
    assert_eq!(read_gt_overlap(&path).unwrap()[0].overlap, 0.25);
}

fn parse_line(e: RegistrationError) -> (PathBuf, usize, String) {
    match e {
        RegistrationError::Parse { path, line, reason } => (path, line, reason),
        other => panic!("expected a parse error, got {other}"),
    }
}

#[test]
fn malformed_files_give_parse_errors_naming_file_and_line() {
    // A truncated record.
    let (_d, path) = temp_file("gt.log", &GOOD_LOG[..GOOD_LOG.len() - 8]);
    let (p, line, _) = parse_line(read_gt_log(&path).unwrap_err());
    assert_eq!((p, line), (path, 4));
    // A bad number on line 3.
    let (_d, path) = temp_file("gt.log", &GOOD_LOG.replace("0 1 0 0", "0 1 zero 0"));
    let (_, line, reason) = parse_line(read_gt_log(&path).unwrap_err());
    assert_eq!(line, 3);
    assert!(reason.contains("zero"), "{reason}");
    // A row with a missing entry.
    let (_d, path) = temp_file("gt.log", &GOOD_LOG.replace("0 0 1 0\n", "0 0 1\n"));
    assert_eq!(parse_line(read_gt_log(&path).unwrap_err()).1, 4);
    // A header with two numbers.
    let (_d, path) = temp_file("gt.log", &GOOD_LOG.replace("0\t 2\t 10", "0 2"));
    assert_eq!(parse_line(read_gt_log(&path).unwrap_err()).1, 1);
    // A matrix that is not a rigid transform (a reflection).
    let (_d, path) = temp_file("gt.log", &GOOD_LOG.replace("0 0 1 0\n", "0 0 -1 0\n"));
    let (_, line, reason) = parse_line(read_gt_log(&path).unwrap_err());
    assert_eq!(line, 2);
    assert!(reason.contains("rigid"), "{reason}");
    // NaN entries are rejected.
    let (_d, path) = temp_file("gt.log", &GOOD_LOG.replace("0.5", "nan"));
    assert_eq!(parse_line(read_gt_log(&path).unwrap_err()).1, 2);
    // Overlap lines need three fields.
    let (_d, path) = temp_file("gt_overlap.log", "0,1,0.5\n0,2\n");
    assert_eq!(parse_line(read_gt_overlap(&path).unwrap_err()).1, 2);
    // A CSV without a transform column, and one with a short row.
    let (_d, path) = temp_file("pairs.csv", "scene,ref_id,src_id\nx,0,1\n");
    let (_, line, reason) = parse_line(read_pairs_csv(&path).unwrap_err());
    assert_eq!(line, 1);
    assert!(reason.contains("t00"), "{reason}");
    let header =
        "scene,ref_id,src_id,t00,t01,t02,t03,t10,t11,t12,t13,t20,t21,t22,t23,t30,t31,t32,t33";
    let (_d, path) = temp_file(
        "pairs.csv",
        &format!("{header}\nx,0,1,1,0,0,0,0,1,0,0,0,0,1,0,0,0,0,1\nx,0,2,1\n"),
    );
    assert_eq!(parse_line(read_pairs_csv(&path).unwrap_err()).1, 3);
    // A missing file is an I/O error naming the path.
    let missing = PathBuf::from("/nonexistent/gt.log");
    match read_gt_log(&missing) {
        Err(RegistrationError::Io { path, .. }) => assert_eq!(path, missing),
        other => panic!("expected an I/O error, got {other:?}"),
    }
}
