"""Shared helpers for the evaluation tests: the reference vectors, rebuilt as per-frame dicts."""

from __future__ import annotations

from pathlib import Path

import numpy as np

VECTORS = Path(__file__).resolve().parents[1] / "data_files" / "nocs_vectors"
GT_KEYS = ("gt_class_ids", "gt_RTs", "gt_scales", "gt_handle_visibility")
PRED_KEYS = ("pred_class_ids", "pred_RTs", "pred_scales", "pred_scores", "pred_bboxes")


def load_case(name: str):
    """(frames, arrays) of a reference case; frames rebuilt in the README's row order."""
    data = dict(np.load(VECTORS / f"{name}.npz"))
    frames = []
    for k in range(int(data["num_images"])):
        g = data["gt_image_idx"] == k
        p = data["pred_image_idx"] == k
        frame = {key: data[key][g] for key in GT_KEYS}
        frame.update({key: data[key][p] for key in PRED_KEYS})
        frames.append(frame)
    return frames, data


def config_kwargs(data, cfg: str) -> dict:
    return {
        "degree_thresholds": data[f"{cfg}__degree_thresholds"].tolist(),
        "shift_thresholds": data[f"{cfg}__shift_thresholds"].tolist(),
        "iou_thresholds": data[f"{cfg}__iou_thresholds"].tolist(),
    }
