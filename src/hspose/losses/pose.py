"""FS-Net-style pose terms: the two axes (L1 and cosine), their orthogonality and confidences,
translation and size (official ``losses/fs_net_loss.py``). All unweighted; B samples.

The x-axis terms count only the samples without y-rotational symmetry (their x axis is
undefined otherwise) and are averaged over those samples, except the x half of
:func:`axis_confidence_loss`, which the official code averages over the whole batch.
"""

from __future__ import annotations

import torch
from torch import Tensor

from hspose.losses._common import masked_sample_mean

__all__ = [
    "axis_l1_loss",
    "axis_cosine_loss",
    "axis_orthogonality_loss",
    "axis_confidence_loss",
    "translation_loss",
    "size_residual_loss",
]

# exp(-13.7 ‖â − a‖²): the confidence target, ≈ 1 for a perfect axis and ≈ 0 beyond ~35°.
_CONFIDENCE_SHARPNESS = 13.7


def axis_l1_loss(pred: Tensor, gt: Tensor, valid: Tensor | None = None) -> Tensor:
    """Mean |â − a| over the 3 coordinates and the (valid) samples. pred, gt (B,3); valid (B,) bool."""
    per_sample = (pred - gt).abs().mean(-1)
    return per_sample.mean() if valid is None else masked_sample_mean(per_sample, valid)


def axis_cosine_loss(pred: Tensor, gt: Tensor, valid: Tensor | None = None) -> Tensor:
    """Mean of 2·(1 − â·a) over the (valid) samples. pred, gt (B,3); valid (B,) bool."""
    per_sample = 2.0 * (1.0 - (pred * gt).sum(-1))
    return per_sample.mean() if valid is None else masked_sample_mean(per_sample, valid)


def axis_orthogonality_loss(axis_y: Tensor, axis_x: Tensor, valid: Tensor) -> Tensor:
    """Mean |ŷ·x̂| over the valid samples (the official ``Rot_regular``). (B,3),(B,3),(B,) → ()."""
    return masked_sample_mean((axis_y * axis_x).sum(-1).abs(), valid)


def axis_confidence_loss(
    axis_y: Tensor,
    axis_x: Tensor,
    gt_y: Tensor,
    gt_x: Tensor,
    conf_y: Tensor,
    conf_x: Tensor,
    valid_x: Tensor,
) -> Tensor:
    """Confidence regression ``|c − exp(−13.7‖â − a‖²)|`` for both axes (official ``R_con``).

    The target is built from the *non-detached* axes, so this term also pulls the axes (kept from
    the official code). The y part is a mean over B; the x part is summed over the valid samples
    and divided by B too, as the official code does (not by the number of valid samples).
    """
    target_y = torch.exp(-_CONFIDENCE_SHARPNESS * (axis_y - gt_y).square().sum(-1))
    target_x = torch.exp(-_CONFIDENCE_SHARPNESS * (axis_x - gt_x).square().sum(-1))
    res_y = (target_y - conf_y).abs().mean()
    zero = torch.zeros((), dtype=conf_x.dtype, device=conf_x.device)
    res_x = torch.where(valid_x, (target_x - conf_x).abs(), zero).mean()
    return res_y + res_x


def translation_loss(pred: Tensor, gt: Tensor) -> Tensor:
    """Mean |T̂ − t| over B×3, metres."""
    return (pred - gt).abs().mean()


def size_residual_loss(pred_residual: Tensor, gt_residual: Tensor) -> Tensor:
    """Mean |ŝ_res − (s − s̄)| over B×3, metres (residuals to the category mean size)."""
    return (pred_residual - gt_residual).abs().mean()
