"""Speed of compute_nocs_map on a REAL275-sized set, and its AP against a plain loop port of the algorithm.

For the speed against the NOCS reference code itself, see bench_nocs_metric.py (needs a checkout).

Builds a seeded REAL275-sized synthetic result set (2,754 frames; about 5 objects per frame;
rotation error |N(0, 4°)|, translation |N(0, 1.5 cm)|, 5% size noise, arbitrary yaw on
symmetric objects, 10% missed GT, duplicates, false positives, class confusions, mixed sRT and
R|t predictions, like the ``noisy`` reference case) and times, with HS-Pose thresholds,

* ``compute_nocs_map`` (vectorised) on the full set and on a subset, and
* ``slow_reference_map`` below: the reference algorithm (docs/design.md §12) written the obvious way,
  one Python loop per image, category, threshold, prediction and GT.

The slow version takes minutes on the full set, so by default it runs on a subset of frames
(``--reference-frames``, printed); both are timed on that same subset, and both results must be
identical there. ``--reference-frames 0`` runs it on the full set.

    python benchmarks/bench_metrics.py [--frames 2754] [--reference-frames 300] [--seed 0]
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np
from scipy.spatial.transform import Rotation
from speed_common import cpu_model, load_average

from hspose.evaluation import compute_nocs_map
from hspose.evaluation.metrics import HSPOSE_DEGREE_THRESHOLDS, HSPOSE_IOU_THRESHOLDS, HSPOSE_SHIFT_THRESHOLDS

NAMES = ("BG", "bottle", "bowl", "camera", "can", "laptop", "mug")
MEAN_SIZE = (
    np.array(
        [[87, 220, 89], [165, 80, 165], [88, 128, 156], [68, 146, 72], [346, 200, 335], [146, 83, 114]],
        dtype=float,
    )
    / 1000
)


# --- synthetic REAL275-like result set -----------------------------------------------------------


def _pose(rotation, translation, scale=1.0):
    m = np.eye(4)
    m[:3, :3] = scale * rotation
    m[:3, 3] = translation
    return m


def make_frames(n_frames: int, rng: np.random.Generator) -> list[dict]:
    frames = []
    for _ in range(n_frames):
        n_obj = int(rng.integers(3, 8))
        classes = rng.integers(1, 7, n_obj)
        gt_rt, gt_scale, vis = [], [], []
        for c in classes:
            extents = MEAN_SIZE[c - 1] * rng.uniform(0.8, 1.2, 3)
            diag = np.linalg.norm(extents)
            yaw = Rotation.from_euler("y", rng.uniform(0, 360), degrees=True)
            tilt = Rotation.from_rotvec(rng.normal(0, 0.4, 3))
            t = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(0.5, 1.2)])
            gt_rt.append(_pose((tilt * yaw).as_matrix(), t, diag))  # NOCS GT: sRT, unit-diagonal size
            gt_scale.append(extents / diag)
            vis.append(int(rng.random() < 0.7))
        p_cls, p_rt, p_scale, p_score = [], [], [], []

        def add(c, rt_gt, scale_gt, p_rt=p_rt, p_scale=p_scale, p_cls=p_cls, p_score=p_score):
            s_gt = np.cbrt(np.linalg.det(rt_gt[:3, :3]))
            r = rt_gt[:3, :3] / s_gt
            err = Rotation.from_rotvec(_unit(rng) * np.radians(abs(rng.normal(0, 4))))
            r = err.as_matrix() @ r
            if c in (1, 2, 4):
                r = r @ Rotation.from_euler("y", rng.uniform(0, 360), degrees=True).as_matrix()
            t = rt_gt[:3, 3] + _unit(rng) * abs(rng.normal(0, 0.015))
            metric = scale_gt * s_gt * (1 + rng.normal(0, 0.05, 3))
            if rng.random() < 0.5:  # HS-Pose form: R|t with metric size
                p_rt.append(_pose(r, t))
                p_scale.append(metric)
            else:  # NOCS form: sRT with unit-diagonal size
                d = np.linalg.norm(metric)
                p_rt.append(_pose(r, t, d))
                p_scale.append(metric / d)
            p_cls.append(c)
            p_score.append(rng.uniform(0.3, 1.0))

        for c, m, s in zip(classes, gt_rt, gt_scale):
            if rng.random() < 0.1:
                continue  # missed
            add(int(c) if rng.random() > 0.03 else int(rng.integers(1, 7)), m, s)  # rare class confusion
            if rng.random() < 0.05:
                add(int(c), m, s)  # duplicate
        if rng.random() < 0.15:  # random false positive
            c = int(rng.integers(1, 7))
            add(
                c,
                _pose(
                    Rotation.random(random_state=rng).as_matrix(),
                    [rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(0.5, 1.2)],
                    np.linalg.norm(MEAN_SIZE[c - 1]),
                ),
                MEAN_SIZE[c - 1] / np.linalg.norm(MEAN_SIZE[c - 1]),
            )
        frames.append(
            {
                "gt_class_ids": classes,
                "gt_RTs": np.array(gt_rt),
                "gt_scales": np.array(gt_scale),
                "gt_handle_visibility": np.array(vis),
                "pred_class_ids": np.array(p_cls, dtype=int),
                "pred_RTs": np.array(p_rt).reshape(-1, 4, 4),
                "pred_scales": np.array(p_scale).reshape(-1, 3),
                "pred_scores": np.array(p_score),
            }
        )
    return frames


def _unit(rng):
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


# --- the slow, obviously-correct reference (docs/design.md §12, one loop per everything) ---------------


def _corners(rt, scales):
    out = []
    for sx in (1, -1):  # any fixed order: corner k of one box is paired with corner k of the other
        for sy in (1, -1):
            for sz in (1, -1):
                local = np.array([sx * scales[0] / 2, sy * scales[1] / 2, sz * scales[2] / 2, 1.0])
                world = rt @ local
                out.append(world[:3] / world[3])
    return out


def _legacy_iou_once(rt1, rt2, s1, s2):
    inter, vol1, vol2, negative = 1.0, 1.0, 1.0, False
    for c1, c2 in zip(_corners(rt1, s1), _corners(rt2, s2)):
        # The reference's "axis-0" interval: min/max over the x, y, z of one corner.
        overlap = min(max(c1), max(c2)) - max(min(c1), min(c2))
        if overlap < 0:
            negative = True
        inter *= overlap
        vol1 *= max(c1) - min(c1)
        vol2 *= max(c2) - min(c2)
    if negative:
        inter = 0.0
    union = vol1 + vol2 - inter
    return inter / union if union != 0 else float("nan")


def _legacy_iou(rt_pred, rt_gt, s_pred, s_gt, symmetric):
    if not symmetric:
        return _legacy_iou_once(rt_pred, rt_gt, s_pred, s_gt)
    best = 0.0
    for i in range(20):
        a = 2 * math.pi * i / 20
        ry = np.array(
            [[math.cos(a), 0, math.sin(a), 0], [0, 1, 0, 0], [-math.sin(a), 0, math.cos(a), 0], [0, 0, 0, 1]]
        )
        value = _legacy_iou_once(rt_pred @ ry, rt_gt, s_pred, s_gt)
        if value > best:
            best = value
    return best


def _pose_error(rt_pred, rt_gt, cls, handle):
    r1 = rt_pred[:3, :3] / np.cbrt(np.linalg.det(rt_pred[:3, :3]))
    r2 = rt_gt[:3, :3] / np.cbrt(np.linalg.det(rt_gt[:3, :3]))
    if NAMES[cls] in ("bottle", "bowl", "can") or (NAMES[cls] == "mug" and handle == 0):
        y1, y2 = r1[:, 1], r2[:, 1]
        cos = float(y1 @ y2) / (math.sqrt(float(y1 @ y1)) * math.sqrt(float(y2 @ y2)))
    else:
        cos = (sum(float(r1[i] @ r2[i]) for i in range(3)) - 1) / 2
    theta = math.degrees(math.acos(cos)) if -1 <= cos <= 1 else float("nan")
    return theta, math.sqrt(float(((rt_pred[:3, 3] - rt_gt[:3, 3]) ** 2).sum())) * 100


def _ap(flags, scores, n_gt):
    order = sorted(range(len(scores)), key=lambda i: -scores[i])
    tp, precision, recall = 0, [0.0], [0.0]
    for rank, i in enumerate(order, start=1):
        tp += flags[i]
        precision.append(tp / rank)
        recall.append(float(np.float32(tp) / np.float32(n_gt)) if n_gt else float("nan"))
    precision.append(0.0)
    recall.append(1.0)
    for i in range(len(precision) - 2, -1, -1):
        precision[i] = max(precision[i], precision[i + 1])
    return sum(
        (recall[i] - recall[i - 1]) * precision[i]
        for i in range(1, len(recall))
        if recall[i] != recall[i - 1]
    )


def slow_reference_map(frames, degrees, shifts, ious, pose_iou=0.1):
    degrees, shifts = list(degrees) + [360.0], list(shifts) + [100.0]
    iou_flags = {c: [[] for _ in ious] for c in range(1, 7)}
    iou_scores = {c: [] for c in range(1, 7)}
    iou_ngt = dict.fromkeys(range(1, 7), 0)
    pose_flags = {c: [[[] for _ in shifts] for _ in degrees] for c in range(1, 7)}
    pose_scores = {c: [] for c in range(1, 7)}
    pose_ngt = dict.fromkeys(range(1, 7), 0)
    for f in frames:
        for c in range(1, 7):
            gts = [j for j in range(len(f["gt_class_ids"])) if f["gt_class_ids"][j] == c]
            preds = [i for i in range(len(f["pred_class_ids"])) if f["pred_class_ids"][i] == c]
            preds.sort(key=lambda i: -f["pred_scores"][i])
            handle = {j: (f["gt_handle_visibility"][j] if c == 6 else 1) for j in gts}
            iou = {}
            for i in preds:
                for j in gts:
                    sym = NAMES[c] in ("bottle", "bowl", "can") or (c == 6 and handle[j] == 0)
                    value = _legacy_iou(
                        f["pred_RTs"][i], f["gt_RTs"][j], f["pred_scales"][i], f["gt_scales"][j], sym
                    )
                    iou[i, j] = float(np.float32(value))

            def match(t, preds=preds, gts=gts, iou=iou):
                matched_gt, flags = set(), []
                for i in preds:
                    ranked = sorted(gts, key=lambda j: -iou[i, j] if not math.isnan(iou[i, j]) else -math.inf)
                    hit = False
                    for j in ranked:
                        if j in matched_gt or math.isnan(iou[i, j]):
                            continue
                        if iou[i, j] < t:
                            break
                        if iou[i, j] > t:
                            matched_gt.add(j)
                            hit = True
                            break
                    flags.append(hit)
                return flags, matched_gt

            iou_ngt[c] += len(gts)
            iou_scores[c] += [f["pred_scores"][i] for i in preds]
            for k, t in enumerate(ious):
                iou_flags[c][k] += match(t)[0]
            flags, matched_gt = match(pose_iou)
            pose_preds = [i for i, hit in zip(preds, flags) if hit]
            pose_gts = [j for j in gts if j in matched_gt]
            pose_ngt[c] += len(pose_gts)
            pose_scores[c] += [f["pred_scores"][i] for i in pose_preds]
            err = {
                (i, j): _pose_error(f["pred_RTs"][i], f["gt_RTs"][j], c, handle[j])
                for i in pose_preds
                for j in pose_gts
            }
            for a, d in enumerate(degrees):
                for b, s in enumerate(shifts):
                    used = set()
                    for i in pose_preds:
                        ranked = sorted(
                            pose_gts, key=lambda j: math.inf if math.isnan(sum(err[i, j])) else sum(err[i, j])
                        )
                        hit = False
                        for j in ranked:
                            if j in used or err[i, j][0] > d or err[i, j][1] > s:
                                continue
                            used.add(j)
                            hit = True
                            break
                        pose_flags[c][a][b].append(hit)
    iou_ap = np.zeros((7, len(ious)))
    pose_ap = np.zeros((7, len(degrees), len(shifts)))
    for c in range(1, 7):
        for k in range(len(ious)):
            iou_ap[c - 1, k] = _ap(iou_flags[c][k], iou_scores[c], iou_ngt[c])
        for a in range(len(degrees)):
            for b in range(len(shifts)):
                pose_ap[c - 1, a, b] = _ap(pose_flags[c][a][b], pose_scores[c], pose_ngt[c])
    iou_ap[6] = iou_ap[:6].mean(axis=0)
    pose_ap[6] = pose_ap[:6].mean(axis=0)
    return iou_ap, pose_ap


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=2754)
    parser.add_argument(
        "--reference-frames", type=int, default=300, help="frames the slow reference is timed on (0 = all)"
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    frames = make_frames(args.frames, rng)
    n_gt = sum(len(f["gt_class_ids"]) for f in frames)
    n_pred = sum(len(f["pred_class_ids"]) for f in frames)
    print(f"synthetic set: {len(frames)} frames, {n_gt} GT, {n_pred} predictions (seed {args.seed})")
    print(f"machine: {cpu_model()}, {os.cpu_count()} logical CPUs, load average {load_average()}, "
          f"numpy {np.__version__}")
    thresholds = dict(
        degree_thresholds=HSPOSE_DEGREE_THRESHOLDS,
        shift_thresholds=HSPOSE_SHIFT_THRESHOLDS,
        iou_thresholds=HSPOSE_IOU_THRESHOLDS,
    )

    start = time.perf_counter()
    full = compute_nocs_map(frames, **thresholds)
    t_full = time.perf_counter() - start
    print(
        f"compute_nocs_map, all {len(frames)} frames: {t_full:.2f} s   (mean IoU50 {100 * full.iou_ap_at(0.5):.1f}, "
        f"5°2cm {100 * full.pose_ap_at(5.0, 2.0):.1f}, 10°5cm {100 * full.pose_ap_at(10.0, 5.0):.1f})"
    )

    n_ref = len(frames) if args.reference_frames <= 0 else min(args.reference_frames, len(frames))
    subset = frames[:n_ref]
    start = time.perf_counter()
    ours = compute_nocs_map(subset, **thresholds)
    t_ours = time.perf_counter() - start
    start = time.perf_counter()
    ref_iou, ref_pose = slow_reference_map(
        subset, HSPOSE_DEGREE_THRESHOLDS, HSPOSE_SHIFT_THRESHOLDS, HSPOSE_IOU_THRESHOLDS
    )
    t_ref = time.perf_counter() - start
    what = (
        "the full set"
        if n_ref == len(frames)
        else f"a subset of the first {n_ref} frames (the slow loop takes minutes on all)"
    )
    print(f"timed side by side on {what}:")
    print(f"  slow loop port:               {t_ref:8.2f} s")
    print(f"  compute_nocs_map:             {t_ours:8.3f} s")
    print(f"  ratio: {t_ref / t_ours:.0f}x faster than this loop port (not the NOCS reference code: "
          "bench_nocs_metric.py times that)")
    if n_ref < len(frames):
        est = t_ref * len(frames) / n_ref
        print(
            f"  slow reference extrapolated to {len(frames)} frames: ~{est:.0f} s"
            f" → ~{est / t_full:.0f}x vs our full-set time"
        )
    assert np.allclose(ours.iou_ap, ref_iou, rtol=0, atol=1e-6, equal_nan=True), (
        "IoU AP differs from the reference loop"
    )
    assert np.allclose(ours.pose_ap, ref_pose, rtol=0, atol=1e-6, equal_nan=True), (
        "pose AP differs from the reference loop"
    )
    print("  identical AP arrays to the loop port (atol 1e-6): yes")


if __name__ == "__main__":
    main()
