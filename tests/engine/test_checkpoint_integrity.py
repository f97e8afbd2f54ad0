"""Checkpoint checksums, the resume fallback to the newest intact checkpoint, orphan temp files."""

import logging

import pytest
import torch
from engine_helpers import tiny_overrides

from hspose.checkpoint import load_checkpoint, save_checkpoint, tensor_checksum
from hspose.config import load_config
from hspose.engine.train import Trainer, train
from hspose.fileio import remove_orphan_temps


def _payload():
    return {"model_config": {"a": 1}, "model": {"w": torch.arange(12, dtype=torch.float32).reshape(3, 4),
                                                "n": torch.tensor(3)},
            "optimizer": {"state": {0: {"exp_avg": torch.ones(4)}}, "param_groups": []}}


def _flip_tensor_bytes(path, count=64):
    """Corrupt bytes inside the stored float data of ``w`` (the zip entry stays readable)."""
    raw = bytearray(path.read_bytes())
    marker = torch.arange(12, dtype=torch.float32)[5:9].numpy().tobytes()
    at = raw.find(marker)
    assert at > 0, "tensor bytes not found in the file"
    for i in range(at, at + min(count, len(marker))):
        raw[i] ^= 0xFF
    path.write_bytes(bytes(raw))


def test_checksum_round_trip_and_detects_flipped_tensor_bytes(tmp_path):
    path = save_checkpoint(tmp_path / "c.pt", _payload())
    data = load_checkpoint(path)
    assert data["checksum"] == tensor_checksum(data) and torch.equal(data["model"]["w"], _payload()["model"]["w"])
    _flip_tensor_bytes(path, 16)
    with pytest.raises(ValueError, match="damaged: its tensors do not match the stored checksum"):
        load_checkpoint(path)


def test_checksum_covers_names_dtypes_and_optimizer_state():
    base = tensor_checksum(_payload())
    other = _payload()
    other["optimizer"]["state"][0]["exp_avg"][2] = 1.0000001
    assert tensor_checksum(other) != base
    renamed = _payload()
    renamed["model"]["v"] = renamed["model"].pop("w")
    assert tensor_checksum(renamed) != base
    retyped = _payload()
    retyped["model"]["n"] = torch.tensor(3, dtype=torch.int32)
    assert tensor_checksum(retyped) != base


def test_version_1_checkpoints_without_checksum_still_load(tmp_path):
    path = tmp_path / "old.pt"
    torch.save({"format": "hspose-checkpoint", "version": 1, **_payload()}, path)
    assert load_checkpoint(path)["model"]["n"] == 3


def test_orphan_temps_are_removed(tmp_path):
    (tmp_path / ".step_0000004.pt.abc123de.tmp").write_bytes(b"x" * 100)
    keep = [tmp_path / "step_0000004.pt", tmp_path / "notes.tmp", tmp_path / ".hidden"]
    for p in keep:
        p.write_bytes(b"y")
    removed = remove_orphan_temps(tmp_path)
    assert [p.name for p in removed] == [".step_0000004.pt.abc123de.tmp"]
    assert all(p.exists() for p in keep)


def test_resume_falls_back_to_newest_intact_checkpoint(synthetic_root, tmp_path, caplog):
    overrides = tiny_overrides(synthetic_root, tmp_path, 4)
    train(load_config(None, overrides))
    newest = tmp_path / "checkpoints" / "step_0000004.pt"
    raw = bytearray(newest.read_bytes())
    middle = len(raw) // 2
    raw[middle:middle + 4096] = bytes(b ^ 0x5A for b in raw[middle:middle + 4096])
    newest.write_bytes(bytes(raw))
    (tmp_path / "checkpoints" / ".step_0000006.pt.zz9zz9zz.tmp").write_bytes(b"partial")
    with caplog.at_level(logging.WARNING, logger="hspose"):
        trainer = Trainer(load_config(None, tiny_overrides(synthetic_root, tmp_path, 6)), resume=True)
    assert trainer.step == 2
    assert "step_0000004.pt" in caplog.text and "resuming from" in caplog.text and "step_0000002.pt" in caplog.text
    trainer.run()
    assert not (tmp_path / "checkpoints" / ".step_0000006.pt.zz9zz9zz.tmp").exists()
    assert load_checkpoint(tmp_path / "checkpoints" / "step_0000006.pt")["step"] == 6


def test_resume_with_every_checkpoint_damaged_is_an_error(synthetic_root, tmp_path):
    train(load_config(None, tiny_overrides(synthetic_root, tmp_path, 2)))
    for path in (tmp_path / "checkpoints").glob("step_*.pt"):
        path.write_bytes(b"garbage")
    with pytest.raises(ValueError, match="no intact checkpoint"):
        Trainer(load_config(None, tiny_overrides(synthetic_root, tmp_path, 4)), resume=True)
