"""The NOCS metric of one checkpoint at precision "float32" and "bf16", side by side.

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python benchmarks/precision_accuracy.py \\
        --checkpoint runs/demo/train/checkpoints/step_0001900.pt --data runs/demo/data \\
        [--config configs/synthetic_demo.yaml] [--split real_test] [--detections DIR | --gt-masks] \\
        [--max-frames N] [--json FILE]

Both runs are ``hspose evaluate``'s own (:func:`hspose.engine.evaluate.evaluate_model`): the same
frames, the same detections (by default the demo's, ``DATA/segmentation_results``), the same
evaluation seed and so the same sampled points and pooling keep-sets; the bf16 run inside
:func:`hspose.precision.matrix_products` ("bf16"), the context ``PoseEstimator(precision="bf16")``
runs its network in. The configuration is ``--config`` (default the demo's recipe,
``configs/synthetic_demo.yaml``: its evaluation seed, points per object and mean sizes) with
``data.root`` set to ``--data``.

Prints both AP tables (NOCS IoU and true box IoU, AP × 100), the difference bf16 − float32 of
every metric on the mean row and per category, the largest difference on the mean row and on any
row, and whether the mean row stays within 1 AP point (the reduced-precision target), plus each
run's network time per frame. ``--json`` writes all of it.
"""

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from hspose.categories import CATEGORY_NAMES  # noqa: E402
from hspose.checkpoint import load_model  # noqa: E402
from hspose.config import load_config  # noqa: E402
from hspose.engine.evaluate import evaluate_model  # noqa: E402
from hspose.evaluation.report import format_table  # noqa: E402
from hspose.fileio import atomic_write_json  # noqa: E402
from hspose.precision import matrix_products, native_bfloat16  # noqa: E402
from hspose.process import configure_process  # noqa: E402

REPOSITORY = Path(__file__).resolve().parents[1]
DEMO_CONFIG = REPOSITORY / "configs" / "synthetic_demo.yaml"
PRECISIONS = ("float32", "bf16")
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
    parser.add_argument("--json", default=None, help="write the tables and differences here")
    args = parser.parse_args()
    data = Path(args.data)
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
    runs = {}
    for precision in PRECISIONS:
        start = time.perf_counter()
        with matrix_products(precision):
            result = evaluate_model(model, config, split=args.split, detections=detections,
                                    max_frames=args.max_frames, progress=sys.stderr.isatty())
        runs[precision] = dict(result, wall_s=time.perf_counter() - start)
    for precision, result in runs.items():
        speed = result["speed"]
        print(f"\n{precision}: {speed['frames']} frames, {speed['objects']} objects; network "
              f"{speed['network_ms_per_frame']:.1f} ms per frame (median), run {result['wall_s']:.0f} s")
        print(format_table(result["metrics"], result["box_metrics"]))
    summaries = {p: {"nocs": r["metrics"].summary(), "box": r["box_metrics"].summary()} for p, r in runs.items()}
    differences = {kind: _differences(summaries["float32"][kind], summaries["bf16"][kind]) for kind in ("nocs", "box")}
    print("\n" + _difference_table(differences))
    mean_value, mean_where = _largest(differences, ("mean",))
    any_value, any_where = _largest(differences, ("mean", *CATEGORY_NAMES))
    within = mean_value <= TARGET_AP_POINTS
    print(f"\nlargest |bf16 − float32| on the mean row: {mean_value:.2f} AP points ({mean_where}); "
          f"on any row: {any_value:.2f} ({any_where})")
    print(f"mean row within {TARGET_AP_POINTS:g} AP point on every metric: {'yes' if within else 'no'}")
    if args.json:
        atomic_write_json(args.json, {
            "checkpoint": args.checkpoint, "data": str(data), "split": args.split,
            "detections": None if detections is None else str(detections), "config": args.config,
            "summaries": summaries, "differences_ap_points": differences,
            "largest_mean_row": [mean_value, mean_where], "largest_any_row": [any_value, any_where],
            "speed": {p: r["speed"] for p, r in runs.items()}}, indent=2, ensure_ascii=False)


if __name__ == "__main__":
    main()
