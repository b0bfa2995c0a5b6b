"""Open3D 0.20 peer for se3et's normals + FPFH.

Two modes:
  golden OUT.json   write a small golden case (points, Open3D normals, Open3D FPFH) cut from data/demo/ref.npy
  bench  CLOUD.npy  time Open3D estimate_normals + compute_fpfh_feature on a cloud (the same settings as
                    `cargo bench -p se3et-registration --bench fpfh`), print one JSON line of timings (ms)

Settings (the Open3D global-registration tutorial at a 5 cm voxel): normals KDTreeSearchParamHybrid(0.1, 30)
oriented towards the origin, FPFH KDTreeSearchParamHybrid(0.25, 100).
Run with /root/venv-o3d/bin/python (open3d 0.20.0, numpy).
"""

import json
import sys
import time

import numpy as np
import open3d as o3d

NORMAL = o3d.geometry.KDTreeSearchParamHybrid(radius=0.1, max_nn=30)
FEATURE = o3d.geometry.KDTreeSearchParamHybrid(radius=0.25, max_nn=100)


def make_cloud(points):
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(points.astype(np.float64))
    return pcd


def golden(out_path, demo_path):
    points = np.load(demo_path).astype(np.float32)
    pcd = make_cloud(points).voxel_down_sample(0.05)
    down = np.asarray(pcd.points).astype(np.float32)
    # A ball of 0.45 m around the cloud point nearest the median: a few hundred points, some on its rim.
    median = np.median(down, axis=0)
    centre = down[np.argmin(np.linalg.norm(down - median, axis=1))]
    keep = np.linalg.norm(down - centre, axis=1) < 0.45
    small = down[keep]
    pcd = make_cloud(small)
    pcd.estimate_normals(NORMAL)
    pcd.orient_normals_towards_camera_location()
    # Round the normals to f32 so that both implementations see bit-identical inputs.
    normals = np.asarray(pcd.normals).astype(np.float32)
    pcd.normals = o3d.utility.Vector3dVector(normals.astype(np.float64))
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(pcd, FEATURE).data.T
    case = {
        "provenance": "crates/registration/benches/peers/open3d_fpfh.py golden, open3d "
        + o3d.__version__
        + ", from data/demo/ref.npy: voxel_down_sample(0.05), ball of 0.45 m around the point nearest the median",
        "normal_search": {"radius_m": 0.1, "max_nn": 30},
        "feature_search": {"radius_m": 0.25, "max_nn": 100},
        "points": small.tolist(),
        "normals": normals.tolist(),
        "fpfh": [[float("%.7g" % v) for v in row] for row in fpfh],
    }
    with open(out_path, "w") as f:
        json.dump(case, f, separators=(",", ":"))
    print(f"wrote {out_path}: {len(small)} points")


def bench(cloud_path, repeats=10):
    points = np.load(cloud_path).astype(np.float32)
    normals_ms, fpfh_ms = [], []
    for _ in range(repeats):
        pcd = make_cloud(points)
        t0 = time.perf_counter()
        pcd.estimate_normals(NORMAL)
        pcd.orient_normals_towards_camera_location()
        t1 = time.perf_counter()
        o3d.pipelines.registration.compute_fpfh_feature(pcd, FEATURE)
        t2 = time.perf_counter()
        normals_ms.append((t1 - t0) * 1e3)
        fpfh_ms.append((t2 - t1) * 1e3)
    print(json.dumps({"points": len(points), "normals_ms_median": float(np.median(normals_ms)),
                      "fpfh_ms_median": float(np.median(fpfh_ms)), "repeats": repeats}))


if __name__ == "__main__":
    if sys.argv[1] == "golden":
        golden(sys.argv[2], sys.argv[3] if len(sys.argv) > 3 else "data/demo/ref.npy")
    elif sys.argv[1] == "bench":
        bench(sys.argv[2])
    else:
        sys.exit(__doc__)
