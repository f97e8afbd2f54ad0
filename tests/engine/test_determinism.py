"""Bit-reproducible training at the default thread and loader-worker counts (2 threads, 2 workers)."""

import os
import subprocess

import pytest
import torch
from engine_helpers import kill_run, paused_train_cmd, tiny_overrides, wait_for

from hspose.checkpoint import load_checkpoint
from hspose.config import load_config
from hspose.engine.train import latest_checkpoint, train

pytestmark = pytest.mark.slow  # several training runs at the default thread and worker counts

ENV = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "PYTHONUNBUFFERED": "1"}
STEPS = 6
# The defaults: 2 torch threads, 2 loader workers. Network, batch and cloud large enough that the
# gather backward takes its multi-threaded path: with train.deterministic=false two runs of exactly
# this setting ended 2.4e-7 apart (measured once by hand; a test cannot rely on a race showing).
DEFAULTS = {"train.threads": 2, "data.workers": 2, "train.batch_size": 4, "data.num_points": 512,
            "model.encoder_channels": "[16, 16, 32, 32, 64]", "model.head_hidden": "[64, 32, 32]",
            "train.checkpoint_every": 2}


def _overrides(root, out, **extra):
    return tiny_overrides(root, out, STEPS, **{**DEFAULTS, **extra})


def _tensors(checkpoint):
    model = checkpoint["model"]
    optimizer = [t for state in checkpoint["optimizer"]["state"].values() for t in state.values()
                 if isinstance(t, torch.Tensor)]
    return model, optimizer


def assert_identical(path_a, path_b):
    (model_a, opt_a), (model_b, opt_b) = _tensors(load_checkpoint(path_a)), _tensors(load_checkpoint(path_b))
    assert model_a.keys() == model_b.keys()
    differing = [k for k in model_a if not torch.equal(model_a[k], model_b[k])]
    assert not differing, f"{len(differing)} tensors differ, e.g. {differing[:3]}"
    assert len(opt_a) == len(opt_b) and all(torch.equal(a, b) for a, b in zip(opt_a, opt_b))


def test_two_runs_with_the_same_seed_give_identical_weights(synthetic_root, tmp_path):
    for name in ("a", "b"):
        train(load_config(None, _overrides(synthetic_root, tmp_path / name)))
    final = f"checkpoints/step_{STEPS:07d}.pt"
    assert_identical(tmp_path / "a" / final, tmp_path / "b" / final)


def test_sigkill_at_every_checkpoint_then_resume_equals_uninterrupted(synthetic_root, tmp_path):
    train(load_config(None, _overrides(synthetic_root, tmp_path / "straight")))
    out = tmp_path / "killed"
    empty = tmp_path / "empty.yaml"
    empty.write_text("{}\n")
    args = sum((["--set", o] for o in _overrides(synthetic_root, out)), [])
    for kill_after in (2, 4):  # every checkpoint before the last
        resume = ["--resume"] if kill_after > 2 else []
        held = tmp_path / f"held_{kill_after}"
        proc = subprocess.Popen(paused_train_cmd(kill_after, held, "train", str(empty), *args, *resume), env=ENV,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        try:  # the run is held right after this checkpoint until killed: no race with its next steps
            wait_for(held.exists, proc, f"its checkpoint of step {kill_after}")
        finally:
            kill_run(proc)
        last = latest_checkpoint(out)
        assert last is not None and int(last.stem.split("_")[1]) == kill_after
    train(load_config(None, _overrides(synthetic_root, out)), resume=True)
    final = f"checkpoints/step_{STEPS:07d}.pt"
    assert_identical(tmp_path / "straight" / final, out / final)
