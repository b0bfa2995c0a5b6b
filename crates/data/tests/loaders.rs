//! Loader tests against the real metadata and fragments in `../shared` (skipped when absent).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use se3et_data::{DataError, kitti, pickle, threedmatch, torch};

fn shared() -> Option<PathBuf> {
    if let Ok(dir) = std::env::var("SE3ET_SHARED") {
        return Some(PathBuf::from(dir));
    }
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared");
    dir.is_dir().then_some(dir)
}

macro_rules! need {
    ($name:literal, $file:literal) => {{
        match shared().map(|s| s.join($file)).filter(|p| p.exists()) {
            Some(p) => p,
            None => {
                eprintln!(concat!(
                    "SKIPPED ",
                    $name,
                    ": ../shared not found (needs ",
                    $file,
                    ")"
                ));
                return;
            }
        }
    }};
}

/// (scene, ref, src) -> (overlap, 4x4) from a benchmark list CSV.
fn read_list(path: &Path) -> BTreeMap<(String, usize, usize), (f64, Vec<f64>)> {
    let text = std::fs::read_to_string(path).unwrap();
    text.lines()
        .skip(1)
        .map(|line| {
            let cols: Vec<&str> = line.split(',').collect();
            let key = (
                cols[0].to_owned(),
                cols[1].parse().unwrap(),
                cols[2].parse().unwrap(),
            );
            let m = cols[4..20].iter().map(|c| c.parse().unwrap()).collect();
            (key, (cols[3].parse().unwrap(), m))
        })
        .collect()
}

fn check_against_list(pkl: &Path, csv: &Path, expected: usize) {
    let pairs = threedmatch::read_metadata(pkl).unwrap();
    assert_eq!(pairs.len(), expected);
    let list = read_list(csv);
    assert_eq!(list.len(), expected);
    for p in &pairs {
        let key = (p.scene_name.clone(), p.ref_frag_id, p.src_frag_id);
        let (overlap, m) = list
            .get(&key)
            .unwrap_or_else(|| panic!("{key:?} not in {}", csv.display()));
        assert!(
            (overlap - p.overlap).abs() < 1e-5,
            "{key:?}: overlap {overlap} vs {}",
            p.overlap
        );
        for r in 0..4 {
            for c in 0..4 {
                let d = (m[4 * r + c] - p.ref_from_src_matrix[(r, c)]).abs();
                assert!(d < 1e-6, "{key:?}[{r},{c}] differs by {d}");
            }
        }
        assert!(
            p.ref_path
                .ends_with(&format!("{}/cloud_bin_{}.pth", p.scene_name, p.ref_frag_id))
        );
        assert!(
            p.src_path
                .ends_with(&format!("{}/cloud_bin_{}.pth", p.scene_name, p.src_frag_id))
        );
        p.ref_from_src().unwrap();
    }
}

#[test]
fn threedmatch_pickle_matches_the_benchmark_list_csv() {
    let pkl = need!(
        "threedmatch_pickle_matches_the_benchmark_list_csv",
        "data/metadata/3DMatch/3DMatch.pkl"
    );
    let csv = need!(
        "threedmatch_pickle_matches_the_benchmark_list_csv",
        "data/3dmatch_test_samples/benchmark_lists/3DMatch_pairs.csv"
    );
    check_against_list(&pkl, &csv, 1623);
}

#[test]
fn threedlomatch_pickle_matches_the_benchmark_list_csv() {
    let pkl = need!(
        "threedlomatch_pickle_matches_the_benchmark_list_csv",
        "data/metadata/3DMatch/3DLoMatch.pkl"
    );
    let csv = need!(
        "threedlomatch_pickle_matches_the_benchmark_list_csv",
        "data/3dmatch_test_samples/benchmark_lists/3DLoMatch_pairs.csv"
    );
    check_against_list(&pkl, &csv, 1781);
}

#[test]
fn val_pickle_and_split_files_read() {
    let pkl = need!(
        "val_pickle_and_split_files_read",
        "data/metadata/3DMatch/val.pkl"
    );
    let pairs = threedmatch::read_metadata(&pkl).unwrap();
    assert_eq!(pairs.len(), 1331);
    let val_split = threedmatch::read_split(&pkl.with_file_name("split/val_3dmatch.txt")).unwrap();
    let train_split =
        threedmatch::read_split(&pkl.with_file_name("split/train_3dmatch.txt")).unwrap();
    assert!(!val_split.is_empty() && !train_split.is_empty());
    // Upstream's two lists share a few scenes, so only membership of val.pkl is checked.
    assert!(val_split.len() < train_split.len());
    assert!(
        pairs.iter().all(|p| val_split.contains(&p.scene_name)),
        "val.pkl scene outside the val split"
    );
}

#[test]
fn kitti_pickles_read_with_the_split_sizes_and_10m_pairs() {
    let test = need!(
        "kitti_pickles_read_with_the_split_sizes_and_10m_pairs",
        "data/metadata/Kitti/test.pkl"
    );
    let csv = need!(
        "kitti_pickles_read_with_the_split_sizes_and_10m_pairs",
        "data/3dmatch_test_samples/benchmark_lists/KITTI_test_pairs.csv"
    );
    let sizes = [
        ("train.pkl", 1358, 0..=5),
        ("val.pkl", 180, 6..=7),
        ("test.pkl", 555, 8..=10),
    ];
    for (file, n, seqs) in sizes {
        let pairs = kitti::read_metadata(&test.with_file_name(file)).unwrap();
        assert_eq!(pairs.len(), n, "{file}");
        for p in &pairs {
            assert!(seqs.contains(&p.seq_id));
            let t = p.ref_from_src().unwrap().translation.vector.norm();
            assert!((5.0..12.0).contains(&t), "{file}: translation {t}");
        }
    }
    // Same GT as the CSV export of the test list.
    let pairs = kitti::read_metadata(&test).unwrap();
    let text = std::fs::read_to_string(&csv).unwrap();
    let rows: Vec<Vec<f64>> = text
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(|c| c.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), pairs.len());
    for (row, p) in rows.iter().zip(&pairs) {
        assert_eq!(
            (row[0] as usize, row[1] as usize, row[2] as usize),
            (p.seq_id, p.ref_frame, p.src_frame)
        );
        for k in 0..16 {
            assert!((row[3 + k] - p.ref_from_src_matrix[(k / 4, k % 4)]).abs() < 1e-6);
        }
    }
}

#[test]
fn legacy_pth_fragment_equals_the_npy_copy() {
    let pth = need!(
        "legacy_pth_fragment_equals_the_npy_copy",
        "data/metadata/pth_format/cloud_bin_34.pth"
    );
    let npy = need!(
        "legacy_pth_fragment_equals_the_npy_copy",
        "data/3dmatch_test_samples/fragments/7-scenes-redkitchen/cloud_bin_34.npy"
    );
    let bytes = std::fs::read(&pth).unwrap();
    let array = torch::decode_numpy_pth(&bytes, &pth).unwrap();
    assert_eq!(array.shape, vec![14602, 3]);
    assert_eq!(array.dtype.size, 8);
    let from_npy = threedmatch::read_fragment(&npy).unwrap();
    assert_eq!(from_npy.len(), 14602);
    for (i, (row, q)) in array.data.chunks_exact(3).zip(&from_npy).enumerate() {
        for k in 0..3 {
            // f64 -> f32 rounding: the npy is the same cloud cast to float32.
            assert_eq!(row[k] as f32, q[k], "point {i} axis {k}");
        }
    }
    assert_eq!(threedmatch::read_fragment(&pth).unwrap(), from_npy);
}

#[test]
fn corrupt_pth_files_give_typed_errors() {
    let pth = need!(
        "corrupt_pth_files_give_typed_errors",
        "data/metadata/pth_format/cloud_bin_34.pth"
    );
    let bytes = std::fs::read(&pth).unwrap();
    let name = Path::new("corrupt.pth");
    // Truncated in the middle of the array data, at the very start, and just before the keys.
    for cut in [bytes.len() / 2, 5, 200, bytes.len() - 3] {
        let err = torch::decode_numpy_pth(&bytes[..cut], name).unwrap_err();
        assert!(
            matches!(err, DataError::TorchFormat { .. }),
            "cut {cut}: {err}"
        );
    }
    // Wrong magic number.
    let mut bad_magic = bytes.clone();
    bad_magic[4] ^= 0xff;
    assert!(matches!(
        torch::decode_numpy_pth(&bad_magic, name),
        Err(DataError::TorchFormat { .. })
    ));
    // A zip-format file.
    assert!(matches!(
        torch::decode_numpy_pth(b"PK\x03\x04rest", name),
        Err(DataError::TorchFormat { .. })
    ));
    // The array's global swapped for os.system (same length: "numpy.core.multiarray" -> "os").
    let pos = bytes
        .windows(21)
        .position(|w| w == b"numpy.core.multiarray")
        .unwrap();
    let mut evil = bytes[..pos].to_vec();
    evil.extend_from_slice(b"os\nsystem\n");
    evil.extend_from_slice(&bytes[pos + b"numpy.core.multiarray\n_reconstruct\n".len()..]);
    match torch::decode_numpy_pth(&evil, name) {
        Err(DataError::PickleGlobal { module, name, .. }) => {
            assert_eq!((module.as_str(), name.as_str()), ("os", "system"))
        }
        other => panic!("expected PickleGlobal, got {other:?}"),
    }
    // A flipped opcode byte inside the object pickle.
    let mut flipped = bytes.clone();
    flipped[139] = 0x00;
    assert!(torch::decode_numpy_pth(&flipped, name).is_err());
}

#[test]
fn truncated_or_tampered_metadata_pickles_give_typed_errors() {
    let pkl = need!(
        "truncated_or_tampered_metadata_pickles_give_typed_errors",
        "data/metadata/3DMatch/3DLoMatch.pkl"
    );
    let bytes = std::fs::read(&pkl).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let write = |name: &str, data: &[u8]| {
        let p = dir.path().join(name);
        std::fs::write(&p, data).unwrap();
        p
    };
    let truncated = write("truncated.pkl", &bytes[..bytes.len() / 3]);
    assert!(matches!(
        threedmatch::read_metadata(&truncated),
        Err(DataError::PickleTruncated { .. })
    ));
    // Rename a key: the record error names it.
    let pos = bytes.windows(8).position(|w| w == b"rotation").unwrap();
    let mut renamed = bytes.clone();
    renamed[pos..pos + 8].copy_from_slice(b"rotatiom");
    let renamed = write("renamed.pkl", &renamed);
    match threedmatch::read_metadata(&renamed) {
        Err(DataError::BadRecord {
            index: 0, reason, ..
        }) => assert!(reason.contains("rotation"), "{reason}"),
        other => panic!("expected BadRecord, got {other:?}"),
    }
    // The numpy module swapped for posix (same length) on the shared global: refused.
    let pos = bytes
        .windows(21)
        .position(|w| w == b"numpy.core.multiarray")
        .unwrap();
    let mut evil = bytes[..pos - 1].to_vec();
    evil.extend_from_slice(&[5]);
    evil.extend_from_slice(b"posix");
    evil.extend_from_slice(&bytes[pos + 21..]);
    let evil = write("evil.pkl", &evil);
    assert!(matches!(
        pickle::read(&evil),
        Err(DataError::PickleGlobal { .. })
    ));
    // Not a file at all.
    assert!(matches!(
        threedmatch::read_metadata(&dir.path().join("missing.pkl")),
        Err(DataError::Io { .. })
    ));
    // A KITTI pickle is not a 3DMatch one.
    let kitti_pkl = pkl.parent().unwrap().join("../Kitti/val.pkl");
    if kitti_pkl.exists() {
        assert!(matches!(
            threedmatch::read_metadata(&kitti_pkl),
            Err(DataError::BadRecord { .. })
        ));
    }
}
