"""The 15 real redkitchen pairs of ../shared through se3et.evaluate, `se3et eval` and a local
Ray cluster of 2 workers: the three agree pair by pair; a failing pair is reported alone."""

import numpy as np
import pytest

import se3et
from conftest import read_json, run_cli, samples_dir


def test_evaluate_matches_se3et_eval(sequential_records, tmp_path):
    samples = samples_dir()
    run_cli("eval", "--pairs", samples / "pairs.csv", "--fragments", samples / "fragments", "--method", "fpfh",
            "--seed", "0", "--output", tmp_path)
    cli = {(r["scene"], r["ref_id"], r["src_id"]): r for r in read_json(tmp_path / "pairs.json") if r["trial"] == 0}
    assert len(sequential_records) == len(cli) == 15
    for record in sequential_records:
        expected = cli[(record["scene"], record["ref_id"], record["src_id"])]
        assert record["error"] is None
        assert record["seed"] == expected["seed"]
        np.testing.assert_array_equal(np.array(record["est_ref_from_src"]), np.array(expected["est_ref_from_src"]))
        assert record["success"] == expected["success"]
        assert record["rre_deg"] == pytest.approx(expected["rre_deg"], abs=1e-9)
    assert (tmp_path / "report.html").is_file()


def test_ray_cluster_reproduces_the_sequential_run_and_isolates_failures(sequential_records):
    ray = pytest.importorskip("ray", reason="ray is not installed (pip install ./python[ray])")
    import se3et.ray as se3et_ray

    samples = samples_dir()
    pairs = se3et.read_pairs(samples / "pairs.csv")
    broken = dict(pairs[0], ref_id=9999)  # no such fragment
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        calls = []
        records = se3et_ray.register_pairs(pairs[:7] + [broken] + pairs[7:], samples / "fragments", num_workers=2,
                                           num_threads=1, seed=0, progress=lambda done, total: calls.append((done, total)))
    finally:
        ray.shutdown()
    assert len(records) == 16
    assert calls == [(k, 16) for k in range(1, 17)]  # one tick per finished pair, on the driver
    failed = records.pop(7)
    assert failed["error_type"] == "IoError" and "cloud_bin_9999" in failed["error"]
    assert len({r["worker_pid"] for r in records}) == 2
    for ours, expected in zip(records, sequential_records):
        assert (ours["scene"], ours["ref_id"], ours["src_id"]) == (expected["scene"], expected["ref_id"], expected["src_id"])
        assert ours["error"] is None
        assert ours["seed"] == expected["seed"]
        np.testing.assert_array_equal(np.array(ours["est_ref_from_src"]), np.array(expected["est_ref_from_src"]))
        assert ours["success"] == expected["success"]
    assert sum(r["success"] for r in records) == sum(r["success"] for r in sequential_records) > 0


def test_ray_runs_auto_with_the_shipped_network_loaded_once_per_worker():
    ray = pytest.importorskip("ray", reason="ray is not installed (pip install ./python[ray])")
    import se3et.ray as se3et_ray

    samples = samples_dir()
    pairs = se3et.read_pairs(samples / "pairs.csv")[:4]
    expected = se3et.evaluate(pairs, samples / "fragments", "auto", model=se3et.Model(), seed=0)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        records = se3et_ray.register_pairs(pairs, samples / "fragments", "auto", num_workers=2, num_threads=1, seed=0)
    finally:
        ray.shutdown()
    assert len(records) == 4
    for ours, want in zip(records, expected):
        assert ours["error"] is None and want["error"] is None, (ours, want)
        np.testing.assert_array_equal(np.array(ours["est_ref_from_src"]), np.array(want["est_ref_from_src"]))
        assert ours["success"] == want["success"]
    assert sum(r["success"] for r in records) > 0
