//! Reading real files: the shipped demo pair, and (when ../shared is present) the bunny PCDs, the raw 3DMatch PLY
//! and the 3DMatch fragment .npy files.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use se3et_cloud::PointCloud;
use se3et_cloud::io::{self, Encoding, Format};

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// `SE3ET_SHARED`, else `<workspace root>/../shared`, when it exists.
fn shared_dir() -> Option<PathBuf> {
    let dir = std::env::var_os("SE3ET_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace_root().join("../shared"));
    dir.is_dir().then_some(dir)
}

/// The shared file, or `None` after printing the skip line.
fn shared_file(test: &str, relative: &str) -> Option<PathBuf> {
    let path = shared_dir()
        .map(|dir| dir.join(relative))
        .filter(|path| path.is_file());
    if path.is_none() {
        eprintln!("SKIPPED {test}: ../shared not found (needs {relative})");
    }
    path
}

macro_rules! shared_or_skip {
    ($test:expr, $relative:expr) => {
        match shared_file($test, $relative) {
            Some(path) => path,
            None => return,
        }
    };
}

#[test]
fn demo_ref_npy_has_18977_finite_points_and_survives_ply_and_pcd_conversion() {
    let path = workspace_root().join("data/demo/ref.npy");
    let file = io::read_file(&path, None).unwrap();
    assert_eq!(file.format, Format::Npy);
    assert_eq!(file.fields, ["x", "y", "z"]);
    let cloud = file.cloud;
    assert_eq!(cloud.len(), 18_977);
    let (lo, hi) = cloud.bounds().unwrap();
    // A 3DMatch fragment spans a few metres.
    for k in 0..3 {
        assert!(
            hi[k] - lo[k] > 0.5 && hi[k] - lo[k] < 10.0,
            "axis {k}: {lo:?} {hi:?}"
        );
    }
    // The .npy header ends on a 64-byte boundary; the payload is N x 3 little-endian f32 in C order, so point 0 is
    // the first 12 bytes after it (read here without the library).
    let bytes = std::fs::read(&path).unwrap();
    let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let raw = &bytes[10 + header_len..];
    assert_eq!(raw.len(), 18_977 * 12);
    let first = [0, 4, 8].map(|o| f32::from_le_bytes(raw[o..o + 4].try_into().unwrap()));
    assert_eq!(cloud.points[0], first);
    let name = Path::new("memory");
    for (format, encoding) in [
        (Format::Ply, Encoding::Binary),
        (Format::Pcd, Encoding::BinaryCompressed),
        (Format::Xyz, Encoding::Ascii),
    ] {
        let bytes = io::encode(&cloud, format, encoding, name).unwrap();
        assert_eq!(
            io::read_bytes(&bytes, format, name).unwrap(),
            cloud,
            "{format}"
        );
    }
}

#[test]
fn bunny_pcd_v07_ascii_reads_points_normals_and_declared_fields() {
    let test = "bunny_pcd_v07_ascii_reads_points_normals_and_declared_fields";
    let path = shared_or_skip!(test, "data/bunny_pcl/bun0.pcd");
    let file = io::read_file(&path, None).unwrap();
    assert_eq!(file.encoding, Encoding::Ascii);
    assert_eq!(
        file.fields,
        [
            "x",
            "y",
            "z",
            "normal_x",
            "normal_y",
            "normal_z",
            "curvature"
        ]
    );
    let cloud = file.cloud;
    assert_eq!(cloud.len(), 397);
    // First data line of the file, as the text it holds.
    let parse = |s: &str| -> [f32; 3] {
        let v: Vec<f32> = s.split(' ').map(|t| t.parse().unwrap()).collect();
        [v[0], v[1], v[2]]
    };
    assert_eq!(cloud.points[0], parse("0.0054215998 0.11349 0.040748999"));
    let normals = cloud.normals.as_ref().unwrap();
    assert_eq!(normals[0], parse("-0.16884723 -0.45159745 -0.87609947"));
    for n in normals {
        let norm = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        assert!((norm - 1.0).abs() < 1e-4, "{n:?}");
    }
}

#[test]
fn bunny_pcd_v05_reads_361_points() {
    let test = "bunny_pcd_v05_reads_361_points";
    let path = shared_or_skip!(test, "data/bunny_pcl/bun4.pcd");
    let cloud = io::read(&path).unwrap();
    assert_eq!(cloud.len(), 361);
    assert_eq!(cloud.points[0], [0.053026, 0.11349, 0.077131]);
    assert!(cloud.normals.is_none());
}

/// Cell of a 2.5 cm grid.
fn cell(p: &[f32; 3], size: f32) -> [i64; 3] {
    p.map(|c| (c / size).floor() as i64)
}

#[test]
fn raw_3dmatch_ply_holds_a_point_near_every_point_of_its_downsampled_fragment() {
    let test = "raw_3dmatch_ply_holds_a_point_near_every_point_of_its_downsampled_fragment";
    let ply = shared_or_skip!(
        test,
        "data/3dmatch_test_samples/raw/7-scenes-redkitchen/cloud_bin_0.ply"
    );
    let npy = shared_or_skip!(
        test,
        "data/3dmatch_test_samples/fragments/7-scenes-redkitchen/cloud_bin_0.npy"
    );
    let raw = io::read(&ply).unwrap();
    assert_eq!(raw.len(), 258_342);
    let down: PointCloud = io::read(&npy).unwrap();
    assert_eq!(down.len(), 18_977);
    // The fragment is the raw cloud voxelised at 2.5 cm (by other software), so each of its points lies within a
    // voxel diagonal of some raw point: a check of the PLY reader against independently processed data.
    let size = 0.025f32;
    let mut grid: HashMap<[i64; 3], Vec<usize>> = HashMap::new();
    for (i, p) in raw.points.iter().enumerate() {
        grid.entry(cell(p, size)).or_default().push(i);
    }
    let max_d2 = 3.0 * size * size;
    let mut worst = 0.0f32;
    for q in &down.points {
        let c = cell(q, size);
        let mut best = f32::INFINITY;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    for &i in grid
                        .get(&[c[0] + dx, c[1] + dy, c[2] + dz])
                        .into_iter()
                        .flatten()
                    {
                        let p = raw.points[i];
                        let d2 =
                            (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
                        best = best.min(d2);
                    }
                }
            }
        }
        worst = worst.max(best);
    }
    assert!(
        worst <= max_d2,
        "farthest fragment point is {} m from the raw cloud",
        worst.sqrt()
    );
}

#[test]
fn every_3dmatch_fragment_npy_reads_with_its_declared_shape() {
    let test = "every_3dmatch_fragment_npy_reads_with_its_declared_shape";
    let mut total = 0;
    for (id, count) in [
        (0, 18_977),
        (4, 19_566),
        (5, 19_084),
        (6, 15_953),
        (21, 25_337),
        (34, 14_602),
    ] {
        let relative =
            format!("data/3dmatch_test_samples/fragments/7-scenes-redkitchen/cloud_bin_{id}.npy");
        let path = shared_or_skip!(test, &relative);
        let cloud = io::read(&path).unwrap();
        assert_eq!(cloud.len(), count, "{relative}");
        total += 1;
    }
    assert_eq!(total, 6);
    // The demo ref is the same fragment as cloud_bin_0.
    let path = shared_or_skip!(
        test,
        "data/3dmatch_test_samples/fragments/7-scenes-redkitchen/cloud_bin_0.npy"
    );
    assert_eq!(
        io::read(path).unwrap(),
        io::read(workspace_root().join("data/demo/ref.npy")).unwrap()
    );
}
