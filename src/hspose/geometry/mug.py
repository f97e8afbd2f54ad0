"""SPD's mug re-centring: the one formula that ``prepare`` labels with and ``synth`` writes truth with.

A NOCS mug model has its origin at the centre of its bounding box, which the handle pulls off the
body's symmetry axis. SPD (and every method trained on its labels, HS-Pose included) moves the
origin onto the body axis and rescales to a unit diagonal: ``p' = (p + shift) · scale``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["mug_recentring", "recentre_mug_pose"]


def mug_recentring(points: np.ndarray) -> tuple[np.ndarray, float]:
    """(shift (3,), scale) of a mug given in NOCS units, handle along +x, body round about y.

    ``points`` (M, 3): the model's vertices (the exact tight box; 1024 surface samples under-reach
    the handle by about 1 %). ``shift_x = (min z − max z)/2 − min x`` puts the body axis (whose
    diameter is the z extent, starting at the minimal x) at the origin; ``scale`` makes the diagonal
    of ``2 · max |p + shift|`` equal to 1.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or not len(points):
        raise ValueError(f"mug points must be (M, 3) with M > 0, got {points.shape}")
    shift = np.array([(points[:, 2].min() - points[:, 2].max()) / 2 - points[:, 0].min(), 0.0, 0.0])
    return shift, float(1.0 / np.linalg.norm(2 * np.abs(points + shift).max(axis=0)))


def recentre_mug_pose(scale: float, rotation: np.ndarray, translation: np.ndarray, shift: np.ndarray,
                      mug_scale: float) -> tuple[float, np.ndarray]:
    """The label (scale', translation') of a mug posed by (scale, rotation, translation) in its
    original NOCS frame: the same camera points, in the re-centred frame of :func:`mug_recentring`."""
    return scale / mug_scale, np.asarray(translation) - scale * np.asarray(rotation) @ np.asarray(shift)
