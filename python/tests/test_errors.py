"""Bad input raises the typed se3et exception with the Rust error's message, never a crash."""

import json
import re
import struct

import numpy as np
import pytest

import se3et
from conftest import TINY_CONFIG


@pytest.fixture(scope="module")
def cloud():
    rng = np.random.default_rng(0)
    return rng.uniform(-1, 1, size=(500, 3)).astype(np.float32)


@pytest.mark.parametrize(
    "bad, message",
    [
        (np.zeros((10, 2), np.float32), "shape [10, 2]"),
        (np.zeros((4, 10, 3), np.float32), "shape [4, 10, 3]"),
        (np.zeros((0, 3), np.float32), "empty"),
        (np.zeros((10, 3), np.int32), "dtype int32"),
        (np.zeros((10, 3), np.complex64), "dtype complex64"),
        (np.array([["a", "b", "c"]]), "dtype <U1"),
        ([[1.0, 2.0], [3.0]], "expected an (N, 3) array"),
    ],
)
def test_malformed_arrays_raise_invalid_input(cloud, bad, message):
    with pytest.raises(se3et.InvalidInputError, match=re.escape(message)):
        se3et.register(bad, cloud)


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_non_finite_points_are_named_by_index(cloud, value):
    bad = cloud.copy()
    bad[7, 1] = value
    with pytest.raises(se3et.InvalidInputError, match="src: point 7 has a non-finite coordinate"):
        se3et.register(cloud, bad)


def test_missing_and_malformed_files(tmp_path, cloud):
    with pytest.raises(se3et.IoError, match="nope.ply"):
        se3et.register(str(tmp_path / "nope.ply"), cloud)
    with pytest.raises(se3et.IoError):
        se3et.read_cloud(tmp_path / "nope.npy")
    garbage = tmp_path / "garbage.ply"
    garbage.write_bytes(b"ply\nformat nonsense\n")
    with pytest.raises(se3et.FormatError, match="garbage.ply"):
        se3et.read_cloud(garbage)
    with pytest.raises(se3et.FormatError, match="cloud.weird"):
        se3et.write_cloud(tmp_path / "cloud.weird", cloud)


def test_bad_options_raise_config_errors(cloud):
    with pytest.raises(se3et.ConfigError, match="unknown fpfh option"):
        se3et.register(cloud, cloud, method="fpfh", voxel_sise=0.05)
    with pytest.raises(se3et.ConfigError, match=r'unknown auto option\(s\) \["voxel_sise"\]'):
        se3et.register(cloud, cloud, voxel_sise=0.05)
    with pytest.raises(se3et.ConfigError, match="unknown method"):
        se3et.register(cloud, cloud, method="icp")
    with pytest.raises(se3et.ConfigError):
        se3et.register(cloud, cloud, voxel_size="big")
    with pytest.raises(se3et.ConfigError, match=r'unknown fpfh option\(s\) \["ransac.max_iter"\]'):
        se3et.register(cloud, cloud, method="fpfh", ransac={"max_iter": 10})
    with pytest.raises(se3et.ConfigError, match=r'unknown auto option\(s\) \["verify.sample"\]'):
        se3et.register(cloud, cloud, verify={"sample": 10})
    # Every default option is accepted as it is, and names what the errors above refer to.
    for method in ("fpfh", "auto"):
        defaults = se3et.default_options(method)
        assert "max_iterations" in defaults["ransac"] and defaults["voxel_size"] == "auto"
    se3et.register(cloud, cloud, method="fpfh", **se3et.default_options("fpfh"))
    assert "verify" in se3et.default_options("auto") and "model" in se3et.default_options("auto")
    assert se3et.default_options("refine")["icp_distance_factors"] == [1.5, 0.4]
    with pytest.raises(se3et.ConfigError, match="unknown method"):
        se3et.default_options("ransac")
    with pytest.raises(se3et.ConfigError, match="voxel_size must be finite and > 0"):
        se3et.register(cloud, cloud, method="fpfh", voxel_size=-1)
    with pytest.raises(se3et.ConfigError, match="voxel mode"):
        se3et.voxel_downsample(cloud, 0.1, mode="median")
    with pytest.raises(se3et.InvalidInputError, match="voxel size"):
        se3et.voxel_downsample(cloud, -1.0)
    with pytest.raises(se3et.ConfigError, match="shipped model"):
        se3et.register(cloud, cloud, method="se3et", config=str(TINY_CONFIG))
    with pytest.raises(se3et.ConfigError, match="not both"):
        se3et.register(cloud, cloud, method="se3et", weights="w.safetensors", random_init=True)


def test_too_few_points_is_a_typed_error_not_a_crash(cloud):
    tiny = np.zeros((2, 3), np.float32)
    with pytest.raises(se3et.Se3etError):
        se3et.register(tiny, tiny)
    # Fewer points than a reliable answer needs inliers: an error, not an unreliable identity.
    five = np.random.default_rng(1).uniform(-1, 1, size=(5, 3)).astype(np.float32)
    with pytest.raises(se3et.InvalidInputError, match="has 5 points, need at least 12"):
        se3et.register(five, cloud, method="fpfh")
    with pytest.raises(se3et.InvalidInputError, match="has 5 points"):
        se3et.refine(cloud, five, np.eye(4))


def write_safetensors(path, tensors):
    """A minimal safetensors file: header length, JSON header, little-endian f32 data."""
    header, data = {}, b""
    for name, values in tensors.items():
        raw = np.asarray(values, dtype="<f4").tobytes()
        header[name] = {"dtype": "F32", "shape": list(np.shape(values)), "data_offsets": [len(data), len(data) + len(raw)]}
        data += raw
    text = json.dumps(header).encode()
    path.write_bytes(struct.pack("<Q", len(text)) + text + data)


def test_weights_that_do_not_fit_the_config_raise_weights_error(tmp_path):
    weights = tmp_path / "wrong.safetensors"
    write_safetensors(weights, {"not.a.parameter": np.zeros(3)})
    with pytest.raises(se3et.WeightsError, match="missing key"):
        se3et.Model(TINY_CONFIG, weights)
    corrupt = tmp_path / "corrupt.safetensors"
    corrupt.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json")
    with pytest.raises(se3et.WeightsError, match="corrupt.safetensors"):
        se3et.Model(TINY_CONFIG, corrupt)
    with pytest.raises(se3et.IoError, match="absent.safetensors"):
        se3et.Model(TINY_CONFIG, tmp_path / "absent.safetensors")
    with pytest.raises(se3et.ConfigError, match="weights"):
        se3et.Model(TINY_CONFIG)
    with pytest.raises(se3et.IoError, match="absent.toml"):
        se3et.Model(tmp_path / "absent.toml", random_init=True)


def test_exceptions_form_one_hierarchy():
    for cls in (se3et.IoError, se3et.FormatError, se3et.InvalidInputError, se3et.ConfigError, se3et.WeightsError, se3et.RegistrationFailed):
        assert issubclass(cls, se3et.Se3etError) and issubclass(cls, Exception)
