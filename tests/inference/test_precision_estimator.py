"""PoseEstimator and ``hspose predict`` at precision "bf16": close to float32, float32 unchanged, checks."""

import json

import numpy as np
import pytest
import torch
from inference_helpers import CATEGORIES, small_model, write_frame_files

import hspose.precision as precision
from hspose.cli import main
from hspose.inference import PoseEstimator, draw_keep_sets, frame_generator

# bf16 against float32 on the small random-weight models of these tests (inference_helpers.SMALL)
# and the five-box frame: measured at most 0.32° / 0.009 mm / 0.016 mm (rotation angle, largest
# translation and size component) over D0, A0 and E0, the largest angle on A0. A planted bf16
# neighbour search reaches 1.2° / 0.16 mm / 0.40 mm on A0 (below).
MAX_ANGLE_DEG = 0.5
MAX_TRANSLATION_M = 1e-4
MAX_SIZE_M = 1e-4


def _angle_deg(r1, r2):
    return float(np.degrees(np.arccos(np.clip((np.trace(r1.T @ r2) - 1) / 2, -1.0, 1.0))))


def _largest_differences(a, b):
    """(angle °, translation m, size m): the largest over the objects of two FramePoses."""
    assert a.indices == b.indices
    return (max(_angle_deg(p.rotation, q.rotation) for p, q in zip(a, b)),
            max(float(np.abs(p.translation - q.translation).max()) for p, q in zip(a, b)),
            max(float(np.abs(p.size - q.size).max()) for p, q in zip(a, b)))


def _within_tolerance(differences):
    angle, translation, size = differences
    return angle <= MAX_ANGLE_DEG and translation <= MAX_TRANSLATION_M and size <= MAX_SIZE_M


@pytest.mark.parametrize("preset", ["D0", "A0", "E0"])
def test_bf16_poses_close_to_float32(scene, preset):
    model = small_model(preset)
    float32 = PoseEstimator.from_model(model).estimate(scene["depth"], "real275", scene["masks"], CATEGORIES)
    reduced = PoseEstimator.from_model(model, precision="bf16")
    assert reduced.precision == "bf16"
    bf16 = reduced.estimate(scene["depth"], "real275", scene["masks"], CATEGORIES)
    assert len(bf16) == len(CATEGORIES)
    differences = _largest_differences(float32, bf16)
    assert _within_tolerance(differences), differences
    assert differences[0] > 0  # the products did run in bfloat16
    for pose in bf16:
        assert np.linalg.det(pose.rotation) == pytest.approx(1.0, abs=1e-5)
        np.testing.assert_allclose(pose.rotation.T @ pose.rotation, np.eye(3), atol=1e-5)


def test_tolerance_fails_on_a_bf16_neighbour_search(scene, monkeypatch):
    """A planted bug, the neighbour search ranking in bfloat16 (its distance expansion), breaks the bound.

    A0: its receptive fields are position neighbourhoods summed over supports, so the random-weight
    model's poses depend on which neighbours it sees; D0's random STE path dominates its output.
    """
    from hspose.ops.knn import squared_distances

    model = small_model("A0")
    float32 = PoseEstimator.from_model(model).estimate(scene["depth"], "real275", scene["masks"], CATEGORIES)
    bf16 = PoseEstimator.from_model(model, precision="bf16").estimate(scene["depth"], "real275", scene["masks"],
                                                                      CATEGORIES)
    assert _within_tolerance(_largest_differences(float32, bf16))

    def bfloat16_search(points, k, chunk_size=None):
        distance = squared_distances(points.bfloat16()).float()
        distance.diagonal(dim1=-2, dim2=-1).fill_(float("inf"))
        return distance.topk(k, dim=-1, largest=False, sorted=True).indices

    monkeypatch.setattr("hspose.model.neighborhoods.knn_indices", bfloat16_search)
    planted = PoseEstimator.from_model(model, precision="bf16").estimate(scene["depth"], "real275", scene["masks"],
                                                                         CATEGORIES)
    assert not _within_tolerance(_largest_differences(float32, planted))


def test_float32_is_bit_identical_to_the_plain_forward(scene):
    """precision="float32" (the default) runs exactly the forward it ran before the option existed."""
    model = small_model("D0")
    default = PoseEstimator.from_model(model)
    explicit = PoseEstimator.from_model(model, precision="float32")
    assert default.precision == explicit.precision == "float32"
    a = default.estimate(scene["depth"], "real275", scene["masks"], CATEGORIES, frame_index=3)
    b = explicit.estimate(scene["depth"], "real275", scene["masks"], CATEGORIES, frame_index=3)
    for p, q in zip(a, b):
        assert np.array_equal(p.rotation, q.rotation) and np.array_equal(p.translation, q.translation)
        assert np.array_equal(p.size, q.size)
    rng = np.random.default_rng(0)
    points = (rng.normal(size=(3, 1028, 3)) * 0.05 + [0, 0, 0.7]).astype(np.float32)
    category = np.array([0, 1, 5])
    keep1, keep2 = draw_keep_sets(frame_generator(0, 3), 1028, model.config.pool_rate)
    with torch.inference_mode():
        plain = model(torch.from_numpy(points), torch.from_numpy(category),
                      neighbors={"pool1_keep": keep1, "pool2_keep": keep2})
    got = explicit.backend(points, category, keep1, keep2)
    for value, reference in zip(got, (plain.rotation, plain.translation, plain.size)):
        assert value.dtype == np.float32 and np.array_equal(value, reference.numpy())
    reduced = PoseEstimator.from_model(model, precision="bf16").backend(points, category, keep1, keep2)
    assert all(value.dtype == np.float32 for value in reduced)  # the output pose is float32 in both


def test_bad_precision_is_refused_before_loading(tmp_path):
    with pytest.raises(ValueError, match=r"precision must be one of 'float32', 'bf16', got 'fp16'"):
        PoseEstimator.from_checkpoint(tmp_path / "missing.pt", precision="fp16")
    with pytest.raises(ValueError, match="got 'bfloat16'"):
        PoseEstimator.from_model(small_model("D0"), precision="bfloat16")


def test_emulated_cpu_warns_and_runs(scene, monkeypatch, caplog):
    monkeypatch.setattr(precision, "_warned", set())
    monkeypatch.setattr(precision, "bfloat16_flags", lambda: set())
    model = small_model("D0")
    PoseEstimator.from_model(model, precision="bf16")
    estimator = PoseEstimator.from_model(model, precision="bf16")
    warnings = [r for r in caplog.records if r.name == "hspose.precision"]
    assert len(warnings) == 1 and "emulated" in warnings[0].getMessage()
    assert len(estimator.estimate(scene["depth"], "real275", scene["masks"], CATEGORIES)) == len(CATEGORIES)


@pytest.fixture(scope="module")
def frame_files(tmp_path_factory, scene):
    return write_frame_files(tmp_path_factory.mktemp("predict_precision"), scene)


def _predict(folder, checkpoint, *extra):
    return main(["predict", "--depth", str(folder / "depth.png"), "--intrinsics", "real275", "--masks",
                 str(folder / "mask.png"), "--categories", *CATEGORIES, "--checkpoint", str(checkpoint), *extra])


def test_predict_precision_bf16_matches_the_library(frame_files, scene):
    folder, checkpoint, model = frame_files
    out = folder / "bf16.json"
    assert _predict(folder, checkpoint, "--precision", "bf16", "--out", str(out)) == 0
    objects = json.loads(out.read_text())["objects"]
    expected = PoseEstimator.from_model(model, precision="bf16").estimate(scene["depth"], "real275",
                                                                          scene["masks"], CATEGORIES)
    float32 = PoseEstimator.from_model(model).estimate(scene["depth"], "real275", scene["masks"], CATEGORIES)
    assert len(objects) == len(expected) == len(CATEGORIES)
    for obj, pose, plain in zip(objects, expected, float32):
        np.testing.assert_allclose(obj["rotation"], pose.rotation, atol=1e-12)
        np.testing.assert_allclose(obj["translation"], pose.translation, atol=1e-12)
        assert not np.array_equal(np.asarray(obj["rotation"]), plain.rotation)


def test_predict_bad_precision_exits_2(frame_files, capsys):
    folder, checkpoint, _ = frame_files
    with pytest.raises(SystemExit) as stop:
        _predict(folder, checkpoint, "--precision", "fp16")
    assert stop.value.code == 2
    assert "--precision: invalid choice: 'fp16'" in capsys.readouterr().err


def test_predict_precision_with_onnx_exits_2(frame_files, caplog):
    folder, _, _ = frame_files
    assert _predict(folder, folder / "model.onnx", "--precision", "bf16", "--out", str(folder / "x.json")) == 2
    assert "--precision bf16 applies to PyTorch checkpoints" in caplog.records[-1].getMessage()


def test_cli_choices_are_the_librarys():
    import argparse

    from hspose.cli.predict import options

    parser = argparse.ArgumentParser()
    options.add_arguments(parser)
    action = next(a for a in parser._actions if a.dest == "precision")
    assert tuple(action.choices) == precision.PRECISIONS and action.default == "float32"
