"""torchvision's COCO Mask R-CNN as an hspose detector (extra ``hspose[detect]``).

COCO has four of the six NOCS categories: bottle → bottle, bowl → bowl, cup → mug and
laptop → laptop. COCO has no camera and no can (a can is detected, if at all, as a cup or a
bottle), so those two need a detector trained on NOCS data; plug one in as any Python callable
(``hspose predict --detector my_module:my_detector``, see :mod:`hspose.detect`).

The weights come through torchvision's own weights API (``MaskRCNN_ResNet50_FPN_V2_Weights``),
downloaded by torchvision into its cache on first use. ``weights=None`` builds the same network
randomly initialised (the tests use it to exercise the plumbing without a download).
"""

from __future__ import annotations

import logging

import numpy as np
import torch

from hspose.detect.base import Detections
from hspose.extras import require

__all__ = ["MaskRCNNDetector", "COCO_TO_NOCS"]

log = logging.getLogger(__name__)

# COCO class name → NOCS category. The only place the correspondence is written down.
COCO_TO_NOCS = {"bottle": "bottle", "bowl": "bowl", "cup": "mug", "laptop": "laptop"}


def _torchvision():
    return require("torchvision", "detect", "the maskrcnn-coco detector")


class MaskRCNNDetector:
    """COCO Mask R-CNN (ResNet-50 FPN v2) → :class:`~hspose.detect.Detections` of NOCS categories.

    Args:
        weights: "DEFAULT" (torchvision's COCO weights, downloaded on first use), a weights enum
            member, or None (random initialisation; only for tests and timing).
        score_threshold: detections scoring lower are dropped.
        mask_threshold: a pixel belongs to an instance where its soft mask is at least this.
        device: torch device of the network.
        model: an already built Mask R-CNN, or any module with torchvision's detection interface
            (skips construction).
        coco_names: the class name of each label index (default: the weights' COCO metadata).
    """

    def __init__(self, weights="DEFAULT", score_threshold: float = 0.5, mask_threshold: float = 0.5,
                 device: str = "cpu", model=None, coco_names=None):
        if not 0.0 <= score_threshold <= 1.0:
            raise ValueError(f"score_threshold must be in [0, 1], got {score_threshold}")
        if not 0.0 < mask_threshold < 1.0:
            raise ValueError(f"mask_threshold must be in (0, 1), got {mask_threshold}")
        if model is None or coco_names is None:
            detection = _torchvision().models.detection
            enum = detection.MaskRCNN_ResNet50_FPN_V2_Weights
            if isinstance(weights, str):
                weights = enum.verify(weights)
            if model is None:
                model = detection.maskrcnn_resnet50_fpn_v2(weights=weights, weights_backbone=None)
            if coco_names is None:
                # Static metadata of the weights enum: known without any download.
                coco_names = (weights or enum.DEFAULT).meta["categories"]
        self.coco_names = list(coco_names)
        missing = [name for name in COCO_TO_NOCS if name not in self.coco_names]
        if missing:
            raise ValueError(f"maskrcnn-coco: the model's classes lack {missing}")
        self.label_to_nocs = {self.coco_names.index(coco): nocs for coco, nocs in COCO_TO_NOCS.items()}
        self.model = model.to(device).eval()
        self.device = torch.device(device)
        self.score_threshold = float(score_threshold)
        self.mask_threshold = float(mask_threshold)

    def __call__(self, color: np.ndarray) -> Detections:
        color = np.asarray(color)
        if color.ndim != 3 or color.shape[2] != 3 or color.dtype != np.uint8:
            raise ValueError(f"maskrcnn-coco: needs an (H, W, 3) uint8 RGB image, got {color.shape} {color.dtype}")
        image = torch.from_numpy(np.ascontiguousarray(color)).permute(2, 0, 1).to(self.device, torch.float32) / 255
        with torch.inference_mode():
            output = self.model([image])[0]
        return self.convert(output, color.shape[:2])

    def convert(self, output: dict, shape: tuple[int, int]) -> Detections:
        """torchvision's output dict (boxes x1y1x2y2, labels, scores, masks (N, 1, H, W)) → NOCS detections."""
        labels = output["labels"].cpu().numpy().astype(np.int64)
        scores = output["scores"].detach().cpu().numpy().astype(np.float64)
        keep = [i for i, (label, score) in enumerate(zip(labels, scores))
                if int(label) in self.label_to_nocs and score >= self.score_threshold]
        if not keep:
            return Detections(np.zeros((0, *shape), bool), [], np.zeros(0), np.zeros((0, 4), np.int64))
        masks = output["masks"][keep, 0].detach().cpu().numpy() >= self.mask_threshold
        x1, y1, x2, y2 = output["boxes"][keep].detach().cpu().numpy().T
        boxes = np.stack([np.floor(y1), np.floor(x1), np.ceil(y2), np.ceil(x2)], axis=1).astype(np.int64)
        categories = [self.label_to_nocs[int(labels[i])] for i in keep]
        return Detections(masks, categories, scores[keep], boxes,
                          extra={"coco_labels": [self.coco_names[int(labels[i])] for i in keep]})
