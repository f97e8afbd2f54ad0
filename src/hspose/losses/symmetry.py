"""Point matching with the assembled rotation and the two symmetry-reconstruction terms
(official ``Prop_pm``, ``Prop_sym_recon``, ``Prop_sym_rt``; ``losses/prop_loss.py``).

Which symmetry a sample gets is read from the official 4-vector ``sym`` =
(rotational_y, reflect_xy, reflect_xz, reflect_yz):

* ``y_rotation``: rotational about y with at least one reflection plane (bottle, bowl, can): the
  reflected copy is the cloud turned 180° about the object y axis;
* ``xy_reflection``: no rotational symmetry, xy plane (laptop, mug with its handle visible): the
  copy is mirrored through the object xy plane;
* ``identity``: no rotational symmetry and no xy plane (camera): the copy is the cloud itself;
* ``excluded``: rotational about y without any plane (a mug whose handle is hidden): no target.
"""

from __future__ import annotations

import torch
from torch import Tensor

from hspose.geometry.rotation import orthogonalize_axes, rotation_from_axes
from hspose.losses._common import canonical_points, rotational_y

__all__ = [
    "symmetry_kinds",
    "point_matching_loss",
    "symmetry_reconstruction_loss",
    "symmetry_pose_loss",
]

# Confidence given to the ground-truth x axis for y-symmetric samples: the predicted y axis keeps
# (almost) all of its direction while the GT x axis is turned orthogonal to it.
_GT_X_CONFIDENCE = 1e-5


def symmetry_kinds(symmetry: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(B,) bool masks ``(y_rotation, xy_reflection, identity)``; samples in none are excluded."""
    rotational = rotational_y(symmetry)
    any_plane = symmetry[:, 1:].sum(-1) > 0
    reflect_xy = symmetry[:, 1] > 0.5
    return rotational & any_plane, ~rotational & reflect_xy, ~rotational & ~reflect_xy


def point_matching_loss(
    points: Tensor,
    axis_y: Tensor,
    axis_x: Tensor,
    conf_y: Tensor,
    conf_x: Tensor,
    translation: Tensor,
    gt_rotation: Tensor,
    gt_translation: Tensor,
    symmetry: Tensor,
) -> Tensor:
    """Mean |R̂ᵀ(p − T̂) − Rᵀ(p − t)| over B×N×3.

    R̂ is assembled from the two axes as at inference (docs/design.md §5) with the
    confidences *detached*, so this term trains the axes and the translation only. For
    y-symmetric samples the ground-truth x axis with confidence 1e-5 stands in for the predicted
    one: the predicted y axis is kept and the free rotation about it is taken from the GT.
    """
    rotational = rotational_y(symmetry)
    gt_x = gt_rotation[..., 0]
    partner = torch.where(rotational.unsqueeze(-1), gt_x, axis_x)
    partner_conf = torch.where(rotational, torch.full_like(conf_x, _GT_X_CONFIDENCE), conf_x.detach())
    new_y, new_x = orthogonalize_axes(axis_y, partner, conf_y.detach(), partner_conf)
    rotation = rotation_from_axes(new_y, new_x)
    predicted = canonical_points(points, rotation, translation)
    target = canonical_points(points, gt_rotation, gt_translation)
    return (predicted - target).abs().mean()


def _mask_points(mask: Tensor, value: Tensor) -> Tensor:
    return torch.where(mask.view(-1, 1, 1), value, torch.zeros_like(value))


def symmetry_reconstruction_loss(
    points: Tensor, recon: Tensor, gt_rotation: Tensor, gt_translation: Tensor, symmetry: Tensor
) -> Tensor:
    """Mean |recon − target| over B×N×3 (excluded samples contribute zeros to the mean).

    Targets, with ``p_c = Rᵀ(p − t)``: ``y_rotation`` → ``R·diag(−1,1,−1)·p_c + t``;
    ``xy_reflection`` → ``R·diag(1,1,−1)·p_c + t``; ``identity`` → ``p``.
    Args: points, recon (B,N,3) camera frame; gt_rotation (B,3,3); gt_translation (B,3); symmetry (B,4).
    """
    y_rotation, xy_reflection, identity = symmetry_kinds(symmetry)
    canonical = canonical_points(points, gt_rotation, gt_translation)
    flip_xz = canonical.new_tensor([-1.0, 1.0, -1.0])
    flip_z = canonical.new_tensor([1.0, 1.0, -1.0])
    to_camera = gt_translation.unsqueeze(-2)
    target_y = (canonical * flip_xz) @ gt_rotation.transpose(-1, -2) + to_camera
    target_xy = (canonical * flip_z) @ gt_rotation.transpose(-1, -2) + to_camera
    target = torch.where(xy_reflection.view(-1, 1, 1), target_xy, points)
    target = torch.where(y_rotation.view(-1, 1, 1), target_y, target)
    included = y_rotation | xy_reflection | identity
    return (_mask_points(included, target) - _mask_points(included, recon)).abs().mean()


def symmetry_pose_loss(
    points: Tensor, recon: Tensor, axis_y: Tensor, axis_x: Tensor, translation: Tensor, symmetry: Tensor
) -> Tensor:
    """Mean |P_b − recon| over B×N×3, where P_b is the copy built from the *predicted* pose.

    ``y_rotation``: ``P_b = p + 2((p − T̂)·ŷ ŷ − (p − T̂))``, a half-turn about the predicted y
    axis through T̂. ``xy_reflection``: the mirror image of p through the plane through T̂ with
    normal ``normalize(x̂ × ŷ)`` (a per-sample cross product; the official one crossed along the
    batch dimension when B = 3). Other samples contribute zeros.
    """
    y_rotation, xy_reflection, _ = symmetry_kinds(symmetry)
    centred = points - translation.unsqueeze(-2)
    along_y = (centred * axis_y.unsqueeze(-2)).sum(-1, keepdim=True) * axis_y.unsqueeze(-2)
    turned = points + 2.0 * (along_y - centred)
    normal = torch.cross(axis_x, axis_y, dim=-1)
    normal = normal / (torch.linalg.vector_norm(normal, dim=-1, keepdim=True) + 1e-8)
    mirrored = points - 2.0 * (centred * normal.unsqueeze(-2)).sum(-1, keepdim=True) * normal.unsqueeze(-2)
    built = _mask_points(y_rotation, turned) + _mask_points(xy_reflection, mirrored)
    observed = _mask_points(y_rotation | xy_reflection, recon)
    return (built - observed).abs().mean()
