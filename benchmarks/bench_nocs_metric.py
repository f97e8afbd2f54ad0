"""Speed of compute_nocs_map against the NOCS reference code's compute_degree_cm_mAP, on the same results.

    python benchmarks/bench_nocs_metric.py --nocs-repo PATH [--frames 300] [--rounds 3] [--seed 0]
        [--figures]

``--nocs-repo`` is a checkout of hughw19/NOCS_CVPR2019 at dd58dbf, kept outside this repository
(``benchmarks/nocs_reference.py`` imports its ``utils.py`` and says what it stands in for).

The result set is the seeded REAL275-like one of ``bench_metrics.make_frames`` (3 to 7 objects per
frame, pose noise, missed GT, duplicates, false positives, class confusions, mixed sRT and R|t
predictions) in the NOCS result-pickle layout; ``pred_bboxes`` is added as one fixed non-empty box
per prediction, because the reference drops all-zero rows before matching and neither metric reads
the boxes otherwise. Both metrics run HS-Pose's evaluation call: its thresholds (0..60°, 0..10 cm
in 0.5 cm steps, IoU i/100), pose matched only on pairs with IoU > 0.1 (``use_matches_for_pose``).

The two run in this one process, interleaved (the reference first in rounds 1, 3, …, hspose first
in rounds 2, 4, …), and the medians of the rounds give the ratio. The reference runs as shipped
except that its console output (one line per frame) goes to ``os.devnull``, its AP pickles go to a
temporary folder and, unless ``--figures``, its matplotlib figures are not drawn (hspose's metric
draws none; its plots are a separate step). Before any ratio is printed, every round's AP arrays of
the two must agree within ``AP_TOLERANCE`` with NaN in the same places (a class without GT), so
that both did the same work; the run stops otherwise. tests/evaluation/test_reference_agreement.py
checks the same agreement on the reference's recorded vectors without a checkout.

The reference takes about 0.1 s per frame on a 2-core machine, so the default is 300 frames;
``--frames 2754`` is the REAL275 test-set size.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import statistics
import tempfile
import time

import numpy as np
from bench_metrics import make_frames
from nocs_reference import (
    NOCS_COMMIT,
    NOCS_REPOSITORY,
    SYNSET_NAMES,
    check_checkout,
    load_nocs_reference,
    nocs_fingerprint,
    stand_ins,
    without_figures,
)
from speed_common import cpu_model, load_average

from hspose.evaluation import compute_nocs_map
from hspose.evaluation.metrics import HSPOSE_DEGREE_THRESHOLDS, HSPOSE_IOU_THRESHOLDS, HSPOSE_SHIFT_THRESHOLDS

# Largest |ΔAP| accepted between the two: the AP arrays are sums of float64 products of the same
# counts, so they differ only in the last bits (2.2e-16 seen); a real disagreement is ≥ 1/(GT count).
AP_TOLERANCE = 1e-12
# What HS-Pose's evaluation passes (its evaluation/evaluate.py): pose only on pairs matched at IoU > 0.1.
IOU_POSE_THRESHOLD = 0.1


def result_set(n_frames: int, seed: int) -> list[dict]:
    frames = make_frames(n_frames, np.random.default_rng(seed))
    for frame in frames:
        frame["pred_bboxes"] = np.tile(np.array([0, 0, 1, 1]), (len(frame["pred_class_ids"]), 1))
    return frames


def run_reference(reference, frames, figures: bool):
    with (tempfile.TemporaryDirectory(prefix="nocs-reference-") as log_dir,
          open(os.devnull, "w") as sink, contextlib.redirect_stdout(sink),
          contextlib.nullcontext() if figures else without_figures(reference)):
        start = time.perf_counter()
        iou_aps, pose_aps = reference.compute_degree_cm_mAP(
            frames, list(SYNSET_NAMES), log_dir,
            degree_thresholds=list(HSPOSE_DEGREE_THRESHOLDS), shift_thresholds=list(HSPOSE_SHIFT_THRESHOLDS),
            iou_3d_thresholds=list(HSPOSE_IOU_THRESHOLDS), iou_pose_thres=IOU_POSE_THRESHOLD,
            use_matches_for_pose=True)
        seconds = time.perf_counter() - start
    # The reference's rows: 0 background (unused), 1..6 the categories, 7 their mean; hspose's: 0..5, 6.
    return seconds, iou_aps[1:], pose_aps[1:]


def run_hspose(frames):
    start = time.perf_counter()
    metrics = compute_nocs_map(frames, HSPOSE_DEGREE_THRESHOLDS, HSPOSE_SHIFT_THRESHOLDS, HSPOSE_IOU_THRESHOLDS,
                               iou="nocs", use_matches_for_pose=True, iou_pose_threshold=IOU_POSE_THRESHOLD)
    return time.perf_counter() - start, metrics.iou_ap, metrics.pose_ap


def disagreement(name: str, ours: np.ndarray, theirs: np.ndarray) -> float:
    """max |ΔAP| over the entries both define; raises SystemExit on a shape, NaN or value mismatch."""
    if ours.shape != theirs.shape:
        raise SystemExit(f"{name}: hspose shape {ours.shape}, reference {theirs.shape}")
    if not np.array_equal(np.isnan(ours), np.isnan(theirs)):
        raise SystemExit(f"{name}: NaN (no GT) in different entries")
    defined = ~np.isnan(ours)
    worst = float(np.max(np.abs(ours[defined] - theirs[defined]), initial=0.0))
    if worst > AP_TOLERANCE:
        raise SystemExit(f"{name}: hspose and the reference differ by up to {worst:.3g} (> {AP_TOLERANCE:g})")
    return worst


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nocs-repo", required=True, help=f"checkout of {NOCS_REPOSITORY} at {NOCS_COMMIT}")
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--figures", action="store_true",
                        help="let the reference draw its matplotlib figures (as shipped) inside its timing")
    args = parser.parse_args()
    if args.frames < 1 or args.rounds < 1:
        parser.error("--frames and --rounds must be at least 1")
    try:
        check_checkout(args.nocs_repo)
    except (FileNotFoundError, ValueError) as error:
        parser.error(str(error))
    reference = load_nocs_reference(args.nocs_repo)

    frames = result_set(args.frames, args.seed)
    n_gt = sum(len(f["gt_class_ids"]) for f in frames)
    n_pred = sum(len(f["pred_class_ids"]) for f in frames)
    print(f"result set: {len(frames)} frames, {n_gt} GT, {n_pred} predictions (bench_metrics.make_frames, "
          f"seed {args.seed})")
    print(f"machine: {cpu_model()}, {os.cpu_count()} logical CPUs, load average {load_average()}, "
          f"Python {platform.python_version()}, numpy {np.__version__}")
    print(f"baseline: the NOCS reference code ({NOCS_REPOSITORY} at {NOCS_COMMIT}, utils.py "
          f"{nocs_fingerprint(args.nocs_repo)}): compute_degree_cm_mAP, "
          f"{'figures drawn' if args.figures else 'figures not drawn'}, console output to os.devnull")
    print(f"stand-ins for its imports that failed here (the metric calls none): {', '.join(stand_ins()) or 'none'}")
    print(f"thresholds: HS-Pose's ({len(HSPOSE_DEGREE_THRESHOLDS)} rotation, {len(HSPOSE_SHIFT_THRESHOLDS)} "
          f"translation, {len(HSPOSE_IOU_THRESHOLDS)} IoU; 360° and 100 cm appended), pose on IoU > "
          f"{IOU_POSE_THRESHOLD} matches")

    times = {"reference": [], "hspose": []}
    worst = 0.0
    for round_index in range(args.rounds):
        order = ("reference", "hspose") if round_index % 2 == 0 else ("hspose", "reference")
        outputs = {}
        for name in order:
            outputs[name] = run_hspose(frames) if name == "hspose" else run_reference(reference, frames, args.figures)
            times[name].append(outputs[name][0])
        worst = max(worst,
                    disagreement("3D IoU AP", outputs["hspose"][1], outputs["reference"][1]),
                    disagreement("pose AP", outputs["hspose"][2], outputs["reference"][2]))
        print(f"round {round_index + 1}: reference {times['reference'][-1]:.2f} s, "
              f"hspose {times['hspose'][-1]:.3f} s, load average {load_average()}")
    reference_s, hspose_s = statistics.median(times["reference"]), statistics.median(times["hspose"])
    print(f"same AP arrays in every round: max |ΔAP| {worst:.2g} (tolerance {AP_TOLERANCE:g}), NaN in the same "
          "entries")
    print(f"median of {args.rounds}: reference {reference_s:.2f} s ({1000 * reference_s / len(frames):.1f} ms per "
          f"frame), hspose {hspose_s:.3f} s ({1000 * hspose_s / len(frames):.2f} ms per frame)")
    print(f"ratio: hspose is {reference_s / hspose_s:.0f}x faster than the NOCS reference code")


if __name__ == "__main__":
    main()
