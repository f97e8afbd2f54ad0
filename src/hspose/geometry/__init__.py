"""Rigid-body, box and camera maths (torch/numpy only, no learning).

Modules: ``rotation`` (axes → rotation matrices), ``camera`` (pinhole intrinsics), ``mug`` (SPD's
mug re-centring, :func:`mug_recentring`), ``image_boxes`` (a mask's 2D box, the 2D IoU).
"""

from hspose.geometry.mug import mug_recentring, recentre_mug_pose

__all__ = ["mug_recentring", "recentre_mug_pose"]
