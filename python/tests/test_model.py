"""The network as an object: the tiny config with random weights, and the shipped model."""

import numpy as np
import pytest

import se3et
from conftest import TINY_CONFIG, demo_crop


@pytest.fixture(scope="module")
def crops(demo):
    ref, src, _ = demo
    return demo_crop(ref, 1500), demo_crop(src, 1500)


@pytest.fixture(scope="module")
def model():
    return se3et.Model(TINY_CONFIG, random_init=True, seed=5)


def test_random_weights_register_and_say_so(model, crops):
    ref, src = crops
    assert model.random_init
    result = model.register(ref, src)
    assert result.method == "se3et" and not result.reliable
    assert any("random weights" in w for w in result.warnings)
    assert result.num_correspondences > 0
    # One load, many pairs: the same model gives the same answer, and so does a fresh load with
    # the same seed through se3et.register.
    np.testing.assert_array_equal(model.register(ref, src).ref_from_src, result.ref_from_src)
    again = se3et.register(ref, src, method="se3et", config=str(TINY_CONFIG), random_init=True, seed=5)
    np.testing.assert_array_equal(again.ref_from_src, result.ref_from_src)
    assert "load" in again.timings_ms and "load" not in result.timings_ms


def test_features_are_per_point_and_deterministic(model, crops):
    ref, _ = crops
    features = model.features(ref)
    assert features["points_f"].shape[0] == features["feats_f"].shape[0] > 0
    assert features["points_c"].shape[0] == features["feats_c"].shape[0] > 0
    assert features["points_f"].shape[0] >= features["points_c"].shape[0]
    assert np.isfinite(features["feats_f"]).all() and np.isfinite(features["feats_c"]).all()
    assert np.ptp(features["feats_f"], axis=0).max() > 0
    again = model.features(ref)
    for key in features:
        np.testing.assert_array_equal(features[key], again[key], err_msg=key)


def test_the_shipped_model_registers_the_demo_pair_with_no_option(demo):
    ref, src, gt = demo
    shipped = se3et.Model()
    assert not shipped.random_init
    result = shipped.register(ref, src)
    rre, rte = se3et.rre_rte(result.ref_from_src, gt)
    assert rre < 15.0 and rte < 0.3, (rre, rte)
    assert not any("random" in w for w in result.warnings)
    once = se3et.register(ref, src, method="se3et")
    np.testing.assert_array_equal(once.ref_from_src, result.ref_from_src)


def test_models_lists_the_shipped_models_and_each_loads_by_name(demo):
    ref, src, gt = demo
    models = se3et.models()
    assert [m["name"] for m in models] == ["se3et-i2-adapt3dm", "se3et-i2-synth"]
    assert [m["default"] for m in models] == [True, False]
    synth = se3et.Model(model="se3et-i2-synth")
    result = synth.register(ref, src)
    rre, rte = se3et.rre_rte(result.ref_from_src, gt)
    assert rre < 15.0 and rte < 0.3, (rre, rte)
    once = se3et.register(ref, src, method="se3et", model="se3et-i2-synth")
    np.testing.assert_array_equal(once.ref_from_src, result.ref_from_src)
    default = se3et.register(ref, src, method="se3et")
    assert not np.array_equal(default.ref_from_src, result.ref_from_src), "the two models are one"
    with pytest.raises(se3et.ConfigError, match="se3et-i2-synth"):
        se3et.Model(model="nope")
    with pytest.raises(se3et.ConfigError, match="not both"):
        se3et.Model(TINY_CONFIG, model="se3et-i2-synth", random_init=True)


def test_auto_is_the_default_and_lists_every_hypothesis_with_its_score(demo):
    ref, src, gt = demo
    result = se3et.register(ref, src)
    assert result.method == "auto"
    rre, rte = se3et.rre_rte(result.ref_from_src, gt)
    assert rre < 15.0 and rte < 0.3, (rre, rte)
    hypotheses = result.hypotheses
    assert [h["source"] for h in hypotheses] == ["fpfh", "se3et/lgr", "se3et/ransac-1000", "se3et/ransac-5000", "joint"]
    chosen = [h for h in hypotheses if h["chosen"]]
    assert len(chosen) == 1
    np.testing.assert_array_equal(np.array(chosen[0]["ref_from_src"]), result.ref_from_src)
    plausible = [h for h in hypotheses if not h["score"]["plausibility"]["failures"]] or hypotheses
    assert chosen[0] in plausible
    assert chosen[0]["score"]["score"] == max(h["score"]["score"] for h in plausible)
    assert result.to_dict()["hypotheses"] == hypotheses
    assert se3et.register(ref, src, method="fpfh").hypotheses == []
    with pytest.raises(se3et.ConfigError, match="ransac-N"):
        se3et.register(ref, src, network_poses=["ransac-2"])


def test_a_loaded_model_runs_auto_as_register_does(demo):
    ref, src, _ = demo
    model = se3et.Model()
    ours = model.register(ref, src, method="auto", seed=3)
    once = se3et.register(ref, src, seed=3)
    assert ours.method == "auto" and len(ours.hypotheses) == 5
    np.testing.assert_array_equal(ours.ref_from_src, once.ref_from_src)
    with pytest.raises(se3et.ConfigError, match="'se3et' or 'auto'"):
        model.register(ref, src, method="fpfh")
