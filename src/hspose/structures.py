"""Typed containers that cross package boundaries (data → model → losses → evaluation).

NamedTuples collate with the stock DataLoader and keep field names in stack traces. Shapes use
one alphabet: B batch, N points, M model points. Units are metres unless a name says otherwise.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from torch import Tensor

__all__ = ["AuxOutput", "PoseOutput", "PoseSample", "ObjectPose", "collate"]


class AuxOutput(NamedTuple):
    """Training-only branches (also computed on request with ``return_aux=True``)."""

    recon: Tensor            # (B, N, 3) symmetry-reflected copy of the input cloud, camera frame
    face_normal: Tensor      # (B, N, 6, 3) unit normals of the 6 box faces, official order y+, x+, z+, x-, z-, y-
    face_distance: Tensor    # (B, N, 6) point-to-face distances (raw head output)
    face_confidence: Tensor  # (B, N, 6) in (0, 1)


class PoseOutput(NamedTuple):
    """What ``HSPose.forward`` returns."""

    axis_y: Tensor         # (B, 3) predicted object y axis (official "green"), ‖·‖ = 1 - O(1e-6)
    axis_x: Tensor         # (B, 3) predicted object x axis (official "red")
    conf_y: Tensor         # (B,) in (0, 1)
    conf_x: Tensor         # (B,) in (0, 1)
    translation: Tensor    # (B, 3) object centre, camera frame
    size_residual: Tensor  # (B, 3) box extents minus the category mean size
    size: Tensor           # (B, 3) box extents x/y/z
    rotation: Tensor       # (B, 3, 3) columns = object x, y, z axes in camera frame, det +1
    aux: AuxOutput | None = None


class PoseSample(NamedTuple):
    """One training/evaluation object (or a batch of them, with a leading B)."""

    points: Tensor        # (N, 3) observed cloud, camera frame
    category: Tensor      # () int64, 0-based
    rotation: Tensor      # (3, 3) object → camera
    translation: Tensor   # (3,) box centre
    size: Tensor          # (3,) full box extents x/y/z
    mean_size: Tensor     # (3,) category mean extents (the size-residual reference)
    symmetry: Tensor      # (4,) float official flags (rotational_y, xy, xz, yz), handle visibility folded in
    model_points: Tensor  # (M, 3) model surface points in the object frame (metres)


def collate(samples: list[PoseSample]) -> PoseSample:
    """A batch: each field of the samples stacked along a new first axis (B)."""
    import torch

    return PoseSample(*(torch.stack(field) for field in zip(*samples)))


class ObjectPose(NamedTuple):
    """One estimated object, as returned by the inference API (numpy, camera frame)."""

    category: int
    rotation: np.ndarray     # (3, 3)
    translation: np.ndarray  # (3,) metres
    size: np.ndarray         # (3,) metres
    score: float
