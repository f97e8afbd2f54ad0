"""The geometric point term (official ``geo_point``, ``losses/geometry_loss.py``).

Projecting the observed points onto each predicted axis through the predicted centre must give
the points' ground-truth object coordinates along that axis. It ties the axes to the translation.
"""

from __future__ import annotations

from torch import Tensor

from hspose.losses._common import canonical_points, masked_sample_mean

__all__ = ["geometric_point_loss"]


def geometric_point_loss(
    points: Tensor,
    axis_y: Tensor,
    axis_x: Tensor,
    translation: Tensor,
    gt_rotation: Tensor,
    gt_translation: Tensor,
    valid_x: Tensor,
) -> Tensor:
    """``mean|(p − T̂)·ŷ − p_c,y| + mean_valid mean_n|(p − T̂)·x̂ − p_c,x|`` with ``p_c = Rᵀ(p − t)``.

    Args:
        points (B,N,3); axis_y, axis_x, translation (B,3) predictions; gt_rotation (B,3,3),
        gt_translation (B,3); valid_x (B,) bool, the samples whose x axis is defined.
    Returns:
        () the y part averaged over B×N plus the x part averaged over the valid samples' points.
    """
    canonical = canonical_points(points, gt_rotation, gt_translation)
    centred = points - translation.unsqueeze(-2)
    along_y = (centred * axis_y.unsqueeze(-2)).sum(-1)
    along_x = (centred * axis_x.unsqueeze(-2)).sum(-1)
    res_y = (along_y - canonical[..., 1]).abs().mean()
    res_x = masked_sample_mean((along_x - canonical[..., 0]).abs().mean(-1), valid_x)
    return res_y + res_x
