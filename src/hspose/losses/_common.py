"""Helpers shared by the loss terms: symmetry masks, canonical points, masked means.

Every helper is batched over a leading B and performs no host synchronisation, so a criterion
call never waits on the device.
"""

from __future__ import annotations

import torch
from torch import Tensor

from hspose.categories import MUG_ID

__all__ = [
    "rotational_y",
    "canonical_points",
    "masked_sample_mean",
    "face_valid_mask",
]

def rotational_y(symmetry: Tensor) -> Tensor:
    """(B,) bool: continuous symmetry about the object y axis (official ``sym[:, 0] == 1``)."""
    return symmetry[:, 0] > 0.5


def canonical_points(points: Tensor, rotation: Tensor, translation: Tensor) -> Tensor:
    """Camera-frame points into the object frame: ``Rᵀ(p − t)``. (B,N,3),(B,3,3),(B,3) → (B,N,3)."""
    return (points - translation.unsqueeze(-2)) @ rotation


def masked_sample_mean(per_sample: Tensor, valid: Tensor) -> Tensor:
    """Mean of ``per_sample`` (B,) over the valid samples; 0 when none is valid.

    The count is ``valid.sum().clamp(min=1)``: a tensor, so no host sync (the official code used
    Python's ``sum`` over a device tensor and an ``if`` on it).
    """
    zero = torch.zeros((), dtype=per_sample.dtype, device=per_sample.device)
    total = torch.where(valid, per_sample, zero).sum()
    return total / valid.sum().clamp(min=1).to(per_sample.dtype)


def face_valid_mask(symmetry: Tensor, category: Tensor, exclude_mug_x: bool = True) -> Tensor:
    """(B, 3) bool validity of the x, y, z face pairs (each pair = the + and − face).

    The y faces always count. The x and z faces count only without y-rotational symmetry (their
    orientation is then defined). Mugs additionally drop the x faces in every box-face term except
    the normal term (official ``obj_ids != 5``), because the handle side is not a box face.
    """
    asym = ~rotational_y(symmetry)
    x_valid = asym & (category != MUG_ID) if exclude_mug_x else asym
    y_valid = torch.ones_like(asym)
    return torch.stack([x_valid, y_valid, asym], dim=-1)
