"""The NOCS mAP metric (``compute_degree_cm_mAP`` of the reference code), vectorised.

Algorithm and quirks: docs/design.md §12. In short, per image and category the
predictions (score-descending) are greedily matched to GT by 3D IoU (> t, strict) for every IoU
threshold at once; the pairs matched at IoU > 0.1 are then re-matched by pose error for every
(degree, shift) pair at once (≤, inclusive); AP is the all-point VOC AP over all images, and
the mean is the unweighted mean of the six per-category APs.

Vectorisation: all (image, category) groups are padded to (groups, max preds, max GT) and the
greedy matching loops only over the prediction rank inside a group (a handful of steps), with
every threshold handled as an array axis.

Tie-breaking (the reference's ``argsort(...)[::-1]`` leaves it to numpy's sort): equal scores
and equal IoUs are broken as a stable sort reversed would (the later prediction / GT first),
equal pose errors by the earlier GT. Float comparisons of the float32-stored IoU with the
thresholds are made in float64 (numpy < 2, or float64 thresholds; under numpy ≥ 2 with
Python-float thresholds the reference compares in float32, which differs only when an IoU
rounds to exactly float32(t)).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from hspose.categories import CATEGORY_NAMES, MUG_ID, NUM_CATEGORIES
from hspose.evaluation.boxes import box_iou, nocs_iou
from hspose.evaluation.results import validate_frame

__all__ = [
    "NocsMetrics",
    "compute_nocs_map",
    "pose_errors",
    "average_precision",
    "HSPOSE_DEGREE_THRESHOLDS",
    "HSPOSE_SHIFT_THRESHOLDS",
    "HSPOSE_IOU_THRESHOLDS",
    "SUMMARY_KEYS",
]

log = logging.getLogger(__name__)

HSPOSE_DEGREE_THRESHOLDS = tuple(float(d) for d in range(61))
HSPOSE_SHIFT_THRESHOLDS = tuple(i / 2 for i in range(21))
HSPOSE_IOU_THRESHOLDS = tuple(i / 100 for i in range(101))
NO_LIMIT_DEGREE = 360.0
NO_LIMIT_SHIFT_CM = 100.0

# bottle, bowl, can (0-based): scored by the y axis alone; a mug only with its handle hidden.
_Y_SYMMETRIC = (0, 1, 3)

# name → (kind, degree, shift cm); None means "no limit" (the 360° / 100 cm sentinel).
SUMMARY_KEYS: dict[str, tuple] = {
    "IoU25": ("iou", 0.25),
    "IoU50": ("iou", 0.5),
    "IoU75": ("iou", 0.75),
    "5°2cm": ("pose", 5.0, 2.0),
    "5°5cm": ("pose", 5.0, 5.0),
    "10°2cm": ("pose", 10.0, 2.0),
    "10°5cm": ("pose", 10.0, 5.0),
    "10°10cm": ("pose", 10.0, 10.0),
    "5°": ("pose", 5.0, None),
    "10°": ("pose", 10.0, None),
    "2cm": ("pose", None, 2.0),
    "5cm": ("pose", None, 5.0),
    "10cm": ("pose", None, 10.0),
}


@dataclass
class NocsMetrics:
    """AP arrays of the NOCS metric. Rows: bottle, bowl, camera, can, laptop, mug, mean.

    ``iou_ap`` (7, n_iou); ``pose_ap`` (7, n_deg + 1, n_shift + 1) whose last degree entry is
    360° and last shift entry 100 cm ("no limit"). Thresholds are stored with the sentinels.
    """

    iou_ap: np.ndarray
    pose_ap: np.ndarray
    iou_thresholds: np.ndarray
    degree_thresholds: np.ndarray
    shift_thresholds: np.ndarray
    iou: str = "nocs"
    num_frames: int = 0
    num_gt: np.ndarray = field(default_factory=lambda: np.zeros(NUM_CATEGORIES, np.int64))
    num_pred: np.ndarray = field(default_factory=lambda: np.zeros(NUM_CATEGORIES, np.int64))

    ROW_NAMES = (*CATEGORY_NAMES, "mean")

    def _row(self, category: str | int) -> int:
        if isinstance(category, str):
            if category not in self.ROW_NAMES:
                raise ValueError(f"unknown row {category!r}; known: {', '.join(self.ROW_NAMES)}")
            return self.ROW_NAMES.index(category)
        return int(category)

    @staticmethod
    def _index(values: np.ndarray, value: float, what: str) -> int:
        # Exact equality, as the reference's list.index(value).
        hits = np.flatnonzero(values == value)
        if hits.size == 0:
            raise ValueError(f"{what} threshold {value} is not among the evaluated thresholds")
        return int(hits[0])

    def iou_ap_at(self, iou: float, category: str | int = "mean") -> float:
        return float(self.iou_ap[self._row(category), self._index(self.iou_thresholds, iou, "IoU")])

    def pose_ap_at(self, degree: float | None, shift_cm: float | None, category: str | int = "mean") -> float:
        """AP at (degree, shift); None selects the 360° / 100 cm "no limit" entry."""
        d = -1 if degree is None else self._index(self.degree_thresholds[:-1], degree, "degree")
        s = -1 if shift_cm is None else self._index(self.shift_thresholds[:-1], shift_cm, "shift")
        return float(self.pose_ap[self._row(category), d, s])

    def summary(self) -> dict[str, dict[str, float]]:
        """``{row: {metric: AP}}`` for rows mean, bottle … mug; metrics whose thresholds were not
        evaluated are left out. Values are AP in [0, 1] (papers print ×100, ``%.1f``)."""
        out: dict[str, dict[str, float]] = {}
        for row in ("mean", *CATEGORY_NAMES):
            values = {}
            for name, spec in SUMMARY_KEYS.items():
                try:
                    if spec[0] == "iou":
                        values[name] = self.iou_ap_at(spec[1], row)
                    else:
                        values[name] = self.pose_ap_at(spec[1], spec[2], row)
                except ValueError:
                    continue
            out[row] = values
        return out

    def to_dict(self) -> dict:
        """JSON-ready dict: the summary plus the full arrays and thresholds (nan → None)."""

        def clean(a):
            return np.where(np.isnan(a), None, a).tolist() if np.size(a) else []

        return {
            "iou": self.iou,
            "num_frames": self.num_frames,
            "num_gt": dict(zip(CATEGORY_NAMES, self.num_gt.tolist())),
            "num_pred": dict(zip(CATEGORY_NAMES, self.num_pred.tolist())),
            "summary": {
                r: {k: (None if np.isnan(v) else v) for k, v in d.items()} for r, d in self.summary().items()
            },
            "iou_thresholds": self.iou_thresholds.tolist(),
            "degree_thresholds": self.degree_thresholds.tolist(),
            "shift_thresholds": self.shift_thresholds.tolist(),
            "iou_ap": clean(self.iou_ap),
            "pose_ap": clean(self.pose_ap),
        }


# ---------------------------------------------------------------------------------------------


def pose_errors(rt_pred, rt_gt, gt_class, gt_handle_visibility) -> tuple[np.ndarray, np.ndarray]:
    """Rotation error (degrees) and translation error (cm) of N pairs, as the reference computes them.

    Args:
        rt_pred, rt_gt: (N, 4, 4). gt_class: (N,) 0-based. gt_handle_visibility: (N,).
    Returns:
        rotation_deg (N,), shift_cm (N,). The arccos argument is not clipped (an exact copy can
        give nan, which then passes every threshold, as in the reference).
    """
    r1 = rt_pred[:, :3, :3] / np.cbrt(np.linalg.det(rt_pred[:, :3, :3]))[:, None, None]
    r2 = rt_gt[:, :3, :3] / np.cbrt(np.linalg.det(rt_gt[:, :3, :3]))[:, None, None]
    y_only = np.isin(gt_class, _Y_SYMMETRIC) | ((gt_class == MUG_ID) & (gt_handle_visibility == 0))
    y1, y2 = r1[:, :, 1], r2[:, :, 1]
    cos_y = (y1 * y2).sum(-1) / (np.sqrt((y1 * y1).sum(-1)) * np.sqrt((y2 * y2).sum(-1)))
    diag = r1[:, :, 0] * r2[:, :, 0] + r1[:, :, 1] * r2[:, :, 1] + r1[:, :, 2] * r2[:, :, 2]
    cos_full = (diag[:, 0] + diag[:, 1] + diag[:, 2] - 1) / 2
    with np.errstate(invalid="ignore"):
        theta = np.arccos(np.where(y_only, cos_y, cos_full)) * (180 / np.pi)
    diff = rt_pred[:, :3, 3] - rt_gt[:, :3, 3]
    return theta, np.sqrt((diff * diff).sum(-1)) * 100


def average_precision(tp: np.ndarray, n_gt: int) -> np.ndarray:
    """All-point VOC AP for K thresholds at once.

    Args:
        tp: (P, K) bool, predictions already sorted by descending score. n_gt: GT count.
    Returns:
        (K,) AP; nan when there are predictions but no GT (recall 0/0), 0 when neither.
    """
    p, k = tp.shape
    if p == 0:
        return np.zeros(k)
    if k > 1:
        # Many thresholds share one TP pattern; score each distinct column once.
        packed = np.packbits(tp, axis=0).T
        _, first, inverse = np.unique(packed, axis=0, return_index=True, return_inverse=True)
        if first.shape[0] < k:
            return (
                average_precision(tp[:, first], n_gt)[inverse.reshape(-1)]
                if first.shape[0] > 1
                else np.repeat(average_precision(tp[:, first], n_gt), k)
            )
    cum = np.cumsum(tp, axis=0, dtype=np.int32)
    precision = cum / np.arange(1, p + 1)[:, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        recall = cum.astype(np.float32) / np.float32(n_gt)  # float32, as the reference
    precision = np.concatenate([np.zeros((1, k)), precision, np.zeros((1, k))])
    recall = np.concatenate([np.zeros((1, k)), recall.astype(np.float64), np.ones((1, k))])
    precision = np.maximum.accumulate(precision[::-1], axis=0)[::-1]
    step = recall[1:] - recall[:-1]
    changed = recall[1:] != recall[:-1]
    return np.where(changed, step * precision[1:], 0.0).sum(axis=0)


def _descending(scores: np.ndarray, position: np.ndarray) -> np.ndarray:
    # argsort(scores)[::-1] with a stable sort: score descending, ties → later position first.
    return np.lexsort((-position, -scores))


class _Groups:
    """(image, category) groups padded for matching: rows = groups, columns = rank inside."""

    def __init__(self, pred_group: np.ndarray, gt_group: np.ndarray, n_groups: int):
        self.n = n_groups
        self.pred_count = np.bincount(pred_group, minlength=n_groups)
        self.gt_count = np.bincount(gt_group, minlength=n_groups)
        self.pred_rank = _rank_in_group(pred_group, n_groups)
        self.gt_rank = _rank_in_group(gt_group, n_groups)
        self.p_max = int(self.pred_count.max(initial=0))
        self.g_max = int(self.gt_count.max(initial=0))


def _rank_in_group(group: np.ndarray, n_groups: int) -> np.ndarray:
    """Position of each element inside its group (elements must already be in group order)."""
    starts = np.concatenate([[0], np.cumsum(np.bincount(group, minlength=n_groups))[:-1]])
    return np.arange(group.shape[0]) - starts[group]


def _pairs(pred_group: np.ndarray, gt_group: np.ndarray, n_groups: int):
    """All (pred, gt) index pairs in the same group; both inputs sorted by group."""
    gt_count = np.bincount(gt_group, minlength=n_groups)
    gt_start = np.concatenate([[0], np.cumsum(gt_count)[:-1]])
    reps = gt_count[pred_group]
    pred_idx = np.repeat(np.arange(pred_group.shape[0]), reps)
    offset = np.arange(pred_idx.shape[0]) - np.repeat(np.cumsum(reps) - reps, reps)
    gt_idx = gt_start[pred_group[pred_idx]] + offset
    return pred_idx, gt_idx


def _width_chunks(active: np.ndarray, width: np.ndarray, chunk: int):
    """Split row indices into chunks of similar width (rows sorted by width) → (rows, max width)."""
    active = active[np.argsort(width[active], kind="stable")]
    for start in range(0, active.shape[0], chunk):
        rows = active[start : start + chunk]
        yield rows, max(int(width[rows[-1]]), 1)


def _iou_matching(iou_pad: np.ndarray, pred_exists: np.ndarray, thresholds: np.ndarray, width: np.ndarray):
    """Greedy IoU matching for all thresholds.

    iou_pad (Gr, Pm, Gm) float32, -inf where no pair or nan; pred_exists (Gr, Pm); width (Gr,)
    the GT count of each group (GT fill the columns from the left).
    Returns pred_matched (Gr, Pm, T) and gt_matched (Gr, Gm, T) bool.
    """
    n, p_max, g_max = iou_pad.shape
    t = thresholds.shape[0]
    gt_matched = np.zeros((n, t, g_max), bool)
    pred_matched = np.zeros((n, p_max, t), bool)
    cols = np.arange(t)[None, :]
    for i in range(p_max):
        for sel, w in _width_chunks(np.flatnonzero(pred_exists[:, i]), width, 4096):
            sub = gt_matched[sel, :, :w]
            avail = np.where(sub, -np.inf, iou_pad[sel, i, None, :w].astype(np.float64))
            best = w - 1 - np.argmax(avail[..., ::-1], axis=-1)  # last index among equal maxima
            best_iou = np.take_along_axis(avail, best[..., None], axis=-1)[..., 0]
            hit = best_iou > thresholds[None, :]
            sub[np.arange(sel.shape[0])[:, None], cols, best] |= hit
            gt_matched[sel, :, :w] = sub
            pred_matched[sel, i] = hit
    return pred_matched, gt_matched.transpose(0, 2, 1)


def _pose_matching(rot, shift, pair_ok, pred_exists, degrees, shifts, chunk=1024):
    """Greedy pose matching for every (degree, shift) pair.

    rot, shift: (Gr, Pm, Gm) errors; pair_ok (Gr, Pm, Gm); pred_exists (Gr, Pm).
    Returns pred_matched (Gr, Pm, D, S) bool.
    """
    n, p_max, g_max = rot.shape
    n_d, n_s = degrees.shape[0], shifts.shape[0]
    out = np.zeros((n, p_max, n_d, n_s), bool)
    with np.errstate(invalid="ignore"):
        total = np.where(pair_ok, rot + shift, np.inf)
    # Candidates are visited by ascending error sum; argsort puts nan last, as the reference's
    # argsort does (ties: stable → earlier GT first). position[g, i, j] = visit rank of GT j.
    order = np.argsort(total, axis=-1, kind="stable")
    position = np.empty_like(order)
    np.put_along_axis(position, order, np.broadcast_to(np.arange(g_max), order.shape), axis=-1)
    position = position.astype(np.int16)
    matched = np.zeros((n, g_max, n_d, n_s), bool)
    gt_ids = np.arange(g_max)[None, :, None, None]
    # GT columns are compacted to the left, so a row's candidates are its first `width` columns.
    width = pair_ok.any(axis=1).sum(axis=-1)
    for i in range(p_max):
        active = np.flatnonzero(pred_exists[:, i] & pair_ok[:, i].any(axis=-1))
        for rows, w in _width_chunks(active, width, chunk):
            with np.errstate(invalid="ignore"):
                # "skip if err > threshold": a nan error passes, as in the reference.
                rot_ok = ~(rot[rows, i, :w][..., None] > degrees)
                shift_ok = ~(shift[rows, i, :w][..., None] > shifts)
            avail = rot_ok[..., None] & shift_ok[..., None, :] & pair_ok[rows, i, :w][..., None, None]
            if i > 0:  # nothing is matched before the first prediction
                avail &= ~matched[rows, :w]
            key = np.where(avail, position[rows, i, :w][..., None, None], np.int16(g_max))
            first = key.argmin(axis=1)  # GT index (original order) of the first available candidate
            hit = key.min(axis=1) < g_max
            matched[rows, :w] |= (gt_ids[:, :w] == first[:, None]) & hit[:, None]
            out[rows, i] = hit
    return out


class _Rows(NamedTuple):
    """Every GT (or prediction) row of all frames, concatenated in frame order."""

    frame: np.ndarray     # (R,) int64 frame index
    category: np.ndarray  # (R,) int64, 0-based
    rt: np.ndarray        # (R, 4, 4) float
    scale: np.ndarray     # (R, 3) float
    extra: np.ndarray     # (R,) GT: handle visibility (int64); predictions: score (float)


def _stack_frames(frames: Iterable[Mapping]) -> tuple[int, _Rows, _Rows]:
    gt_parts, pred_parts = [], []
    n_frames = 0
    for index, frame in enumerate(frames):
        f = validate_frame(frame, index)
        n_frames += 1
        g, p = f["gt_class_ids"].shape[0], f["pred_class_ids"].shape[0]
        gt_parts.append(
            (np.full(g, index), f["gt_class_ids"] - 1, f["gt_RTs"], f["gt_scales"], f["gt_handle_visibility"])
        )
        pred_parts.append(
            (np.full(p, index), f["pred_class_ids"] - 1, f["pred_RTs"], f["pred_scales"], f["pred_scores"])
        )

    def cat(parts, j, shape, dtype):
        arrays = [part[j] for part in parts]
        return np.concatenate(arrays).astype(dtype) if arrays else np.zeros(shape, dtype)

    layout = [((0,), np.int64), ((0,), np.int64), ((0, 4, 4), float), ((0, 3), float)]
    gt = _Rows(*(cat(gt_parts, j, shape, dtype) for j, (shape, dtype) in enumerate(layout)),
               cat(gt_parts, 4, (0,), np.int64))
    pred = _Rows(*(cat(pred_parts, j, shape, dtype) for j, (shape, dtype) in enumerate(layout)),
                 cat(pred_parts, 4, (0,), float))
    return n_frames, gt, pred


class _Grouping(NamedTuple):
    """GT and predictions arranged by (frame, category) group: the unit inside which they match."""

    keys: np.ndarray      # (G,) frame * NUM_CATEGORIES + category of each group, ascending
    gt_order: np.ndarray  # GT rows in group order (a group's GT keep their order)
    pr_order: np.ndarray  # prediction rows in group order, score-descending inside a group
    gt_group: np.ndarray  # group of each row of gt_order
    pr_group: np.ndarray  # group of each row of pr_order
    groups: _Groups


def _group(gt: _Rows, pred: _Rows) -> _Grouping:
    gt_key = gt.frame * NUM_CATEGORIES + gt.category
    pr_key = pred.frame * NUM_CATEGORIES + pred.category
    gt_order = np.argsort(gt_key, kind="stable")
    pr_order = np.lexsort((-np.arange(pr_key.shape[0]), -pred.extra, pr_key))
    keys, inverse = np.unique(np.concatenate([gt_key, pr_key]), return_inverse=True)
    gt_group, pr_group = inverse[: gt_key.shape[0]][gt_order], inverse[gt_key.shape[0] :][pr_order]
    return _Grouping(keys, gt_order, pr_order, gt_group, pr_group, _Groups(pr_group, gt_group, keys.shape[0]))


class _Pairs(NamedTuple):
    """Every same-group (prediction, GT) pair and the padded (groups, preds, GT) grid of their IoUs."""

    pi: np.ndarray           # (Q,) index into grouping.pr_order
    gi: np.ndarray           # (Q,) index into grouping.gt_order
    p_rows: np.ndarray       # (Q,) prediction row
    g_rows: np.ndarray       # (Q,) GT row
    category: np.ndarray     # (Q,) the GT's category
    iou_pad: np.ndarray      # (G, Pm, Gm) float32, -inf where no pair (or a NaN IoU)
    pred_exists: np.ndarray  # (G, Pm) bool
    gt_exists: np.ndarray    # (G, Gm) bool


def _pair_overlaps(grouping: _Grouping, gt: _Rows, pred: _Rows, iou: str) -> _Pairs:
    """Overlaps of every same-group pair (float32 storage, as the reference)."""
    groups = grouping.groups
    pi, gi = _pairs(grouping.pr_group, grouping.gt_group, groups.n)
    p_rows, g_rows = grouping.pr_order[pi], grouping.gt_order[gi]
    cls = gt.category[g_rows]
    symmetric = np.isin(cls, _Y_SYMMETRIC) | ((cls == MUG_ID) & (gt.extra[g_rows] == 0))
    iou_fn = nocs_iou if iou == "nocs" else box_iou
    pair_iou = iou_fn(pred.rt[p_rows], pred.scale[p_rows], gt.rt[g_rows], gt.scale[g_rows], symmetric)
    pair_iou = pair_iou.astype(np.float32)
    shape = (groups.n, max(groups.p_max, 1), max(groups.g_max, 1))
    iou_pad = np.full(shape, -np.inf, np.float32)
    iou_pad[grouping.pr_group[pi], groups.pred_rank[pi], groups.gt_rank[gi]] = np.where(
        np.isnan(pair_iou), -np.inf, pair_iou
    )
    pred_exists = np.arange(shape[1])[None, :] < groups.pred_count[:, None]
    gt_exists = np.arange(shape[2])[None, :] < groups.gt_count[:, None]
    return _Pairs(pi, gi, p_rows, g_rows, cls, iou_pad, pred_exists, gt_exists)


def _pose_candidates(grouping: _Grouping, pairs: _Pairs, use_matches: bool, iou_threshold: float):
    """(G, Pm), (G, Gm) bool: the predictions and GT that enter the pose stage.

    With ``use_matches``, those matched to each other at IoU > ``iou_threshold``; else all of them.
    """
    if not use_matches:
        return pairs.pred_exists, pairs.gt_exists
    threshold = np.array([iou_threshold], dtype=np.float64)
    pose_pred, pose_gt = _iou_matching(pairs.iou_pad, pairs.pred_exists, threshold, grouping.groups.gt_count)
    return pose_pred[..., 0], pose_gt[..., 0]


def _pose_hits(grouping: _Grouping, pairs: _Pairs, gt: _Rows, pred: _Rows, pose_pred, pose_gt,
               degrees_all, shifts_all) -> np.ndarray:
    """(G, Pm, D, S) bool: prediction matched by pose at each (degree, shift), among the pose candidates.

    Unmatched predictions and GT leave the pose stage; the survivors keep their relative order
    and are compacted to the left of a smaller padded grid.
    """
    groups, pi, gi = grouping.groups, pairs.pi, pairs.gi
    pair_group = grouping.pr_group[pi]
    new_p = np.cumsum(pose_pred, axis=1) - 1
    new_g = np.cumsum(pose_gt, axis=1) - 1
    keep = pose_pred[pair_group, groups.pred_rank[pi]] & pose_gt[pair_group, groups.gt_rank[gi]]
    rot_pair, shift_pair = pose_errors(
        pred.rt[pairs.p_rows[keep]], gt.rt[pairs.g_rows[keep]], pairs.category[keep], gt.extra[pairs.g_rows[keep]]
    )
    pose_shape = (
        groups.n,
        max(int(pose_pred.sum(1).max(initial=0)), 1),
        max(int(pose_gt.sum(1).max(initial=0)), 1),
    )
    rot = np.full(pose_shape, np.inf)
    shift = np.full(pose_shape, np.inf)
    pair_ok = np.zeros(pose_shape, bool)
    at = (
        pair_group[keep],
        new_p[pair_group[keep], groups.pred_rank[pi][keep]],
        new_g[pair_group[keep], groups.gt_rank[gi][keep]],
    )
    rot[at], shift[at], pair_ok[at] = rot_pair, shift_pair, True
    compact_exists = np.arange(pose_shape[1])[None, :] < pose_pred.sum(axis=1)[:, None]
    compact_hit = _pose_matching(rot, shift, pair_ok, compact_exists, degrees_all, shifts_all)
    pose_hit = np.zeros((groups.n, pairs.iou_pad.shape[1], degrees_all.shape[0], shifts_all.shape[0]), bool)
    gi_, pi_ = np.nonzero(pose_pred)
    pose_hit[gi_, pi_] = compact_hit[gi_, new_p[gi_, pi_]]
    return pose_hit


def _average_precisions(grouping: _Grouping, gt: _Rows, pred: _Rows, pred_iou_hit, pose_pred, pose_gt, pose_hit):
    """AP per category over all frames, and their mean as the last row: (C + 1, T), (C + 1, D, S)."""
    pr_group, pr_rank = grouping.pr_group, grouping.groups.pred_rank
    n_deg, n_shift = pose_hit.shape[2:]
    group_cls = grouping.keys % NUM_CATEGORIES
    iou_ap = np.zeros((NUM_CATEGORIES + 1, pred_iou_hit.shape[2]))
    pose_ap = np.zeros((NUM_CATEGORIES + 1, n_deg, n_shift))
    sorted_scores = pred.extra[grouping.pr_order]
    position = np.arange(grouping.pr_order.shape[0])  # concatenation order: frame, then score-descending
    num_gt = np.bincount(gt.category, minlength=NUM_CATEGORIES)
    for c in range(NUM_CATEGORIES):
        sel = np.flatnonzero(group_cls[pr_group] == c)
        order = sel[_descending(sorted_scores[sel], position[sel])]
        tp = pred_iou_hit[pr_group[order], pr_rank[order]]
        iou_ap[c] = average_precision(tp, int(num_gt[c]))
        in_pose = pose_pred[pr_group[order], pr_rank[order]]
        order_pose = order[in_pose]
        tp_pose = pose_hit[pr_group[order_pose], pr_rank[order_pose]].reshape(order_pose.shape[0], n_deg * n_shift)
        n_gt_pose = int(pose_gt[group_cls == c].sum())
        pose_ap[c] = average_precision(tp_pose, n_gt_pose).reshape(n_deg, n_shift)
    iou_ap[-1] = iou_ap[:-1].mean(axis=0)
    pose_ap[-1] = pose_ap[:-1].mean(axis=0)
    return iou_ap, pose_ap


def _thresholds(values, default, name) -> np.ndarray:
    arr = np.asarray(default if values is None else list(values), dtype=np.float64)
    if arr.ndim != 1 or arr.size == 0 or not np.isfinite(arr).all():
        raise ValueError(f"{name} must be a non-empty list of finite numbers")
    return arr


def compute_nocs_map(
    frames: Iterable[Mapping],
    degree_thresholds=None,
    shift_thresholds=None,
    iou_thresholds=None,
    iou: str = "nocs",
    use_matches_for_pose: bool = True,
    iou_pose_threshold: float = 0.1,
) -> NocsMetrics:
    """The NOCS 3D-IoU and pose mAP over a list of per-frame result dicts.

    Args:
        frames: iterable of frame dicts (see :mod:`hspose.evaluation.results`).
        degree_thresholds, shift_thresholds (cm), iou_thresholds: lists; default HS-Pose's
            (0..60 step 1, 0..10 step 0.5, i/100). 360° and 100 cm are appended.
        iou: ``"nocs"`` (the reference's legacy 3D IoU, for comparability) or ``"box"`` (the
            true oriented-box IoU). Both use the reference's 20-step symmetry sweep.
        use_matches_for_pose: evaluate pose only on pairs matched at IoU > ``iou_pose_threshold``.
    Returns:
        :class:`NocsMetrics`.
    Raises:
        ValueError for bad frames (naming frame index and key) or bad arguments.
    """
    if iou not in ("nocs", "box"):
        raise ValueError(f"iou must be 'nocs' or 'box', got {iou!r}")
    ious = _thresholds(iou_thresholds, HSPOSE_IOU_THRESHOLDS, "iou_thresholds")
    degrees_all = np.append(_thresholds(degree_thresholds, HSPOSE_DEGREE_THRESHOLDS, "degree_thresholds"),
                            NO_LIMIT_DEGREE)
    shifts_all = np.append(_thresholds(shift_thresholds, HSPOSE_SHIFT_THRESHOLDS, "shift_thresholds"),
                           NO_LIMIT_SHIFT_CM)

    n_frames, gt, pred = _stack_frames(frames)
    gt = gt._replace(extra=np.where(gt.category == MUG_ID, gt.extra, 1))  # the driver forces 1 for non-mugs
    grouping = _group(gt, pred)
    pairs = _pair_overlaps(grouping, gt, pred, iou)
    pred_iou_hit, _ = _iou_matching(pairs.iou_pad, pairs.pred_exists, ious, grouping.groups.gt_count)
    pose_pred, pose_gt = _pose_candidates(grouping, pairs, use_matches_for_pose, iou_pose_threshold)
    pose_hit = _pose_hits(grouping, pairs, gt, pred, pose_pred, pose_gt, degrees_all, shifts_all)
    iou_ap, pose_ap = _average_precisions(grouping, gt, pred, pred_iou_hit, pose_pred, pose_gt, pose_hit)
    log.debug("NOCS mAP (%s IoU) over %d frames, %d GT, %d predictions", iou, n_frames, gt.category.size,
              pred.category.size)
    return NocsMetrics(iou_ap=iou_ap, pose_ap=pose_ap, iou_thresholds=ious, degree_thresholds=degrees_all,
                       shift_thresholds=shifts_all, iou=iou, num_frames=n_frames,
                       num_gt=np.bincount(gt.category, minlength=NUM_CATEGORIES),
                       num_pred=np.bincount(pred.category, minlength=NUM_CATEGORIES))
