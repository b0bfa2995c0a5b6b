//! Voxel subsampling, radius search and the full 3DMatch pyramid on the demo pair
//! (data/demo, 18,977 + 15,953 points). The Open3D 0.20 peer is `benches/peers/open3d_pyramid.py`,
//! run on the same input in the same session.

use std::hint::black_box;
use std::path::Path;

use criterion::{Criterion, criterion_group, criterion_main};
use se3et_cloud::neighbors::KdTree;
use se3et_cloud::pyramid::{PyramidConfig, build_pyramid};
use se3et_cloud::voxel::{VoxelMode, voxel_subsample_points};

fn demo_pair() -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let demo = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/demo");
    let read = |name: &str| {
        se3et_cloud::io::read(demo.join(name))
            .unwrap_or_else(|e| panic!("{e}"))
            .points
    };
    (read("ref.npy"), read("src.npy"))
}

fn bench_demo_pair(c: &mut Criterion) {
    let (ref_points, src_points) = demo_pair();
    let mut group = c.benchmark_group("demo_pair");
    group.sample_size(20);
    for (name, mode) in [
        ("nearest", VoxelMode::NearestToCentroid),
        ("centroid", VoxelMode::Centroid),
    ] {
        for voxel in [0.025f32, 0.05] {
            group.bench_function(format!("voxel_{name}_{voxel}"), |b| {
                b.iter(|| {
                    let r = voxel_subsample_points(black_box(&ref_points), voxel, mode).unwrap();
                    let s = voxel_subsample_points(black_box(&src_points), voxel, mode).unwrap();
                    (r, s)
                })
            });
        }
    }
    group.bench_function("kdtree_radius_stage0", |b| {
        b.iter(|| {
            [&ref_points, &src_points].map(|points| {
                let tree = KdTree::new(black_box(points)).unwrap();
                tree.radius_batch(points, 0.0625, Some(38))
            })
        })
    });
    let config = PyramidConfig::three_dmatch();
    group.bench_function("pyramid_3dmatch", |b| {
        b.iter(|| build_pyramid(black_box(&ref_points), black_box(&src_points), &config).unwrap())
    });
    group.finish();
}

criterion_group!(benches, bench_demo_pair);
criterion_main!(benches);
