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
import os
import random
import re
import signal
import subprocess
import time
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Sampler

from hspose.checkpoint import load_checkpoint, save_checkpoint
from hspose.config import ExperimentConfig, config_to_dict, model_config, save_config
from hspose.data.augment import Augmenter
from hspose.data.datasets import MixedDataset, MixedSourceSampler, PoseDataset
from hspose.engine.optim import build_optimizer
from hspose.engine.schedule import build_scheduler
from hspose.losses.criterion import HSPoseCriterion, LossWeights
from hspose.model.hspose import HSPose
from hspose.structures import PoseSample

__all__ = ["Trainer", "train", "build_datasets", "git_revision", "latest_checkpoint"]

log = logging.getLogger("hspose.train")
CHECKPOINT_PATTERN = re.compile(r"step_(\d+)\.pt$")


def git_revision() -> str:
    try:
        root = Path(__file__).resolve().parents[3]
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=5)
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return out.stdout.strip() + ("-dirty" if dirty else "") if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def latest_checkpoint(out_dir: str | Path) -> Path | None:
    folder = Path(out_dir) / "checkpoints"
    found = [(int(m.group(1)), p) for p in folder.glob("step_*.pt") if (m := CHECKPOINT_PATTERN.search(p.name))]
    return max(found)[1] if found else None


def build_datasets(config: ExperimentConfig) -> tuple[MixedDataset, list[float]]:
    """The training sources of ``data.sources`` and their sampling probabilities."""
    d = config.data
    sources = list(d.sources)
    if not sources or any(s not in ("Real", "CAMERA") for s in sources):
        raise ValueError(f"data.sources must be a non-empty list of 'Real' / 'CAMERA', got {sources}")
    datasets = [PoseDataset(d.root, source, "train", num_points=d.num_points, seed=config.seed + i,
                            min_points=d.min_points, mean_size_source=d.mean_size_source,
                            handle_visibility=d.handle_visibility, mask_noise_p=d.mask_noise_p,
                            camera_depth=d.camera_depth)
                for i, source in enumerate(sources)]
    if len(sources) == 1:
        probabilities = [1.0]
    else:
        probabilities = [d.camera_fraction if s == "CAMERA" else 1.0 - d.camera_fraction for s in sources]
    return MixedDataset(datasets), probabilities


class _RankSampler(Sampler[int]):
    """Sample positions of one rank: global step s, rank r takes positions (s·W + r)·B … + B − 1."""

    def __init__(self, base: MixedSourceSampler, batch_size: int, rank: int, world: int, start_step: int,
                 steps: int):
        self.base, self.batch_size, self.rank, self.world = base, batch_size, rank, world
        self.start_step, self.steps = start_step, steps

    def __len__(self) -> int:
        return (self.steps - self.start_step) * self.batch_size

    def __iter__(self):
        for step in range(self.start_step, self.steps):
            first = (step * self.world + self.rank) * self.batch_size
            for position in range(first, first + self.batch_size):
                yield self.base.index_at(position)


def _collate(samples: list[PoseSample]) -> PoseSample:
    return PoseSample(*(torch.stack(field) for field in zip(*samples)))


def _to_device(batch: PoseSample, device: torch.device) -> PoseSample:
    return PoseSample(*(t.to(device, non_blocking=True) for t in batch))


def _resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"train.device={name} but no CUDA device is available")
    return device


class Trainer:
    """One training run (see the module docstring); ``run()`` trains to ``train.steps``."""

    def __init__(self, config: ExperimentConfig, resume: str | Path | bool | None = None):
        self.config = config
        self.distributed = dist.is_available() and dist.is_initialized()
        self.rank = dist.get_rank() if self.distributed else 0
        self.world = dist.get_world_size() if self.distributed else 1
        self.is_main = self.rank == 0
        device = _resolve_device(config.train.device)
        if self.distributed and device.type == "cuda":
            device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
            torch.cuda.set_device(device)
        self.device = device
        threads = config.train.threads or max(1, (os.cpu_count() or 2) - config.data.workers)
        torch.set_num_threads(threads)
        self.out_dir = Path(config.train.out_dir)
        self._stop_signal: int | None = None
        self._datasets: tuple[MixedDataset, list[float]] | None = None

        seed = config.seed + self.rank
        random.seed(seed)
        np.random.seed(seed % 2**32)
        torch.manual_seed(seed)
        self.model = HSPose(model_config(config)).to(device)
        self.criterion = HSPoseCriterion(LossWeights(**config.loss.weights),
                                         official_plane_offset=config.loss.official_plane_offset)
        a = config.augment
        self.augmenter = Augmenter(a.p_box, a.p_pose, a.p_cage, a.p_stretch)
        o = config.optim
        self.optimizer = build_optimizer(self.model.parameters(), lr=o.lr, lookahead_steps=o.lookahead_steps,
                                         lookahead_alpha=o.lookahead_alpha,
                                         gradient_centralization=o.gradient_centralization)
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
        if resume:
            path = latest_checkpoint(self.out_dir) if resume is True else Path(resume)
            if path is None:
                log.info("no checkpoint in %s: starting from scratch", self.out_dir)
            else:
                self.load(path)
        self.ddp_model = self.model
        if self.distributed:
            self.ddp_model = torch.nn.parallel.DistributedDataParallel(
                self.model, device_ids=[device.index] if device.type == "cuda" else None)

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

    def load(self, path: Path) -> None:
        data = load_checkpoint(path)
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
        np.random.set_state(rng["numpy"])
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
                          collate_fn=_collate, generator=generator, pin_memory=self.device.type == "cuda",
                          prefetch_factor=4 if workers else None, drop_last=True)

    def loader(self) -> DataLoader:
        """Training batches from the current step on: this rank's share of the sample positions."""
        dataset, probabilities = self.datasets()
        batch = self.config.train.batch_size
        total_positions = self.config.train.steps * self.world * batch
        base = MixedSourceSampler(dataset.sizes, probabilities, num_samples=total_positions, seed=self.config.seed)
        sampler = _RankSampler(base, batch, self.rank, self.world, self.step, self.config.train.steps)
        return self._data_loader(sampler, seed_offset=3 + self.rank)

    # ------------------------------------------------------------------ one step
    def train_step(self, batch: PoseSample) -> tuple[dict[str, float], bool]:
        """Augment, forward, loss, backward, clip, step. Returns (named loss values, finite?)."""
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

    @torch.no_grad()
    def recompute_batch_norm(self, num_batches: int) -> None:
        """Precise BN: running statistics = the plain average over ``num_batches`` fresh batches."""
        norms = [m for m in self.model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
        if not norms or num_batches <= 0:
            return
        dataset, probabilities = self.datasets()
        batch = self.config.train.batch_size
        # positions past the end of training: samples no training step has drawn
        first = self.config.train.steps * self.world * batch
        sampler = MixedSourceSampler(dataset.sizes, probabilities, num_samples=first + num_batches * batch,
                                     seed=self.config.seed, start=first)
        loader = self._data_loader(sampler, seed_offset=4)
        momenta = [m.momentum for m in norms]
        for m in norms:
            m.reset_running_stats()
            m.momentum = None  # cumulative moving average
        self.model.train()
        generator = torch.Generator().manual_seed(self.config.seed + 5)
        for samples in loader:
            samples = _to_device(samples, self.device)
            self.model(samples.points, samples.category, generator=generator)
        for m, momentum in zip(norms, momenta):
            m.momentum = momentum
        log.info("BatchNorm statistics recomputed over %d batches", num_batches)

    # ------------------------------------------------------------------ the loop
    def _on_signal(self, signum, frame):
        self._stop_signal = signum
        log.warning("signal %d: saving a checkpoint after this step", signum)

    def run(self) -> dict:
        cfg = self.config.train
        if self.is_main:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            save_config(self.config, self.out_dir / "config.yaml")
            log.info("config: %s", json.dumps(config_to_dict(self.config)))
            log.info("git revision %s, seed %d, world size %d, device %s, threads %d", git_revision(),
                     self.config.seed, self.world, self.device, torch.get_num_threads())
        previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        writer = self._tensorboard() if self.is_main else None
        metrics_file = open(self.out_dir / "metrics.jsonl", "a") if self.is_main else None  # noqa: SIM115
        if self.step == 0:
            self.save()  # the untrained model: the baseline every evaluation of this run is compared to
        last: dict[str, float] = {}
        try:
            from tqdm import tqdm

            bar = tqdm(total=cfg.steps, initial=self.step, disable=not self.is_main, desc=self.config.name,
                       unit="step", dynamic_ncols=True)
            start, start_step = time.perf_counter(), self.step
            data_time, tic = 0.0, time.perf_counter()
            for batch in self.loader():
                data_time += time.perf_counter() - tic
                values, _ = self.train_step(batch)
                last = values
                elapsed = time.perf_counter() - start
                samples_per_s = (self.step - start_step) * cfg.batch_size * self.world / max(elapsed, 1e-9)
                bar.update(1)
                bar.set_postfix(loss=f"{values['total']:.3f}", samples_s=f"{samples_per_s:.1f}")
                if self.is_main and (self.step % cfg.log_every == 0 or self.step == cfg.steps):
                    lr = self.optimizer.param_groups[0]["lr"]
                    record = {"step": self.step, "lr": lr, "samples_per_s": samples_per_s,
                              "data_fraction": data_time / max(elapsed, 1e-9),
                              "skipped_steps": self.skipped_steps, **values}
                    metrics_file.write(json.dumps(record) + "\n")
                    metrics_file.flush()
                    log.info("step %d loss %.4f lr %.2e %.1f samples/s", self.step, values["total"], lr,
                             samples_per_s)
                    if writer:
                        for key, value in values.items():
                            writer.add_scalar(f"loss/{key}", value, self.step)
                        writer.add_scalar("train/lr", lr, self.step)
                        writer.add_scalar("train/samples_per_s", samples_per_s, self.step)
                if self.config.eval.every and self.step % self.config.eval.every == 0:
                    self._validate(writer)
                if self.step == cfg.steps and cfg.precise_bn_batches:
                    self.recompute_batch_norm(cfg.precise_bn_batches)
                if self.step % cfg.checkpoint_every == 0 or self.step == cfg.steps or self._stop_signal:
                    self.save()
                if self._stop_signal:
                    break
                tic = time.perf_counter()
            bar.close()
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)
            if writer:
                writer.close()
            if metrics_file:
                metrics_file.close()
        return {"step": self.step, "skipped_steps": self.skipped_steps, "last": last,
                "interrupted": self._stop_signal is not None}

    def _tensorboard(self):
        if not self.config.train.tensorboard:
            return None
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            log.warning("tensorboard is not installed; install hspose[tb] for TensorBoard logs")
            return None
        return SummaryWriter(str(self.out_dir / "tensorboard"))

    def _validate(self, writer) -> None:
        if not self.is_main:
            return
        from hspose.engine.evaluate import evaluate_model

        ecfg = self.config.eval
        result = evaluate_model(self.model, self.config, split=ecfg.split, detections=ecfg.detections,
                                seed=ecfg.seed, max_frames=ecfg.max_frames)
        summary = result["metrics"].summary()["mean"]
        log.info("validation at step %d: %s", self.step, {k: round(v * 100, 1) for k, v in summary.items()})
        if writer:
            for key, value in summary.items():
                writer.add_scalar(f"val/{key}", value * 100, self.step)


def train(config: ExperimentConfig, resume: str | Path | bool | None = None) -> dict:
    """Train (or resume) one experiment; under ``torchrun`` this initialises the process group."""
    started_here = False
    if "WORLD_SIZE" in os.environ and int(os.environ["WORLD_SIZE"]) > 1 and not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() and config.train.device != "cpu" else "gloo"
        dist.init_process_group(backend)
        started_here = True
    try:
        trainer = Trainer(config, resume=resume)
        _log_to_file(trainer)
        return trainer.run()
    finally:
        if started_here:
            dist.destroy_process_group()


def _log_to_file(trainer: Trainer) -> None:
    if not trainer.is_main:
        return
    trainer.out_dir.mkdir(parents=True, exist_ok=True)
    path = trainer.out_dir / "train.log"
    root = logging.getLogger("hspose")
    if not any(isinstance(h, logging.FileHandler) and Path(h.baseFilename) == path.resolve() for h in root.handlers):
        handler = logging.FileHandler(path)
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        root.addHandler(handler)
        root.setLevel(logging.INFO)


