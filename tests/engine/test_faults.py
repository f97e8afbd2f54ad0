"""Faults inside training, made real: ENOSPC at each writer, SIGKILL to a DataLoader worker, a file
truncated mid-run. Each ends in one line (or a counted skip) and loses nothing."""

import errno
import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from disk_faults import CHILD_PRELUDE, full_disk
from engine_helpers import tiny_overrides

from hspose.checkpoint import load_checkpoint
from hspose.config import load_config
from hspose.engine.hooks import HookBase
from hspose.engine.train import Trainer, train

ENV = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "PYTHONUNBUFFERED": "1"}
HERE = str(Path(__file__).parent)
STEPS = 6


def _overrides(root, out, **extra):
    return tiny_overrides(root, out, STEPS, **{"train.precise_bn_batches": 2, **extra})


@pytest.fixture(scope="module")
def reference(synthetic_root, tmp_path_factory):
    """The uninterrupted run every faulted-then-resumed run must equal."""
    out = tmp_path_factory.mktemp("reference")
    train(load_config(None, _overrides(synthetic_root, out)))
    return load_checkpoint(out / "checkpoints" / f"step_{STEPS:07d}.pt")


def _assert_equal_runs(a, b):
    assert a["step"] == b["step"] == STEPS
    for key, value in a["model"].items():
        assert torch.equal(value, b["model"][key]), key
    for index, state in a["optimizer"]["state"].items():
        for name, value in state.items():
            if torch.is_tensor(value):
                assert torch.equal(value, b["optimizer"]["state"][index][name]), (index, name)


def _temporaries(folder):
    return [p.name for p in Path(folder).rglob("*.tmp")]


@pytest.mark.parametrize("target", ["step_0000004.pt", f"step_{STEPS:07d}.pt", "metrics.jsonl", "train.log",
                                    "config.yaml"])
def test_a_full_disk_ends_the_run_naming_the_file_and_resume_is_bit_exact(synthetic_root, tmp_path, reference,
                                                                          target):
    """ENOSPC while writing a checkpoint (the last one after precise BN too), the metrics log, the
    run's log or its config: an OSError naming the file; the checkpoints before it are intact, no
    temporary is left, and --resume gives the uninterrupted run's weights bit for bit."""
    out = tmp_path / "run"
    # the logs take a few records before the disk is full; a checkpoint or the config none
    after = 700 if target in ("metrics.jsonl", "train.log") else 0
    with full_disk(lambda path: path.endswith(target) or f".{target}." in path, after), \
            pytest.raises(OSError) as caught:
        train(load_config(None, _overrides(synthetic_root, out)))
    assert caught.value.errno == errno.ENOSPC and caught.value.filename.endswith(target), caught.value
    assert not _temporaries(out)
    for checkpoint in (out / "checkpoints").glob("step_*.pt"):
        load_checkpoint(checkpoint)  # every checkpoint written before the fault is whole
    if target.endswith(".pt"):
        assert not (out / "checkpoints" / target).exists()
    train(load_config(None, _overrides(synthetic_root, out)), resume=True)
    _assert_equal_runs(load_checkpoint(out / "checkpoints" / f"step_{STEPS:07d}.pt"), reference)
    lines = (out / "metrics.jsonl").read_text().splitlines()
    assert all(json.loads(line) for line in lines)  # a line the full disk cut short was dropped


def test_full_disk_in_the_learning_curve_and_tensorboard(synthetic_root, tmp_path):
    for target, extra in (("learning_curve.jsonl", {"eval.curve_every": 2, "eval.curve_samples": 2}),
                          ("tfevents", {"train.tensorboard": "true"})):
        out = tmp_path / target
        with full_disk(lambda path, target=target: target in path, 300), pytest.raises(OSError) as caught:
            train(load_config(None, _overrides(synthetic_root, out, **extra)))
        assert caught.value.errno == errno.ENOSPC, caught.value
        assert target in caught.value.filename or caught.value.filename.endswith("tensorboard"), caught.value
        assert not _temporaries(out)


def test_cli_full_disk_at_a_checkpoint_is_one_line(synthetic_root, tmp_path):
    out = tmp_path / "run"
    empty = tmp_path / "empty.yaml"
    empty.write_text("{}\n")
    args = sum((["--set", o] for o in _overrides(synthetic_root, out)), [])
    prelude = CHILD_PRELUDE.format(here=HERE, pattern="step_0000004.pt", after=0)
    proc = subprocess.run([sys.executable, "-c", prelude, "train", str(empty), *args], env=ENV, capture_output=True,
                          text=True, timeout=600)
    errors = [line for line in proc.stderr.splitlines() if " ERROR " in line]
    assert proc.returncode == 2 and len(errors) == 1, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr and errors[0].endswith("step_0000004.pt: No space left on device")
    assert str(out / "checkpoints") in errors[0] and not _temporaries(out)


class _TruncateAt(HookBase):
    """After step ``step``: cut the depth PNGs of ``frames`` in half, as a failing disk or a sync would."""

    def __init__(self, step, files):
        self.step, self.files = step, files

    def after_step(self):
        if self.trainer.step == self.step:
            for path in self.files:
                data = path.read_bytes()
                path.write_bytes(data[: len(data) // 2])


def test_a_frame_truncated_mid_run_is_skipped_named_and_counted(synthetic_root, tmp_path, caplog):
    import shutil

    root = tmp_path / "data"
    shutil.copytree(synthetic_root, root)
    depths = sorted((root / "Real" / "train").rglob("*_depth.png"))
    bad = depths[: len(depths) // 2 + 1]
    out = tmp_path / "run"
    trainer = Trainer(load_config(None, tiny_overrides(root, out, 8)))
    trainer.register_hooks(trainer.build_hooks() + [_TruncateAt(2, bad)])
    with caplog.at_level(logging.WARNING, logger="hspose"):
        result = trainer.run()
    assert result["step"] == 8 and trainer.skipped_samples > 0
    skips = [r.getMessage() for r in caplog.records if "skipped an unreadable sample" in r.getMessage()]
    assert len(skips) == trainer.skipped_samples
    assert all(any(str(p) in message for p in bad) for message in skips), skips[:3]
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert records[1]["skipped_samples"] == 0 and records[-1]["skipped_samples"] == trainer.skipped_samples
    assert load_checkpoint(out / "checkpoints" / "step_0000008.pt")["skipped_samples"] == trainer.skipped_samples


def _children(pid):
    try:
        return [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


@pytest.mark.slow
def test_a_killed_dataloader_worker_is_one_line_saying_which_and_how_to_resume(synthetic_root, tmp_path):
    out = tmp_path / "run"
    empty = tmp_path / "empty.yaml"
    empty.write_text("{}\n")
    overrides = tiny_overrides(synthetic_root, out, 10_000, **{"data.workers": 2, "train.checkpoint_every": 2})
    proc = subprocess.Popen([sys.executable, "-m", "hspose.cli", "train", str(empty),
                             *sum((["--set", o] for o in overrides), [])], env=ENV, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while time.time() < deadline and not (out / "checkpoints" / "step_0000002.pt").exists():
        time.sleep(0.05)
    workers = _children(proc.pid)
    assert len(workers) >= 2, workers
    os.kill(workers[-1], signal.SIGKILL)
    _, stderr = proc.communicate(timeout=300)
    errors = [line for line in stderr.splitlines() if " ERROR " in line]
    assert proc.returncode == 1 and len(errors) == 1 and "Traceback" not in stderr, stderr[-3000:]
    message = errors[0]
    assert f"pid {workers[-1]}" in message and "DataLoader worker" in message and "SIGKILL" in message
    assert "--resume" in message and "step_" in message and "Real/" in message
