//! Normals and FPFH against Open3D 0.20 on a small real cloud (golden data in tests/data, made by
//! benches/peers/open3d_fpfh.py; provenance in tests/data/README.md).

use se3et_registration::fpfh::{FPFH_DIM, FpfhConfig, compute_fpfh};
use se3et_registration::normals::{NeighborSearch, NormalConfig, estimate_normals};

#[derive(serde::Deserialize)]
struct Golden {
    points: Vec<[f32; 3]>,
    normals: Vec<[f32; 3]>,
    fpfh: Vec<Vec<f64>>,
}

fn golden() -> Golden {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/fpfh_open3d_golden.json"
    );
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn fpfh_matches_open3d_on_the_golden_cloud_given_the_same_normals() {
    let g = golden();
    let config = FpfhConfig {
        search: NeighborSearch::Hybrid {
            radius_m: 0.25,
            max_nn: 100,
        },
    };
    let ours = compute_fpfh(&g.points, &g.normals, &config).unwrap();
    assert_eq!(ours.len(), g.fpfh.len());
    let mut max_err = 0.0f64;
    for (i, (a, b)) in ours.iter().zip(&g.fpfh).enumerate() {
        assert_eq!(b.len(), FPFH_DIM);
        for k in 0..FPFH_DIM {
            let err = (f64::from(a[k]) - b[k]).abs();
            max_err = max_err.max(err);
            // Values are up to ~200; f32 storage and the 7-digit golden give ~1e-6 relative.
            assert!(
                err < 1e-4 * (1.0 + b[k].abs()),
                "point {i} bin {k}: {} vs {}",
                a[k],
                b[k]
            );
        }
    }
    eprintln!(
        "max |ours - open3d| over {} descriptors: {max_err:.2e}",
        ours.len()
    );
}

#[test]
fn normals_match_open3d_oriented_towards_the_origin_on_the_golden_cloud() {
    let g = golden();
    let config = NormalConfig {
        search: NeighborSearch::Hybrid {
            radius_m: 0.1,
            max_nn: 30,
        },
        ..NormalConfig::default()
    };
    let ours = estimate_normals(&g.points, &config).unwrap();
    let mut worst = 1.0f32;
    for (a, b) in ours.iter().zip(&g.normals) {
        let dot = a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
        worst = worst.min(dot);
    }
    // The same eigenvector (Open3D's analytic 3x3 solver, nalgebra's iterative one) and sign.
    assert!(worst > 0.9999, "worst dot {worst}");
}
