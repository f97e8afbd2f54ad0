"""Axis-aligned image boxes ``[y1, x1, y2, x2]`` with exclusive ends: a mask's box and the 2D IoU.

The NOCS detection and label files store boxes in this order and convention; 3D boxes (the
evaluation's IoU) are :mod:`hspose.evaluation.boxes`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["bbox_from_mask", "box_iou_2d"]


def bbox_from_mask(mask: np.ndarray) -> np.ndarray | None:
    """(4,) int64 [y1, x1, y2, x2] of a boolean (H, W) mask, y2/x2 exclusive; None for an empty mask."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    return np.array([rows[0], cols[0], rows[-1] + 1, cols[-1] + 1], dtype=np.int64)


def box_iou_2d(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two [y1, x1, y2, x2] boxes (exclusive ends); 0 when both are empty."""
    y1, x1 = max(a[0], b[0]), max(a[1], b[1])
    y2, x2 = min(a[2], b[2]), min(a[3], b[3])
    inter = max(0.0, float(y2 - y1)) * max(0.0, float(x2 - x1))
    area = float((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1])) - inter
    return inter / area if area > 0 else 0.0
