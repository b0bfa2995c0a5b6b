"""se3et.register against Open3D's Python FPFH + RANSAC pipeline on the same pairs, same process.

Usage (from the workspace root, with se3et and open3d installed in one environment):
  python python/benches/compare_open3d.py [SAMPLES_DIR] [--rotations N]
SAMPLES_DIR defaults to ../shared/data/3dmatch_test_samples (pairs.csv + fragments/). Every pair
runs as given and at N seeded uniform random rotations of src (default 2); both pipelines get the
same arrays. Open3D uses the settings of crates/registration/benches/peers/open3d_fpfh_pipeline.py
(the Open3D global-registration tutorial at voxel 0.05 m, RANSAC 100,000 iterations, confidence
0.999, seeded per trial), se3et its defaults (voxel 0.05 m, same RANSAC budget, then ICP) and the
same without ICP. Success: RRE < 15 deg and RTE < 0.3 m. Prints a Markdown table.
"""

import argparse
import os
import sys
import time

import numpy as np
import open3d as o3d

import se3et

# The Open3D pipeline of the Rust peer comparison, reused as it is.
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "crates", "registration",
                                "benches", "peers"))
from open3d_fpfh_pipeline import DISTANCE, prepare, reg  # noqa: E402


def open3d_register(ref, src, seed):
    o3d.utility.random.seed(seed % (2**31))
    ref_down, ref_fpfh = prepare(ref)
    src_down, src_fpfh = prepare(src)
    result = reg.registration_ransac_based_on_feature_matching(
        src_down, ref_down, src_fpfh, ref_fpfh, True, DISTANCE,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(DISTANCE)],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    return np.asarray(result.transformation)


def random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q @ np.diag(np.sign(np.diag(r)))
    return q if np.linalg.det(q) > 0 else -q


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("samples", nargs="?", default=os.path.join("..", "shared", "data", "3dmatch_test_samples"))
    parser.add_argument("--rotations", type=int, default=2)
    args = parser.parse_args()
    pairs = se3et.read_pairs(os.path.join(args.samples, "pairs.csv"))
    fragments = os.path.join(args.samples, "fragments")
    methods = {
        "se3et.register (ICP)": lambda r, s, seed: se3et.register(r, s, seed=seed).ref_from_src,
        "se3et.register (no ICP)": lambda r, s, seed: se3et.register(r, s, seed=seed, icp_refine=False).ref_from_src,
        f"open3d {o3d.__version__}": open3d_register,
    }
    stats = {name: {"success": 0, "times": []} for name in methods}
    trials = 0
    for pair in pairs:
        scene = pair["scene"]
        ref = se3et.read_cloud(os.path.join(fragments, scene, f"cloud_bin_{pair['ref_id']}.npy"))
        src0 = se3et.read_cloud(os.path.join(fragments, scene, f"cloud_bin_{pair['src_id']}.npy"))
        gt0 = np.array(pair["gt_ref_from_src"])
        rng = np.random.default_rng(pair["ref_id"] * 1000 + pair["src_id"])
        for trial in range(1 + args.rotations):
            rot = np.eye(3) if trial == 0 else random_rotation(rng)
            src = (src0.astype(np.float64) @ rot.T).astype(np.float32)
            rot4 = np.eye(4)
            rot4[:3, :3] = rot
            gt = gt0 @ np.linalg.inv(rot4)
            seed = pair["ref_id"] * 7919 + pair["src_id"] * 104729 + trial
            trials += 1
            for name, run in methods.items():
                start = time.perf_counter()
                est = run(ref, src, seed)
                stats[name]["times"].append((time.perf_counter() - start) * 1e3)
                rre, rte = se3et.rre_rte(est, gt)
                stats[name]["success"] += rre < 15.0 and rte < 0.3
    print(f"{len(pairs)} pairs x {1 + args.rotations} trials = {trials}, {se3et.get_num_threads()} threads\n")
    print("| pipeline | successes | median ms | mean ms |")
    print("| --- | --- | --- | --- |")
    for name, s in stats.items():
        print(f"| {name} | {s['success']}/{trials} | {np.median(s['times']):.0f} | {np.mean(s['times']):.0f} |")


if __name__ == "__main__":
    main()
