"""What an Open3D user reaches for: source=/target= names, an initial guess (init=) and ICP
alone (se3et.refine), each against a second answer: the positional call, the ground truth of
the demo pair, and the method's answer without a guess."""

import numpy as np
import pytest

import se3et


def perturbed(gt, degrees, shift):
    """gt composed with a rotation of `degrees` about (1, 1, 0) and a shift along x."""
    axis = np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0)
    a = np.radians(degrees)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    off = np.eye(4)
    off[:3, :3] = np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k
    off[0, 3] = shift
    return off @ gt


def test_source_and_target_are_open3d_names_and_mean_what_they_mean_there(demo, demo_result):
    ref, src, _ = demo
    # Open3D: source is moved onto target; the transform maps source into target = src into ref.
    named = se3et.register(source=src, target=ref, method="fpfh", seed=0)
    np.testing.assert_array_equal(named.ref_from_src, demo_result.ref_from_src)
    with pytest.raises(TypeError, match="not both"):
        se3et.register(ref, source=src, target=ref, method="fpfh")
    with pytest.raises(TypeError, match="together"):
        se3et.register(source=src, method="fpfh")
    with pytest.raises(TypeError, match="two clouds"):
        se3et.register(ref)


def test_a_wrong_guess_does_not_spoil_a_right_answer_and_a_right_guess_rescues_a_wrong_one(demo, demo_result):
    ref, src, gt = demo
    far = perturbed(gt, 60.0, 1.0)
    kept = se3et.register(ref, src, method="fpfh", seed=0, init=far)
    np.testing.assert_array_equal(kept.ref_from_src, demo_result.ref_from_src)
    assert [h["source"] for h in kept.hypotheses] == ["fpfh", "init"]
    assert kept.hypotheses[0]["chosen"] and not kept.hypotheses[1]["chosen"]

    # One RANSAC iteration: a wrong FPFH answer (checked), which a guess 3° and 3 cm off rescues.
    crippled = dict(method="fpfh", seed=0, ransac={"max_iterations": 1, "confidence": None})
    wrong = se3et.register(ref, src, **crippled)
    assert se3et.rre_rte(wrong.ref_from_src, gt)[0] > 15.0
    rescued = se3et.register(ref, src, init=perturbed(gt, 3.0, 0.03), **crippled)
    rre, rte = se3et.rre_rte(rescued.ref_from_src, gt)
    assert rre < 2.0 and rte < 0.1, (rre, rte)
    assert rescued.hypotheses[1]["source"] == "init" and rescued.hypotheses[1]["chosen"]
    assert any("guess" in w for w in rescued.warnings)


def test_refine_converges_from_a_near_guess_and_checks_its_input(demo):
    ref, src, gt = demo
    result = se3et.refine(ref, src, perturbed(gt, 4.0, 0.05))
    # The clouds' best fit, where FPFH lands too, is 0.66° and 8.2 cm from the ground truth.
    rre, rte = se3et.rre_rte(result.ref_from_src, gt)
    assert rre < 1.5 and rte < 0.1, (rre, rte)
    assert result.method == "icp" and result.reliable
    named = se3et.refine(source=src, target=ref, init=perturbed(gt, 4.0, 0.05))
    np.testing.assert_array_equal(named.ref_from_src, result.ref_from_src)
    far = se3et.refine(ref, src, perturbed(gt, 60.0, 1.0))
    assert se3et.rre_rte(far.ref_from_src, gt)[0] > 15.0 and not far.reliable

    with pytest.raises(se3et.InvalidInputError, match="4x4"):
        se3et.refine(ref, src, np.eye(3))
    shear = np.eye(4)
    shear[0, 1] = 0.5
    with pytest.raises(se3et.InvalidInputError, match="rigid"):
        se3et.refine(ref, src, shear)
    with pytest.raises(se3et.ConfigError, match="unknown refine option"):
        se3et.refine(ref, src, np.eye(4), max_iter=3)
    with pytest.raises(se3et.InvalidInputError, match="4x4"):
        se3et.register(ref, src, method="fpfh", init=[[1, 0], [0, 1]])
