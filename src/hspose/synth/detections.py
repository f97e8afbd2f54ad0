"""Imperfect instance segmentation in the style of the Mask R-CNN results HS-Pose is tested with.

Starting from the exact masks: instances are missed now and then (more often when small), masks
are eroded or dilated by up to 3 px, bleed into a neighbour, get a ragged boundary, classes are
confused at a low rate, and false positives appear on distractors or on the table. Scores are
high and tightly spread for good detections, lower for confused classes and false positives.
``outlier_ratio`` mixes background pixels (with depth) into every mask, for the noise study.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hspose.categories import NUM_CATEGORIES
from hspose.geometry.image_boxes import bbox_from_mask

__all__ = ["DetectionOptions", "simulate_detections"]


@dataclass(frozen=True)
class DetectionOptions:
    miss_rate: float = 0.04
    small_miss_rate: float = 0.3
    small_pixels: int = 300
    confusion_rate: float = 0.03
    false_positives: float = 0.25
    max_morph_px: int = 3
    bleed_prob: float = 0.3
    ragged_prob: float = 0.5
    outlier_ratio: float = 0.0


def _crop(mask: np.ndarray, margin: int):
    box = bbox_from_mask(mask)
    y1, x1, y2, x2 = (0, 0, 0, 0) if box is None else box  # an occluded distractor: the top-left margin
    h, w = mask.shape
    return slice(max(0, y1 - margin), min(h, y2 + margin)), slice(max(0, x1 - margin), min(w, x2 + margin))


def _erode(mask: np.ndarray, iterations: int = 1) -> np.ndarray:
    """Binary erosion by the 4-neighbour cross, outside the array counting as False
    (``scipy.ndimage.binary_erosion`` with its defaults), as plain numpy slicing."""
    m = mask
    for _ in range(iterations):
        out = m.copy()
        out[1:] &= m[:-1]
        out[:-1] &= m[1:]
        out[:, 1:] &= m[:, :-1]
        out[:, :-1] &= m[:, 1:]
        out[0] = out[-1] = False
        out[:, 0] = out[:, -1] = False
        m = out
    return m


def _dilate(mask: np.ndarray, iterations: int = 1) -> np.ndarray:
    """Binary dilation by the 4-neighbour cross (``scipy.ndimage.binary_dilation`` defaults)."""
    m = mask
    for _ in range(iterations):
        out = m.copy()
        out[1:] |= m[:-1]
        out[:-1] |= m[1:]
        out[:, 1:] |= m[:, :-1]
        out[:, :-1] |= m[:, 1:]
        m = out
    return m


def _perturb(mask: np.ndarray, rng: np.random.Generator, options: DetectionOptions) -> np.ndarray:
    margin = options.max_morph_px + 14
    sl = _crop(mask, margin)
    m = mask[sl].copy()
    k = int(rng.integers(-options.max_morph_px, options.max_morph_px + 1))
    if k > 0:
        m = _dilate(m, k)
    elif k < 0:
        eroded = _erode(m, -k)
        m = eroded if eroded.sum() >= 0.5 * m.sum() else m
    if rng.random() < options.bleed_prob and m.any():
        ys, xs = np.nonzero(m ^ _erode(m))
        if len(ys):
            i = int(rng.integers(len(ys)))
            r = rng.uniform(3, 10)
            yy, xx = np.ogrid[: m.shape[0], : m.shape[1]]
            m |= (yy - ys[i]) ** 2 + (xx - xs[i]) ** 2 <= r * r
    if rng.random() < options.ragged_prob:
        band = _dilate(m) & ~_erode(m)
        m = np.where(band, rng.random(m.shape) < 0.5, m)
    out = np.zeros_like(mask)
    out[sl] = m
    return out


def _add_outliers(mask: np.ndarray, has_depth: np.ndarray, ratio: float, rng: np.random.Generator):
    count = int(round(ratio * mask.sum()))
    if count <= 0:
        return mask
    sl = _crop(mask, 30)
    region = has_depth[sl] & ~mask[sl]
    ys, xs = np.nonzero(region)
    if not len(ys):
        return mask
    pick = rng.choice(len(ys), min(count, len(ys)), replace=False)
    out = mask.copy()
    out[sl][ys[pick], xs[pick]] = True  # a basic slice is a view, so this writes into `out`
    return out


def _score(rng, good: bool) -> float:
    if good:
        return float(np.clip(1.0 - rng.gamma(1.2, 0.025), 0.55, 0.9999))
    return float(rng.uniform(0.35, 0.85))


def simulate_detections(
    instance_masks: list[np.ndarray],
    class_ids: list[int],
    depth_mm: np.ndarray,
    distractor_masks: list[np.ndarray],
    rng: np.random.Generator,
    options: DetectionOptions,
) -> dict:
    """Detections for one frame: ``pred_class_ids`` (N,) int32 1..6, ``pred_bboxes`` (N, 4) int32
    [y1, x1, y2, x2], ``pred_scores`` (N,) float32, ``pred_masks`` (H, W, N) uint8 0/1, by score.

    ``instance_masks`` are the exact (H, W) bool masks of the ground-truth instances (``class_ids``
    1-based), ``distractor_masks`` those of class-0 objects (false-positive candidates).
    """
    has_depth = depth_mm > 0
    masks, classes, scores = [], [], []
    for mask, cls in zip(instance_masks, class_ids):
        visible = int((mask & has_depth).sum())
        miss = options.miss_rate + (options.small_miss_rate if visible < options.small_pixels else 0.0)
        if rng.random() < miss:
            continue
        good = rng.random() >= options.confusion_rate
        pred_cls = cls if good else int(rng.choice([c for c in range(1, NUM_CATEGORIES + 1) if c != cls]))
        masks.append(_perturb(mask, rng, options))
        classes.append(pred_cls)
        scores.append(_score(rng, good) * (0.9 if visible < options.small_pixels else 1.0))
    for _ in range(int(rng.poisson(options.false_positives))):
        if distractor_masks and rng.random() < 0.6:
            mask = _perturb(distractor_masks[int(rng.integers(len(distractor_masks)))], rng, options)
        else:
            h, w = depth_mm.shape
            cy, cx, ry, rx = rng.uniform(0, h), rng.uniform(0, w), rng.uniform(8, 40), rng.uniform(8, 40)
            yy, xx = np.ogrid[:h, :w]
            mask = (((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 <= 1.0) & has_depth
        if mask.sum() < 20:
            continue
        masks.append(mask)
        classes.append(int(rng.integers(1, NUM_CATEGORIES + 1)))
        scores.append(_score(rng, False))
    if options.outlier_ratio > 0:
        masks = [_add_outliers(m, has_depth, options.outlier_ratio, rng) for m in masks]
    keep = [i for i, m in enumerate(masks) if m.any()]
    order = sorted(keep, key=lambda i: -scores[i])
    h, w = depth_mm.shape
    stacked = np.zeros((h, w, len(order)), np.uint8)
    for j, i in enumerate(order):
        stacked[:, :, j] = masks[i]
    return {
        "pred_class_ids": np.asarray([classes[i] for i in order], np.int32),
        "pred_bboxes": np.asarray([bbox_from_mask(masks[i]) for i in order], np.int32).reshape(-1, 4),  # non-empty
        "pred_scores": np.asarray([scores[i] for i in order], np.float32),
        "pred_masks": stacked,
    }
