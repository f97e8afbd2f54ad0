"""Pose smoothing over a stream: associate each frame's objects with tracks, filter their poses.

Association: within a category, greedy by 2D box IoU (largest first), at least ``min_iou``.
Filtering (per matched track, weight ``alpha`` on the new observation):

* translation and size: exponential moving average, t ← t + α (t_new − t);
* rotation: the weighted chordal L2 mean of the track and the observation, i.e. the rotation
  nearest (in Frobenius norm) to (1 − α) R + α R_new, by SVD projection onto SO(3). For two
  rotations it lies on the geodesic between them, like a slerp with weight ≈ α, and it needs no
  quaternion sign bookkeeping.

A track unmatched for more than ``max_missed`` frames is dropped; an observation that matches
none starts a new track with a new id. A jump larger than ``reset_distance`` metres or
``reset_angle`` degrees restarts the filter at the observation (a re-detection, not noise).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from hspose.geometry.image_boxes import box_iou_2d
from hspose.geometry.rotation import rotation_angle_deg

__all__ = ["PoseTracker", "Track", "chordal_mean"]


def chordal_mean(rotations: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """argmin over SO(3) of Σ w_i ‖R − R_i‖_F²: SVD projection of the weighted sum (det fixed to +1)."""
    total = np.einsum("i,ijk->jk", np.asarray(weights, np.float64), np.asarray(rotations, np.float64))
    u, _, vt = np.linalg.svd(total)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    return u @ np.diag([1.0, 1.0, d]) @ vt


@dataclass
class Track:
    track_id: int
    category: int
    box: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    size: np.ndarray
    missed: int = 0
    length: int = 1


class PoseTracker:
    """Smooths object poses frame to frame. Call :meth:`update` once per frame."""

    def __init__(self, alpha: float = 0.4, min_iou: float = 0.3, max_missed: int = 5,
                 reset_distance: float = 0.10, reset_angle: float = 45.0):
        if not 0.0 < alpha <= 1.0:
            raise ValueError(f"--track alpha must be in (0, 1], got {alpha}")
        if not 0.0 < min_iou <= 1.0:
            raise ValueError(f"min_iou must be in (0, 1], got {min_iou}")
        self.alpha, self.min_iou, self.max_missed = float(alpha), float(min_iou), int(max_missed)
        self.reset_distance, self.reset_angle = float(reset_distance), float(reset_angle)
        self.tracks: list[Track] = []
        self._next_id = 0

    def update(self, categories, boxes, rotations, translations, sizes) -> list[Track]:
        """Observations of one frame (M of each) → the M tracks they belong to, filtered, in input order."""
        count = len(categories)
        pairs = []
        for i in range(count):
            for j, track in enumerate(self.tracks):
                if track.category == int(categories[i]):
                    iou = box_iou_2d(np.asarray(boxes[i]), track.box)
                    if iou >= self.min_iou:
                        pairs.append((iou, i, j))
        assigned: dict[int, int] = {}
        used = set()
        for _, i, j in sorted(pairs, key=lambda p: -p[0]):
            if i not in assigned and j not in used:
                assigned[i] = j
                used.add(j)
        result = []
        for i in range(count):
            r, t, s = (np.asarray(a[i], np.float64) for a in (rotations, translations, sizes))
            if i in assigned:
                track = self.tracks[assigned[i]]
                turn = float(rotation_angle_deg(torch.tensor(track.rotation), torch.tensor(r)))
                jump = np.linalg.norm(t - track.translation) > self.reset_distance or turn > self.reset_angle
                a = 1.0 if jump else self.alpha
                track.rotation = chordal_mean(np.stack([track.rotation, r]), np.array([1.0 - a, a]))
                track.translation = track.translation + a * (t - track.translation)
                track.size = track.size + a * (s - track.size)
                track.box, track.missed = np.asarray(boxes[i]), 0
                track.length += 1
            else:
                track = Track(self._next_id, int(categories[i]), np.asarray(boxes[i]), r, t, s)
                self._next_id += 1
                self.tracks.append(track)
            result.append(track)
        seen = {id(t) for t in result}
        for track in self.tracks:
            if id(track) not in seen:
                track.missed += 1
        self.tracks = [t for t in self.tracks if t.missed <= self.max_missed]
        return result
