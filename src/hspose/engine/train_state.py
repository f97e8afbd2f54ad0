"""A run's training state as a checkpoint holds it, and its restoration for an exact resume.

The state is everything a resumed run needs to continue bit for bit (on CPU): the weights, the
optimizer's and the schedule's states, the AMP scaler, the step and skip counters, and the
generators of augmentation and pooling (:mod:`hspose.engine.rng_state`); with them the config,
the seed, the git revision and the world size, to say where a checkpoint came from.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from hspose.checkpoint import load_checkpoint
from hspose.config import config_to_dict
from hspose.engine.rng_state import capture_rng, restore_rng
from hspose.engine.run_folder import git_revision, newest_intact_checkpoint
from hspose.model.hspose import HSPoseConfig

__all__ = ["training_state", "restore_training_state", "resume_latest"]

log = logging.getLogger("hspose.train")


def training_state(trainer: Any) -> dict:
    """The checkpoint contents of ``trainer`` (a :class:`hspose.engine.train.Trainer`) now."""
    return {
        "model_config": trainer.model.config.to_dict(),
        "model": trainer.model.state_dict(),
        "optimizer": trainer.optimizer.state_dict(),
        "scheduler": trainer.scheduler.state_dict(),
        "scaler": trainer.scaler.state_dict() if trainer.scaler else None,
        "step": trainer.step,
        "skipped_steps": trainer.skipped_steps,
        "skipped_samples": trainer.skipped_samples,
        "rng": capture_rng(trainer.augment_generator, trainer.pool_generator),
        "config": config_to_dict(trainer.config),
        "seed": trainer.config.seed,
        "git_revision": git_revision(),
        "world_size": trainer.world,
    }


def restore_training_state(trainer: Any, path: Path, data: dict | None = None) -> None:
    """Restore checkpoint ``path`` into ``trainer`` (``data``: its already-read contents)."""
    data = load_checkpoint(path) if data is None else data
    for key in ("optimizer", "scheduler", "step", "rng"):
        if key not in data:
            raise ValueError(f"{path} is not a training checkpoint (no {key!r}); it cannot be resumed")
    # Compared as configurations, so that a checkpoint written before a field was added (with its
    # default) still resumes.
    if HSPoseConfig.from_dict(data["model_config"]) != trainer.model.config:
        raise ValueError(f"{path} was trained with another model configuration; cannot resume")
    trainer.model.load_state_dict(data["model"])
    trainer.optimizer.load_state_dict(data["optimizer"])
    trainer.scheduler.load_state_dict(data["scheduler"])
    if trainer.scaler and data.get("scaler"):
        trainer.scaler.load_state_dict(data["scaler"])
    trainer.step, trainer.skipped_steps = int(data["step"]), int(data.get("skipped_steps", 0))
    trainer.skipped_samples = int(data.get("skipped_samples", 0))
    restore_rng(data["rng"], trainer.augment_generator, trainer.pool_generator)
    log.info("resumed from %s at step %d", path, trainer.step)


def resume_latest(trainer: Any) -> None:
    """Resume from the newest checkpoint in ``trainer.out_dir`` that loads; a damaged one is
    reported and skipped (:func:`hspose.engine.run_folder.newest_intact_checkpoint`)."""
    found = newest_intact_checkpoint(trainer.out_dir)
    if found is None:
        log.info("no checkpoint in %s: starting from scratch", trainer.out_dir)
        return
    trainer.load(*found)
