//! The committed corpus: every malformed file yields its expected typed error; the exotic valid files (written by
//! tests/data/generate_corpus.py with Python's `struct`, and by pcd-rs) decode to the values their generators wrote.

use std::path::{Path, PathBuf};

use se3et_cloud::io::{self, Encoding, Format};
use se3et_cloud::{CloudError, PointCloud};

fn data_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data")
}

type Check = fn(&CloudError) -> bool;

/// Every file of tests/data/malformed and the error it must produce.
fn expectations() -> Vec<(&'static str, Check)> {
    use CloudError as E;
    vec![
        (
            "ply_truncated_binary.ply",
            |e| matches!(e, E::Truncated { expected: 100, found: 41, unit, .. } if unit == "vertices"),
        ),
        (
            "ply_bad_magic.ply",
            |e| matches!(e, E::BadHeader { reason, .. } if reason.contains("magic")),
        ),
        (
            "ply_no_end_header.ply",
            |e| matches!(e, E::BadHeader { reason, .. } if reason.contains("end_header")),
        ),
        (
            "ply_no_format_line.ply",
            |e| matches!(e, E::BadHeader { reason, .. } if reason.contains("format")),
        ),
        (
            "ply_unknown_type.ply",
            |e| matches!(e, E::UnsupportedType { field, type_name, .. } if field == "x" && type_name == "float16"),
        ),
        (
            "ply_missing_z.ply",
            |e| matches!(e, E::MissingField { field, .. } if field == "z"),
        ),
        (
            "ply_no_vertex_element.ply",
            |e| matches!(e, E::BadHeader { reason, .. } if reason.contains("vertex")),
        ),
        (
            "ply_ascii_non_numeric.ply",
            |e| matches!(e, E::InvalidNumber { line: 10, token, .. } if token == "abc"),
        ),
        ("ply_ascii_bad_utf8.ply", |e| {
            matches!(e, E::InvalidUtf8 { line: 10, .. })
        }),
        (
            "ply_ascii_more_than_declared.ply",
            |e| matches!(e, E::TooMuchData { declared: 3, extra, .. } if extra == "2 more lines"),
        ),
        ("ply_ascii_fewer_than_declared.ply", |e| {
            matches!(
                e,
                E::Truncated {
                    what: "ascii data",
                    expected: 5,
                    found: 3,
                    ..
                }
            )
        }),
        (
            "ply_binary_trailing_bytes.ply",
            |e| matches!(e, E::TooMuchData { declared: 2, extra, .. } if extra == "12 bytes"),
        ),
        ("ply_nan_vertex.ply", |e| {
            matches!(e, E::NonFinitePoint { index: 2, .. })
        }),
        ("ply_inf_binary.ply", |e| {
            matches!(e, E::NonFinitePoint { index: 1, .. })
        }),
        ("ply_empty.ply", |e| matches!(e, E::EmptyCloud { .. })),
        (
            "ply_negative_list_length.ply",
            |e| matches!(e, E::BadData { reason, .. } if reason.contains("-1")),
        ),
        (
            "ply_face_list_truncated.ply",
            |e| matches!(e, E::Truncated { expected: 2, found: 1, unit, .. } if unit == "faces"),
        ),
        (
            "ply_bad_element_count.ply",
            |e| matches!(e, E::BadHeader { reason, .. } if reason.contains("-5")),
        ),
        ("pcd_truncated_binary.pcd", |e| {
            matches!(
                e,
                E::Truncated {
                    what: "binary data",
                    expected: 50,
                    found: 20,
                    ..
                }
            )
        }),
        (
            "pcd_binary_trailing_bytes.pcd",
            |e| matches!(e, E::TooMuchData { declared: 2, extra, .. } if extra == "16 bytes"),
        ),
        (
            "pcd_width_height_vs_points.pcd",
            |e| matches!(e, E::BadHeader { reason, .. } if reason.contains("POINTS 12")),
        ),
        (
            "pcd_unknown_type.pcd",
            |e| matches!(e, E::UnsupportedType { field, type_name, .. } if field == "z" && type_name == "F2"),
        ),
        (
            "pcd_ascii_more_than_declared.pcd",
            |e| matches!(e, E::TooMuchData { declared: 2, extra, .. } if extra == "2 more lines"),
        ),
        ("pcd_ascii_fewer_than_declared.pcd", |e| {
            matches!(
                e,
                E::Truncated {
                    what: "ascii data",
                    expected: 6,
                    found: 4,
                    ..
                }
            )
        }),
        ("pcd_ascii_column_count.pcd", |e| {
            matches!(
                e,
                E::ColumnCount {
                    line: 13,
                    expected: 3,
                    found: 2,
                    ..
                }
            )
        }),
        (
            "pcd_no_data_line.pcd",
            |e| matches!(e, E::BadHeader { reason, .. } if reason.contains("DATA")),
        ),
        (
            "pcd_unknown_data_kind.pcd",
            |e| matches!(e, E::BadHeader { reason, .. } if reason.contains("binary_zstd")),
        ),
        (
            "pcd_missing_x.pcd",
            |e| matches!(e, E::MissingField { field, .. } if field == "x"),
        ),
        (
            "pcd_size_count_mismatch.pcd",
            |e| matches!(e, E::BadHeader { reason, .. } if reason.contains("2 SIZE")),
        ),
        ("pcd_nan_ascii.pcd", |e| {
            matches!(e, E::NonFinitePoint { index: 1, .. })
        }),
        ("pcd_empty.pcd", |e| matches!(e, E::EmptyCloud { .. })),
        (
            "pcd_non_numeric_ascii.pcd",
            |e| matches!(e, E::InvalidNumber { line: 12, token, .. } if token == "three"),
        ),
        (
            "pcd_lzf_reference_before_start.pcd",
            |e| matches!(e, E::Decompress { reason, .. } if reason.contains("before the start")),
        ),
        (
            "pcd_compressed_size_mismatch.pcd",
            |e| matches!(e, E::Decompress { reason, .. } if reason.contains("uncompressed size 16")),
        ),
        ("pcd_compressed_truncated.pcd", |e| {
            matches!(
                e,
                E::Truncated {
                    what: "compressed data",
                    expected: 40,
                    found: 13,
                    ..
                }
            )
        }),
        (
            "npy_int_dtype.npy",
            |e| matches!(e, E::NpyDtype { descr, .. } if descr == "<i4"),
        ),
        (
            "npy_structured_dtype.npy",
            |e| matches!(e, E::NpyDtype { descr, .. } if descr.contains("'x'")),
        ),
        (
            "npy_shape_1d.npy",
            |e| matches!(e, E::NpyShape { shape, .. } if shape == &[6]),
        ),
        (
            "npy_shape_n_by_2.npy",
            |e| matches!(e, E::NpyShape { shape, .. } if shape == &[3, 2]),
        ),
        (
            "npy_shape_3d.npy",
            |e| matches!(e, E::NpyShape { shape, .. } if shape == &[1, 2, 3]),
        ),
        (
            "npy_truncated.npy",
            |e| matches!(e, E::Truncated { expected: 10, found: 2, unit, .. } if unit == "rows"),
        ),
        (
            "npy_more_than_declared.npy",
            |e| matches!(e, E::TooMuchData { declared: 1, extra, .. } if extra == "12 bytes"),
        ),
        (
            "npy_bad_magic.npy",
            |e| matches!(e, E::BadHeader { reason, .. } if reason.contains("magic")),
        ),
        (
            "npy_header_cut.npy",
            |e| matches!(e, E::BadHeader { reason, .. } if reason.contains("ends inside")),
        ),
        ("npy_nan.npy", |e| {
            matches!(e, E::NonFinitePoint { index: 2, .. })
        }),
        ("npy_empty.npy", |e| matches!(e, E::EmptyCloud { .. })),
        ("xyz_two_columns.xyz", |e| {
            matches!(
                e,
                E::ColumnCount {
                    line: 1,
                    expected: 3,
                    found: 2,
                    ..
                }
            )
        }),
        ("xyz_ragged_rows.xyz", |e| {
            matches!(
                e,
                E::ColumnCount {
                    line: 3,
                    expected: 3,
                    found: 4,
                    ..
                }
            )
        }),
        (
            "xyz_non_numeric.xyz",
            |e| matches!(e, E::InvalidNumber { line: 2, token, .. } if token == "five"),
        ),
        ("xyz_bad_utf8.txt", |e| {
            matches!(e, E::InvalidUtf8 { line: 2, .. })
        }),
        ("xyz_only_comments.xyz", |e| {
            matches!(e, E::EmptyCloud { .. })
        }),
        ("xyz_infinite.txt", |e| {
            matches!(e, E::NonFinitePoint { index: 2, .. })
        }),
        ("kitti_bad_length.bin", |e| {
            matches!(e, E::BinLength { len: 100, .. })
        }),
        ("kitti_empty.bin", |e| matches!(e, E::EmptyCloud { .. })),
        ("kitti_nan.bin", |e| {
            matches!(e, E::NonFinitePoint { index: 1, .. })
        }),
    ]
}

#[test]
fn every_malformed_file_yields_its_expected_error_variant_naming_the_file() {
    let dir = data_dir().join("malformed");
    let table = expectations();
    let mut listed: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|entry| entry.unwrap().file_name().into_string().unwrap())
        .collect();
    listed.sort();
    let mut expected_names: Vec<String> = table.iter().map(|(name, _)| name.to_string()).collect();
    expected_names.sort();
    assert_eq!(
        listed, expected_names,
        "every corpus file needs an expectation and vice versa"
    );
    assert!(table.len() >= 20);
    let mut failures = Vec::new();
    for (name, check) in &table {
        let path = dir.join(name);
        match io::read(&path) {
            Ok(cloud) => failures.push(format!("{name}: read {} points", cloud.len())),
            Err(err) => {
                let message = err.to_string();
                if !check(&err) {
                    failures.push(format!("{name}: unexpected error {err:?}"));
                } else if !message.contains(name) {
                    failures.push(format!("{name}: message does not name the file: {message}"));
                }
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn truncated_binary_ply_message_reads_like_the_spec() {
    let path = data_dir().join("malformed/ply_truncated_binary.ply");
    let message = io::read(&path).unwrap_err().to_string();
    assert!(
        message.ends_with(
            "ply_truncated_binary.ply: truncated binary data: expected 100 vertices, found 41"
        ),
        "{message}"
    );
}

#[test]
fn unknown_extension_and_missing_file_are_typed_errors() {
    let err = io::read("scan.las").unwrap_err();
    assert!(matches!(err, CloudError::UnknownFormat { .. }), "{err:?}");
    assert!(err.to_string().starts_with("scan.las: "));
    let missing = data_dir().join("no_such_file.ply");
    assert!(matches!(io::read(&missing), Err(CloudError::Io { .. })));
    assert_eq!("KITTI".parse::<Format>().unwrap(), Format::KittiBin);
    assert!("las".parse::<Format>().is_err());
}

fn read_valid(name: &str) -> io::CloudFile {
    let path = data_dir().join("valid").join(name);
    io::read_file(&path, None).unwrap_or_else(|e| panic!("{name}: {e}"))
}

#[test]
fn big_endian_ply_with_mixed_types_lists_and_extra_elements_decodes_exactly() {
    let file = read_valid("ply_binary_be_mixed_types.ply");
    assert_eq!(file.encoding, Encoding::BinaryBigEndian);
    let cloud = file.cloud;
    assert_eq!(cloud.len(), 5);
    for i in 0..5 {
        let f = i as f32;
        assert_eq!(cloud.points[i], [0.5 * f, -0.25 * f, 3.0 * f]);
        assert_eq!(cloud.normals.as_ref().unwrap()[i], [0.0, 0.0, 1.0]);
        assert_eq!(
            cloud.colors.as_ref().unwrap()[i],
            [10 * i as u8, 20 * i as u8, 30 * i as u8]
        );
        assert_eq!(cloud.intensity.as_ref().unwrap()[i], 1000.0 + f);
    }
    assert_eq!(
        file.fields,
        [
            "x",
            "y",
            "z",
            "tags",
            "nx",
            "ny",
            "nz",
            "red",
            "green",
            "blue",
            "intensity",
            "confidence"
        ]
    );
}

#[test]
fn ascii_ply_with_crlf_float_colours_and_a_vertex_list_decodes_exactly() {
    let cloud = read_valid("ply_ascii_float_colors_crlf.ply").cloud;
    assert_eq!(
        cloud.points,
        vec![[1.5, -2.0, 0.125], [0.0, 0.0, 0.25], [1e-3, 250.0, -4.0]]
    );
    // float channels in [0, 1] -> round(255 v)
    assert_eq!(
        cloud.colors.unwrap(),
        vec![[0, 128, 255], [255, 255, 0], [51, 51, 51]]
    );
    assert!(cloud.normals.is_none() && cloud.intensity.is_none());
}

#[test]
fn organised_binary_pcd_with_padding_and_packed_rgb_decodes_exactly() {
    let file = read_valid("pcd_binary_rgb_padding_organized.pcd");
    assert_eq!(file.encoding, Encoding::Binary);
    let cloud = file.cloud;
    assert_eq!(cloud.len(), 6);
    for i in 0..6 {
        let f = i as f32;
        assert_eq!(cloud.points[i], [f, 2.0 * f, -f]);
        assert_eq!(
            cloud.colors.as_ref().unwrap()[i],
            [i as u8, 100 + i as u8, 255 - i as u8]
        );
        assert_eq!(cloud.normals.as_ref().unwrap()[i], [1.0, 0.0, 0.0]);
        assert_eq!(cloud.intensity.as_ref().unwrap()[i], 0.5 * f);
    }
}

#[test]
fn ascii_pcd_with_float_packed_rgb_and_a_count_two_field_decodes_exactly() {
    let cloud = read_valid("pcd_ascii_packed_rgb_count2.pcd").cloud;
    assert_eq!(cloud.len(), 4);
    for i in 0..4 {
        let f = i as f32;
        assert_eq!(cloud.points[i], [(0.1f64 * i as f64) as f32, -f, f * f]);
        assert_eq!(cloud.colors.as_ref().unwrap()[i], [200, 10 * i as u8, 3]);
        assert_eq!(cloud.intensity.as_ref().unwrap()[i], f + 0.5);
    }
}

#[test]
fn pcd_v05_without_count_or_viewpoint_reads_doubles_and_uint_rgb() {
    let cloud = read_valid("pcd_v05_double_uint_rgb.pcd").cloud;
    assert_eq!(
        cloud.points,
        vec![[0.25, 0.5, 0.75], [1.25, 1.5, 1.75], [2.25, 2.5, 2.75]]
    );
    assert_eq!(cloud.colors.unwrap(), vec![[1, 2, 0], [1, 2, 1], [1, 2, 2]]);
}

#[test]
fn npy_variants_decode_by_byte_order_memory_order_and_width() {
    // value at (row, col) = 10 row + col in every file.
    let expected = |rows: usize| -> Vec<[f32; 3]> {
        (0..rows)
            .map(|r| {
                [
                    10.0 * r as f32,
                    10.0 * r as f32 + 1.0,
                    10.0 * r as f32 + 2.0,
                ]
            })
            .collect()
    };
    let fortran = read_valid("npy_f8_big_endian_fortran.npy");
    assert_eq!(fortran.encoding, Encoding::BinaryBigEndian);
    assert_eq!(fortran.cloud.points, expected(4));
    let wide = read_valid("npy_f4_v2_wide.npy");
    assert_eq!(wide.cloud.points, expected(3));
    assert!(wide.cloud.intensity.is_none());
    assert_eq!(wide.fields, ["x", "y", "z", "column_3", "column_4"]);
    let kitti_like = read_valid("npy_f4_n4_intensity.npy").cloud;
    assert_eq!(kitti_like.points, expected(3));
    assert_eq!(kitti_like.intensity.unwrap(), vec![3.0, 13.0, 23.0]);
}

#[test]
fn text_files_honour_header_names_commas_comments_and_ignore_unnamed_extra_columns() {
    let csv = read_valid("xyz_comma_header.csv").cloud;
    assert_eq!(
        csv.points,
        vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]]
    );
    assert_eq!(csv.intensity.unwrap(), vec![0.5, 0.25, 1.0]);
    let six = read_valid("txt_six_columns_no_header.txt");
    assert_eq!(
        six.cloud,
        PointCloud::from_points(vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    );
    assert_eq!(six.fields.len(), 6);
}

#[test]
fn kitti_bin_decodes_xyz_and_intensity() {
    let cloud = read_valid("kitti_three_points.bin").cloud;
    for i in 0..3 {
        let f = i as f32;
        assert_eq!(cloud.points[i], [f, -f, 0.5 * f]);
        assert_eq!(
            cloud.intensity.as_ref().unwrap()[i],
            (0.1f64 * i as f64) as f32
        );
    }
}

fn pcd_rs(name: &str) -> PathBuf {
    data_dir().join("pcd_rs").join(name)
}

#[test]
fn binary_compressed_pcd_in_pcl_plane_layout_decodes_exactly() {
    let file = read_valid("pcd_binary_compressed_planes.pcd");
    assert_eq!(file.encoding, Encoding::BinaryCompressed);
    let cloud = file.cloud;
    assert_eq!(cloud.len(), 60);
    for i in 0..60 {
        assert_eq!(
            cloud.points[i],
            [0.5 * (i % 7) as f32, (i / 7) as f32, -1.0]
        );
        assert_eq!(
            cloud.colors.as_ref().unwrap()[i],
            [i as u8, 2 * i as u8, 3 * i as u8]
        );
        assert_eq!(cloud.intensity.as_ref().unwrap()[i], 0.25 * i as f32);
    }
}

#[test]
fn pcd_rs_files_decompress_and_corrupt_ones_are_rejected() {
    // pcd-rs stores records row by row inside the LZF stream (PCL stores one plane per field), so only its
    // layout-invariant file can be compared point by point; its streams are checked byte-exact in io::lzf's tests.
    let highly = io::read(pcd_rs("highly_compressed.pcd")).unwrap();
    assert_eq!(highly, io::read(pcd_rs("highly_uncompressed.pcd")).unwrap());
    assert_eq!(highly.points, vec![[1.0; 3]; 1000]);
    assert_eq!(
        io::read(pcd_rs("large_compressed.pcd")).unwrap().len(),
        10_000
    );
    let corrupt = io::read(pcd_rs("corrupt_compressed.pcd")).unwrap_err();
    assert!(
        matches!(corrupt, CloudError::Decompress { .. }),
        "{corrupt:?}"
    );
}
