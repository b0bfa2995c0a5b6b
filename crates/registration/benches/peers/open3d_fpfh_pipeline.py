"""Open3D 0.20 peer of se3et's FPFH pipeline, on exactly the trials `se3et eval` ran.

Usage (from the workspace root, after `se3et eval ... --output OUT`):
  /root/venv-o3d/bin/python crates/registration/benches/peers/open3d_fpfh_pipeline.py \
      OUT/pairs.json FRAGMENTS_ROOT [OUT_DIR] [--ours OTHER/pairs.json ...]

For every trial of pairs.json it rotates the fragments exactly as se3et did (the ref_rotation and
src_rotation stored per trial), then runs the Open3D global-registration tutorial with se3et's
default settings:
  voxel_down_sample(0.05); estimate_normals(KDTreeSearchParamHybrid(0.1, 30)) oriented towards the
  origin; compute_fpfh_feature(KDTreeSearchParamHybrid(0.25, 100));
  registration_ransac_based_on_feature_matching(mutual_filter=True, distance 0.075,
  TransformationEstimationPointToPoint(False), ransac_n=3,
  [CorrespondenceCheckerBasedOnEdgeLength(0.9), CorrespondenceCheckerBasedOnDistance(0.075)],
  RANSACConvergenceCriteria(100000, 0.999)), seeded per trial (o3d.utility.random.seed).
A trial succeeds when RRE < 15 deg and RTE < 0.3 m against the trial's ground truth; where the
trial carries its pair's gt.info matrix (`se3et eval --gt-info`), the covariance error and the
gt.info RR are computed as se3et's `metrics::covariance_error` does.
Writes OUT_DIR/open3d_pairs.csv and prints a Markdown comparison with the se3et results given.
"""

import argparse
import csv
import json
import os
import time

import numpy as np
import open3d as o3d

VOXEL = 0.05
DISTANCE = 1.5 * VOXEL
reg = o3d.pipelines.registration


def load(root, scene, idx):
    for ext in ("npy", "ply", "pcd"):
        path = os.path.join(root, scene, f"cloud_bin_{idx}.{ext}")
        if os.path.isfile(path):
            if ext == "npy":
                return np.load(path)[:, :3].astype(np.float32)
            return np.asarray(o3d.io.read_point_cloud(path).points, dtype=np.float32)
    raise FileNotFoundError(f"{root}/{scene}/cloud_bin_{idx}")


def prepare(points):
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    down = pcd.voxel_down_sample(VOXEL)
    down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * VOXEL, max_nn=30))
    down.orient_normals_towards_camera_location()
    fpfh = reg.compute_fpfh_feature(down, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * VOXEL, max_nn=100))
    return down, fpfh


def rre_rte(est, gt):
    cos = (np.trace(est[:3, :3].T @ gt[:3, :3]) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))), float(np.linalg.norm(gt[:3, 3] - est[:3, 3]))


def covariance_error(est, gt, information):
    """3DMatch pose error: dT = gt^-1 est, er = [dt, q_xyz] (w >= 0), er' S er / S[0, 0]."""
    delta = np.linalg.inv(gt) @ est
    u, _, vt = np.linalg.svd(delta[:3, :3])
    rot = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    w = np.sqrt(max(0.0, 1.0 + np.trace(rot))) / 2.0
    if w > 1e-6:
        xyz = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]]) / (4.0 * w)
    else:
        # A half turn: the axis from the largest diagonal entry.
        k = int(np.argmax(np.diag(rot)))
        xyz = np.zeros(3)
        xyz[k] = np.sqrt(max(0.0, 1.0 + 2.0 * rot[k, k] - np.trace(rot))) / 2.0
        for j in range(3):
            if j != k:
                xyz[j] = (rot[j, k] + rot[k, j]) / (4.0 * xyz[k])
    er = np.concatenate([delta[:3, 3], xyz])
    return float(er @ information @ er / information[0, 0])


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("trials")
    parser.add_argument("fragments")
    parser.add_argument("out_dir", nargs="?", default=None)
    parser.add_argument("--ours", action="append", default=[], help="more se3et pairs.json to compare (label=path)")
    args = parser.parse_args()
    trials = json.load(open(args.trials))
    out_dir = args.out_dir or os.path.dirname(os.path.abspath(args.trials))
    cache = {}
    rows = []
    for t in trials:
        key = (t["scene"], t["ref_id"], t["src_id"])
        if key not in cache:
            cache[key] = (load(args.fragments, t["scene"], t["ref_id"]), load(args.fragments, t["scene"], t["src_id"]))
        ref_pts, src_pts = cache[key]
        ref_rot = np.array(t["ref_rotation"], dtype=np.float64)
        src_rot = np.array(t["src_rotation"], dtype=np.float64)
        gt = np.array(t["gt_ref_from_src"], dtype=np.float64)
        ref_moved = (ref_pts.astype(np.float64) @ ref_rot.T).astype(np.float32)
        src_moved = (src_pts.astype(np.float64) @ src_rot.T).astype(np.float32)
        o3d.utility.random.seed(int(t["seed"]) % (2**31))
        start = time.perf_counter()
        ref_down, ref_fpfh = prepare(ref_moved)
        src_down, src_fpfh = prepare(src_moved)
        result = reg.registration_ransac_based_on_feature_matching(
            src_down, ref_down, src_fpfh, ref_fpfh, True, DISTANCE,
            reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(DISTANCE)],
            reg.RANSACConvergenceCriteria(100000, 0.999))
        ms = (time.perf_counter() - start) * 1e3
        rre, rte = rre_rte(np.asarray(result.transformation), gt)
        info = t.get("information")
        cov = None if info is None else covariance_error(np.asarray(result.transformation), gt, np.array(info))
        rows.append({"scene": t["scene"], "ref_id": t["ref_id"], "src_id": t["src_id"], "trial": t["trial"],
                     "benchmark": t["benchmark"], "success": rre < 15.0 and rte < 0.3, "rre_deg": rre, "rte_m": rte,
                     "covariance_error": cov, "fitness": result.fitness, "time_ms": ms})
    with open(os.path.join(out_dir, "open3d_pairs.csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
        writer.writeheader()
        writer.writerows(rows)

    columns = [("se3et", trials)]
    for spec in args.ours:
        label, path = spec.split("=", 1)
        columns.append((label, json.load(open(path))))
    success = {name: {(r["scene"], r["ref_id"], r["src_id"], r["trial"]): r["success"] for r in recs}
               for name, recs in columns}
    success["open3d"] = {(r["scene"], r["ref_id"], r["src_id"], r["trial"]): r["success"] for r in rows}
    times = {name: [r["time_ms"] for r in recs if r["time_ms"] is not None] for name, recs in columns}
    times["open3d"] = [r["time_ms"] for r in rows]
    names = [n for n, _ in columns] + ["open3d"]
    num_trials = 1 + max(r["trial"] for r in rows)
    print(f"open3d {o3d.__version__}, {len(rows)} trials ({len(cache)} pairs x {num_trials})\n")
    print("| pair | benchmark | " + " | ".join(names) + " |")
    print("| --- | --- | " + " | ".join("---" for _ in names) + " |")
    for (scene, ref_id, src_id) in cache:
        bench = next(r["benchmark"] for r in rows if (r["scene"], r["ref_id"], r["src_id"]) == (scene, ref_id, src_id))
        cells = []
        for n in names:
            hits = sum(success[n].get((scene, ref_id, src_id, k), False) for k in range(num_trials))
            cells.append(f"{hits}/{num_trials}")
        print(f"| {ref_id}-{src_id} | {bench} | " + " | ".join(cells) + " |")
    totals = [f"**{sum(success[n].values())}/{len(rows)}**" for n in names]
    print("| **total** | | " + " | ".join(totals) + " |")
    print("| median time ms | | " + " | ".join(f"{np.median(times[n]):.0f}" for n in names) + " |")
    print_protocols(rows)


def print_protocols(rows):
    """Open3D's successes per benchmark list and protocol (trial 0 as given, the others rotated),
    the gt.info RR (non-consecutive pairs, covariance error < 0.2^2) where every trial has its
    matrix, and the mean RRE / RTE of the successes, as the blocks of `se3et eval`."""
    print("\n| Open3D: list / protocol | success | RR % (gt.info) | mean RRE deg / RTE m of successes | median ms |")
    print("| --- | --- | --- | --- | --- |")
    for bench in sorted({r["benchmark"] for r in rows}):
        for protocol, keep in (("original", lambda t: t == 0), ("rotated", lambda t: t > 0)):
            sel = [r for r in rows if r["benchmark"] == bench and keep(r["trial"])]
            if not sel:
                continue
            ok = [r for r in sel if r["success"]]
            errors = (f"{np.mean([r['rre_deg'] for r in ok]):.2f} / {np.mean([r['rte_m'] for r in ok]):.3f}"
                      if ok else "-")
            median = np.median([r["time_ms"] for r in sel])
            counted = [r for r in sel if r["src_id"] > r["ref_id"] + 1]
            rr = (f"{100.0 * np.mean([r['covariance_error'] < 0.04 for r in counted]):.1f}"
                  if counted and all(r["covariance_error"] is not None for r in sel) else "-")
            print(f"| {bench} / {protocol} | {len(ok)}/{len(sel)} | {rr} | {errors} | {median:.0f} |")


if __name__ == "__main__":
    main()
