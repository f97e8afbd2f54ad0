"""Evaluation frames: every detection of a test frame, preprocessed, beside its ground truth.

Detections come from DualPoseNet-style pickles or from the GT masks; GT fields from the
detection file when it has them, else from the frame's label (docs/design.md §10.1).
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch.utils.data import Dataset

from hspose.categories import mean_size_table, symmetry_flags
from hspose.data.images import load_depth
from hspose.data.nocs import intrinsics_for, read_detections, read_label, read_list, read_mask
from hspose.data.preprocess import NUM_POINTS, frame_object_points
from hspose.geometry.camera import Intrinsics
from hspose.nocs_layout import (
    BENCHMARKS,
    LABEL,
    MASK,
    check_camera_depth,
    check_root,
    depth_image_path,
    detection_name,
    frame_file,
    list_path,
)

__all__ = ["EvalDataset", "EvalFrame"]


class EvalFrame(NamedTuple):
    """All detections of one evaluation frame. Detection arrays cover all K detections; ``points``,
    ``category``, ``mean_size`` and ``symmetry`` only the K' kept ones (``kept`` indexes them)."""

    frame: str  # list entry, e.g. "test/scene_1/0000"
    points: torch.Tensor  # (K', N, 3) float32 camera frame
    category: torch.Tensor  # (K',) int64 0-based (from the predicted class)
    mean_size: torch.Tensor  # (K', 3)
    symmetry: torch.Tensor  # (K', 4) mug always handle-visible [0, 1, 0, 0] (official)
    kept: np.ndarray  # (K',) indices into the detections
    pred_class_ids: np.ndarray  # (K,) 1-based
    pred_scores: np.ndarray  # (K,)
    pred_bboxes: np.ndarray  # (K, 4) y1x1y2x2
    gt_class_ids: np.ndarray  # (G,) 1-based
    gt_RTs: np.ndarray  # (G, 4, 4) sRT
    gt_scales: np.ndarray  # (G, 3) NOCS-normalised extents
    gt_handle_visibility: np.ndarray  # (G,)
    skipped: list  # [(detection index, reason)]


class EvalDataset(Dataset):
    """Evaluation frames of ``split`` ("real_test" = Real/test, "camera_val" = CAMERA/val).

    Detections come from ``detections_dir`` (DualPoseNet's pickles:
    ``REAL275/results_test_<scene>_<frame>.pkl``,
    ``CAMERA25/results_val_<folder>_<frame>.pkl``; the folder itself may be given) or, with
    ``use_gt_masks=True``, from the GT instance masks (score 1). GT fields come from the detection
    file when it has them, else from ``_label.pkl``. A detection whose crop has fewer than
    ``min_points`` valid pixels is reported in ``skipped``; the frame is always returned.
    Frame i's randomness is ``default_rng([seed, i])``.
    """

    SPLITS = {"real_test": ("Real", "test", BENCHMARKS[("Real", "test")]),
              "camera_val": ("CAMERA", "val", BENCHMARKS[("CAMERA", "val")])}

    def __init__(
        self,
        root,
        split: str = "real_test",
        detections_dir=None,
        use_gt_masks: bool = False,
        *,
        num_points: int = NUM_POINTS,
        seed: int = 0,
        min_points: int = 2,
        depth_scale: float = 1000.0,
        intrinsics: Intrinsics | None = None,
        mean_size_source: str = "real",
        list_file=None,
        outlier_ratio: float = 0.0,
        camera_depth: str = "plain",
    ):
        if split not in self.SPLITS:
            raise ValueError(f"split must be one of {sorted(self.SPLITS)}, got {split!r}")
        if (detections_dir is None) == (not use_gt_masks):
            raise ValueError("give exactly one of detections_dir=... or use_gt_masks=True")
        self.root = Path(root)
        self.source, self.subset, self.benchmark = self.SPLITS[split]
        check_root(self.root, self.source)
        self.camera_depth = check_camera_depth(camera_depth)
        self.use_gt_masks = use_gt_masks
        self.detections_dir = None
        if detections_dir is not None:
            det = Path(detections_dir)
            self.detections_dir = det / self.benchmark if (det / self.benchmark).is_dir() else det
            if not self.detections_dir.is_dir():
                raise FileNotFoundError(f"detections folder not found: {self.detections_dir}")
        self.num_points, self.seed, self.min_points = int(num_points), int(seed), int(min_points)
        self.depth_scale = float(depth_scale)  # depth units per metre (NOCS PNGs: mm)
        if not 0.0 <= outlier_ratio < 1.0:
            raise ValueError(f"outlier_ratio must be in [0, 1), got {outlier_ratio}")
        self.outlier_ratio = float(outlier_ratio)  # background share of every cloud (noise study)
        self.intrinsics = intrinsics or intrinsics_for(self.root, self.source)
        self.mean_sizes = mean_size_table(mean_size_source)
        self.frames = read_list(Path(list_file) if list_file else list_path(self.root, self.source, self.subset))

    def __len__(self) -> int:
        return len(self.frames)

    def detection_path(self, rel: str) -> Path:
        return self.detections_dir / detection_name(self.subset, rel)

    def _detections(self, rel: str, depth: np.ndarray, label: dict | None) -> tuple:
        """(masks (K, H, W), class ids (K,) 1-based, scores (K,), boxes (K, 4), the detection file's dict);
        ``label`` (the frame's) with ``use_gt_masks``."""
        if label is not None:
            ids = read_mask(frame_file(self.root, self.source, rel, MASK))
            masks = ids[None] == label["instance_ids"].astype(np.uint8)[:, None, None]
            scores = np.ones(len(label["class_ids"]), dtype=np.float32)
            return masks, label["class_ids"], scores, label["bboxes"], {}
        found = read_detections(self.detection_path(rel))
        if found["pred_masks"].shape[1:] != depth.shape:
            raise ValueError(
                f"{self.detection_path(rel)}: masks {found['pred_masks'].shape[1:]} differ from the depth "
                f"image {depth.shape}"
            )
        return found["pred_masks"], found["pred_class_ids"], found["pred_scores"], found["pred_bboxes"], found

    def _ground_truth(self, rel: str, detections: dict, label: dict | None) -> tuple:
        """(class ids (G,) 1-based, sRT (G, 4, 4), NOCS scales (G, 3), handle visibility (G,)) from the
        detection file when it has them, else from ``label`` (read here when None)."""
        if "gt_RTs" in detections and "gt_class_ids" in detections:
            gt = detections
            if gt.get("gt_scales") is None:
                raise ValueError(f"{self.detection_path(rel)}: has gt_RTs but no gt_scales")
            handle = gt.get("gt_handle_visibility", np.ones(len(gt["gt_class_ids"]), dtype=np.int64))
            return gt["gt_class_ids"], gt["gt_RTs"], gt["gt_scales"], handle
        path = frame_file(self.root, self.source, rel, LABEL)
        label = label if label is not None else read_label(path)
        for key in ("poses", "size"):
            if key not in label:
                raise ValueError(f"{path}: test label lacks {key!r} (prepare the test split)")
        handle = label.get("handle_visibility", np.ones(len(label["class_ids"])))
        return label["class_ids"], label["poses"], label["size"], np.asarray(handle).reshape(-1)

    def __getitem__(self, index: int) -> EvalFrame:
        rel = self.frames[int(index)]
        rng = np.random.default_rng([self.seed, int(index)])
        depth = load_depth(depth_image_path(self.root, self.source, rel, self.camera_depth))
        label = read_label(frame_file(self.root, self.source, rel, LABEL)) if self.use_gt_masks else None
        masks, pred_class_ids, pred_scores, pred_bboxes, found = self._detections(rel, depth, label)
        points, kept, skipped = frame_object_points(
            depth,
            self.intrinsics,
            masks,
            pred_bboxes,
            self.num_points,
            rng,
            min_points=self.min_points,
            depth_scale=self.depth_scale,
            outlier_ratio=self.outlier_ratio,
        )
        gt_class_ids, gt_rts, gt_scales, gt_handle = self._ground_truth(rel, found, label)
        category = np.asarray(pred_class_ids, dtype=np.int64)[kept] - 1
        symmetry = np.stack([symmetry_flags(int(c)) for c in category]) if len(category) else np.zeros((0, 4))
        return EvalFrame(
            frame=rel,
            points=torch.from_numpy(points),
            category=torch.from_numpy(category),
            mean_size=torch.from_numpy(self.mean_sizes[category].reshape(-1, 3)),
            symmetry=torch.from_numpy(symmetry.astype(np.float32)),
            kept=kept,
            pred_class_ids=np.asarray(pred_class_ids, dtype=np.int64),
            pred_scores=np.asarray(pred_scores, dtype=np.float32),
            pred_bboxes=np.asarray(pred_bboxes, dtype=np.int64),
            gt_class_ids=np.asarray(gt_class_ids, dtype=np.int64),
            gt_RTs=np.asarray(gt_rts, dtype=np.float64),
            gt_scales=np.asarray(gt_scales, dtype=np.float64),
            gt_handle_visibility=np.asarray(gt_handle, dtype=np.int64),
            skipped=skipped,
        )
