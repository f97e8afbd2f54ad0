"""Known poses for the metric: ground-truth scenes, exact perturbations of their poses, and the AP
tables those perturbations must give.

A prediction that is its ground truth turned by θ about one of the object's axes has rotation
error exactly θ (or 0 for a y-symmetric object turned about y); one moved by d along an axis has
shift error exactly d; one whose box is scaled by f about its centre has the same pose. So every
pose AP of a category whose predictions all carry the same error is a step: 1 where the error is
within both thresholds, else 0 — and the IoU AP is a step at that pair's IoU.

The comparisons leave out the "knife-edge" entries only: a threshold equal to the error itself
(7° against 7°, 3 cm against 3 cm: the computed error lands a rounding step either side) and the
0° row (an arccos of a rounded cosine is never exactly 0 for a general rotation).
"""

import numpy as np
from scipy.spatial.transform import Rotation

from hspose.categories import CATEGORY_NAMES

__all__ = ["SIZES", "ground_truth_frames", "predictions", "turn", "move", "resize", "expected_pose_ap",
           "assert_pose_ap", "assert_iou_ap_step", "axis_about", "poses"]

# Full box extents (m) per 0-based category: every object of a category has the same box, so a
# perturbation gives the same IoU for all of them and the IoU AP is a clean step.
SIZES = {
    0: (0.087, 0.220, 0.089),  # bottle
    1: (0.165, 0.080, 0.165),  # bowl
    2: (0.088, 0.128, 0.156),  # camera
    3: (0.068, 0.146, 0.072),  # can
    4: (0.346, 0.200, 0.335),  # laptop
    5: (0.146, 0.083, 0.114),  # mug
}


def axis_about(name: str) -> np.ndarray:
    return {"x": np.array([1.0, 0, 0]), "y": np.array([0, 1.0, 0]), "z": np.array([0, 0, 1.0])}[name]


def ground_truth_frames(n_frames: int = 4, seed: int = 0) -> list[dict]:
    """Frames of ground truth in the NOCS label form (sRT with unit-diagonal-normalised scales):
    one object of every category per frame, a second camera in frames 1 and 3, and mugs whose
    handle is hidden in the even frames. Objects sit 0.5 m apart: no two boxes overlap."""
    rng = np.random.default_rng(seed)
    frames = []
    for index in range(n_frames):
        classes = list(range(6)) + ([2] if index % 2 else [])
        rts, scales, handles = [], [], []
        for slot, category in enumerate(classes):
            extents = np.asarray(SIZES[category])
            scale = float(np.linalg.norm(extents))  # NOCS: the box diagonal is 1 in object units
            rt = np.eye(4)
            rt[:3, :3] = scale * Rotation.random(random_state=rng).as_matrix()
            rt[:3, 3] = (0.5 * (slot % 4) - 0.75, 0.5 * (slot // 4) - 0.25, 1.5 + 0.1 * index)
            rts.append(rt)
            scales.append(extents / scale)
            handles.append(0 if (category == 5 and index % 2 == 0) else 1)
        frames.append({
            "gt_class_ids": np.array(classes) + 1, "gt_RTs": np.array(rts), "gt_scales": np.array(scales),
            "gt_handle_visibility": np.array(handles),
        })
    return frames


def poses(frame: dict):
    """(rotations, translations, metric extents) of a frame's ground truth."""
    scale = np.cbrt(np.linalg.det(frame["gt_RTs"][:, :3, :3]))
    rotations = frame["gt_RTs"][:, :3, :3] / scale[:, None, None]
    return rotations, frame["gt_RTs"][:, :3, 3], frame["gt_scales"] * scale[:, None]


def turn(axis: str, degrees: float):
    """Turn each prediction about its own ``axis`` by ``degrees``."""
    local = Rotation.from_rotvec(np.radians(degrees) * axis_about(axis)).as_matrix()
    return lambda r, t, s, category: (r @ local, t, s)


def move(axis: str, metres: float):
    """Move each prediction by ``metres`` along its own ``axis``."""
    return lambda r, t, s, category: (r, t + metres * (r @ axis_about(axis)), s)


def resize(factor: float):
    return lambda r, t, s, category: (r, t, factor * s)


def predictions(frames: list[dict], perturb=None, scores=None) -> list[dict]:
    """Result frames predicting every ground-truth object (R|t, metric scales), optionally perturbed.
    ``scores(frame index, object index, category)`` gives the score (default: distinct, descending)."""
    out = []
    for index, frame in enumerate(frames):
        rotations, translations, extents = poses(frame)
        rts, sizes, values = [], [], []
        for j, (r, t, s, c) in enumerate(zip(rotations, translations, extents, frame["gt_class_ids"] - 1)):
            if perturb is not None:
                r, t, s = perturb(r, t, s, int(c))
            rt = np.eye(4)
            rt[:3, :3], rt[:3, 3] = r, t
            rts.append(rt)
            sizes.append(s)
            values.append(scores(index, j, int(c)) if scores else 0.9 - 0.01 * (10 * index + j))
        out.append({**frame, "pred_class_ids": frame["gt_class_ids"].copy(), "pred_RTs": np.array(rts),
                    "pred_scales": np.array(sizes), "pred_scores": np.array(values)})
    return out


def expected_pose_ap(metrics, rotation_deg: float, shift_cm: float) -> np.ndarray:
    """(n_deg + 1, n_shift + 1) AP of a category whose every prediction is off by exactly
    ``rotation_deg`` and ``shift_cm`` (and matched at IoU > 0.1): 1 within both thresholds."""
    within_degree = metrics.degree_thresholds >= rotation_deg
    within_shift = metrics.shift_thresholds >= shift_cm
    return (within_degree[:, None] & within_shift[None, :]).astype(float)


def _compared(metrics, rotation_deg, shift_cm):
    rows = (metrics.degree_thresholds != rotation_deg) & (metrics.degree_thresholds != 0)
    cols = metrics.shift_thresholds != shift_cm
    return np.ix_(rows, cols)


def assert_pose_ap(metrics, category: int, expected: np.ndarray, rotation_deg: float, shift_cm: float,
                   atol: float = 0.0):
    """The category's pose-AP table equals ``expected`` outside the knife-edge entries (exactly,
    or within ``atol`` for fractional APs, whose recall the metric keeps in float32)."""
    at = _compared(metrics, rotation_deg, shift_cm)
    got = metrics.pose_ap[category][at]
    want = expected[at]
    wrong = np.abs(got - want) > atol
    if wrong.any():
        bad = np.argwhere(wrong)[0]
        degree = metrics.degree_thresholds[at[0].ravel()][bad[0]]
        shift = metrics.shift_thresholds[at[1].ravel()][bad[1]]
        raise AssertionError(f"{CATEGORY_NAMES[category]}: pose AP at {degree}°, {shift} cm is "
                             f"{got[tuple(bad)]}, expected {want[tuple(bad)]}")


def assert_iou_ap_step(metrics, category: int, iou: float):
    """IoU AP of the category is 1 at every threshold below ``iou`` and 0 at and above it."""
    thresholds = metrics.iou_thresholds
    keep = np.abs(thresholds - iou) > 1e-6
    want = (thresholds < iou).astype(float)
    got = metrics.iou_ap[category]
    assert np.array_equal(got[keep], want[keep]), (
        f"{CATEGORY_NAMES[category]}: IoU AP is not a step at {iou:.4f}: {got.tolist()}")
