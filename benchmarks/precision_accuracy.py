"""The NOCS metric of one checkpoint at precision "float32" and "bf16", side by side.

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python benchmarks/precision_accuracy.py \\
        --checkpoint runs/demo/train/checkpoints/step_0001900.pt --data runs/demo/data \\
        [--config configs/synthetic_demo.yaml] [--split real_test] [--detections DIR | --gt-masks] \\
        [--seeds 3] [--max-frames N] [--json FILE]

Both runs are ``hspose evaluate``'s own (:func:`hspose.engine.evaluate.evaluate_model`): the same
frames, the same detections (by default the demo's, ``DATA/segmentation_results``), the same
evaluation seed and so the same sampled points and pooling keep-sets; the bf16 run inside
:func:`hspose.precision.network_products` ("bf16"), the context ``PoseEstimator(precision="bf16")``
runs its network in. The configuration is ``--config`` (default the demo's recipe,
``configs/synthetic_demo.yaml``: its evaluation seed, points per object and mean sizes) with
``data.root`` set to ``--data``.

Prints both AP tables at the first seed (NOCS IoU and true box IoU, AP × 100) and the difference
bf16 − float32 of every metric on the mean row and per category. The sampled points and pooling
keep-sets follow the evaluation seed, and on a small test split one object crossing a threshold
moves a per-category AP by several points, so it repeats both runs at ``--seeds`` consecutive
seeds (default 3): the largest difference at each seed, the differences averaged over the seeds
(what bf16 itself changes), and, for scale, how far float32 alone moves between seeds. The target
line (the mean row within 1 AP point on every metric) reads the seed average. Per detection, how
far bf16 moves the pose (rotation, translation, size) at the first seed, beside what float32 on
the PyTorch operator path instead of the native kernels (last-bit rounding) moves it. ``--json``
writes all of it.
"""

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from hspose.categories import CATEGORY_NAMES, SYMMETRIC_AT_TEST, from_nocs_class_id  # noqa: E402
from hspose.checkpoint import load_model  # noqa: E402
from hspose.config import load_config  # noqa: E402
from hspose.engine.evaluate import evaluate_model  # noqa: E402
from hspose.evaluation.report import format_table  # noqa: E402
from hspose.fileio import atomic_write_json  # noqa: E402
from hspose.ops import native  # noqa: E402
from hspose.precision import native_bfloat16, network_products  # noqa: E402
from hspose.process import configure_process  # noqa: E402

REPOSITORY = Path(__file__).resolve().parents[1]
DEMO_CONFIG = REPOSITORY / "configs" / "synthetic_demo.yaml"
PRECISIONS = ("float32", "bf16")
KINDS = ("nocs", "box")
TARGET_AP_POINTS = 1.0


def _differences(float32: dict, bf16: dict) -> dict[str, dict[str, float]]:
    """{row: {metric: AP points}} of bf16 − float32 over the metrics both summaries hold."""
    return {row: {key: 100 * (bf16[row][key] - float32[row][key]) for key in float32[row] if key in bf16[row]}
            for row in float32}


def _difference_table(differences: dict[str, dict[str, dict[str, float]]]) -> str:
    """Markdown rows (mean, then categories) of the differences, NOCS IoU then box IoU columns."""
    nocs, box = differences["nocs"], differences["box"]
    iou_keys = [k for k in nocs["mean"] if k.startswith("IoU")]
    pose_keys = [k for k in nocs["mean"] if not k.startswith("IoU")]
    header = [f"{k} NOCS" for k in iou_keys] + [f"{k} box" for k in iou_keys if k in box["mean"]] + pose_keys
    lines = ["| bf16 − float32 (AP points) | " + " | ".join(header) + " |", "|---" + "|---:" * len(header) + "|"]
    for row in ("mean", *CATEGORY_NAMES):
        cells = ([nocs[row][k] for k in iou_keys] + [box[row][k] for k in iou_keys if k in box["mean"]]
                 + [nocs[row][k] for k in pose_keys])
        lines.append(f"| {row} | " + " | ".join(f"{value:+.2f}" for value in cells) + " |")
    return "\n".join(lines)


def _largest(differences: dict, rows) -> tuple[float, str]:
    """(|largest difference|, where) over ``rows`` of both IoU kinds."""
    found = [(abs(value), f"{kind} {row} {key}") for kind, table in differences.items() for row in rows
             for key, value in table[row].items()]
    return max(found)


def pose_changes(frames_a: list[dict], frames_b: list[dict]) -> dict[str, tuple[float, float, float]]:
    """Per detection, how far run b's pose is from run a's: (median, 95th percentile, largest) of the
    rotation angle in degrees (the y axis alone for the y-symmetric categories, as the metric scores
    them), the translation in mm and the largest size component in mm."""
    angle, shift, size = [], [], []
    for a, b in zip(frames_a, frames_b, strict=True):
        for nocs_class, rt_a, rt_b, s_a, s_b in zip(a["pred_class_ids"], a["pred_RTs"], b["pred_RTs"],
                                                    a["pred_scales"], b["pred_scales"], strict=True):
            if from_nocs_class_id(int(nocs_class)) in SYMMETRIC_AT_TEST:
                cosine = rt_a[:3, 1] @ rt_b[:3, 1]
            else:
                cosine = (np.trace(rt_a[:3, :3].T @ rt_b[:3, :3]) - 1) / 2
            angle.append(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))
            shift.append(1000 * np.linalg.norm(rt_a[:3, 3] - rt_b[:3, 3]))
            size.append(1000 * np.abs(np.asarray(s_a) - np.asarray(s_b)).max())
    return {name: (float(np.median(v)), float(np.percentile(v, 95)), float(np.max(v)))
            for name, v in (("rotation_deg", angle), ("translation_mm", shift), ("size_mm", size))}


def _changes_line(label: str, changes: dict) -> str:
    return f"{label:<44}" + "".join(f"{changes[k][0]:>9.3f}{changes[k][1]:>9.3f}{changes[k][2]:>9.3f}" for k in changes)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True, help="hspose checkpoint (or an official model.pth)")
    parser.add_argument("--data", required=True, help="dataset root in the NOCS layout (the demo's runs/demo/data)")
    parser.add_argument("--config", default=str(DEMO_CONFIG), help="experiment YAML (default: the demo's)")
    parser.add_argument("--split", default="real_test")
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--detections", default=None, help="detection results (default DATA/segmentation_results)")
    source.add_argument("--gt-masks", action="store_true", help="ground-truth masks instead of detections")
    parser.add_argument("--max-frames", type=int, default=None)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seeds", type=int, default=3,
                        help="evaluation seeds from the config's (default 3): both precisions at each; the "
                             "differences averaged over them, and float32's own moves between them for scale")
    parser.add_argument("--json", default=None, help="write the tables and differences here")
    args = parser.parse_args()
    data = Path(args.data)
    if args.seeds < 1:
        parser.error("--seeds must be at least 1")
    if not data.is_dir():
        parser.error(f"--data: not a folder: {data}")
    detections = None if args.gt_masks else Path(args.detections) if args.detections else data / "segmentation_results"
    if detections is not None and not detections.is_dir():
        parser.error(f"detections folder not found: {detections} (give --detections DIR or --gt-masks)")
    configure_process(threads=args.threads)
    try:
        config = load_config(args.config, [f"data.root={data}"])
        model = load_model(args.checkpoint, device=args.device)
    except (FileNotFoundError, ValueError) as error:
        parser.error(str(error))
    device = torch.device(args.device)
    print(f"checkpoint {args.checkpoint}; data {data}, split {args.split}, "
          f"{'ground-truth masks' if detections is None else f'detections {detections}'}; config {args.config} "
          f"(evaluation seed {config.eval.seed}, {config.data.num_points} points); device {device}, "
          f"{torch.get_num_threads()} threads; native bfloat16 products: {native_bfloat16(device)}")
    seeds = [config.eval.seed + extra for extra in range(args.seeds)]
    runs, summaries = {}, {}
    for seed in seeds:
        for precision in PRECISIONS:
            start = time.perf_counter()
            with network_products(precision, model):
                result = evaluate_model(model, config, split=args.split, detections=detections, seed=seed,
                                        max_frames=args.max_frames, progress=sys.stderr.isatty())
            runs[precision, seed] = dict(result, wall_s=time.perf_counter() - start)
            summaries[precision, seed] = {"nocs": result["metrics"].summary(), "box": result["box_metrics"].summary()}
    first = seeds[0]
    for precision in PRECISIONS:
        result = runs[precision, first]
        speed = result["speed"]
        print(f"\n{precision}, evaluation seed {first}: {speed['frames']} frames, {speed['objects']} objects; network "
              f"{speed['network_ms_per_frame']:.1f} ms per frame (median), run {result['wall_s']:.0f} s")
        print(format_table(result["metrics"], result["box_metrics"]))
    per_seed = {seed: {kind: _differences(summaries["float32", seed][kind], summaries["bf16", seed][kind])
                       for kind in KINDS} for seed in seeds}
    print(f"\nevaluation seed {first}:\n" + _difference_table(per_seed[first]))
    # For scale: float32 again on the PyTorch operator path instead of the native kernels (which sum
    # in another order): what last-bit float32 rounding alone changes in the poses.
    with native.disabled():
        operator_path = evaluate_model(model, config, split=args.split, detections=detections, seed=first,
                                       max_frames=args.max_frames)
    changes = {"bf16": pose_changes(runs["float32", first]["frames"], runs["bf16", first]["frames"]),
               "float32, operator path": pose_changes(runs["float32", first]["frames"], operator_path["frames"])}
    print(f"\npose changes against float32 per detection, seed {first}: median, 95th percentile, largest of")
    print(f"{'':<44}{'rotation (deg)':>27}{'translation (mm)':>27}{'size (mm)':>27}")
    print(_changes_line("bf16", changes["bf16"]))
    print(_changes_line("float32, PyTorch operators (for scale)", changes["float32, operator path"]))
    report = {"checkpoint": args.checkpoint, "pose_changes": changes, "data": str(data), "split": args.split,
              "config": args.config,
              "detections": None if detections is None else str(detections), "seeds": seeds,
              "summaries": {f"{p} {seed}": v for (p, seed), v in summaries.items()},
              "differences_ap_points": {str(seed): d for seed, d in per_seed.items()},
              "speed": {f"{p} {seed}": r["speed"] for (p, seed), r in runs.items()}}
    print()
    for seed in seeds:
        mean_value, mean_where = _largest(per_seed[seed], ("mean",))
        any_value, any_where = _largest(per_seed[seed], ("mean", *CATEGORY_NAMES))
        print(f"seed {seed}: largest |bf16 − float32| on the mean row {mean_value:.2f} AP points ({mean_where}); "
              f"on any row {any_value:.2f} ({any_where})")
        report.setdefault("largest", {})[str(seed)] = {"mean_row": [mean_value, mean_where],
                                                       "any_row": [any_value, any_where]}
    if len(seeds) > 1:
        # The signed difference averaged over seeds: what bf16 changes beyond the sampling of one run.
        averaged = {kind: {row: {key: sum(per_seed[seed][kind][row][key] for seed in seeds) / len(seeds)
                                 for key in per_seed[first][kind][row]} for row in per_seed[first][kind]}
                    for kind in KINDS}
        print(f"\nmean over the {len(seeds)} seeds of bf16 − float32:\n" + _difference_table(averaged))
        value, where = _largest(averaged, ("mean",))
        print(f"largest on the mean row, averaged over seeds: {value:.2f} AP points ({where})")
        moved = [_largest({kind: _differences(summaries["float32", first][kind], summaries["float32", seed][kind])
                           for kind in KINDS}, ("mean",)) for seed in seeds[1:]]
        print("for scale, float32 at the other seeds against seed " + f"{first} (other sampled points and keep-sets, "
              "same network): largest on the mean row " + ", ".join(f"{v:.2f} ({w})" for v, w in moved))
        report.update(averaged_differences=averaged, largest_averaged_mean_row=[value, where],
                      float32_seed_moves=[list(m) for m in moved])
    else:
        value, where = _largest(per_seed[first], ("mean",))
    print(f"mean row within {TARGET_AP_POINTS:g} AP point on every metric"
          f"{' (averaged over seeds)' if len(seeds) > 1 else ''}: {'yes' if value <= TARGET_AP_POINTS else 'no'}")
    if args.json:
        atomic_write_json(args.json, report, indent=2, ensure_ascii=False)

if __name__ == "__main__":
    main()
