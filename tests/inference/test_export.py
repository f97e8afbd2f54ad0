import json

import numpy as np
import onnx
import pytest
from inference_helpers import CATEGORIES, OBJECTS, small_model

import hspose.export as export
from hspose.checkpoint import save_checkpoint
from hspose.cli import main
from hspose.data.preprocess import frame_object_points
from hspose.export import ExportMismatch, compare_onnx, export_onnx, random_clouds, tiled_quantised_clouds
from hspose.inference import PoseEstimator

pytestmark = pytest.mark.slow  # every test traces an ONNX graph (a minute or more each on 2 cores) or uses one



@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A0 (position-only kNN) exported once; export_onnx itself checks random B=1 and B=8 at 1e-4."""
    model = small_model("A0", seed=7)
    folder = tmp_path_factory.mktemp("onnx")
    checkpoint = save_checkpoint(folder / "a0.pt", {"model_config": model.config.to_dict(),
                                                    "model": model.state_dict()})
    path = folder / "a0.onnx"
    report = export_onnx(model, path, check_batches=(1, 8))
    return {"model": model, "path": path, "checkpoint": checkpoint, "report": report,
            "bytes": path.read_bytes()}


def _scene_clouds(scene, batch):
    clouds = []
    for seed in range(batch // len(OBJECTS) + 1):
        points, kept, _ = frame_object_points(scene["depth"], scene["K"], scene["masks"], None, 1028,
                                              np.random.default_rng(seed))
        clouds.append(points)
    category = np.resize(np.array([0, 1, 2, 3, 5]), batch)
    return np.concatenate(clouds)[:batch], category.astype(np.int64)


def test_export_report_and_metadata(exported):
    report = exported["report"]
    assert report["atol"] == 1e-4 and [c["case"] for c in report["checks"]] == ["random B=1", "random B=8"]
    assert report["max_abs_diff"] < 1e-4
    info = json.loads({p.key: p.value for p in onnx.load(exported["path"]).metadata_props}["hspose"])
    assert info["num_points"] == 1028 and len(info["pool1_keep"]) == 257 and len(info["pool2_keep"]) == 64
    graph = onnx.load(exported["path"]).graph
    assert [i.name for i in graph.input] == ["points", "category", "pool1_keep", "pool2_keep"]
    assert [o.name for o in graph.output] == ["rotation", "translation", "size"]
    assert graph.input[0].type.tensor_type.shape.dim[0].dim_param  # symbolic batch


@pytest.mark.parametrize("batch", [1, 8, 3])
def test_onnx_matches_pytorch_on_random_clouds(exported, batch):
    import onnxruntime

    session = onnxruntime.InferenceSession(str(exported["path"]), providers=["CPUExecutionProvider"])
    points, category = random_clouds(batch, seed=100 + batch)
    for seed in (0, 1):
        diff = compare_onnx(session, exported["model"], points, category, seed=seed)
        assert max(diff.values()) < 1e-4, (seed, diff)


@pytest.mark.parametrize("batch", [1, 8])
def test_onnx_matches_pytorch_on_depth_clouds(exported, scene, batch):
    """Clouds from a mm-quantised depth image hold exact duplicates (the 256x256 nearest crop repeats
    pixels) and exactly tied grid distances, whose kNN order a one-ulp change of the centred cloud
    flips (rotation moves by ~1e-3). Both runtimes centre with the same float64-accumulated
    centroid, so they see the same cloud bit for bit and agree to float32 rounding."""
    import onnxruntime

    session = onnxruntime.InferenceSession(str(exported["path"]), providers=["CPUExecutionProvider"])
    for points, category in (_scene_clouds(scene, batch), tiled_quantised_clouds(batch, seed=batch)):
        for seed in (0, 1):
            diff = compare_onnx(session, exported["model"], points, category, seed=seed)
            assert max(diff.values()) < 1e-4, (seed, diff)


@pytest.mark.parametrize("preset", ["D0", "E0"])
def test_export_feature_knn_presets_on_quantised_clouds(preset, tmp_path):
    """RF-F (feature-space kNN) presets pass the same 1e-4 check on random and tiled quantised clouds."""
    model = small_model(preset, seed=3)
    extra = [tiled_quantised_clouds(b, seed=b) for b in (1, 8)]
    report = export_onnx(model, tmp_path / f"{preset}.onnx", check_batches=(1, 8), extra_checks=extra)
    assert report["max_abs_diff"] < 1e-4 and len(report["checks"]) == 4


def test_onnx_estimator_matches_pytorch_estimator(exported, scene):
    torch_est = PoseEstimator.from_model(exported["model"], seed=2)
    onnx_est = PoseEstimator.from_onnx(exported["path"], seed=2, threads=1)
    a = torch_est.estimate(scene["depth"], scene["K"], scene["masks"], CATEGORIES)
    b = onnx_est.estimate(scene["depth"], scene["K"], scene["masks"], CATEGORIES)
    assert a.indices == b.indices == [0, 1, 2, 3, 4]
    for p, q in zip(a, b):
        for field in ("rotation", "translation", "size"):
            np.testing.assert_allclose(getattr(p, field), getattr(q, field), atol=1e-4, rtol=0)
    onnx_est.warmup()
    with pytest.raises(ValueError, match="takes exactly 1028 points"):
        PoseEstimator(onnx_est.backend, num_points=512)


def test_mismatch_refuses_to_write(exported, tmp_path, monkeypatch):
    monkeypatch.setattr(export, "build_onnx", lambda *a, **k: exported["bytes"])
    real = export._torch_poses

    def off_by_1e3(*args):
        out = real(*args)
        out["translation"] = out["translation"] + 1e-3
        return out

    monkeypatch.setattr(export, "_torch_poses", off_by_1e3)
    target = tmp_path / "bad.onnx"
    with pytest.raises(ExportMismatch, match="differs from PyTorch by 0.001") as info:
        export_onnx(exported["model"], target)
    assert not target.exists() and not list(tmp_path.iterdir())
    assert info.value.report["checks"][0]["translation"] == pytest.approx(1e-3, rel=1e-3)


def test_export_cli(exported, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(export, "build_onnx", lambda *a, **k: exported["bytes"])
    out = tmp_path / "model.onnx"
    assert main(["export", "--checkpoint", str(exported["checkpoint"]), "--format", "onnx", "--out", str(out)]) == 0
    assert out.read_bytes() == exported["bytes"]
    assert "random B=8" in capsys.readouterr().out
    assert main(["export", "--checkpoint", str(tmp_path / "missing.pt"), "--out", str(out)]) == 2


def test_non_onnx_file_is_refused(tmp_path):
    path = tmp_path / "other.onnx"
    graph = onnx.helper.make_graph([onnx.helper.make_node("Identity", ["x"], ["y"])], "g",
                                   [onnx.helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1])],
                                   [onnx.helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1])])
    onnx.save(onnx.helper.make_model(graph), path)
    with pytest.raises(ValueError, match="not an hspose ONNX export"):
        PoseEstimator.from_onnx(path)


def test_the_export_check_compares_with_the_traced_operator_path(monkeypatch):
    """compare_onnx's reference is the PyTorch operator path (what the graph was traced from), not
    the native kernels, whose own rounding differs in the last bits."""
    from hspose.export import _torch_poses
    from hspose.inference import draw_keep_sets
    from hspose.ops import native
    from hspose.seeding import frame_generator

    if not native.available():
        pytest.skip("no native build here")
    model = small_model("D0", seed=3)
    points, category = random_clouds(8, seed=5)
    keep = draw_keep_sets(frame_generator(0), 1028, model.config.pool_rate)
    reference = _torch_poses(model, points, category, *keep)
    with_native = _torch_poses(model, points, category, *keep, use_native=True)
    monkeypatch.setattr(native, "supports", lambda *tensors: False)
    operators = _torch_poses(model, points, category, *keep, use_native=True)
    for name in reference:
        np.testing.assert_array_equal(reference[name], operators[name])
    assert np.abs(with_native["rotation"] - operators["rotation"]).max() > 0  # the two paths do differ
