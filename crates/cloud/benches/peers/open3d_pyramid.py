"""Open3D 0.20 peer of benches/pyramid.rs on the same demo pair (data/demo/{ref,src}.npy).

Times, as medians over repeats (milliseconds):
- voxel_down_sample at 0.025 and 0.05 m on both clouds (Open3D keeps the voxel centroid);
- stage-0 radius search (r = 0.0625 m, at most 38 neighbours, nearest first) on both clouds, with the
  legacy KDTreeFlann (one Python call per query) and with the tensor NearestNeighborSearch
  (hybrid_search, batched in C++);
- the whole 3DMatch stack-mode pyramid (4 stages, voxel 0.025 doubling, radius 0.0625 doubling,
  limits [38, 36, 36, 38], last stage capped at 2000 points per cloud): per-stage voxel_down_sample
  per cloud, then every neighbors / subsampling / upsampling table per cloud, with both search
  back-ends. Open3D has no "nearest point to the centroid" mode, so the stages use centroids.

Usage: /root/venv-o3d/bin/python crates/cloud/benches/peers/open3d_pyramid.py [--repeats N]
"""

import argparse
import pathlib
import statistics
import time

import numpy as np
import open3d as o3d
import open3d.core as o3c

DEMO = pathlib.Path(__file__).resolve().parents[4] / "data" / "demo"
VOXEL = 0.025
RADIUS = 0.0625
LIMITS = [38, 36, 36, 38]
NUM_STAGES = 4
LAST_STAGE_CAP = 2000


def to_pcd(points):
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(points.astype(np.float64))
    return pcd


def stage_points(ref, src):
    """Per-stage (ref, src) float32 arrays: stage 0 is the input, then voxel_down_sample per cloud."""
    stages = [(ref, src)]
    for i in range(1, NUM_STAGES):
        v = VOXEL * 2**i
        r, s = (
            np.asarray(to_pcd(c).voxel_down_sample(v).points, dtype=np.float32) for c in stages[-1]
        )
        stages.append((r, s))
    r, s = stages[-1]
    stages[-1] = (r[:LAST_STAGE_CAP], s[:LAST_STAGE_CAP])
    return stages


def legacy_search(support, queries, radius, limit):
    tree = o3d.geometry.KDTreeFlann(to_pcd(support))
    q64 = queries.astype(np.float64)
    return [np.asarray(tree.search_hybrid_vector_3d(q, radius, limit)[1]) for q in q64]


def tensor_index(support, radius):
    nns = o3c.nns.NearestNeighborSearch(o3c.Tensor(support))
    nns.hybrid_index(radius)
    return nns


def tensor_search(nns, queries, radius, limit):
    indices, _, counts = nns.hybrid_search(o3c.Tensor(queries), radius, limit)
    return indices.numpy(), counts.numpy()


def pyramid_legacy(ref, src):
    stages = stage_points(ref, src)
    tables = []
    for i in range(NUM_STAGES):
        r = RADIUS * 2**i
        for c in range(2):
            tables.append(legacy_search(stages[i][c], stages[i][c], r, LIMITS[i]))
            if i + 1 < NUM_STAGES:
                tables.append(legacy_search(stages[i][c], stages[i + 1][c], r, LIMITS[i]))
                tables.append(legacy_search(stages[i + 1][c], stages[i][c], 2 * r, LIMITS[i + 1]))
    return tables


def pyramid_tensor(ref, src):
    stages = stage_points(ref, src)
    # The index of stage i (radius r_i) serves neighbors[i], subsampling[i] and upsampling[i - 1].
    index = [[tensor_index(stages[i][c], RADIUS * 2**i) for c in range(2)] for i in range(NUM_STAGES)]
    tables = []
    for i in range(NUM_STAGES):
        r = RADIUS * 2**i
        for c in range(2):
            tables.append(tensor_search(index[i][c], stages[i][c], r, LIMITS[i]))
            if i + 1 < NUM_STAGES:
                tables.append(tensor_search(index[i][c], stages[i + 1][c], r, LIMITS[i]))
                tables.append(tensor_search(index[i + 1][c], stages[i][c], 2 * r, LIMITS[i + 1]))
    return tables


def median_ms(fn, repeats):
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=10)
    args = parser.parse_args()
    ref = np.load(DEMO / "ref.npy").astype(np.float32)
    src = np.load(DEMO / "src.npy").astype(np.float32)
    ref_pcd, src_pcd = to_pcd(ref), to_pcd(src)
    n = args.repeats
    results = {
        "voxel_down_sample_0.025": median_ms(
            lambda: (ref_pcd.voxel_down_sample(0.025), src_pcd.voxel_down_sample(0.025)), n
        ),
        "voxel_down_sample_0.05": median_ms(
            lambda: (ref_pcd.voxel_down_sample(0.05), src_pcd.voxel_down_sample(0.05)), n
        ),
        "radius_stage0_legacy_kdtreeflann": median_ms(
            lambda: [legacy_search(c, c, RADIUS, LIMITS[0]) for c in (ref, src)], max(1, n // 5)
        ),
        "radius_stage0_tensor_nns": median_ms(
            lambda: [tensor_search(tensor_index(c, RADIUS), c, RADIUS, LIMITS[0]) for c in (ref, src)], n
        ),
        "pyramid_3dmatch_legacy_kdtreeflann": median_ms(lambda: pyramid_legacy(ref, src), max(1, n // 5)),
        "pyramid_3dmatch_tensor_nns": median_ms(lambda: pyramid_tensor(ref, src), n),
    }
    stages = stage_points(ref, src)
    print(f"open3d {o3d.__version__}; demo pair {len(ref)} + {len(src)} points; "
          f"stage sizes {[len(r) + len(s) for r, s in stages]}; threads: Open3D default")
    for name, ms in results.items():
        print(f"{name:40s} {ms:10.3f} ms")


if __name__ == "__main__":
    main()
