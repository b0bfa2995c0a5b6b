"""Shared fixtures: the repository's demo pair and, when present, the reference material in
../shared (tests that need it print `SKIPPED <test>: ../shared not found` and skip)."""

import json
import os
import pathlib
import subprocess

import numpy as np
import pytest

import se3et

ROOT = pathlib.Path(__file__).resolve().parents[2]
DEMO = ROOT / "data" / "demo"
TINY_CONFIG = ROOT / "configs" / "tiny.toml"


def shared_dir():
    return pathlib.Path(os.environ.get("SE3ET_SHARED", ROOT.parent / "shared"))


def samples_dir():
    """../shared/data/3dmatch_test_samples, or skip the test saying so."""
    samples = shared_dir() / "data" / "3dmatch_test_samples"
    if not (samples / "pairs.csv").is_file():
        name = os.environ.get("PYTEST_CURRENT_TEST", "test").split(" ")[0]
        print(f"SKIPPED {name}: ../shared not found (set SE3ET_SHARED)")
        pytest.skip(f"../shared not found: {samples} (set SE3ET_SHARED)")
    return samples


def cli_binary():
    """The `se3et` binary built from this checkout, or skip."""
    candidates = [os.environ.get("SE3ET_BIN", "")]
    target = os.environ.get("CARGO_TARGET_DIR", str(ROOT / "target"))
    candidates.append(os.path.join(target, "release", "se3et"))
    for c in candidates:
        if c and os.path.isfile(c) and os.access(c, os.X_OK):
            return c
    pytest.skip("the se3et binary is not built (cargo build --release -p se3et, or set SE3ET_BIN)")


@pytest.fixture(scope="session")
def demo():
    """ref, src (float32 arrays) and the ground truth of data/demo."""
    gt = np.loadtxt(DEMO / "ref_from_src.txt")
    return np.load(DEMO / "ref.npy")[:, :3].astype(np.float32), np.load(DEMO / "src.npy")[:, :3].astype(np.float32), gt


@pytest.fixture(scope="session")
def demo_result(demo):
    ref, src, _ = demo
    return se3et.register(ref, src, method="fpfh", seed=0)


@pytest.fixture(scope="session")
def sequential_records():
    """se3et.evaluate over the 15 real pairs (FPFH, seed 0): the reference of the Ray run."""
    samples = samples_dir()
    return se3et.evaluate(samples / "pairs.csv", samples / "fragments", seed=0)


def demo_crop(points, count):
    """The `count` points nearest the first one (a small cloud for the network tests)."""
    d = np.linalg.norm(points - points[0], axis=1)
    return np.ascontiguousarray(points[np.argsort(d, kind="stable")[:count]])


def run_cli(*args):
    out = subprocess.run([cli_binary(), *map(str, args)], capture_output=True, text=True, check=False)
    assert out.returncode == 0, out.stderr
    return out


def read_json(path):
    with open(path) as f:
        return json.load(f)
