"""Every random state a training run draws from, captured into a checkpoint and restored from it.

The global generators (Python's ``random``, numpy's legacy one, torch's CPU and CUDA ones: dropout
and anything else that draws globally) and the run's own generators (augmentation, pooling
keep-sets) together decide every random choice after a step, so restoring them all is what makes
a resumed run continue bit for bit. numpy's key array is stored as a tensor by
:func:`hspose.checkpoint.to_plain`; both that and the ndarray of older checkpoints restore.
"""

from __future__ import annotations

import random

import numpy as np
import torch

__all__ = ["capture_rng", "restore_rng"]


def capture_rng(augment: torch.Generator, pool: torch.Generator) -> dict:
    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
            "augment": augment.get_state(), "pool": pool.get_state()}


def restore_rng(rng: dict, augment: torch.Generator, pool: torch.Generator) -> None:
    random.setstate(rng["python"])
    name, keys, *rest = rng["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), *rest))
    torch.set_rng_state(rng["torch"])
    if rng.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])
    augment.set_state(rng["augment"])
    pool.set_state(rng["pool"])
