"""Samplers that emit the dataset index rule's indices (``global item + total · position``).

An index encodes an item of the concatenated (frame, instance) index and a draw number
(``item = index % total``, ``draw = index // total``; see :mod:`hspose.data.datasets`), so a
sampler's position alone fixes a sample and its augmentation: training resumes exactly with any
number of loader workers.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np
from torch.utils.data import Sampler

__all__ = ["MixedSourceSampler"]


class MixedSourceSampler(Sampler[int]):
    """Seeded sampler over sources with fixed probabilities (CAMERA+Real: sizes (Lc, Lr), 0.75/0.25).

    Position p draws from ``default_rng([seed, p])`` a source by probability and a uniform item of
    that source's (frame, instance) index, and yields ``global_item + total · p`` (see module doc),
    so every position gets fresh augmentation randomness. ``start`` resumes at a position.
    """

    def __init__(
        self,
        sizes: Sequence[int],
        probabilities: Sequence[float] = (0.75, 0.25),
        *,
        num_samples: int,
        seed: int = 0,
        start: int = 0,
    ):
        sizes = [int(s) for s in sizes]
        probabilities = np.asarray(probabilities, dtype=np.float64)
        if len(sizes) != len(probabilities) or not sizes:
            raise ValueError(f"{len(sizes)} sizes but {len(probabilities)} probabilities")
        if (probabilities < 0).any() or probabilities.sum() <= 0:
            raise ValueError(f"probabilities must be non-negative with a positive sum, got {probabilities}")
        for size, prob in zip(sizes, probabilities):
            if prob > 0 and size <= 0:
                raise ValueError("a source with positive probability has no items")
        if not 0 <= start <= num_samples:
            raise ValueError(f"start {start} outside 0..{num_samples}")
        self.sizes, self.seed, self.num_samples, self.start = sizes, int(seed), int(num_samples), int(start)
        self.cumulative = np.cumsum(probabilities / probabilities.sum())
        self.offsets = np.cumsum([0] + sizes)
        self.total = int(self.offsets[-1])

    def __len__(self) -> int:
        return self.num_samples - self.start

    def index_at(self, position: int) -> int:
        rng = np.random.default_rng([self.seed, int(position)])
        source = min(int(np.searchsorted(self.cumulative, rng.random(), side="right")), len(self.sizes) - 1)
        item = int(self.offsets[source]) + int(rng.integers(self.sizes[source]))
        return item + self.total * int(position)

    def __iter__(self) -> Iterator[int]:
        for position in range(self.start, self.num_samples):
            yield self.index_at(position)
