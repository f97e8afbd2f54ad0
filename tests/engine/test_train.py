import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from engine_helpers import kill_run, paused_train_cmd, tiny_overrides, wait_for

from hspose.checkpoint import load_checkpoint, save_checkpoint
from hspose.config import load_config
from hspose.engine.train import Trainer, latest_checkpoint, train

ENV = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "PYTHONUNBUFFERED": "1"}


def hspose_cmd(*args):
    return [sys.executable, "-m", "hspose.cli", *args]


def assert_same_state(a, b):
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


@pytest.mark.slow  # two training runs, one in a killed subprocess
def test_resume_after_sigkill_is_bit_exact(synthetic_root, tmp_path):
    steps = 8
    reference = train(load_config(None, tiny_overrides(synthetic_root, tmp_path / "straight", steps)))
    assert reference["step"] == steps

    out = tmp_path / "killed"
    # hspose train needs a config file; an empty YAML gives the defaults, the overrides do the rest
    empty = tmp_path / "empty.yaml"
    empty.write_text("{}\n")
    args = sum((["--set", o] for o in tiny_overrides(synthetic_root, out, steps, **{"train.checkpoint_every": 3})), [])
    held = tmp_path / "held"
    proc = subprocess.Popen(paused_train_cmd(3, held, "train", str(empty), *args), env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        wait_for(held.exists, proc, "its checkpoint of step 3")  # the run is held there until killed
    finally:
        kill_run(proc)
    killed_at = latest_checkpoint(out)
    assert killed_at is not None and int(killed_at.stem.split("_")[1]) == 3

    resumed = train(load_config(None, tiny_overrides(synthetic_root, out, steps, **{"train.checkpoint_every": 3})),
                    resume=True)
    assert resumed["step"] == steps
    a = load_checkpoint(tmp_path / "straight" / "checkpoints" / f"step_{steps:07d}.pt")
    b = load_checkpoint(out / "checkpoints" / f"step_{steps:07d}.pt")
    assert_same_state(a["model"], b["model"])
    slow_a = [s["slow_buffer"] for s in a["optimizer"]["state"].values() if "slow_buffer" in s]
    slow_b = [s["slow_buffer"] for s in b["optimizer"]["state"].values() if "slow_buffer" in s]
    assert slow_a and all(torch.equal(x, y) for x, y in zip(slow_a, slow_b))


@pytest.mark.slow  # a training subprocess
def test_sigterm_saves_a_checkpoint_and_exits(synthetic_root, tmp_path):
    empty = tmp_path / "empty.yaml"
    empty.write_text("{}\n")
    out = tmp_path / "run"
    overrides = tiny_overrides(synthetic_root, out, 10_000, **{"train.checkpoint_every": 10_000})
    args = sum((["--set", o] for o in overrides), [])
    proc = subprocess.Popen(hspose_cmd("train", str(empty), *args), env=ENV, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    metrics = out / "metrics.jsonl"
    try:
        # the first logged step: training is under way (and its signal handler installed)
        wait_for(lambda: metrics.is_file() and metrics.stat().st_size > 0, proc, "its first logged step")
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, stderr[-2000:]
    last = latest_checkpoint(out)
    assert last is not None and 0 < load_checkpoint(last)["step"] < 10_000


def test_non_finite_loss_is_skipped(synthetic_root, tmp_path):
    trainer = Trainer(load_config(None, tiny_overrides(synthetic_root, tmp_path, 3)))
    batch = next(iter(trainer.loader()))
    before = {k: v.clone() for k, v in trainer.model.state_dict().items() if v.is_floating_point()}
    original = trainer.criterion.__call__

    def poisoned(output, target):
        terms = original(output, target)
        terms["translation"] = terms["translation"] * float("nan")
        return terms

    trainer.criterion = poisoned
    values, finite = trainer.train_step(batch)
    assert not finite and math.isnan(values["total"]) and trainer.skipped_steps == 1 and trainer.step == 1
    after = trainer.model.state_dict()
    # parameters unchanged (BatchNorm running statistics do move in the forward)
    for name, p in trainer.model.named_parameters():
        assert torch.equal(p, before[name]), name
    assert after is not None


def test_resume_refuses_another_model(synthetic_root, tmp_path):
    train(load_config(None, tiny_overrides(synthetic_root, tmp_path, 2)))
    other = tiny_overrides(synthetic_root, tmp_path, 4, **{"model.preset": "A0"})
    with pytest.raises(ValueError, match="another model configuration"):
        Trainer(load_config(None, other), resume=True)


def test_resume_of_a_checkpoint_written_before_the_training_branch_widths_were_recorded(synthetic_root, tmp_path):
    # checkpoints from before HSPoseConfig had reconstruction_hidden / box_face_hidden lack the keys;
    # they hold the defaults, so they resume
    train(load_config(None, tiny_overrides(synthetic_root, tmp_path, 2)))
    path = latest_checkpoint(tmp_path)
    data = load_checkpoint(path)
    for key in ("reconstruction_hidden", "box_face_hidden"):
        del data["model_config"][key]
    save_checkpoint(path, data)
    assert Trainer(load_config(None, tiny_overrides(synthetic_root, tmp_path, 4)), resume=True).step == 2
    # a recorded width that differs from the run's is still another model
    data["model_config"]["box_face_hidden"] = [8, 8, 8]
    save_checkpoint(path, data)
    with pytest.raises(ValueError, match="another model configuration"):
        Trainer(load_config(None, tiny_overrides(synthetic_root, tmp_path, 4)), resume=True)


@pytest.mark.slow
def test_smoke_training_reduces_loss_and_pose_error(synthetic_root, tmp_path):
    """A short CPU run: the loss falls and the held-out y-axis error drops well below the untrained model's."""
    import json

    import numpy as np

    from hspose.checkpoint import load_model
    from hspose.engine.evaluate import evaluate_model

    steps = 120
    overrides = tiny_overrides(synthetic_root, tmp_path, steps, **{
        "train.batch_size": 8, "train.checkpoint_every": steps, "optim.lr": 3e-3, "optim.warmup_steps": 5,
        "model.encoder_channels": "[16, 16, 32, 32, 32]", "model.head_hidden": "[64, 32, 32]",
        "model.head_dropout": 0.0, "train.precise_bn_batches": 5})
    config = load_config(None, overrides)
    train(config)
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    first = np.mean([r["total"] for r in records[:10]])
    last = np.mean([r["total"] for r in records[-10:]])
    assert last < 0.8 * first, (first, last)

    def y_axis_error_deg(checkpoint):
        result = evaluate_model(load_model(checkpoint), config, detections=None, split="real_test")
        errors = []
        for frame in result["frames"]:
            scaled = frame["gt_RTs"][:, :3, :3]
            gt_rotations = scaled / np.cbrt(np.linalg.det(scaled))[:, None, None]
            for rt in frame["pred_RTs"]:
                nearest = np.argmin(((frame["gt_RTs"][:, :3, 3] - rt[:3, 3]) ** 2).sum(-1))
                cosine = np.clip(rt[:3, 1] @ gt_rotations[nearest][:, 1], -1.0, 1.0)
                errors.append(np.degrees(np.arccos(cosine)))
        return float(np.mean(errors))

    untrained = y_axis_error_deg(tmp_path / "checkpoints" / "step_0000000.pt")
    trained = y_axis_error_deg(tmp_path / "checkpoints" / f"step_{steps:07d}.pt")
    assert trained < 0.8 * untrained, (untrained, trained)


@pytest.mark.slow  # DDP: two torchrun processes
def test_torchrun_two_processes_match_single_process(synthetic_root, tmp_path):
    """One DDP step on 2 gloo ranks equals the single-process step over both ranks' samples."""
    from hspose.data.datasets import MixedSourceSampler
    from hspose.engine.train import _collate, _RankSampler

    empty = tmp_path / "empty.yaml"
    empty.write_text("{}\n")
    out = tmp_path / "ddp"
    # no augmentation and no dropout: their per-rank draws would differ from a single process by design
    extra = {"augment.p_box": 0, "augment.p_pose": 0, "augment.p_cage": 0, "augment.p_stretch": 0,
             "model.head_dropout": 0.0, "train.checkpoint_every": 1}
    overrides = tiny_overrides(synthetic_root, out, 1, **extra)
    args = sum((["--set", o] for o in overrides), [])
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "hspose.cli",
           "train", str(empty), *args]
    done = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    ddp = load_checkpoint(out / "checkpoints" / "step_0000001.pt")
    assert ddp["world_size"] == 2

    # The reference: the same initial model, each rank's half-batch forwarded on its own (BatchNorm
    # statistics are per rank), gradients averaged as DDP's all-reduce does, then one step.
    config = load_config(None, tiny_overrides(synthetic_root, tmp_path / "single", 1, **extra))
    trainer = Trainer(config)
    dataset = trainer.loader().dataset
    base = MixedSourceSampler(dataset.sizes, [1.0], num_samples=2 * config.train.batch_size, seed=config.seed)
    grads = None
    trainer.model.train()
    for rank in range(2):
        indices = list(_RankSampler(base, config.train.batch_size, rank, 2, 0, 1))
        batch = _collate([dataset[i] for i in indices])
        generator = torch.Generator().manual_seed(config.seed + 2)
        output = trainer.model(batch.points, batch.category, generator=generator)
        loss = torch.stack(list(trainer.criterion(output, batch).values())).sum()
        rank_grads = torch.autograd.grad(loss, list(trainer.model.parameters()))
        grads = rank_grads if grads is None else [a + b for a, b in zip(grads, rank_grads)]
    for p, g in zip(trainer.model.parameters(), grads):
        p.grad = g / 2
    torch.nn.utils.clip_grad_norm_(trainer.model.parameters(), config.optim.grad_clip)
    trainer.optimizer.step()
    for name, p in trainer.model.named_parameters():
        torch.testing.assert_close(ddp["model"][name], p.detach(), rtol=1e-5, atol=1e-6, msg=name)


def test_train_cli_errors(tmp_path):
    from hspose.cli import main

    assert main(["train", str(tmp_path / "missing.yaml")]) == 2
    bad = tmp_path / "bad.yaml"
    bad.write_text("train: {stepz: 3}\n")
    assert main(["train", str(bad)]) == 2
    assert Path(tmp_path).exists()


def test_periodic_validation_and_tensorboard(synthetic_root, tmp_path):
    overrides = tiny_overrides(synthetic_root, tmp_path, 2, **{"eval.every": 2, "eval.detections": "null",
                                                              "train.tensorboard": "true"})
    train(load_config(None, overrides))
    log_text = (tmp_path / "train.log").read_text()
    assert "validation at step 2" in log_text and "5°5cm" in log_text
    events = list((tmp_path / "tensorboard").glob("events.out.tfevents.*"))
    assert events and events[0].stat().st_size > 0


def test_the_trainer_leaves_the_thread_count_to_its_caller(synthetic_root, tmp_path):
    """Trainer() changes no process-wide setting; run() computes at train.threads and restores the caller's."""
    from hspose.engine.hooks import HookBase
    from hspose.engine.train import training_threads

    class Seen(HookBase):
        def __init__(self):
            self.threads = []

        def after_step(self):
            self.threads.append(torch.get_num_threads())

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        config = load_config(None, tiny_overrides(synthetic_root, tmp_path, 1, **{"train.threads": 1}))
        assert training_threads(config) == 1
        trainer = Trainer(config)
        assert torch.get_num_threads() == 2
        seen = Seen()
        trainer.register_hooks(trainer.build_hooks() + [seen])
        assert trainer.run()["step"] == 1
        assert seen.threads == [1] and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    defaults = load_config(None, tiny_overrides(synthetic_root, tmp_path, 1, **{"train.threads": "null",
                                                                                "data.workers": 1}))
    assert training_threads(defaults) == max(1, (os.cpu_count() or 2) - 1)
