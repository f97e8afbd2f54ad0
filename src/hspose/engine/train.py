"""The training loop: data → augmentation → HS-Pose → criterion → Ranger, with exact resume.

    batch = augmenter(batch, augment_generator)                  # outside the model
    output = model(batch.points, batch.category, generator=pool_generator)
    terms = criterion(output, batch)                             # named, already weighted
    loss = sum(terms.values())                                   # skipped (and counted) if not finite

Everything random is either a pure function of (seed, sample position) — the data — or a
generator whose state is checkpointed — augmentation, pooling, dropout — so a run killed at
any point and resumed from its last checkpoint continues bit for bit (on CPU). Under
``torchrun`` the same loop runs with DistributedDataParallel; every rank draws its own share of
the sample positions and rank 0 alone writes checkpoints and logs.
"""

from __future__ import annotations

import json
import logging
import re
import sys
import time
import warnings
from pathlib import Path

import torch
import torch.distributed as dist
from torch.utils.data import DataLoader

from hspose.checkpoint import save_checkpoint
from hspose.config import ExperimentConfig, config_to_dict, model_config, save_config
from hspose.data.augment import Augmenter
from hspose.data.datasets import MixedDataset
from hspose.engine.distributed import DistributedContext, process_group
from hspose.engine.faults import worker_death
from hspose.engine.hooks import (
    HookBase,
    LearningCurve,
    MetricsLogger,
    PeriodicCheckpointer,
    PeriodicValidation,
    PreciseBatchNorm,
    ProgressBar,
    SignalHandler,
    TensorBoardWriter,
    constant_axes,
)
from hspose.engine.optim import build_optimizer, parameter_groups
from hspose.engine.precise_bn import batch_norms, recompute_batch_norm
from hspose.engine.reproducibility import deterministic_kernels, seed_globals
from hspose.engine.run_folder import RunFolder, RunLog, claim_run_folder, git_revision, latest_checkpoint
from hspose.engine.sampling import RankSampler
from hspose.engine.schedule import build_scheduler
from hspose.engine.train_state import restore_training_state, resume_latest, training_state
from hspose.engine.training_data import TrainingData, build_datasets, held_out_dataset, training_axes
from hspose.losses.criterion import HSPoseCriterion, LossWeights
from hspose.model.hspose import HSPose
from hspose.process import torch_threads, usable_cores
from hspose.structures import PoseSample, collate

__all__ = ["Trainer", "train", "training_threads", "build_datasets", "git_revision", "latest_checkpoint", "collate",
           "training_axes"]

log = logging.getLogger("hspose.train")


_collate = collate  # the earlier private names
_RankSampler = RankSampler


def _to_device(batch: PoseSample, device: torch.device) -> PoseSample:
    return PoseSample(*(t.to(device, non_blocking=True) for t in batch))


_deterministic_kernels = deterministic_kernels  # the earlier private name


def training_threads(config: ExperimentConfig) -> int:
    """The torch thread count of a training run: ``train.threads``, else the cores left after the
    loader workers. ``hspose train`` sets it for its whole process; ``Trainer()`` changes nothing,
    and :meth:`Trainer.run` holds it only while it runs (a step called outside ``run`` computes
    at the caller's count); a program that wants the command's setting for the whole process
    calls ``hspose.process.configure_process(threads=training_threads(config))``."""
    return config.train.threads or max(1, usable_cores() - config.data.workers)


class Trainer:
    """One training run (see the module docstring); ``run()`` trains to ``train.steps``."""

    def __init__(self, config: ExperimentConfig, resume: str | Path | bool | None = None, force: bool = False):
        self.config = config
        self.resume_requested, self.force = bool(resume), bool(force)
        self.context = DistributedContext.current(config.train.device)
        self.distributed, self.rank, self.world = self.context.distributed, self.context.rank, self.context.world
        self.is_main, self.device = self.context.is_main, self.context.device
        device = self.device
        self.out_dir = Path(config.train.out_dir)
        self._stop_signal: int | None = None
        self.hooks: list[HookBase] = []
        self.writer = None  # a TensorBoard SummaryWriter while the TensorBoardWriter hook runs
        self.last_values: dict[str, float] = {}
        self.samples_per_s = self.data_fraction = self.data_time = 0.0
        self.data = TrainingData(config, self.rank, self.world, device)
        self.run_log = RunLog()  # out_dir/train.log, from the claim of the folder on
        self.run_folder: RunFolder | None = None

        seed = config.seed + self.rank
        seed_globals(seed)
        self.model = self.build_model().to(device)
        self.criterion = HSPoseCriterion(LossWeights(**config.loss.weights),
                                         official_plane_offset=config.loss.official_plane_offset)
        a = config.augment
        self.augmenter = Augmenter(a.p_box, a.p_pose, a.p_cage, a.p_stretch)
        o = config.optim
        self.optimizer = self.build_optimizer(self.model)
        self.scheduler = build_scheduler(self.optimizer, config.train.steps, warmup_steps=o.warmup_steps,
                                         warmup_factor=o.warmup_factor, anneal_start=o.anneal_start)
        # Augmentation draws on the batch's device; pooling keep-sets are drawn on the CPU, as official.
        self.augment_generator = torch.Generator(device=device).manual_seed(seed + 1)
        # Every rank draws the same keep-sets, so a DDP step equals the single-process one.
        self.pool_generator = torch.Generator().manual_seed(config.seed + 2)
        self.step = 0
        self.skipped_steps = 0
        self.skipped_samples = 0  # training samples whose files could not be read, replaced (engine.faults)
        self.scaler = None
        if config.train.amp == "fp16" and device.type == "cuda":
            self.scaler = torch.amp.GradScaler("cuda")
        if resume and self.out_dir.is_dir():
            self.datasets()  # a bad data root fails here, before anything is read from the run
            if self.is_main:
                self.run_log.collect()  # a fallback to an older checkpoint goes into the run's log too
        try:
            if resume is True:
                self._resume_latest()
            elif resume:
                self.load(Path(resume))
        finally:
            self.run_log.stop_collecting()  # nothing is written before run() claims the folder
        self.ddp_model = self.context.wrap(self.model)

    # ------------------------------------------------------------------ parts (override to change)
    def build_model(self) -> torch.nn.Module:
        return HSPose(model_config(self.config))

    def build_optimizer(self, model: torch.nn.Module) -> torch.optim.Optimizer:
        """Ranger over the model's parameters; ``optim.gradient_centralization_exclude`` names the
        parameters (name prefixes) whose gradients are not centralised."""
        o = self.config.optim
        groups = parameter_groups(model, o.gradient_centralization_exclude)
        if len(o.betas) != 2:
            raise ValueError(f"optim.betas must be two numbers (β1, β2), got {o.betas}")
        return build_optimizer(groups, lr=o.lr, betas=tuple(o.betas), lookahead_steps=o.lookahead_steps,
                               lookahead_alpha=o.lookahead_alpha, gradient_centralization=o.gradient_centralization)

    # ------------------------------------------------------------------ state (engine.train_state)
    def state(self) -> dict:
        return training_state(self)

    def save(self) -> Path | None:
        if not self.is_main:
            return None
        path = save_checkpoint(self.out_dir / "checkpoints" / f"step_{self.step:07d}.pt", self.state())
        log.info("checkpoint %s", path)
        return path

    def _resume_latest(self) -> None:
        resume_latest(self)

    def load(self, path: Path, data: dict | None = None) -> None:
        """Restore the training state of checkpoint ``path`` (``data``: its already-read contents)."""
        restore_training_state(self, path, data)

    # ------------------------------------------------------------------ data (engine.training_data)
    def datasets(self) -> tuple[MixedDataset, list[float]]:
        """The training sources, built once (building the index reads every label file)."""
        return self.data.datasets()

    def loader(self, skipping: bool = False) -> DataLoader:
        """Training batches from the current step on: this rank's share of the sample positions
        (``skipping``: as the loop reads them, with the unreadable items replaced and named)."""
        return self.data.loader(self.step, skipping)

    @property
    def sampler(self) -> RankSampler | None:
        return self.data.sampler

    def step_samples(self, step: int) -> list[str]:
        """The frames and instances this rank draws at ``step`` (for fault messages)."""
        return self.data.step_samples(step)

    def _reporting_skips(self, loader):
        for batch, skipped in loader:
            self.report_skipped(skipped)
            yield batch

    def report_skipped(self, skipped: list[str]) -> None:
        """Count and name the training samples that could not be read (replaced by the next item)."""
        self.skipped_samples += len(skipped)
        for name in skipped:
            log.warning("step %d: skipped an unreadable sample, %s (%d skipped so far)", self.step + 1, name,
                        self.skipped_samples)

    # ------------------------------------------------------------------ one step
    def train_step(self, batch: PoseSample) -> tuple[dict[str, float], bool]:
        """Augment, forward, loss, backward, clip, step. Returns (named loss values, finite?)."""
        with deterministic_kernels(self.config.train.deterministic, self.device):
            return self._train_step(batch)

    def _train_step(self, batch: PoseSample) -> tuple[dict[str, float], bool]:
        self.model.train()
        batch = self.augmenter(_to_device(batch, self.device), self.augment_generator)
        amp = self.config.train.amp
        use_amp = amp in ("bf16", "fp16") and self.device.type == "cuda"
        dtype = torch.bfloat16 if amp == "bf16" else torch.float16
        with torch.autocast(self.device.type, dtype=dtype, enabled=use_amp):
            output = self.ddp_model(batch.points, batch.category, generator=self.pool_generator)
        terms = self.criterion(output, batch)
        loss = torch.stack(list(terms.values())).sum()
        finite = bool(torch.isfinite(loss))
        if self.distributed:  # every rank must agree on skipping, or DDP's all-reduce would hang
            flag = torch.tensor([float(finite)], device=self.device)
            dist.all_reduce(flag, op=dist.ReduceOp.MIN)
            finite = bool(flag.item() > 0)
        self.optimizer.zero_grad(set_to_none=True)
        if finite:
            if self.scaler:
                self.scaler.scale(loss).backward()
                self.scaler.unscale_(self.optimizer)
            else:
                loss.backward()
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.config.optim.grad_clip)
            if self.scaler:
                self.scaler.step(self.optimizer)
                self.scaler.update()
            else:
                self.optimizer.step()
        else:
            self.skipped_steps += 1
            log.warning("step %d: non-finite loss, step skipped (%d so far)", self.step, self.skipped_steps)
        with warnings.catch_warnings():
            # a skipped first step calls the scheduler before any optimizer.step(): intended, the
            # schedule follows the step count whether or not a step was applied
            warnings.filterwarnings("ignore", message=re.escape("Detected call of `lr_scheduler.step()`"))
            self.scheduler.step()
        self.step += 1
        values = {k: float(v.detach()) for k, v in terms.items()}
        values["total"] = float(loss.detach())
        return values, finite

    def recompute_batch_norm(self, num_batches: int) -> None:
        """Precise BN (:mod:`hspose.engine.precise_bn`) over ``num_batches`` batches that no training
        step draws: the sample positions past the end of training."""
        if num_batches <= 0 or not batch_norms(self.model):
            return
        loader = self.data.past_the_end_loader(num_batches)
        generator = torch.Generator().manual_seed(self.config.seed + 5)
        recompute_batch_norm(self.model, self._reporting_skips(loader), self.device, generator)
        log.info("BatchNorm statistics recomputed over %d batches", num_batches)

    # ------------------------------------------------------------------ hooks and the loop
    def request_stop(self, signum: int | None = None) -> None:
        """Stop after the current step (its checkpoint is written first)."""
        self._stop_signal = signum if signum is not None else -1

    @property
    def stop_requested(self) -> bool:
        return self._stop_signal is not None

    def register_hooks(self, hooks: list[HookBase]) -> None:
        for hook in hooks:
            hook.trainer = self
        self.hooks.extend(hooks)

    def build_hooks(self) -> list[HookBase]:
        """The default hooks, in order; override to add or replace some (see hspose.engine.hooks)."""
        cfg, ecfg = self.config.train, self.config.eval
        hooks: list[HookBase] = [SignalHandler(), ProgressBar()]
        if self.is_main and cfg.tensorboard:
            hooks.append(TensorBoardWriter())
        if self.is_main:
            hooks.append(MetricsLogger(cfg.log_every))
        # precise BN first, so the evaluations of the last step see the model that is saved
        hooks.append(PreciseBatchNorm(cfg.precise_bn_batches))
        if self.is_main and ecfg.every:
            hooks.append(PeriodicValidation(ecfg.every))
        if self.is_main and ecfg.curve_every:
            hooks.append(self.build_learning_curve())
        hooks.append(PeriodicCheckpointer(cfg.checkpoint_every))
        return hooks

    def build_learning_curve(self) -> LearningCurve:
        """Held-out errors on ``eval.curve_samples`` items of ``eval.curve_list`` (or the test list)."""
        e = self.config.eval
        held_out = held_out_dataset(self.config)
        dataset, _ = self.datasets()
        rotations, x_valid = training_axes(dataset)
        return LearningCurve(e.curve_every, held_out, e.curve_samples, constant_axes(rotations, x_valid),
                             seed=e.seed, batch_size=self.config.train.batch_size)

    def claim_out_dir(self) -> None:
        """Check the data first, then claim the output folder (:mod:`hspose.engine.run_folder`: one
        run per folder, locked before anything is written); nothing is written for a doomed run."""
        self.datasets()
        if not self.is_main:
            return
        self.run_folder = claim_run_folder(self.out_dir, resume=self.resume_requested, force=self.force)
        self.run_log.start(self.out_dir)
        save_config(self.config, self.out_dir / "config.yaml")
        log.info("config: %s", json.dumps(config_to_dict(self.config)))
        log.info("git revision %s, seed %d, world size %d, device %s, threads %d", git_revision(),
                 self.config.seed, self.world, self.device, torch.get_num_threads())

    _prepare_out_dir = claim_out_dir  # the earlier private name

    def _release_out_dir(self) -> None:
        self.run_log.stop()
        if self.run_folder is not None:
            self.run_folder.release()
            self.run_folder = None

    def _loop(self) -> None:
        start, start_step = time.perf_counter(), self.step
        self.data_time, tic = 0.0, time.perf_counter()
        iterator = iter(self.loader(skipping=True))
        try:
            for batch, skipped in iterator:
                self.data_time += time.perf_counter() - tic
                self.report_skipped(skipped)
                for hook in self.hooks:
                    hook.before_step()
                self.last_values, _ = self.train_step(batch)
                elapsed = max(time.perf_counter() - start, 1e-9)
                self.samples_per_s = (self.step - start_step) * self.config.train.batch_size * self.world / elapsed
                self.data_fraction = self.data_time / elapsed
                for hook in self.hooks:
                    hook.after_step()
                self.run_log.check()  # a train.log that can no longer be written ends the run here
                if self.stop_requested:
                    break
                tic = time.perf_counter()
        except RuntimeError as error:  # a killed DataLoader worker: one line, and how to resume
            fault = worker_death(error, iterator, self.step, start_step, self.step_samples,
                                 latest_checkpoint(self.out_dir) if self.is_main else None)
            if fault is None:
                raise
            raise fault from None

    def run(self) -> dict:
        """Train from the current step to ``train.steps`` (or until a stop request), running the hooks.

        The run computes at :func:`training_threads` torch threads (``train.threads``, else the
        cores left to the loader workers): torch's count is process-wide, so other threads of the
        process see it too while ``run`` lasts; the caller's count is restored when it returns.
        """
        with torch_threads(training_threads(self.config)):
            return self._run()

    def _run(self) -> dict:
        try:
            self.claim_out_dir()
        except BaseException:
            self._release_out_dir()
            raise
        if not self.hooks:
            self.register_hooks(self.build_hooks())
        self.last_values = {}
        try:
            for hook in self.hooks:
                hook.before_train()
            self._loop()
            self.run_log.check()
        finally:
            failures = []
            for hook in self.hooks:
                try:
                    hook.after_train()
                except Exception as error:  # every hook closes its files, even after another failed
                    failures.append(error)
            self._release_out_dir()
            if failures and sys.exc_info()[1] is None:
                raise failures[0]
        return {"step": self.step, "skipped_steps": self.skipped_steps, "last": self.last_values,
                "interrupted": self._stop_signal is not None}


def train(config: ExperimentConfig, resume: str | Path | bool | None = None, force: bool = False) -> dict:
    """Train (or resume) one experiment; under ``torchrun`` this initialises the process group.

    A non-empty ``train.out_dir`` is refused unless ``resume`` (continue it) or ``force`` (move it
    aside to ``<out_dir>.previous-<time>``); the data root is checked before anything is written.

    Process-wide settings stay the caller's: the run holds :func:`training_threads` only while it
    lasts (:meth:`Trainer.run`); ``hspose train`` sets that count and the heap retention
    (:mod:`hspose.allocator`) for its whole process, and a program gets the same with
    ``hspose.process.configure_process(threads=training_threads(config))``.
    """
    with process_group(config.train.device):
        return Trainer(config, resume=resume, force=force).run()


def _stop_log_file(trainer: Trainer) -> None:
    """Stop copying the log into the run's ``train.log`` (the earlier helper of ``engine.demo``)."""
    trainer.run_log.stop()
