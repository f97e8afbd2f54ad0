"""Detectors: a colour image in, instance masks with categories and scores out.

HS-Pose estimates the pose of objects that something else has segmented. This package is the
seam where that something plugs in. A **detector** is any callable

    detector(color: np.ndarray) -> Detections        # color (H, W, 3) uint8 RGB

returning a :class:`Detections` (or a dict with the same keys): ``masks`` (M, H, W) bool,
``categories`` M NOCS names or 0-based ids, ``scores`` (M,) in [0, 1], optional ``boxes``
(M, 4) y1, x1, y2, x2. Every detector's output goes through :func:`as_detections`, which
checks it against the image and names what is wrong.

Implementations:

* :class:`FixedDetections` — the existing files: an instance-id mask PNG
  (:func:`from_mask_png`) or a NOCS / DualPoseNet detections pickle (:func:`from_pickle`);
* :func:`load_detector` ``"module:callable"`` or ``"path/to/file.py:callable"`` — any Python
  callable (a class is instantiated once with no arguments);
* :class:`~hspose.detect.maskrcnn.MaskRCNNDetector` (``"maskrcnn-coco"``) — torchvision's COCO
  Mask R-CNN, for bottle, bowl, cup → mug and laptop (extra ``hspose[detect]``).

Your own detector in ten lines::

    import numpy as np
    from hspose.detect import Detections

    def my_detector(color):                      # hspose predict --detector my_module:my_detector
        masks = run_my_segmenter(color)          # (M, H, W) bool
        return Detections(masks, ["mug"] * len(masks), np.full(len(masks), 0.9))
"""

from hspose.detect.base import (
    Detections,
    Detector,
    FixedDetections,
    as_detections,
    filter_detections,
    from_mask_png,
    from_pickle,
    load_detector,
)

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
