"""Box-shaped clouds with exact labels, for the tests and the speed benchmarks that need a training batch.

One module (outside any conftest) so that the benchmarks, which put ``tests/`` on ``sys.path``, draw
the same clouds as the tests."""

from __future__ import annotations

import torch

from hspose.structures import PoseSample

__all__ = ["box_batch"]


def box_batch(batch: int, num_points: int, seed: int = 0, model_points: int = 64) -> PoseSample:
    """Clouds uniform inside random oriented boxes, categories cycling 0..5 (a y-symmetric bottle among them).

    The model points are the first ``model_points`` of each box's local cloud, in metres.
    """
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(batch, 3, 3, generator=g))
    rotation = q * torch.linalg.det(q).sign().view(-1, 1, 1)
    size = torch.rand(batch, 3, generator=g) * 0.2 + 0.05
    translation = torch.tensor([0.0, 0.0, 0.8]) + 0.1 * torch.randn(batch, 3, generator=g)
    local = (torch.rand(batch, num_points, 3, generator=g) - 0.5) * size.unsqueeze(1)
    points = local @ rotation.transpose(1, 2) + translation.unsqueeze(1)
    category = torch.arange(batch) % 6
    symmetry = torch.zeros(batch, 4)
    symmetry[:, 0] = (category == 0).float()  # bottles: y-rotational symmetry
    return PoseSample(points, category, rotation, translation, size, size.clone(), symmetry,
                      local[:, :model_points].clone())
