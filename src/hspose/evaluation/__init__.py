"""hspose.evaluation: the NOCS metric (bug-compatible 3D IoU and the true box IoU), result files,
reports, plots and pose-box overlays. Imports only level-0 modules (categories, structures)."""

from hspose.evaluation.boxes import box_corners, box_iou, nocs_iou
from hspose.evaluation.metrics import (
    HSPOSE_DEGREE_THRESHOLDS,
    HSPOSE_IOU_THRESHOLDS,
    HSPOSE_SHIFT_THRESHOLDS,
    SUMMARY_KEYS,
    NocsMetrics,
    average_precision,
    compute_nocs_map,
    pose_errors,
)
from hspose.evaluation.results import load_frame_results, save_frame_result, validate_frame

__all__ = [
    "HSPOSE_DEGREE_THRESHOLDS",
    "HSPOSE_IOU_THRESHOLDS",
    "HSPOSE_SHIFT_THRESHOLDS",
    "SUMMARY_KEYS",
    "NocsMetrics",
    "average_precision",
    "box_corners",
    "box_iou",
    "compute_nocs_map",
    "load_frame_results",
    "nocs_iou",
    "pose_errors",
    "save_frame_result",
    "validate_frame",
]
