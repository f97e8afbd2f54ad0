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

import contextlib
import json
import logging
import os
import random
import re
import time
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Sampler

from hspose.allocator import retain_freed_memory
from hspose.categories import symmetry_flags
from hspose.checkpoint import load_checkpoint, save_checkpoint
from hspose.config import ExperimentConfig, config_to_dict, model_config, save_config
from hspose.data.augment import Augmenter
from hspose.data.datasets import MixedDataset, MixedSourceSampler, PoseDataset
from hspose.engine.distributed import DistributedContext, process_group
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
from hspose.engine.optim import build_optimizer
from hspose.engine.precise_bn import batch_norms, recompute_batch_norm
from hspose.engine.run_folder import (
    RunFolder,
    RunLog,
    checkpoints_newest_first,
    claim_run_folder,
    git_revision,
    latest_checkpoint,
)
from hspose.engine.sampling import RankSampler
from hspose.engine.schedule import build_scheduler
from hspose.losses.criterion import HSPoseCriterion, LossWeights
from hspose.model.hspose import HSPose
from hspose.safe_pickle import UnsafePickleError
from hspose.structures import PoseSample, collate

__all__ = ["Trainer", "train", "build_datasets", "git_revision", "latest_checkpoint", "collate", "training_axes"]

log = logging.getLogger("hspose.train")


def build_datasets(config: ExperimentConfig) -> tuple[MixedDataset, list[float]]:
    """The training sources of ``data.sources`` and their sampling probabilities."""
    d = config.data
    sources = list(d.sources)
    if not sources or any(s not in ("Real", "CAMERA") for s in sources):
        raise ValueError(f"data.sources must be a non-empty list of 'Real' / 'CAMERA', got {sources}")
    datasets = [PoseDataset(d.root, source, "train", num_points=d.num_points, seed=config.seed + i,
                            min_points=d.min_points, mean_size_source=d.mean_size_source,
                            handle_visibility=d.handle_visibility, mask_noise_p=d.mask_noise_p,
                            camera_depth=d.camera_depth,
                            list_file=Path(d.root) / d.train_list if d.train_list and source == "Real" else None)
                for i, source in enumerate(sources)]
    if len(sources) == 1:
        probabilities = [1.0]
    else:
        probabilities = [d.camera_fraction if s == "CAMERA" else 1.0 - d.camera_fraction for s in sources]
    return MixedDataset(datasets), probabilities


_collate = collate  # the earlier private names
_RankSampler = RankSampler


def _to_device(batch: PoseSample, device: torch.device) -> PoseSample:
    return PoseSample(*(t.to(device, non_blocking=True) for t in batch))


@contextlib.contextmanager
def _deterministic_kernels(enabled: bool, device: torch.device):
    """``torch.use_deterministic_algorithms(enabled)`` for the block, then the previous setting.

    On CUDA an op without a deterministic kernel warns instead of failing (bit-exact GPU training
    also needs CUBLAS_WORKSPACE_CONFIG, which the user sets before start-up).
    """
    previous, previous_warn = torch.are_deterministic_algorithms_enabled(), \
        torch.is_deterministic_algorithms_warn_only_enabled()
    torch.use_deterministic_algorithms(enabled, warn_only=device.type == "cuda")
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(previous, warn_only=previous_warn)


class Trainer:
    """One training run (see the module docstring); ``run()`` trains to ``train.steps``."""

    def __init__(self, config: ExperimentConfig, resume: str | Path | bool | None = None, force: bool = False):
        self.config = config
        self.resume_requested, self.force = bool(resume), bool(force)
        self.context = DistributedContext.current(config.train.device)
        self.distributed, self.rank, self.world = self.context.distributed, self.context.rank, self.context.world
        self.is_main, self.device = self.context.is_main, self.context.device
        device = self.device
        threads = config.train.threads or max(1, (os.cpu_count() or 2) - config.data.workers)
        torch.set_num_threads(threads)
        self.out_dir = Path(config.train.out_dir)
        self._stop_signal: int | None = None
        self.hooks: list[HookBase] = []
        self.writer = None  # a TensorBoard SummaryWriter while the TensorBoardWriter hook runs
        self.last_values: dict[str, float] = {}
        self.samples_per_s = self.data_fraction = self.data_time = 0.0
        self._datasets: tuple[MixedDataset, list[float]] | None = None
        self.run_log = RunLog()  # out_dir/train.log, from the claim of the folder on
        self.run_folder: RunFolder | None = None

        seed = config.seed + self.rank
        random.seed(seed)
        np.random.seed(seed % 2**32)
        torch.manual_seed(seed)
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
        params = list(model.named_parameters())
        excluded = [p for name, p in params if name.startswith(tuple(o.gradient_centralization_exclude))]
        if o.gradient_centralization_exclude:
            known = [prefix for prefix in o.gradient_centralization_exclude
                     if not any(name.startswith(prefix) for name, _ in params)]
            if known:
                raise ValueError(f"optim.gradient_centralization_exclude: no parameter is named {known[0]!r}…")
            ids = {id(p) for p in excluded}
            groups = [{"params": [p for _, p in params if id(p) not in ids]},
                      {"params": excluded, "gradient_centralization": False}]
        else:
            groups = [p for _, p in params]
        if len(o.betas) != 2:
            raise ValueError(f"optim.betas must be two numbers (β1, β2), got {o.betas}")
        return build_optimizer(groups, lr=o.lr, betas=tuple(o.betas), lookahead_steps=o.lookahead_steps,
                               lookahead_alpha=o.lookahead_alpha, gradient_centralization=o.gradient_centralization)

    # ------------------------------------------------------------------ state
    def state(self) -> dict:
        return {
            "model_config": self.model.config.to_dict(),
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict() if self.scaler else None,
            "step": self.step,
            "skipped_steps": self.skipped_steps,
            # save_checkpoint stores numpy's key array as a tensor (checkpoint.to_plain)
            "rng": {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state(),
                    "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
                    "augment": self.augment_generator.get_state(), "pool": self.pool_generator.get_state()},
            "config": config_to_dict(self.config),
            "seed": self.config.seed,
            "git_revision": git_revision(),
            "world_size": self.world,
        }

    def save(self) -> Path | None:
        if not self.is_main:
            return None
        path = save_checkpoint(self.out_dir / "checkpoints" / f"step_{self.step:07d}.pt", self.state())
        log.info("checkpoint %s", path)
        return path

    def _resume_latest(self) -> None:
        """Resume from the newest checkpoint that loads; a damaged one is reported and skipped."""
        candidates = checkpoints_newest_first(self.out_dir)
        if not candidates:
            log.info("no checkpoint in %s: starting from scratch", self.out_dir)
            return
        for path in candidates:
            try:
                data = load_checkpoint(path)
            except UnsafePickleError:
                raise  # a checkpoint that names code was put there: a person must look, not a fallback
            except ValueError as error:  # unreadable or failing its checksum: a damaged file
                log.warning("%s; falling back to the previous checkpoint", error)
                continue
            if path != candidates[0]:
                log.warning("resuming from %s, the newest intact checkpoint", path)
            self.load(path, data)
            return
        raise ValueError(f"no intact checkpoint in {self.out_dir / 'checkpoints'}: all {len(candidates)} are damaged")

    def load(self, path: Path, data: dict | None = None) -> None:
        """Restore the training state of checkpoint ``path`` (``data``: its already-read contents)."""
        data = load_checkpoint(path) if data is None else data
        for key in ("optimizer", "scheduler", "step", "rng"):
            if key not in data:
                raise ValueError(f"{path} is not a training checkpoint (no {key!r}); it cannot be resumed")
        if data["model_config"] != self.model.config.to_dict():
            raise ValueError(f"{path} was trained with another model configuration; cannot resume")
        self.model.load_state_dict(data["model"])
        self.optimizer.load_state_dict(data["optimizer"])
        self.scheduler.load_state_dict(data["scheduler"])
        if self.scaler and data.get("scaler"):
            self.scaler.load_state_dict(data["scaler"])
        self.step, self.skipped_steps = int(data["step"]), int(data.get("skipped_steps", 0))
        rng = data["rng"]
        random.setstate(rng["python"])
        name, keys, *rest = rng["numpy"]
        np.random.set_state((name, np.asarray(keys, dtype=np.uint32), *rest))
        torch.set_rng_state(rng["torch"])
        if rng.get("cuda") is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(rng["cuda"])
        self.augment_generator.set_state(rng["augment"])
        self.pool_generator.set_state(rng["pool"])
        log.info("resumed from %s at step %d", path, self.step)

    # ------------------------------------------------------------------ data
    def datasets(self) -> tuple[MixedDataset, list[float]]:
        """The training sources, built once (building the index reads every label file)."""
        if self._datasets is None:
            self._datasets = build_datasets(self.config)
        return self._datasets

    def _data_loader(self, sampler: Sampler[int], seed_offset: int) -> DataLoader:
        dataset, _ = self.datasets()
        workers = self.config.data.workers
        # Its own generator: creating an iterator draws a base seed, which must not come from the
        # global RNG that dropout uses (a resumed run creates its iterator at another point).
        generator = torch.Generator().manual_seed(self.config.seed + seed_offset)
        return DataLoader(dataset, batch_size=self.config.train.batch_size, sampler=sampler, num_workers=workers,
                          collate_fn=collate, generator=generator, pin_memory=self.device.type == "cuda",
                          prefetch_factor=4 if workers else None, drop_last=True)

    def loader(self) -> DataLoader:
        """Training batches from the current step on: this rank's share of the sample positions."""
        dataset, probabilities = self.datasets()
        batch = self.config.train.batch_size
        total_positions = self.config.train.steps * self.world * batch
        base = MixedSourceSampler(dataset.sizes, probabilities, num_samples=total_positions, seed=self.config.seed)
        sampler = RankSampler(base, batch, self.rank, self.world, self.step, self.config.train.steps)
        return self._data_loader(sampler, seed_offset=3 + self.rank)

    # ------------------------------------------------------------------ one step
    def train_step(self, batch: PoseSample) -> tuple[dict[str, float], bool]:
        """Augment, forward, loss, backward, clip, step. Returns (named loss values, finite?)."""
        with _deterministic_kernels(self.config.train.deterministic, self.device):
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
        dataset, probabilities = self.datasets()
        batch = self.config.train.batch_size
        first = self.config.train.steps * self.world * batch
        sampler = MixedSourceSampler(dataset.sizes, probabilities, num_samples=first + num_batches * batch,
                                     seed=self.config.seed, start=first)
        loader = self._data_loader(sampler, seed_offset=4)
        generator = torch.Generator().manual_seed(self.config.seed + 5)
        recompute_batch_norm(self.model, loader, self.device, generator)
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
        d, e = self.config.data, self.config.eval
        split = "train" if e.curve_list else "test"
        list_file = Path(d.root) / e.curve_list if e.curve_list else None
        held_out = PoseDataset(d.root, "Real", split, num_points=d.num_points, seed=e.seed, min_points=d.min_points,
                               mean_size_source=d.mean_size_source, handle_visibility=d.handle_visibility,
                               mask_noise_p=0.0, list_file=list_file)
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

    def run(self) -> dict:
        """Train from the current step to ``train.steps`` (or until a stop request), running the hooks."""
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
            start, start_step = time.perf_counter(), self.step
            self.data_time, tic = 0.0, time.perf_counter()
            for batch in self.loader():
                self.data_time += time.perf_counter() - tic
                for hook in self.hooks:
                    hook.before_step()
                self.last_values, _ = self.train_step(batch)
                elapsed = max(time.perf_counter() - start, 1e-9)
                self.samples_per_s = (self.step - start_step) * self.config.train.batch_size * self.world / elapsed
                self.data_fraction = self.data_time / elapsed
                for hook in self.hooks:
                    hook.after_step()
                if self.stop_requested:
                    break
                tic = time.perf_counter()
        finally:
            for hook in self.hooks:
                hook.after_train()
            self._release_out_dir()
        return {"step": self.step, "skipped_steps": self.skipped_steps, "last": self.last_values,
                "interrupted": self._stop_signal is not None}


def training_axes(dataset: MixedDataset) -> tuple[np.ndarray, np.ndarray]:
    """(rotations (n, 3, 3), x-axis defined (n,)) of every training item, read from the index."""
    rotations, valid = [], []
    for part in dataset.datasets:
        rotation, handle = part.index.rotation, part.index.handle
        symmetric = np.array([symmetry_flags(int(c), bool(h))[0] > 0.5 for c, h in zip(part.categories, handle)],
                             dtype=bool)
        rotations.append(np.asarray(rotation, np.float64))
        valid.append(~symmetric)
    return np.concatenate(rotations), np.concatenate(valid)


def train(config: ExperimentConfig, resume: str | Path | bool | None = None, force: bool = False) -> dict:
    """Train (or resume) one experiment; under ``torchrun`` this initialises the process group.

    A non-empty ``train.out_dir`` is refused unless ``resume`` (continue it) or ``force`` (move it
    aside to ``<out_dir>.previous-<time>``); the data root is checked before anything is written.
    """
    retain_freed_memory()
    with process_group(config.train.device):
        return Trainer(config, resume=resume, force=force).run()


def _stop_log_file(trainer: Trainer) -> None:
    """Stop copying the log into the run's ``train.log`` (the earlier helper of ``engine.demo``)."""
    trainer.run_log.stop()
