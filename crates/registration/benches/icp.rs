//! ICP point-to-point and point-to-plane on the demo pair near the ground truth, ours against
//! Open3D 0.20 in the same run.
//!
//! Input: data/demo/{src,ref}.npy (15,953 / 18,977 points), init = GT · (rotation vector
//! (0.02, 0.01, −0.02) rad, translation (3, 0, −2) cm), max correspondence distance 0.05 m, 30
//! iterations, relative fitness/RMSE 1e-6. Point-to-plane uses ref normals from
//! `normals::estimate_normals` (hybrid 0.1 m / 30), written to .npy so both sides use the same.
//!
//! `cargo bench -p se3et-registration --bench icp`. Criterion measures ours; then, only under
//! `cargo bench`, a comparison gives medians of 10 runs of ours and of the Open3D peer
//! (`benches/peers/open3d_ransac_icp.py icp`, `SE3ET_OPEN3D_PYTHON`, default
//! `/root/venv-o3d/bin/python`), their ratio, success (RRE < 15°, RTE < 0.3 m against the GT)
//! and the difference between the two results. `SE3ET_BENCH_SKIP_PEER=1` skips the peer.

mod common;

use common::{demo_gt, demo_points, median, open3d_python, workspace_root, write_npy};

use std::hint::black_box;
use std::process::Command;
use std::time::Instant;

use criterion::Criterion;
use nalgebra::{Isometry3, Matrix4, Translation3, UnitQuaternion, Vector3};
use se3et_registration::icp::{Icp, IcpConfig, IcpMethod, IcpResult};
use se3et_registration::metrics::{rre_deg, rte_m};
use se3et_registration::normals::{NeighborSearch, NormalConfig, estimate_normals};

const REPEATS: usize = 10;

struct Input {
    src: Vec<[f32; 3]>,
    ref_: Vec<[f32; 3]>,
    ref_normals: Vec<[f32; 3]>,
    gt: Isometry3<f64>,
    init: Isometry3<f64>,
}

fn build_input() -> Input {
    let ref_ = demo_points("ref.npy");
    let normals = NormalConfig {
        search: NeighborSearch::Hybrid {
            radius_m: 0.1,
            max_nn: 30,
        },
        ..NormalConfig::default()
    };
    let gt = demo_gt();
    let perturbation = Isometry3::from_parts(
        Translation3::new(0.03, 0.0, -0.02),
        UnitQuaternion::from_scaled_axis(Vector3::new(0.02, 0.01, -0.02)),
    );
    Input {
        src: demo_points("src.npy"),
        ref_normals: estimate_normals(&ref_, &normals).unwrap(),
        ref_,
        gt,
        init: gt * perturbation,
    }
}

fn icp(method: IcpMethod) -> Icp {
    Icp::new(IcpConfig {
        method,
        ..IcpConfig::default()
    })
    .unwrap()
}

fn run_ours(method: IcpMethod, input: &Input) -> IcpResult {
    icp(method)
        .run(
            &input.src,
            &input.ref_,
            Some(&input.ref_normals),
            &input.init,
        )
        .unwrap()
}

fn main() {
    let input = build_input();
    let mut c = Criterion::default().configure_from_args();
    {
        let mut group = c.benchmark_group("icp_demo_pair_near_gt");
        group.sample_size(20);
        for (name, method) in [
            ("point_to_point", IcpMethod::PointToPoint),
            ("point_to_plane", IcpMethod::PointToPlane),
        ] {
            group.bench_function(name, |b| b.iter(|| black_box(run_ours(method, &input))));
        }
        group.finish();
    }
    c.final_summary();
    if std::env::args().any(|a| a == "--bench") {
        compare_with_open3d(&input);
    }
}

fn compare_with_open3d(input: &Input) {
    let Some(python) = open3d_python() else {
        return;
    };
    let dir = std::env::temp_dir().join("se3et-bench-icp");
    std::fs::create_dir_all(&dir).unwrap();
    let paths = [
        dir.join("src.npy"),
        dir.join("ref.npy"),
        dir.join("ref_normals.npy"),
    ];
    write_npy(&paths[0], &input.src);
    write_npy(&paths[1], &input.ref_);
    write_npy(&paths[2], &input.ref_normals);
    let init_path = dir.join("init.txt");
    let m = input.init.to_homogeneous();
    let init_text: String = (0..4)
        .map(|r| format!("{} {} {} {}\n", m[(r, 0)], m[(r, 1)], m[(r, 2)], m[(r, 3)]))
        .collect();
    std::fs::write(&init_path, init_text).unwrap();
    let script = workspace_root().join("crates/registration/benches/peers/open3d_ransac_icp.py");
    eprintln!(
        "\nICP on the demo pair near the GT, input in {}; {} rayon threads",
        dir.display(),
        rayon::current_num_threads()
    );
    for (name, method) in [
        ("point_to_point", IcpMethod::PointToPoint),
        ("point_to_plane", IcpMethod::PointToPlane),
    ] {
        let mut seconds = Vec::new();
        let mut ours = None;
        for _ in 0..REPEATS {
            let start = Instant::now();
            ours = Some(run_ours(method, input));
            seconds.push(start.elapsed().as_secs_f64());
        }
        let (ours_s, ours) = (median(seconds), ours.unwrap());
        eprintln!(
            "  {name}: ours {ours_s:.4} s (median of {REPEATS}), {} iterations, fitness {:.4}, RMSE {:.5}, RRE {:.3} deg, RTE {:.4} m",
            ours.num_iterations,
            ours.fitness,
            ours.inlier_rmse,
            rre_deg(&ours.ref_from_src, &input.gt),
            rte_m(&ours.ref_from_src, &input.gt),
        );
        let out = Command::new(&python)
            .arg(&script)
            .args(["icp", "--src"])
            .arg(&paths[0])
            .arg("--ref")
            .arg(&paths[1])
            .arg("--ref-normals")
            .arg(&paths[2])
            .arg("--init")
            .arg(&init_path)
            .args([
                "--method",
                name,
                "--max-distance",
                "0.05",
                "--max-iterations",
                "30",
            ])
            .args(["--repeat", &REPEATS.to_string()])
            .output();
        let parsed = out.ok().filter(|o| o.status.success()).and_then(|o| {
            let v: serde_json::Value = serde_json::from_slice(&o.stdout).ok()?;
            let seconds: Vec<f64> = v["seconds"]
                .as_array()?
                .iter()
                .filter_map(|s| s.as_f64())
                .collect();
            let rows: Vec<f64> = v["ref_from_src"]
                .as_array()?
                .iter()
                .flat_map(|r| {
                    r.as_array()
                        .into_iter()
                        .flatten()
                        .filter_map(|x| x.as_f64())
                })
                .collect();
            let t =
                se3et_geometry::se3::isometry_from_matrix(&Matrix4::from_row_slice(&rows)).ok()?;
            Some((
                median(seconds),
                t,
                v["fitness"].as_f64()?,
                v["inlier_rmse"].as_f64()?,
            ))
        });
        match parsed {
            Some((peer_s, t, fitness, rmse)) => {
                let ok =
                    |x: &Isometry3<f64>| rre_deg(x, &input.gt) < 15.0 && rte_m(x, &input.gt) < 0.3;
                eprintln!(
                    "  {name}: Open3D {peer_s:.4} s (median of {REPEATS}), fitness {fitness:.4}, RMSE {rmse:.5}, RRE {:.3} deg, RTE {:.4} m; success ours {} / Open3D {}; ours vs Open3D: {:.2e} deg, {:.2e} m; Open3D / ours = {:.2}x",
                    rre_deg(&t, &input.gt),
                    rte_m(&t, &input.gt),
                    ok(&ours.ref_from_src),
                    ok(&t),
                    rre_deg(&ours.ref_from_src, &t),
                    rte_m(&ours.ref_from_src, &t),
                    peer_s / ours_s,
                );
            }
            None => eprintln!("  {name}: Open3D peer gave no result"),
        }
    }
}
