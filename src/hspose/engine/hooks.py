"""Trainer hooks: everything around the optimisation step, as plug-ins (Detectron2's ``HookBase``).

    trainer.register_hooks([MetricsLogger(50), PeriodicCheckpointer(1000), ...])
    before_train()                      once, after resuming, before the first step
    before_step() / after_step()        around every step; ``trainer.step`` counts finished steps
    after_train()                       once, also when training stops on an error or a signal

Hooks run in their registration order. A hook reaches the run through ``self.trainer``:
``step``, ``last_values`` (the step's named losses), ``writer`` (TensorBoard or None),
``out_dir``, ``config``, ``model``, ``is_main`` and ``request_stop()``. Adding a logger, EMA
weights or another evaluation is a new hook, not an edit of the loop.
"""

from __future__ import annotations

import json
import logging
import signal
from typing import Any

import numpy as np
import torch

from hspose.structures import collate

__all__ = ["HookBase", "ProgressBar", "MetricsLogger", "TensorBoardWriter", "PeriodicValidation", "LearningCurve",
           "PreciseBatchNorm", "PeriodicCheckpointer", "SignalHandler", "axis_errors_deg", "constant_axes"]

log = logging.getLogger("hspose.train")


class HookBase:
    """Does nothing; subclasses override the moments they need. ``trainer`` is set on registration."""

    trainer: Any  # the hspose.engine.train.Trainer that registered it (not imported: it imports this module)

    def before_train(self) -> None:
        pass

    def before_step(self) -> None:
        pass

    def after_step(self) -> None:
        pass

    def after_train(self) -> None:
        pass


def _due(step: int, every: int, last: int) -> bool:
    return bool(every) and (step % every == 0 or step == last)


class ProgressBar(HookBase):
    """A tqdm bar with the running loss and the training throughput."""

    def before_train(self) -> None:
        from tqdm import tqdm

        t = self.trainer
        self.bar = tqdm(total=t.config.train.steps, initial=t.step, disable=not t.is_main, desc=t.config.name,
                        unit="step", dynamic_ncols=True)

    def after_step(self) -> None:
        self.bar.update(1)
        self.bar.set_postfix(loss=f"{self.trainer.last_values['total']:.3f}",
                             samples_s=f"{self.trainer.samples_per_s:.1f}")

    def after_train(self) -> None:
        if hasattr(self, "bar"):
            self.bar.close()


class TensorBoardWriter(HookBase):
    """Opens ``out_dir/tensorboard`` as ``trainer.writer`` for the hooks after it; register it first."""

    def before_train(self) -> None:
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            log.warning("tensorboard is not installed; install hspose[tb] for TensorBoard logs")
            return
        self.trainer.writer = SummaryWriter(str(self.trainer.out_dir / "tensorboard"))

    def after_train(self) -> None:
        if self.trainer.writer is not None:
            self.trainer.writer.close()
            self.trainer.writer = None


class MetricsLogger(HookBase):
    """Every ``every`` steps (and at the last): a line of ``metrics.jsonl``, the log and TensorBoard."""

    def __init__(self, every: int):
        self.every = every
        self.file = None

    def before_train(self) -> None:
        self.file = open(self.trainer.out_dir / "metrics.jsonl", "a")  # noqa: SIM115 (closed in after_train)

    def after_step(self) -> None:
        t = self.trainer
        if not _due(t.step, self.every, t.config.train.steps):
            return
        values = t.last_values
        lr = t.optimizer.param_groups[0]["lr"]
        record = {"step": t.step, "lr": lr, "samples_per_s": t.samples_per_s, "data_fraction": t.data_fraction,
                  "skipped_steps": t.skipped_steps, **values}
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()
        log.info("step %d loss %.4f lr %.2e %.1f samples/s", t.step, values["total"], lr, t.samples_per_s)
        if t.writer is not None:
            for key, value in values.items():
                t.writer.add_scalar(f"loss/{key}", value, t.step)
            t.writer.add_scalar("train/lr", lr, t.step)
            t.writer.add_scalar("train/samples_per_s", t.samples_per_s, t.step)

    def after_train(self) -> None:
        if self.file is not None:
            self.file.close()
            self.file = None


class PeriodicValidation(HookBase):
    """The NOCS evaluation of ``eval.split`` every ``every`` steps (``eval.every``), logged."""

    def __init__(self, every: int):
        self.every = every

    def after_step(self) -> None:
        t = self.trainer
        if not (self.every and t.step % self.every == 0):
            return
        from hspose.engine.evaluate import evaluate_model

        ecfg = t.config.eval
        result = evaluate_model(t.model, t.config, split=ecfg.split, detections=ecfg.detections, seed=ecfg.seed,
                                max_frames=ecfg.max_frames)
        summary = result["metrics"].summary()["mean"]
        log.info("validation at step %d: %s", t.step, {k: round(v * 100, 1) for k, v in summary.items()})
        if t.writer is not None:
            for key, value in summary.items():
                t.writer.add_scalar(f"val/{key}", value * 100, t.step)


def axis_errors_deg(axis_y, axis_x, translation, rotation, gt_translation, x_valid) -> dict[str, float]:
    """Median y-axis, x-axis (samples with a defined x axis) and translation errors, degrees and cm."""
    def angle(a, b):
        return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0)))

    y = angle(axis_y, rotation[:, :, 1])
    x = angle(axis_x, rotation[:, :, 0])[x_valid]
    t = np.linalg.norm(translation - gt_translation, axis=-1) * 100
    return {"y_deg": float(np.median(y)), "x_deg": float(np.median(x)) if len(x) else float("nan"),
            "t_cm": float(np.median(t))}


def constant_axes(rotations: np.ndarray, x_valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The constant-direction predictor: the mean y axis (and mean x axis of the x-valid samples)."""
    y = rotations[:, :, 1].mean(0)
    x = rotations[x_valid][:, :, 0].mean(0) if x_valid.any() else np.array([1.0, 0.0, 0.0])
    return y / np.linalg.norm(y), x / np.linalg.norm(x)


class LearningCurve(HookBase):
    """Held-out median axis and translation errors on a fixed subset, every ``every`` steps.

    The subset is ``num_samples`` items of ``dataset`` (a :class:`~hspose.data.datasets.PoseDataset`,
    each item's draw 0: the same clouds every time), predicted in eval mode with one fixed pooling
    generator. Each record also holds the constant predictor's errors (the training set's mean
    axes, ``constant``) on the same samples, the yardstick that needs no learning. Records go to
    ``out_dir/learning_curve.jsonl``, the log and TensorBoard.
    """

    def __init__(self, every: int, dataset, num_samples: int, constant: tuple[np.ndarray, np.ndarray],
                 seed: int = 0, batch_size: int = 16):
        self.every, self.dataset, self.constant, self.seed = every, dataset, constant, seed
        count = min(num_samples, len(dataset))
        self.items = np.linspace(0, len(dataset) - 1, count).round().astype(int) if count else np.zeros(0, int)
        self.batch_size = batch_size
        self.batches = None

    def _load(self) -> None:
        self.batches = [collate([self.dataset.sample(int(i)) for i in self.items[s:s + self.batch_size]])
                        for s in range(0, len(self.items), self.batch_size)]

    def evaluate(self) -> dict[str, float]:
        """The errors of the current model, and of the constant predictor, on the subset."""
        from hspose.losses._common import rotational_y

        if self.batches is None:
            self._load()
        model = self.trainer.model
        was_training = model.training
        model.eval()
        generator = torch.Generator().manual_seed(self.seed)
        parts = {k: [] for k in ("y", "x", "t", "R", "gt_t", "valid")}
        device = self.trainer.device
        with torch.no_grad():
            for batch in self.batches:
                out = model(batch.points.to(device), batch.category.to(device), generator=generator)
                parts["y"].append(out.axis_y.double().cpu().numpy())
                parts["x"].append(out.axis_x.double().cpu().numpy())
                parts["t"].append(out.translation.double().cpu().numpy())
                parts["R"].append(batch.rotation.double().numpy())
                parts["gt_t"].append(batch.translation.double().numpy())
                parts["valid"].append((~rotational_y(batch.symmetry)).numpy())
        model.train(was_training)
        a = {k: np.concatenate(v) for k, v in parts.items()}
        result = axis_errors_deg(a["y"], a["x"], a["t"], a["R"], a["gt_t"], a["valid"])
        cy, cx = self.constant
        n = len(a["y"])
        constant = axis_errors_deg(np.tile(cy, (n, 1)), np.tile(cx, (n, 1)), a["gt_t"], a["R"], a["gt_t"],
                                   a["valid"])
        result.update({"constant_y_deg": constant["y_deg"], "constant_x_deg": constant["x_deg"]})
        return result

    def before_train(self) -> None:
        self.path = self.trainer.out_dir / "learning_curve.jsonl"
        if self.trainer.step == 0 and self.every and len(self.items):
            self._record()

    def after_step(self) -> None:
        if len(self.items) and _due(self.trainer.step, self.every, self.trainer.config.train.steps):
            self._record()

    def _record(self) -> None:
        t = self.trainer
        record = {"step": t.step, **self.evaluate()}
        with open(self.path, "a") as handle:
            handle.write(json.dumps(record) + "\n")
        log.info("learning curve at step %d: y %.1f° x %.1f° t %.2f cm (constant predictor y %.1f° x %.1f°)",
                 t.step, record["y_deg"], record["x_deg"], record["t_cm"], record["constant_y_deg"],
                 record["constant_x_deg"])
        if t.writer is not None:
            for key in ("y_deg", "x_deg", "t_cm"):
                t.writer.add_scalar(f"curve/{key}", record[key], t.step)


class PreciseBatchNorm(HookBase):
    """After the last step: BatchNorm running statistics recomputed over ``num_batches`` batches."""

    def __init__(self, num_batches: int):
        self.num_batches = num_batches

    def after_step(self) -> None:
        t = self.trainer
        if t.step == t.config.train.steps and self.num_batches:
            t.recompute_batch_norm(self.num_batches)


class PeriodicCheckpointer(HookBase):
    """The untrained model at step 0, then every ``every`` steps, the last step and on a stop request."""

    def __init__(self, every: int):
        self.every = every

    def before_train(self) -> None:
        if self.trainer.step == 0:
            self.trainer.save()  # the untrained model: the baseline every evaluation of this run is compared to

    def after_step(self) -> None:
        t = self.trainer
        if _due(t.step, self.every, t.config.train.steps) or t.stop_requested:
            t.save()


class SignalHandler(HookBase):
    """SIGINT / SIGTERM: finish the step, checkpoint (register before the checkpointer's check), stop."""

    def before_train(self) -> None:
        self.previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}

    def _on_signal(self, signum, frame) -> None:
        self.trainer.request_stop(signum)
        log.warning("signal %d: saving a checkpoint after this step", signum)

    def after_train(self) -> None:
        for s, handler in getattr(self, "previous", {}).items():
            signal.signal(s, handler)
