"""The process-wide switches a training run sets so that its steps repeat bit for bit.

- :func:`seed_globals`: Python's, numpy's and torch's global generators, which dropout and any
  third-party code draw from (hspose's own draws take explicit generators);
- :func:`deterministic_kernels`: ``torch.use_deterministic_algorithms`` for the duration of a
  step, then the caller's setting again.
"""

from __future__ import annotations

import contextlib
import random

import numpy as np
import torch

__all__ = ["seed_globals", "deterministic_kernels"]


def seed_globals(seed: int) -> None:
    """Seed the global generators of ``random``, numpy and torch with ``seed``."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


@contextlib.contextmanager
def deterministic_kernels(enabled: bool, device: torch.device):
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
