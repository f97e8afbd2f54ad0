"""The official learning-rate schedule ``flat_and_anneal`` (linear warm-up, flat, cosine to 0),
stepped once per iteration."""

from __future__ import annotations

import math

import torch

__all__ = ["flat_and_anneal_factor", "build_scheduler"]


def flat_and_anneal_factor(
    step: int,
    total_steps: int,
    warmup_steps: int = 1000,
    warmup_factor: float = 0.001,
    anneal_start: float = 0.72,
) -> float:
    """Learning-rate factor at iteration ``step`` (0-based).

    * ``step < warmup_steps``: linear from ``warmup_factor`` (step 0) towards 1;
    * otherwise, before ``anneal_start·total_steps``: 1;
    * then cosine ``0.5·(1 + cos(π·(step − a)/(total − a)))`` with ``a = anneal_start·total``,
      reaching 0 at ``step = total_steps`` and staying 0 after it.

    Warm-up takes precedence over annealing when they overlap, as in the official function. The
    official one is cyclic (``step % total``); training ends at ``total_steps`` so we clamp instead.
    """
    if total_steps < 1:
        raise ValueError(f"total_steps must be >= 1, got {total_steps}")
    if warmup_steps < 0:
        raise ValueError(f"warmup_steps must be >= 0, got {warmup_steps}")
    if not 0.0 <= anneal_start <= 1.0:
        raise ValueError(f"anneal_start must be in [0, 1], got {anneal_start}")
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    if step < warmup_steps:
        alpha = step / warmup_steps
        return warmup_factor * (1.0 - alpha) + alpha
    start = anneal_start * total_steps
    if step < start:
        return 1.0
    if step >= total_steps:
        return 0.0
    return 0.5 * (1.0 + math.cos(math.pi * (step - start) / (total_steps - start)))


def build_scheduler(
    optimizer: torch.optim.Optimizer,
    total_steps: int,
    warmup_steps: int = 1000,
    warmup_factor: float = 0.001,
    anneal_start: float = 0.72,
) -> torch.optim.lr_scheduler.LambdaLR:
    """``LambdaLR`` applying :func:`flat_and_anneal_factor`; call ``scheduler.step()`` every iteration."""
    flat_and_anneal_factor(0, total_steps, warmup_steps, warmup_factor, anneal_start)  # validate now

    def factor(step: int) -> float:
        return flat_and_anneal_factor(step, total_steps, warmup_steps, warmup_factor, anneal_start)

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
