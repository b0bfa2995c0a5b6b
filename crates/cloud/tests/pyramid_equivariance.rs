//! Exact equivariance of the pyramid under the 24 octahedral rotations (signed permutation matrices
//! with determinant +1, which act exactly in floating point): the pyramid of a rotated cloud has the
//! same index tables and the rotated points, bit for bit.

use std::path::Path;

use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use se3et_cloud::pyramid::{Pyramid, PyramidConfig, build_pyramid};
use se3et_cloud::voxel::{VoxelMode, voxel_subsample_indices};

/// Reads a little-endian C-order `(N, 3)` float32/float64 `.npy` file.
fn read_npy_points(path: &Path) -> Vec<[f32; 3]> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(
        &bytes[..6],
        b"\x93NUMPY",
        "{}: not an npy file",
        path.display()
    );
    let (header_len, start) = if bytes[6] == 1 {
        (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10)
    } else {
        (
            u32::from_le_bytes(bytes[8..12].try_into().unwrap()) as usize,
            12,
        )
    };
    let header = std::str::from_utf8(&bytes[start..start + header_len]).unwrap();
    assert!(header.contains("'fortran_order': False"), "{header}");
    let width = if header.contains("'<f4'") {
        4
    } else {
        assert!(header.contains("'<f8'"), "{header}");
        8
    };
    let data = &bytes[start + header_len..];
    data.chunks_exact(3 * width)
        .map(|c| {
            std::array::from_fn(|i| {
                let v = &c[i * width..(i + 1) * width];
                if width == 4 {
                    f32::from_le_bytes(v.try_into().unwrap())
                } else {
                    f64::from_le_bytes(v.try_into().unwrap()) as f32
                }
            })
        })
        .collect()
}

/// The `n` points nearest the cloud's first point, in file order, jittered by ±1 mm (seeded).
fn jittered_crop(points: &[[f32; 3]], n: usize, seed: u64) -> Vec<[f32; 3]> {
    let center = points[0];
    let mut order: Vec<usize> = (0..points.len()).collect();
    let d2 = |p: &[f32; 3]| {
        (0..3)
            .map(|a| f64::from(p[a] - center[a]).powi(2))
            .sum::<f64>()
    };
    order.sort_by(|&a, &b| d2(&points[a]).total_cmp(&d2(&points[b])).then(a.cmp(&b)));
    order.truncate(n);
    order.sort_unstable();
    let mut rng = StdRng::seed_from_u64(seed);
    order
        .iter()
        .map(|&i| points[i].map(|c| c + (rng.random::<f32>() - 0.5) * 0.002))
        .collect()
}

/// The 24 rotations of the cube: signed permutation matrices with determinant +1, as
/// (permutation, signs): `(R p)[i] = signs[i] * p[perm[i]]`.
fn octahedral_rotations() -> Vec<([usize; 3], [f32; 3])> {
    let perms = [
        [0, 1, 2],
        [1, 2, 0],
        [2, 0, 1],
        [0, 2, 1],
        [2, 1, 0],
        [1, 0, 2],
    ];
    let mut rotations = Vec::new();
    for (k, perm) in perms.iter().enumerate() {
        let perm_sign = if k < 3 { 1.0 } else { -1.0 };
        for bits in 0..8u32 {
            let signs: [f32; 3] =
                std::array::from_fn(|i| if bits >> i & 1 == 1 { -1.0 } else { 1.0 });
            if perm_sign * signs[0] * signs[1] * signs[2] > 0.0 {
                rotations.push((*perm, signs));
            }
        }
    }
    rotations
}

fn rotate(points: &[[f32; 3]], (perm, signs): &([usize; 3], [f32; 3])) -> Vec<[f32; 3]> {
    points
        .iter()
        .map(|p| std::array::from_fn(|i| signs[i] * p[perm[i]]))
        .collect()
}

fn demo_crops() -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let demo = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/demo");
    let ref_points = jittered_crop(&read_npy_points(&demo.join("ref.npy")), 3000, 1);
    let src_points = jittered_crop(&read_npy_points(&demo.join("src.npy")), 3000, 2);
    (ref_points, src_points)
}

fn assert_rotated_pyramid_is_exact(
    base: &Pyramid,
    rotated: &Pyramid,
    rotation: &([usize; 3], [f32; 3]),
) {
    assert_eq!(rotated.lengths, base.lengths, "{rotation:?}");
    for (stage, (p, q)) in base.points.iter().zip(&rotated.points).enumerate() {
        let expected: Vec<[u32; 3]> = rotate(p, rotation)
            .iter()
            .map(|x| x.map(f32::to_bits))
            .collect();
        let got: Vec<[u32; 3]> = q.iter().map(|x| x.map(f32::to_bits)).collect();
        assert!(expected == got, "{rotation:?}: stage {stage} points");
    }
    assert!(
        rotated.neighbors == base.neighbors,
        "{rotation:?}: neighbors"
    );
    assert!(
        rotated.subsampling == base.subsampling,
        "{rotation:?}: subsampling"
    );
    assert!(
        rotated.upsampling == base.upsampling,
        "{rotation:?}: upsampling"
    );
}

#[test]
fn octahedral_group_has_24_distinct_rotations() {
    let rotations = octahedral_rotations();
    assert_eq!(rotations.len(), 24);
    let probe = [[1.0f32, 2.0, 3.0]];
    let mut images: Vec<[u32; 3]> = rotations
        .iter()
        .map(|r| rotate(&probe, r)[0].map(f32::to_bits))
        .collect();
    images.sort_unstable();
    images.dedup();
    assert_eq!(images.len(), 24);
}

#[test]
fn pyramid_of_a_rotated_demo_crop_has_the_same_indices_and_rotated_points_for_all_24_octahedral_rotations()
 {
    let (ref_points, src_points) = demo_crops();
    let config = PyramidConfig::three_dmatch();
    let base = build_pyramid(&ref_points, &src_points, &config).unwrap();
    // The crop must exercise every stage and the neighbour limits.
    assert!(base.points[3].len() > 20, "{:?}", base.lengths);
    assert!(
        base.neighbors[0].num_cols == config.neighbor_limits[0],
        "limit reached at stage 0"
    );
    for rotation in octahedral_rotations() {
        let rotated = build_pyramid(
            &rotate(&ref_points, &rotation),
            &rotate(&src_points, &rotation),
            &config,
        )
        .unwrap();
        assert_rotated_pyramid_is_exact(&base, &rotated, &rotation);
    }
}

#[test]
fn centroid_mode_pyramid_is_exactly_equivariant_under_the_octahedral_rotations() {
    let (ref_points, src_points) = demo_crops();
    let config = PyramidConfig {
        subsample_mode: VoxelMode::Centroid,
        ..PyramidConfig::three_dmatch()
    };
    let base = build_pyramid(&ref_points, &src_points, &config).unwrap();
    for rotation in octahedral_rotations() {
        let rotated = build_pyramid(
            &rotate(&ref_points, &rotation),
            &rotate(&src_points, &rotation),
            &config,
        )
        .unwrap();
        assert_rotated_pyramid_is_exact(&base, &rotated, &rotation);
    }
}

#[test]
fn voxel_subsampling_of_the_full_demo_cloud_commutes_with_the_octahedral_rotations() {
    let demo = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/demo");
    let points = jittered_crop(&read_npy_points(&demo.join("ref.npy")), usize::MAX, 3);
    for voxel in [0.025f32, 0.05, 0.1] {
        let base = voxel_subsample_indices(&points, voxel).unwrap();
        assert!(base.len() < points.len());
        for rotation in octahedral_rotations() {
            assert_eq!(
                voxel_subsample_indices(&rotate(&points, &rotation), voxel).unwrap(),
                base
            );
        }
    }
}
