"""Rotations from the two predicted axes (the official ``get_vertical_rot_vec`` + ``get_rot_mat_y_first``)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["axis_angle_to_matrix", "orthogonalize_axes", "rotation_from_axes", "rotation_angle_deg"]


def axis_angle_to_matrix(axis: Tensor, angle: Tensor) -> Tensor:
    """Rodrigues' formula. axis (..., 3) unit, angle (...) radians → (..., 3, 3)."""
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    skew = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*axis.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=axis.dtype, device=axis.device).expand_as(skew)
    s = torch.sin(angle)[..., None, None]
    c = torch.cos(angle)[..., None, None]
    return eye + s * skew + (1.0 - c) * (skew @ skew)


def orthogonalize_axes(axis_y: Tensor, axis_x: Tensor, conf_y: Tensor, conf_x: Tensor) -> tuple[Tensor, Tensor]:
    """Rotate the two axes in their common plane until they are orthogonal.

    Each axis moves by a share of the excess angle over 90° inversely proportional to its own
    confidence, so the more confident axis moves less; ``conf_x = 0`` keeps ``axis_y`` exactly
    (how symmetric categories are assembled).

    Args:
        axis_y, axis_x: (B, 3) predicted axes. conf_y, conf_x: (B,) non-negative, not both zero.
    Returns:
        (axis_y', axis_x'), each (B, 3).
    """
    rotation_axis = F.normalize(torch.cross(axis_y, axis_x, dim=-1), dim=-1, eps=1e-8)
    cosine = (axis_y * axis_x).sum(-1).clamp(-1 + 1e-6, 1 - 1e-6)
    excess = torch.acos(cosine) - math.pi / 2
    total = conf_y + conf_x
    new_y = axis_angle_to_matrix(rotation_axis, excess * conf_x / total) @ axis_y.unsqueeze(-1)
    new_x = axis_angle_to_matrix(rotation_axis, -excess * conf_y / total) @ axis_x.unsqueeze(-1)
    return new_y.squeeze(-1), new_x.squeeze(-1)


def rotation_from_axes(axis_y: Tensor, axis_x: Tensor) -> Tensor:
    """(B, 3, 3) with columns x, y, z built y-first: y kept, z = x × y normalised, x = y × z."""
    y = F.normalize(axis_y, dim=-1)
    z = F.normalize(torch.cross(axis_x, y, dim=-1), dim=-1)
    x = torch.cross(y, z, dim=-1)
    return torch.stack([x, y, z], dim=-1)


def rotation_angle_deg(r1: Tensor, r2: Tensor) -> Tensor:
    """Geodesic angle between rotations (..., 3, 3), in degrees, with a clamped arccos."""
    trace = (r1.transpose(-1, -2) @ r2).diagonal(dim1=-2, dim2=-1).sum(-1)
    return torch.rad2deg(torch.acos(((trace - 1) / 2).clamp(-1.0, 1.0)))
