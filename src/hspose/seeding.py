"""Per-frame randomness as a pure function of (seed, frame index).

Evaluation, ``hspose predict`` and the Python API draw point subsets and pooling keep-sets
from these, so a frame's poses do not depend on which frames ran before it, nor on workers.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["frame_rng", "frame_generator"]


def frame_rng(seed: int, index: int) -> np.random.Generator:
    """numpy Generator for point sampling of frame ``index``."""
    return np.random.default_rng([int(seed), int(index)])


def frame_generator(seed: int, index: int = 0) -> torch.Generator:
    """torch CPU Generator for the random pooling keep-sets of frame ``index``."""
    state = np.random.SeedSequence([int(seed), int(index), 1]).generate_state(1, dtype=np.uint64)[0]
    return torch.Generator().manual_seed(int(state))
