"""Open3D 0.20 peer for the RANSAC and ICP benchmarks of se3et-registration.

Runs the same inputs with the same settings as crates/registration/benches/{ransac,icp}.rs and
prints one JSON object on stdout: the wall-clock seconds of every repetition of the Open3D call
alone (file loading excluded), and the result (4x4 ref_from_src, fitness, inlier RMSE).

    python open3d_ransac_icp.py ransac --src S.npy --ref R.npy --threshold 0.05 --ransac-n 3 \
        --max-iterations 50000 --confidence 1.0 --seed 0 --repeat 1
    python open3d_ransac_icp.py icp --src S.npy --ref R.npy [--ref-normals N.npy] --init T.txt \
        --method point_to_point|point_to_plane --max-distance 0.05 --max-iterations 30 --repeat 5

RANSAC is the reference's call (reference §5 item 6): identity correspondences between the two
paired arrays, `TransformationEstimationPointToPoint(False)`, no checkers,
`RANSACConvergenceCriteria(max_iterations, confidence)`; confidence 1.0 runs every iteration.
"""

import argparse
import json
import time

import numpy as np
import open3d as o3d

reg = o3d.pipelines.registration


def cloud(points, normals=None):
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(normals.astype(np.float64))
    return pcd


def run_ransac(args):
    src = np.load(args.src)
    ref = np.load(args.ref)
    assert src.shape == ref.shape and src.shape[1] == 3
    src_pcd, ref_pcd = cloud(src), cloud(ref)
    n = src.shape[0]
    corres = o3d.utility.Vector2iVector(np.stack([np.arange(n), np.arange(n)], axis=1).astype(np.int32))
    o3d.utility.random.seed(args.seed)
    seconds = []
    result = None
    for _ in range(args.repeat):
        start = time.perf_counter()
        result = reg.registration_ransac_based_on_correspondence(
            src_pcd,
            ref_pcd,
            corres,
            args.threshold,
            reg.TransformationEstimationPointToPoint(False),
            args.ransac_n,
            [],
            reg.RANSACConvergenceCriteria(args.max_iterations, args.confidence),
        )
        seconds.append(time.perf_counter() - start)
    return seconds, result


def run_icp(args):
    src = np.load(args.src)
    ref = np.load(args.ref)
    normals = np.load(args.ref_normals) if args.ref_normals else None
    init = np.loadtxt(args.init).reshape(4, 4)
    src_pcd, ref_pcd = cloud(src), cloud(ref, normals)
    if args.method == "point_to_plane":
        estimation = reg.TransformationEstimationPointToPlane()
    else:
        estimation = reg.TransformationEstimationPointToPoint(False)
    criteria = reg.ICPConvergenceCriteria(1e-6, 1e-6, args.max_iterations)
    seconds = []
    result = None
    for _ in range(args.repeat):
        start = time.perf_counter()
        result = reg.registration_icp(src_pcd, ref_pcd, args.max_distance, init, estimation, criteria)
        seconds.append(time.perf_counter() - start)
    return seconds, result


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("ransac")
    r.add_argument("--src", required=True)
    r.add_argument("--ref", required=True)
    r.add_argument("--threshold", type=float, required=True)
    r.add_argument("--ransac-n", type=int, required=True)
    r.add_argument("--max-iterations", type=int, required=True)
    r.add_argument("--confidence", type=float, required=True)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--repeat", type=int, default=1)
    i = sub.add_parser("icp")
    i.add_argument("--src", required=True)
    i.add_argument("--ref", required=True)
    i.add_argument("--ref-normals")
    i.add_argument("--init", required=True)
    i.add_argument("--method", choices=["point_to_point", "point_to_plane"], required=True)
    i.add_argument("--max-distance", type=float, required=True)
    i.add_argument("--max-iterations", type=int, required=True)
    i.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()

    seconds, result = run_ransac(args) if args.command == "ransac" else run_icp(args)
    print(
        json.dumps(
            {
                "open3d_version": o3d.__version__,
                "seconds": seconds,
                "ref_from_src": np.asarray(result.transformation).tolist(),
                "fitness": result.fitness,
                "inlier_rmse": result.inlier_rmse,
            }
        )
    )


if __name__ == "__main__":
    main()
