"""The one schema of SPD's ``<frame>_label.pkl`` (level 0: numpy only).

``hspose prepare`` writes it (:func:`hspose.data.nocs.write_label`), the readers check it
(:func:`hspose.data.nocs.read_label`), and ``hspose synth`` writes its ``_truth.pkl`` in the same
schema, so that a label and the generator's truth compare key by key. One :class:`TruthRow` per
instance; :func:`label_dict` turns rows into the pickled dict.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

__all__ = ["LABEL_KEYS", "TEST_LABEL_KEYS", "TruthRow", "label_dict", "similarity_matrix"]

# Keys every label has (SPD's) and the test splits' extras (hspose also adds handle_visibility and
# depth_pixels when known).
LABEL_KEYS = ("class_ids", "bboxes", "scales", "rotations", "translations", "instance_ids", "model_list")
TEST_LABEL_KEYS = ("size", "poses")


def similarity_matrix(scale: float, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """(4, 4) float64 sRT: ``[[scale · rotation, translation], [0, 0, 0, 1]]`` (NOCS's ``gt_RTs``, SPD's ``poses``)."""
    pose = np.eye(4)
    pose[:3, :3] = scale * np.asarray(rotation)
    pose[:3, 3] = translation
    return pose


class TruthRow(NamedTuple):
    """One instance of a label, in the frame and units of SPD's labels (mugs re-centred)."""

    class_id: int  # 1-based NOCS class
    instance_id: int  # its id in the frame's mask
    model_name: str
    bbox: np.ndarray  # (4,) y1 x1 y2 x2, exclusive ends
    scale: float  # NOCS unit → metres
    rotation: np.ndarray  # (3, 3) object → camera
    translation: np.ndarray  # (3,) metres
    handle_visibility: int = 1
    depth_pixels: int | None = None  # mask pixels with depth; None where not counted
    size: np.ndarray | None = None  # (3,) NOCS-unit box of the model: needed by the test splits

    def pose(self) -> np.ndarray:
        """(4, 4) sRT."""
        return similarity_matrix(self.scale, self.rotation, self.translation)


def label_dict(rows: Sequence[TruthRow], test_split: bool) -> dict:
    """The label dict of ``rows``: SPD's keys and dtypes, plus ``handle_visibility``, ``depth_pixels``
    (when every row has it) and, for a test split, ``size`` (n, 3) float64 and ``poses`` (n, 4, 4).

    Train labels keep ``class_ids`` a list of ints (as SPD writes them), test labels an int64 array.
    """
    n = len(rows)
    class_ids = [int(r.class_id) for r in rows]
    out = {
        "class_ids": np.asarray(class_ids, np.int64) if test_split else class_ids,
        "bboxes": np.asarray([r.bbox for r in rows], np.int32).reshape(n, 4),
        "scales": np.asarray([r.scale for r in rows], np.float32).reshape(n),
        "rotations": np.asarray([r.rotation for r in rows], np.float32).reshape(n, 3, 3),
        "translations": np.asarray([r.translation for r in rows], np.float32).reshape(n, 3),
        "instance_ids": [int(r.instance_id) for r in rows],
        "model_list": [str(r.model_name) for r in rows],
        "handle_visibility": np.asarray([r.handle_visibility for r in rows], np.int64).reshape(n),
    }
    if all(r.depth_pixels is not None for r in rows):
        out["depth_pixels"] = np.asarray([r.depth_pixels for r in rows], np.int64).reshape(n)
    if test_split:
        if any(r.size is None for r in rows):
            raise ValueError("a test-split label needs every row's size")
        out["size"] = np.asarray([r.size for r in rows], np.float64).reshape(n, 3)
        out["poses"] = np.asarray([r.pose() for r in rows], np.float32).reshape(n, 4, 4)
    return out
