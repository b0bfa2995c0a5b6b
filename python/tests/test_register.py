"""se3et.register and the cloud helpers against their second answers: the ground truth of the
demo pair, the CLI's JSON on the same pair, and the same input in other dtypes and layouts."""

import logging

import numpy as np
import pytest

import se3et
from conftest import DEMO, read_json, run_cli


def test_demo_pair_registers_close_to_its_ground_truth(demo, demo_result):
    _, _, gt = demo
    rre, rte = se3et.rre_rte(demo_result.ref_from_src, gt)
    assert rre < 2.0 and rte < 0.1, (rre, rte)
    assert demo_result.reliable
    assert demo_result.ref_from_src.shape == (4, 4) and demo_result.ref_from_src.dtype == np.float64
    np.testing.assert_allclose(demo_result.ref_from_src[3], [0, 0, 0, 1])
    ref_corr, src_corr = demo_result.correspondences
    assert ref_corr.shape == src_corr.shape == (demo_result.num_correspondences, 3)
    assert 0.0 < demo_result.inlier_ratio <= 1.0 and 0.0 < demo_result.fitness <= 1.0
    assert "total" in demo_result.timings_ms
    assert isinstance(demo_result.warnings, list)


def test_to_dict_matches_the_cli_json(demo_result, tmp_path):
    out = tmp_path / "cli.json"
    run_cli("register", DEMO / "ref.npy", DEMO / "src.npy", "--method", "fpfh", "--seed", "0", "--json", out)
    cli = read_json(out)
    ours = demo_result.to_dict()
    assert set(ours) == set(cli) - {"ref", "src"}
    np.testing.assert_array_equal(np.array(ours["ref_from_src"]), np.array(cli["ref_from_src"]))
    np.testing.assert_array_equal(demo_result.ref_from_src, np.array(cli["ref_from_src"]))
    for key in ("method", "num_correspondences", "inlier_ratio", "fitness", "reliable", "warnings"):
        assert ours[key] == cli[key], key


def test_dtype_layout_path_and_open3d_like_inputs_give_the_same_estimate(demo, demo_result):
    ref, src, _ = demo
    expected = demo_result.ref_from_src

    class FakeOpen3dCloud:  # Open3D's PointCloud exposes its points as `.points`
        def __init__(self, points):
            self.points = [tuple(p) for p in points.astype(np.float64)]

    variants = {
        "float64": (ref.astype(np.float64), src.astype(np.float64)),
        "fortran": (np.asfortranarray(ref), np.asfortranarray(src)),
        "strided": (np.repeat(ref, 2, axis=0)[::2], src),
        "paths": (str(DEMO / "ref.npy"), DEMO / "src.npy"),
        "open3d-like": (FakeOpen3dCloud(ref), FakeOpen3dCloud(src)),
    }
    wide = np.hstack([ref, np.zeros_like(ref)])  # a non-contiguous (N, 3) view
    variants["view"] = (wide[:, :3], src)
    for name, (r, s) in variants.items():
        np.testing.assert_array_equal(se3et.register(r, s, method="fpfh", seed=0).ref_from_src, expected, err_msg=name)


def test_the_estimate_does_not_depend_on_the_thread_count(demo, demo_result):
    ref, src, _ = demo
    try:
        se3et.set_num_threads(1)
        assert se3et.get_num_threads() == 1
        one = se3et.register(ref, src, method="fpfh", seed=0)
    finally:
        se3et.set_num_threads(0)
    np.testing.assert_array_equal(one.ref_from_src, demo_result.ref_from_src)


def test_options_reach_the_pipeline(demo):
    ref, src, _ = demo
    no_icp = se3et.register(ref, src, method="fpfh", seed=0, icp_refine=False)
    assert "icp" not in no_icp.timings_ms
    coarse = se3et.register(ref, src, method="fpfh", seed=0, voxel_size=0.1)
    assert coarse.num_correspondences < no_icp.num_correspondences


def test_read_write_and_voxel_downsample_round_trip(demo, tmp_path):
    ref, _, _ = demo
    for ext in ("ply", "pcd", "npy", "xyz"):
        path = tmp_path / f"cloud.{ext}"
        se3et.write_cloud(path, ref)
        back = se3et.read_cloud(path)
        assert back.shape == ref.shape and back.dtype == np.float32
        np.testing.assert_allclose(back, ref, rtol=1e-6 if ext == "xyz" else 0, err_msg=ext)
    down = se3et.voxel_downsample(ref, 0.1)
    # nearest mode keeps real points, one per occupied 0.1 m voxel
    cells = {tuple(c) for c in np.floor(ref.astype(np.float64) / np.float64(np.float32(0.1))).astype(np.int64)}
    assert len(down) == len(cells)
    assert set(map(tuple, down)) <= set(map(tuple, ref))
    centroids = se3et.voxel_downsample(ref, 0.1, mode="centroid")
    assert len(centroids) == len(cells)


def test_render_writes_a_png_of_four_panels_and_a_caption_strip(demo, demo_result, tmp_path):
    _, _, gt = demo
    size = {}
    for name, kwargs in [("bare", dict(legend=False)), ("legend", {}), ("gt", dict(gt=gt))]:
        path = tmp_path / f"{name}.png"
        demo_result.render(path, panel_px=100, **kwargs)
        data = path.read_bytes()
        assert data[1:4] == b"PNG"
        size[name] = (int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big"))
    assert size["bare"] == (200, 200)
    # The strip under the panels: the legend and one caption line; with gt, one line more (RRE, RTE).
    assert size["legend"][0] == 200 and size["legend"][1] > 200
    assert size["gt"][1] > size["legend"][1]
    with pytest.raises(se3et.InvalidInputError, match="gt must be a 4x4"):
        demo_result.render(tmp_path / "x.png", gt=np.eye(3))


def test_correspondence_indices_name_the_nearest_input_points(demo, demo_result):
    ref, src, _ = demo
    indices = demo_result.correspondence_indices
    ref_corr, src_corr = demo_result.correspondences
    assert indices.dtype == np.int64 and indices.shape == (len(ref_corr), 2)
    for cloud, points, column in ((ref, ref_corr, 0), (src, src_corr, 1)):
        cloud = np.asarray(cloud, dtype=np.float32)
        for k in range(0, len(points), 50):
            d = ((cloud - points[k]) ** 2).sum(axis=1)
            assert d[indices[k, column]] <= d.min() * (1 + 1e-5), (column, k)


def test_evaluate_reports_progress_after_each_pair(demo, tmp_path):
    # The demo pair in the fragments layout evaluate reads: <root>/<scene>/cloud_bin_<id>.npy.
    scene = tmp_path / "demo"
    scene.mkdir()
    np.save(scene / "cloud_bin_0.npy", np.load(DEMO / "ref.npy"))
    np.save(scene / "cloud_bin_1.npy", np.load(DEMO / "src.npy"))
    _, _, gt = demo
    pair = dict(scene="demo", ref_id=0, src_id=1, gt_ref_from_src=gt.tolist(), overlap=None, benchmark=None)
    calls = []
    records = se3et.evaluate([pair, pair], tmp_path, "fpfh", progress=lambda done, total: calls.append((done, total)))
    assert calls == [(1, 2), (2, 2)]
    assert [r["success"] for r in records] == [True, True] and records[0]["error"] is None


def test_the_library_warnings_reach_python_logging(demo, caplog):
    ref, src, _ = demo
    with caplog.at_level(logging.WARNING):
        result = se3et.register(ref, src, method="fpfh", seed=0, ransac={"max_iterations": 1, "confidence": None})
    logged = [r for r in caplog.records if r.name.startswith("se3et") and r.levelno == logging.WARNING]
    assert any("RANSAC found" in r.getMessage() for r in logged), [r.getMessage() for r in caplog.records]
    # The same words as the result's own warnings.
    assert any("RANSAC found" in w for w in result.warnings)
