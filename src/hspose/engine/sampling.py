"""Which sample positions each training step of each rank draws.

The base sampler (:class:`hspose.data.samplers.MixedSourceSampler`) maps a global position to a
dataset index as a pure function of the seed; a rank only chooses positions. Global step s, rank r
of W, batch B takes positions (s·W + r)·B … (s·W + r)·B + B − 1, so a resumed run (starting at
its checkpoint's step) and a run with another world size draw exactly the positions they would
have drawn uninterrupted.
"""

from __future__ import annotations

from torch.utils.data import Sampler

from hspose.data.samplers import MixedSourceSampler

__all__ = ["RankSampler"]


class RankSampler(Sampler[int]):
    """The dataset indices of rank ``rank`` for steps ``start_step`` … ``steps`` − 1."""

    def __init__(self, base: MixedSourceSampler, batch_size: int, rank: int, world: int, start_step: int,
                 steps: int):
        self.base, self.batch_size, self.rank, self.world = base, batch_size, rank, world
        self.start_step, self.steps = start_step, steps

    def __len__(self) -> int:
        return (self.steps - self.start_step) * self.batch_size

    def positions(self, step: int) -> range:
        """The global sample positions of ``step`` on this rank."""
        first = (step * self.world + self.rank) * self.batch_size
        return range(first, first + self.batch_size)

    def __iter__(self):
        for step in range(self.start_step, self.steps):
            for position in self.positions(step):
                yield self.base.index_at(position)
