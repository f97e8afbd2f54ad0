"""3D graph max pooling (the official ``Pool_layer``)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from hspose.ops.graph import graph_max_pool, random_subsample

__all__ = ["GraphMaxPool"]


class GraphMaxPool(nn.Module):
    """Max over each point's ``num_neighbors`` nearest other points, then keep a random N // rate.

    The keep-set is one permutation shared by the whole batch, drawn at inference too (which is
    why evaluation is seeded); pass ``generator`` to make it reproducible, or ``keep`` to fix it.
    """

    def __init__(self, rate: int = 4, num_neighbors: int = 4):
        super().__init__()
        self.rate = rate
        self.num_neighbors = num_neighbors

    def sample_keep(self, num_points: int, generator: torch.Generator | None = None) -> Tensor:
        return random_subsample(num_points, self.rate, generator)

    def forward(self, points: Tensor, features: Tensor, neighbors: Tensor, keep: Tensor) -> tuple[Tensor, Tensor]:
        return graph_max_pool(points, features, neighbors[..., : self.num_neighbors], keep)
