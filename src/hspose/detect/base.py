"""The detector protocol, its checked output, and the file- and callable-based detectors."""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from hspose.categories import CATEGORY_NAMES, category_ids, from_nocs_class_id

__all__ = [
    "Detections",
    "Detector",
    "FixedDetections",
    "as_detections",
    "filter_detections",
    "from_mask_png",
    "from_pickle",
    "load_detector",
]


@dataclass
class Detections:
    """Instance segmentation of one image.

    masks (M, H, W) bool; categories M NOCS names or 0-based ids (0-based ids after
    :func:`as_detections`); scores (M,) in [0, 1]; boxes (M, 4) y1, x1, y2, x2 (exclusive ends) or
    None (from the masks); ids (M,) the number each object is reported under (an instance id of a
    mask PNG, else 0..M-1); ``id_key`` the JSON name of that number.
    """

    masks: np.ndarray
    categories: list
    scores: np.ndarray | None = None
    boxes: np.ndarray | None = None
    ids: np.ndarray | None = None
    id_key: str = "detection"
    extra: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.masks)

    @property
    def names(self) -> list[str]:
        return [CATEGORY_NAMES[c] if isinstance(c, (int, np.integer)) else str(c) for c in self.categories]


@runtime_checkable
class Detector(Protocol):
    """Anything called on an (H, W, 3) uint8 RGB image that returns :class:`Detections` (or a dict)."""

    def __call__(self, color: np.ndarray) -> Detections | dict: ...


def as_detections(result, shape: tuple[int, int], where: str = "detector") -> Detections:
    """Check a detector's output against an image of ``shape`` (H, W); categories become 0-based ids.

    Accepts a :class:`Detections` or a dict with ``masks``, ``categories`` and optional
    ``scores``/``boxes``. Raises ValueError naming ``where`` and the field at fault.
    """
    if isinstance(result, dict):
        unknown = set(result) - {"masks", "categories", "scores", "boxes", "ids"}
        if "masks" not in result or "categories" not in result or unknown:
            raise ValueError(f"{where}: a dict result needs keys masks, categories (scores, boxes optional); "
                             f"got {sorted(result)}")
        result = Detections(result["masks"], result["categories"], result.get("scores"), result.get("boxes"),
                            result.get("ids"))
    if not isinstance(result, Detections):
        raise ValueError(f"{where}: returned {type(result).__name__}; expected hspose.detect.Detections or a dict")
    masks = np.asarray(result.masks)
    if masks.ndim == 3 and masks.shape[0] == 0:
        masks = np.zeros((0, *shape), bool)
    if masks.ndim != 3 or masks.shape[1:] != tuple(shape):
        raise ValueError(f"{where}: masks must be (M, {shape[0]}, {shape[1]}) to match the image, got {masks.shape}")
    if masks.dtype != bool:
        if np.issubdtype(masks.dtype, np.integer) and masks.size and set(np.unique(masks).tolist()) <= {0, 1}:
            masks = masks.astype(bool)
        elif not (np.issubdtype(masks.dtype, np.integer) and masks.size == 0):
            raise ValueError(f"{where}: masks must be bool (or 0/1 integers), got dtype {masks.dtype}; threshold "
                             f"soft masks first, e.g. masks > 0.5")
        masks = masks.astype(bool)
    count = len(masks)
    try:
        ids = category_ids(list(result.categories), count).tolist()
    except ValueError as error:
        raise ValueError(f"{where}: {error}") from None
    scores = np.ones(count) if result.scores is None else np.asarray(result.scores, dtype=np.float64).reshape(-1)
    if scores.shape != (count,):
        raise ValueError(f"{where}: scores must have shape ({count},), got {scores.shape}")
    if not np.isfinite(scores).all() or (scores < 0).any() or (scores > 1).any():
        raise ValueError(f"{where}: scores must be finite and in [0, 1], got {scores.tolist()}")
    boxes = None
    if result.boxes is not None:
        boxes = np.asarray(result.boxes, dtype=np.float64)
        if boxes.shape != (count, 4) or not np.isfinite(boxes).all():
            raise ValueError(f"{where}: boxes must be ({count}, 4) finite y1, x1, y2, x2, got shape {boxes.shape}")
        boxes = np.round(boxes).astype(np.int64)
    numbers = np.arange(count) if result.ids is None else np.asarray(result.ids, dtype=np.int64).reshape(-1)
    if numbers.shape != (count,):
        raise ValueError(f"{where}: ids must have shape ({count},), got {numbers.shape}")
    return Detections(np.ascontiguousarray(masks), ids, scores, boxes, numbers, result.id_key, dict(result.extra))


def filter_detections(detections: Detections, min_score: float = 0.0) -> Detections:
    """The detections scoring at least ``min_score`` (order kept)."""
    keep = np.flatnonzero(np.asarray(detections.scores) >= min_score)
    return Detections(detections.masks[keep], [detections.categories[i] for i in keep], detections.scores[keep],
                      None if detections.boxes is None else detections.boxes[keep],
                      None if detections.ids is None else np.asarray(detections.ids)[keep], detections.id_key,
                      dict(detections.extra))


class FixedDetections:
    """A detector that returns the same detections for every image (those read from a file)."""

    def __init__(self, detections: Detections, where: str = "detections"):
        self.detections = detections
        self.where = where

    def __call__(self, color: np.ndarray | None = None) -> Detections:
        if color is not None and np.asarray(color).shape[:2] != self.detections.masks.shape[1:]:
            raise ValueError(f"{self.where}: masks are {self.detections.masks.shape[1:]}, the image "
                             f"{np.asarray(color).shape[:2]}")
        return self.detections


def from_mask_png(path, categories) -> Detections:
    """An instance-id mask PNG (0 and 255 are background); ``categories`` name the sorted ids in order,
    or explicitly as ``"ID=name"`` entries."""
    from hspose.data.images import read_png

    image = read_png(path, "mask PNG")
    if image.ndim == 3:
        image = image[:, :, 0]
    present = [int(i) for i in np.unique(image) if i not in (0, 255)]
    if not categories:
        raise ValueError("--masks needs --categories (one per instance id)")
    if all("=" in str(c) for c in categories):
        pairs = [str(c).split("=", 1) for c in categories]
        try:
            table = {int(k): v for k, v in pairs}
        except ValueError:
            raise ValueError(f"--categories: ID=name entries need integer ids, got {list(categories)}") from None
        missing = sorted(set(table) - set(present))
        if missing:
            raise ValueError(f"{path}: instance ids {missing} named in --categories are not in the mask")
        chosen = sorted(table)
        names = [table[i] for i in chosen]
    else:
        if len(categories) != len(present):
            raise ValueError(f"{path}: {len(present)} instance ids {present} but {len(categories)} categories given")
        chosen, names = present, list(categories)
    masks = image[None] == np.asarray(chosen, dtype=np.int64).reshape(-1, 1, 1)
    return Detections(masks, names, None, None, np.asarray(chosen, dtype=np.int64), "instance_id")


def from_pickle(path) -> Detections:
    """A NOCS / DualPoseNet segmentation-results pickle (masks, 1-based classes, scores, boxes)."""
    from hspose.data.nocs import read_detections

    det = read_detections(path)
    return Detections(det["pred_masks"], [from_nocs_class_id(c) for c in det["pred_class_ids"]],
                      det["pred_scores"], det["pred_bboxes"], None, "detection")


def load_detector(spec: str):
    """``"module:callable"`` or ``"path/to/file.py:callable"`` → the detector (a class → an instance)."""
    if ":" not in spec:
        raise ValueError(f"--detector {spec!r}: expected 'maskrcnn-coco', 'module:callable' or 'file.py:callable'")
    module_name, _, attribute = spec.rpartition(":")
    if module_name.endswith(".py"):
        path = Path(module_name)
        if not path.is_file():
            raise FileNotFoundError(f"--detector: file not found: {path}")
        module_spec = importlib.util.spec_from_file_location(f"hspose_user_detector_{path.stem}", path)
        module = importlib.util.module_from_spec(module_spec)
        module_spec.loader.exec_module(module)
    else:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as error:
            raise ValueError(f"--detector {spec!r}: cannot import {module_name!r} ({error})") from None
    try:
        target = getattr(module, attribute)
    except AttributeError:
        raise ValueError(f"--detector {spec!r}: {module_name!r} has no attribute {attribute!r}") from None
    if isinstance(target, type):
        target = target()
    if not callable(target):
        raise ValueError(f"--detector {spec!r}: {attribute!r} is not callable")
    return target
