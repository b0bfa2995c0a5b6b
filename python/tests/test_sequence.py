"""se3et.register_sequence against its second answers: the demo pair's ground truth, and the
CLI's `se3et map` on the same scans (same per-pair seeds, same poses)."""

import numpy as np
import pytest

import se3et
from conftest import DEMO, run_cli


def _turn() -> np.ndarray:
    """90 degrees about z and a shift: the third scan is the demo source moved by this."""
    t = np.eye(4)
    t[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    t[:3, 3] = [2.0, -1.0, 0.5]
    return t


def _scans():
    ref = se3et.read_cloud(DEMO / "ref.npy")
    src = se3et.read_cloud(DEMO / "src.npy")
    t = _turn()
    moved = (src.astype(np.float64) @ t[:3, :3].T + t[:3, 3]).astype(np.float32)
    return [ref, src, moved]


def test_three_scans_are_placed_as_the_ground_truth_says_and_progress_counts_every_pair():
    gt = np.loadtxt(DEMO / "ref_from_src.txt")
    calls = []
    result = se3et.register_sequence(_scans(), "fpfh", progress=lambda done, total: calls.append((done, total)))
    assert result.placed == [True, True, True] and result.anchor == 0
    rre, rte = se3et.rre_rte(result.map_from_scan[1], gt)
    assert rre < 2.0 and rte < 0.1, (rre, rte)
    # Scan 2 is scan 1 moved: its pose is scan 1's composed with the inverse move.
    rre, rte = se3et.rre_rte(result.map_from_scan[2], gt @ np.linalg.inv(_turn()))
    assert rre < 2.0 and rte < 0.1, (rre, rte)
    assert [(e["ref"], e["src"], e["kind"]) for e in result.edges] == [
        (0, 1, "sequence"), (0, 2, "sequence"), (1, 2, "sequence")]
    # Every answer the graph used is kept; the demo pair's own answer is reliable.
    assert result.edges[0]["reliable"] and all(e["inlier"] == (e["weight"] > 0) for e in result.edges)
    assert result.map.ndim == 2 and result.map.shape[1] == 3 and len(result.map) > 1000
    # The sequence stage (3 pairs), then an empty loop stage: the count never goes back.
    assert calls[-1] == (3, 3) and (1, 3) in calls
    assert all(a[0] <= b[0] for a, b in zip(calls, calls[1:]))
    assert "3/3 scans placed" in repr(result)


def test_the_poses_match_the_cli_map_of_the_same_folder(tmp_path):
    folder = tmp_path / "scans"
    folder.mkdir()
    scans = _scans()
    for k, scan in enumerate(scans):
        se3et.write_cloud(folder / f"scan_{k}.npy", scan)
    out = tmp_path / "map"
    run_cli("map", folder, "--out", out, "--method", "fpfh")
    lines = (out / "poses.log").read_text().split("\n")
    cli = [np.array([[float(v) for v in lines[5 * k + 1 + r].split()] for r in range(4)]) for k in range(3)]
    ours = se3et.register_sequence([folder / f"scan_{k}.npy" for k in range(3)], "fpfh", progress=False)
    for k in range(3):
        np.testing.assert_allclose(ours.map_from_scan[k], cli[k], atol=1e-8)


def test_bad_map_options_and_too_few_scans_are_typed_errors():
    scans = _scans()
    with pytest.raises(se3et.ConfigError, match="window_size"):
        se3et.register_sequence(scans, "fpfh", map_options={"window_size": 3})
    with pytest.raises(se3et.ConfigError, match="window"):
        se3et.register_sequence(scans, "fpfh", map_options={"window": 0})
    with pytest.raises(se3et.ConfigError, match="at least two scans"):
        se3et.register_sequence(scans[:1], "fpfh")
    with pytest.raises(se3et.ConfigError, match="unknown fpfh option"):
        se3et.register_sequence(scans, "fpfh", voxel=0.05)
