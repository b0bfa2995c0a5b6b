//! Write -> read round trips for every format and encoding, attributes included (as far as each format holds them).

use std::path::Path;

use proptest::prelude::*;
use se3et_cloud::io::{self, Encoding, Format};
use se3et_cloud::{CloudError, PointCloud};

/// A cloud with every attribute and awkward values: negative zero, subnormals, large magnitudes, many digits.
fn sample_cloud() -> PointCloud {
    let points = vec![
        [0.0, -0.0, 1.0],
        [1.0e-40, -3.402_823e38, 0.1],
        [123_456.79, -7.25, 1.0 / 3.0],
        [-1.5e-7, 2.0e20, 9.999_999],
    ];
    PointCloud {
        normals: Some(vec![
            [0.0, 0.0, 1.0],
            [0.6, -0.8, 0.0],
            [0.267_261_24, 0.534_522_5, 0.801_783_7],
            [-1.0, 0.0, 0.0],
        ]),
        colors: Some(vec![
            [0, 0, 0],
            [255, 255, 255],
            [1, 128, 254],
            [17, 0, 200],
        ]),
        intensity: Some(vec![0.0, 0.5, 1.0e-3, 65_535.0]),
        points,
    }
}

/// What `format` keeps of `cloud`.
fn kept(cloud: &PointCloud, format: Format) -> PointCloud {
    match format {
        Format::Ply | Format::Pcd | Format::Xyz => cloud.clone(),
        Format::Npy => PointCloud {
            intensity: cloud.intensity.clone(),
            ..PointCloud::from_points(cloud.points.clone())
        },
        Format::KittiBin => PointCloud {
            intensity: Some(
                cloud
                    .intensity
                    .clone()
                    .unwrap_or_else(|| vec![0.0; cloud.len()]),
            ),
            ..PointCloud::from_points(cloud.points.clone())
        },
    }
}

/// Bit-exact comparison (so that -0.0 vs 0.0 or a changed subnormal would fail).
fn assert_bit_equal(got: &PointCloud, want: &PointCloud, context: &str) {
    let bits3 = |v: &[[f32; 3]]| v.iter().map(|p| p.map(f32::to_bits)).collect::<Vec<_>>();
    assert_eq!(bits3(&got.points), bits3(&want.points), "{context}: points");
    assert_eq!(
        got.normals.as_deref().map(bits3),
        want.normals.as_deref().map(bits3),
        "{context}: normals"
    );
    assert_eq!(got.colors, want.colors, "{context}: colors");
    let bits1 = |v: &Vec<f32>| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(
        got.intensity.as_ref().map(bits1),
        want.intensity.as_ref().map(bits1),
        "{context}: intensity"
    );
}

fn round_trip(cloud: &PointCloud, format: Format, encoding: Encoding) -> io::CloudFile {
    let name = Path::new("memory");
    let bytes = io::encode(cloud, format, encoding, name).unwrap();
    io::decode(&bytes, format, name).unwrap_or_else(|e| panic!("{format} {encoding}: {e}"))
}

#[test]
fn every_format_and_encoding_round_trips_bit_exact_with_attributes() {
    let cloud = sample_cloud();
    let mut pairs = 0;
    for format in Format::ALL {
        for &encoding in format.writable_encodings() {
            let file = round_trip(&cloud, format, encoding);
            assert_eq!(file.encoding, encoding, "{format}");
            assert_eq!(file.format, format);
            assert_bit_equal(
                &file.cloud,
                &kept(&cloud, format),
                &format!("{format} {encoding}"),
            );
            pairs += 1;
        }
    }
    assert_eq!(pairs, 10);
}

#[test]
fn clouds_without_optional_attributes_round_trip_without_gaining_any() {
    let cloud = PointCloud::from_points(sample_cloud().points);
    for format in [Format::Ply, Format::Pcd, Format::Npy, Format::Xyz] {
        for &encoding in format.writable_encodings() {
            let file = round_trip(&cloud, format, encoding);
            assert_bit_equal(&file.cloud, &cloud, &format!("{format} {encoding}"));
        }
    }
}

#[test]
fn write_and_read_through_files_choose_the_format_from_the_extension() {
    let dir = tempfile::tempdir().unwrap();
    let cloud = sample_cloud();
    for (name, format) in [
        ("a.ply", Format::Ply),
        ("a.PCD", Format::Pcd),
        ("a.npy", Format::Npy),
        ("a.xyz", Format::Xyz),
        ("a.txt", Format::Xyz),
        ("a.csv", Format::Xyz),
        ("a.bin", Format::KittiBin),
    ] {
        let path = dir.path().join(name);
        io::write(&path, &cloud).unwrap();
        let file = io::read_file(&path, None).unwrap();
        assert_eq!(file.format, format);
        assert_eq!(file.encoding, format.default_encoding());
        assert_bit_equal(&file.cloud, &kept(&cloud, format), name);
    }
    // An explicit format overrides the extension.
    let odd = dir.path().join("cloud.dat");
    io::write_as(&odd, &cloud, Format::Pcd, Encoding::Ascii).unwrap();
    assert!(matches!(
        io::read(&odd),
        Err(CloudError::UnknownFormat { .. })
    ));
    assert_bit_equal(&io::read_as(&odd, Format::Pcd).unwrap(), &cloud, "explicit");
}

#[test]
fn writing_rejects_clouds_that_could_not_be_read_back() {
    let name = Path::new("out.ply");
    let empty = PointCloud::default();
    assert!(matches!(
        io::encode(&empty, Format::Ply, Encoding::Binary, name),
        Err(CloudError::EmptyCloud { .. })
    ));
    let nan = PointCloud::from_points(vec![[0.0; 3], [f32::NAN, 0.0, 0.0]]);
    assert!(matches!(
        io::encode(&nan, Format::Ply, Encoding::Binary, name),
        Err(CloudError::NonFinitePoint { index: 1, .. })
    ));
    let mut short = sample_cloud();
    short.colors.as_mut().unwrap().pop();
    let err = io::encode(&short, Format::Pcd, Encoding::Binary, name).unwrap_err();
    assert!(
        matches!(
            err,
            CloudError::AttributeLength {
                attribute: "colors",
                expected: 4,
                found: 3,
                ..
            }
        ),
        "{err:?}"
    );
    let err = io::encode(&sample_cloud(), Format::Xyz, Encoding::Binary, name).unwrap_err();
    assert!(matches!(err, CloudError::UnsupportedEncoding { .. }));
    assert_eq!(
        err.to_string(),
        "out.ply: cannot write XYZ with encoding binary (little endian)"
    );
}

#[test]
fn converting_between_formats_preserves_shared_attributes() {
    let cloud = sample_cloud();
    let name = Path::new("memory");
    let ply = io::encode(&cloud, Format::Ply, Encoding::Binary, name).unwrap();
    let from_ply = io::read_bytes(&ply, Format::Ply, name).unwrap();
    let pcd = io::encode(&from_ply, Format::Pcd, Encoding::BinaryCompressed, name).unwrap();
    let from_pcd = io::read_bytes(&pcd, Format::Pcd, name).unwrap();
    let xyz = io::encode(&from_pcd, Format::Xyz, Encoding::Ascii, name).unwrap();
    assert_bit_equal(
        &io::read_bytes(&xyz, Format::Xyz, name).unwrap(),
        &cloud,
        "ply -> pcd -> xyz",
    );
}

fn finite_f32() -> impl Strategy<Value = f32> {
    prop_oneof![
        any::<f32>().prop_filter("finite", |v| v.is_finite()),
        -10.0f32..10.0,
        Just(0.0),
        Just(-0.0)
    ]
}

/// `Some(values)` when `present`, else `None`.
fn maybe<T: std::fmt::Debug + Clone + 'static>(
    present: bool,
    values: impl Strategy<Value = T> + 'static,
) -> BoxedStrategy<Option<T>> {
    if present {
        values.prop_map(Some).boxed()
    } else {
        Just(None).boxed()
    }
}

fn arbitrary_cloud() -> impl Strategy<Value = PointCloud> {
    (1usize..40, any::<bool>(), any::<bool>(), any::<bool>()).prop_flat_map(
        |(n, normals, colors, intensity)| {
            let xyz = || proptest::collection::vec(proptest::array::uniform3(finite_f32()), n);
            (
                xyz(),
                maybe(normals, xyz()),
                maybe(
                    colors,
                    proptest::collection::vec(proptest::array::uniform3(any::<u8>()), n),
                ),
                maybe(intensity, proptest::collection::vec(finite_f32(), n)),
            )
                .prop_map(|(points, normals, colors, intensity)| PointCloud {
                    points,
                    normals,
                    colors,
                    intensity,
                })
        },
    )
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, rng_seed: proptest::test_runner::RngSeed::Fixed(7), ..ProptestConfig::default() })]

    #[test]
    fn random_clouds_round_trip_bit_exact_through_every_writer(cloud in arbitrary_cloud()) {
        for format in Format::ALL {
            for &encoding in format.writable_encodings() {
                let file = round_trip(&cloud, format, encoding);
                assert_bit_equal(&file.cloud, &kept(&cloud, format), &format!("{format} {encoding}"));
            }
        }
    }
}
