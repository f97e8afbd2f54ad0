"""Checkpoints load with torch.load(weights_only=True); a file that names code is refused, and the
CLI answers a hostile checkpoint, result pickle or label with one line and exit code 2."""

import io
import os
import pickle
import shutil
import subprocess
import sys
import zipfile

import numpy as np
import pytest
import torch
from engine_helpers import tiny_overrides
from hostile_files import PAYLOAD_NAMES, refused_global, write_hostile_checkpoint, write_hostile_pickle
from PIL import Image

from hspose.checkpoint import load_checkpoint, save_checkpoint, tensor_checksum
from hspose.cli import main
from hspose.config import load_config
from hspose.engine.train import Trainer, latest_checkpoint, train
from hspose.model.hspose import HSPose, HSPoseConfig
from hspose.safe_pickle import UnsafePickleError

ENV = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "PYTHONUNBUFFERED": "1"}


def small_payload():
    model = HSPose(HSPoseConfig.preset("D0", encoder_channels=(8, 8, 16, 16, 16), head_hidden=(16, 8, 8)))
    return {"model_config": model.config.to_dict(), "model": model.state_dict()}


@pytest.mark.parametrize("payload", PAYLOAD_NAMES)
def test_hostile_checkpoints_are_refused_and_never_run(tmp_path, payload):
    from hspose.inference import PoseEstimator

    marker = tmp_path / "ran"
    path = write_hostile_checkpoint(tmp_path / "evil.pt", marker, payload)
    for load in (load_checkpoint, PoseEstimator.from_checkpoint):
        with pytest.raises(UnsafePickleError) as caught:
            load(path)
        message = str(caught.value)
        assert str(path) in message and refused_global(marker, payload) in message
        assert f"hspose convert-checkpoint --trust {path}" in message
    assert not marker.exists()


def test_written_checkpoints_need_no_allow_list(synthetic_root, tmp_path):
    train(load_config(None, tiny_overrides(synthetic_root, tmp_path, 2)))
    data = torch.load(latest_checkpoint(tmp_path), weights_only=True)  # torch's own, no numpy allowed
    name, keys, *rest = data["rng"]["numpy"]
    assert name == "MT19937" and torch.is_tensor(keys) and keys.dtype == torch.int64 and keys.shape == (624,)


def test_numpy_values_of_older_checkpoints_still_load_and_resume(synthetic_root, tmp_path):
    """Before the plain form, the numpy RNG state was an ndarray: read through the checked constructors."""
    train(load_config(None, tiny_overrides(synthetic_root, tmp_path, 2)))
    path = latest_checkpoint(tmp_path)
    data = torch.load(path, weights_only=True)
    name, keys, *rest = data["rng"]["numpy"]
    old_state = (name, keys.numpy().astype(np.uint32), *rest)
    data["rng"]["numpy"] = old_state
    data["extra_numbers"] = [np.float32(0.5), np.int64(7)]
    data["checksum"] = tensor_checksum(data)  # as the old writer computed it: over the tensors only
    torch.save(data, path)
    with pytest.raises(pickle.UnpicklingError):
        torch.load(path, weights_only=True)
    loaded = load_checkpoint(path)
    assert isinstance(loaded["rng"]["numpy"][1], np.ndarray) and loaded["rng"]["numpy"][1].dtype == np.uint32
    assert loaded["extra_numbers"] == [0.5, 7] and isinstance(loaded["extra_numbers"][1], np.int64)
    trainer = Trainer(load_config(None, tiny_overrides(synthetic_root, tmp_path, 4)), resume=True)
    assert trainer.step == 2
    state = np.random.get_state()
    assert np.array_equal(state[1], old_state[1]) and state[2:] == tuple(old_state[2:])


def _rewrite_pickle(path, old: bytes, new: bytes):
    """Replace bytes inside a torch.save zip's data.pkl (the archive rewritten member by member)."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(buffer, "w", zipfile.ZIP_STORED) as dst:
        for info in src.infolist():
            content = src.read(info)
            if info.filename.endswith("data.pkl"):
                assert old in content
                content = content.replace(old, new)
            dst.writestr(info, content)
    path.write_bytes(buffer.getvalue())


def test_a_numpy_dtype_state_that_hides_objects_is_refused(tmp_path):
    path = tmp_path / "bent.pt"
    torch.save({"value": np.float64(1.0)}, path)
    _rewrite_pickle(path, b"X\x02\x00\x00\x00f8", b"X\x02\x00\x00\x00O8")  # object dtype, object flags 0
    with pytest.raises(UnsafePickleError, match=r"bent\.pt.*numpy dtype"):
        load_checkpoint(path)


def test_official_checkpoints_load_with_weights_only(tmp_path):
    from official_weights import make_official_state_dict

    weights = make_official_state_dict("hspose_k20", 4)
    parameter = torch.nn.Parameter(torch.zeros(3))
    optimizer = torch.optim.Adam([parameter], lr=1e-3)
    parameter.grad = torch.ones(3)
    optimizer.step()
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda it: 0.5)
    official = tmp_path / "model.pth"
    torch.save({"seed": 4, "epoch": 149, "posenet_state_dict": weights, "scheduler": scheduler.state_dict(),
                "optimizer": optimizer.state_dict()}, official)
    data = load_checkpoint(official)
    assert data["source"] == "official" and data["epoch"] == 149
    torch.load(official, weights_only=True)


def test_convert_checkpoint_trust_rewrites_a_trusted_file(tmp_path):
    import datetime

    old = tmp_path / "old.pt"
    payload = small_payload()
    save_checkpoint(old, payload)
    data = torch.load(old, weights_only=True)
    data["made"] = datetime.date(2024, 1, 2)  # a harmless type outside the allow-list
    torch.save(data, old)
    with pytest.raises(UnsafePickleError, match="datetime.date.*convert-checkpoint --trust"):
        load_checkpoint(old)
    new = tmp_path / "new.pt"
    assert main(["convert-checkpoint", str(old), str(new)]) == 2  # refused without --trust, nothing written
    assert not new.exists()
    assert main(["convert-checkpoint", "--trust", str(old), str(new)]) == 0
    rewritten = load_checkpoint(new)
    assert rewritten["made"] == "2024-01-02"  # the foreign type kept as its text
    torch.load(new, weights_only=True)
    for key, value in payload["model"].items():
        assert torch.equal(rewritten["model"][key], value), key


def _run_cli(*args):
    proc = subprocess.run([sys.executable, "-m", "hspose.cli", *map(str, args)], env=ENV, capture_output=True,
                          text=True, timeout=300)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    return proc.returncode, lines


def _assert_one_line(code, lines, *expected, log_lines=False):
    """Exit code 2 and one error line naming ``expected``: the only line, or (``log_lines``) the
    last after the run's INFO / WARNING log lines."""
    assert code == 2, lines
    assert len(lines) == 1 or (log_lines and all(" INFO " in line or " WARNING " in line for line in lines[:-1])), lines
    assert " ERROR " in lines[-1] and all(e in lines[-1] for e in expected), lines
    assert not any("Traceback" in line for line in lines)


def test_cli_predict_refuses_a_hostile_checkpoint(tmp_path):
    marker = tmp_path / "ran"
    checkpoint = write_hostile_checkpoint(tmp_path / "evil.pt", marker, "os.system")
    depth = np.zeros((48, 64), np.uint16)
    depth[10:30, 10:30] = 600
    Image.fromarray(depth).save(tmp_path / "depth.png")
    mask = np.full((48, 64), 255, np.uint8)
    mask[10:30, 10:30] = 1
    Image.fromarray(mask).save(tmp_path / "mask.png")
    code, lines = _run_cli("predict", "--depth", tmp_path / "depth.png", "--intrinsics", "real275", "--masks",
                           tmp_path / "mask.png", "--categories", "mug", "--checkpoint", checkpoint,
                           "--out", tmp_path / "poses.json")
    _assert_one_line(code, lines, str(checkpoint), refused_global(marker, "os.system"), "--trust")
    assert not marker.exists() and not (tmp_path / "poses.json").exists()


def test_cli_evaluate_results_refuses_a_hostile_pickle(tmp_path):
    marker = tmp_path / "ran"
    folder = tmp_path / "results"
    folder.mkdir()
    path = write_hostile_pickle(folder / "results_0000.pkl", marker, "eval", around={"gt_class_ids": [1]})
    code, lines = _run_cli("evaluate-results", folder, "--out", tmp_path / "report")
    _assert_one_line(code, lines, str(path), "builtins.eval")
    assert not marker.exists()


@pytest.mark.parametrize("hostile", ["model points", "every label"])
def test_cli_train_refuses_hostile_data(synthetic_root, tmp_path, hostile):
    root = tmp_path / "data"
    shutil.copytree(synthetic_root, root, ignore=shutil.ignore_patterns(".hspose_index"))
    marker = tmp_path / "ran"
    if hostile == "model points":
        targets = sorted((root / "obj_models").glob("real_train*.pkl"))[:1]
    else:
        targets = sorted((root / "Real" / "train").rglob("*_label.pkl"))
    assert targets
    for target in targets:
        write_hostile_pickle(target, marker, "subprocess.call", around=pickle.loads(target.read_bytes()))
    empty = tmp_path / "empty.yaml"
    empty.write_text("{}\n")
    out = tmp_path / "run"
    args = sum((["--set", o] for o in tiny_overrides(root, out, 2)), [])
    code, lines = _run_cli("train", empty, *args)
    _assert_one_line(code, lines, str(targets[0]), "subprocess.call", log_lines=hostile == "every label")
    if hostile == "every label":  # each refused label is a frame left out: three named, then the count
        warned = [line for line in lines if " WARNING " in line]
        assert len(warned) == 4 and f"{len(targets)} of {len(targets)} frames left out" in warned[-1]
    assert not marker.exists() and not out.exists()
