"""Precise BatchNorm: running statistics as the plain average over fresh batches.

After training, each BatchNorm's running mean and variance are an exponential average dominated
by the last steps' batches (and by weights that kept changing meanwhile). Recomputing them with
the final weights, as the cumulative average (``momentum=None``) over ``num_batches`` batches that
no training step drew, gives the statistics the saved model is evaluated with.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable

import torch

from hspose.structures import PoseSample

__all__ = ["batch_norms", "recompute_batch_norm"]

log = logging.getLogger("hspose.train")


def batch_norms(model: torch.nn.Module) -> list[torch.nn.modules.batchnorm._BatchNorm]:
    return [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]


@torch.no_grad()
def recompute_batch_norm(model: torch.nn.Module, batches: Iterable[PoseSample], device: torch.device,
                         generator: torch.Generator) -> int:
    """Reset every BatchNorm of ``model`` and average its statistics over ``batches`` (train mode,
    pooling keep-sets from ``generator``); the momenta are restored afterwards. Returns the count."""
    norms = batch_norms(model)
    if not norms:
        return 0
    momenta = [m.momentum for m in norms]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # cumulative moving average
    model.train()
    count = 0
    try:
        for samples in batches:
            samples = PoseSample(*(t.to(device, non_blocking=True) for t in samples))
            model(samples.points, samples.category, generator=generator)
            count += 1
    finally:
        for m, momentum in zip(norms, momenta):
            m.momentum = momentum
    return count
