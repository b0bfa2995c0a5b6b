//! Reading the demo pair in each format: npy (as shipped), then PLY / PCD / XYZ / KITTI copies written to a temp dir.
//!
//! Run: `cargo bench -p se3et-cloud --bench io`. Every format is timed on the same two clouds (18,977 + 15,953
//! points), so the numbers compare as ratios against the npy read in the same run.

use std::hint::black_box;
use std::path::{Path, PathBuf};

use criterion::{Criterion, criterion_group, criterion_main};
use se3et_cloud::io::{self, Encoding, Format};

fn demo(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../data/demo")
        .join(name)
}

fn bench_read(c: &mut Criterion) {
    let sources = [demo("ref.npy"), demo("src.npy")];
    let clouds = sources.each_ref().map(|p| io::read(p).expect("demo pair"));
    let dir = tempfile::tempdir().expect("temp dir");
    let mut group = c.benchmark_group("read_demo_pair");
    group.sample_size(20);
    // The floor: the bytes alone, no parsing.
    group.bench_function("fs_read_npy_bytes", |b| {
        b.iter(|| {
            sources
                .iter()
                .map(|p| std::fs::read(black_box(p)).unwrap().len())
                .sum::<usize>()
        })
    });
    group.bench_function("npy", |b| {
        b.iter(|| {
            sources
                .iter()
                .map(|p| io::read(black_box(p)).unwrap().len())
                .sum::<usize>()
        })
    });
    let variants = [
        ("ply_binary", Format::Ply, Encoding::Binary, "ply"),
        ("ply_ascii", Format::Ply, Encoding::Ascii, "ply"),
        ("pcd_binary", Format::Pcd, Encoding::Binary, "pcd"),
        (
            "pcd_binary_compressed",
            Format::Pcd,
            Encoding::BinaryCompressed,
            "pcd",
        ),
        ("pcd_ascii", Format::Pcd, Encoding::Ascii, "pcd"),
        ("xyz", Format::Xyz, Encoding::Ascii, "xyz"),
        ("kitti_bin", Format::KittiBin, Encoding::Binary, "bin"),
    ];
    for (label, format, encoding, ext) in variants {
        let paths = ["ref", "src"].map(|name| dir.path().join(format!("{name}_{label}.{ext}")));
        for (path, cloud) in paths.iter().zip(&clouds) {
            io::write_as(path, cloud, format, encoding).expect("write copy");
        }
        group.bench_function(label, |b| {
            b.iter(|| {
                paths
                    .iter()
                    .map(|p| io::read(black_box(p)).unwrap().len())
                    .sum::<usize>()
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench_read);
criterion_main!(benches);
