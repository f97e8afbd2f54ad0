"""Evaluation: run a model over a test split with its detections, score it with the NOCS metric.

Per frame: all detections form one batch; point sampling and pooling keep-sets are drawn from
``hspose.seeding`` (pure functions of the evaluation seed and the frame index), so a frame's
poses do not depend on the frames before it. A detection with too few points is reported and
left out; its frame still counts (the official evaluation drops the whole frame, docs/design.md §7.3).
"""

from __future__ import annotations

import functools
import json
import logging
import platform
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from hspose.categories import CATEGORY_NAMES
from hspose.config import ExperimentConfig
from hspose.data.datasets import EvalDataset, EvalFrame
from hspose.evaluation import compute_nocs_map, save_frame_result
from hspose.evaluation.plots import plot_metric_vs_outlier_ratio
from hspose.evaluation.report import format_table, write_report
from hspose.inference import default_keep_sets
from hspose.model.hspose import HSPose
from hspose.nocs_layout import COLOR, frame_file
from hspose.seeding import frame_generator

__all__ = ["evaluate_model", "predict_eval_frame", "frame_result", "hardware_description", "summarize_seeds",
           "render_overlays", "EvaluationStudy", "evaluate_checkpoints"]

log = logging.getLogger("hspose.evaluate")


def hardware_description(device: torch.device) -> str:
    if device.type == "cuda":
        return f"{torch.cuda.get_device_name(device)} (CUDA {torch.version.cuda})"
    return f"{platform.processor() or platform.machine()} CPU, {torch.get_num_threads()} threads"


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def predict_eval_frame(model: HSPose, frame: EvalFrame, generator: torch.Generator, device: torch.device,
                  keep_sets: tuple[torch.Tensor, torch.Tensor] | None = None):
    """(rotations (K',3,3), translations (K',3), sizes (K',3)) numpy for the frame's kept detections.

    ``keep_sets`` fixes both pooling keep-sets (else they are drawn from ``generator``).
    """
    if len(frame.points) == 0:
        empty = np.zeros((0, 3))
        return np.zeros((0, 3, 3)), empty, empty
    neighbors = None if keep_sets is None else {"pool1_keep": keep_sets[0], "pool2_keep": keep_sets[1]}
    with torch.inference_mode():
        out = model(frame.points.to(device), frame.category.to(device), generator=generator, neighbors=neighbors)
    return (out.rotation.double().cpu().numpy(), out.translation.double().cpu().numpy(),
            out.size.double().cpu().numpy())


def frame_result(frame: EvalFrame, rotations, translations, sizes) -> dict:
    """The per-frame result dict of the field's format (pure R|t with metric scales)."""
    rts = np.tile(np.eye(4), (len(rotations), 1, 1))
    rts[:, :3, :3] = rotations
    rts[:, :3, 3] = translations
    kept = frame.kept
    return {
        "image_path": frame.frame,
        "gt_class_ids": frame.gt_class_ids, "gt_RTs": frame.gt_RTs, "gt_scales": frame.gt_scales,
        "gt_handle_visibility": frame.gt_handle_visibility,
        "pred_class_ids": frame.pred_class_ids[kept], "pred_scores": frame.pred_scores[kept],
        "pred_bboxes": frame.pred_bboxes[kept], "pred_RTs": rts, "pred_scales": np.asarray(sizes, np.float64),
        "skipped": [(int(i), str(r)) for i, r in frame.skipped],
    }


def evaluate_model(model: HSPose, config: ExperimentConfig, *, split: str = "real_test", detections=None,
                   seed: int | None = None, max_frames: int | None = None, outlier_ratio: float = 0.0,
                   results_dir: str | Path | None = None, progress: bool = False,
                   fixed_keep_sets: bool = False) -> dict:
    """Predict every frame of ``split`` and score it; returns metrics (NOCS and box IoU) and speed.

    ``fixed_keep_sets`` pools every frame with the exported graph's default keep-sets
    (:func:`hspose.inference.default_keep_sets`) instead of a seeded random draw per frame, which
    measures what an ONNX runtime fed the stored default computes.
    """
    device = next(model.parameters()).device
    seed = config.eval.seed if seed is None else seed
    root = Path(config.data.root)
    kwargs = dict(num_points=config.data.num_points, seed=seed, mean_size_source=config.data.mean_size_source,
                  camera_depth=config.data.camera_depth)
    if outlier_ratio:
        kwargs["outlier_ratio"] = outlier_ratio
    if detections:
        dataset = EvalDataset(root, split, detections_dir=detections, **kwargs)
    else:
        dataset = EvalDataset(root, split, use_gt_masks=True, **kwargs)
    count = len(dataset) if max_frames is None else min(len(dataset), max_frames)
    keep_sets = default_keep_sets(config.data.num_points, model.config.pool_rate) if fixed_keep_sets else None
    was_training = model.training
    model.eval()
    frames, network_s, total_s, objects, skipped = [], [], [], 0, 0
    iterator = range(count)
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, desc=f"evaluate {split}", unit="frame", dynamic_ncols=True)
    try:
        for index in iterator:
            start = time.perf_counter()
            frame = dataset[index]
            _sync(device)
            net_start = time.perf_counter()
            rotations, translations, sizes = predict_eval_frame(model, frame, frame_generator(seed, index), device,
                                                           keep_sets)
            _sync(device)
            end = time.perf_counter()
            result = frame_result(frame, rotations, translations, sizes)
            frames.append(result)
            objects += len(rotations)
            skipped += len(frame.skipped)
            if len(rotations):
                network_s.append(end - net_start)
                total_s.append(end - start)
            if results_dir is not None:
                parts = frame.frame.split("/")
                save_frame_result(Path(results_dir) / f"results_{parts[-3]}_{parts[-2]}_{parts[-1]}.pkl", result)
    finally:
        model.train(was_training)
    speed = {
        "hardware": hardware_description(device),
        "frames": count, "objects": objects, "skipped_detections": skipped,
        "network_ms_per_frame": 1000 * statistics.median(network_s) if network_s else None,
        "end_to_end_ms_per_frame": 1000 * statistics.median(total_s) if total_s else None,
    }
    if network_s:
        speed["network_fps"] = 1000 / speed["network_ms_per_frame"]
        speed["end_to_end_fps"] = 1000 / speed["end_to_end_ms_per_frame"]
    return {"frames": frames, "metrics": compute_nocs_map(frames, iou="nocs"),
            "box_metrics": compute_nocs_map(frames, iou="box"), "speed": speed}


def summarize_seeds(summaries: list[dict]) -> dict:
    """{row: {metric: (mean, std)}} in percent over evaluation seeds."""
    out = {}
    for row in summaries[0]:
        out[row] = {}
        for key in summaries[0][row]:
            values = [100 * s[row][key] for s in summaries]
            out[row][key] = (float(np.mean(values)), float(np.std(values)))
    return out


TABLE_KEYS = ("IoU25", "IoU50", "IoU75", "5°2cm", "5°5cm", "10°2cm", "10°5cm")


def _markdown_table(rows: dict[str, list[str]], keys=TABLE_KEYS) -> str:
    """Markdown table: one line per named row of already formatted cells under ``keys``."""
    lines = ["| | " + " | ".join(keys) + " |", "|---" * (len(keys) + 1) + "|"]
    lines += [f"| {name} | " + " | ".join(cells) + " |" for name, cells in rows.items()]
    return "\n".join(lines)


def _rows_table(rows: dict, keys=TABLE_KEYS) -> str:
    """Named metric rows (fractions, shown in percent)."""
    return _markdown_table({name: [f"{100 * row[k]:.1f}" for k in keys] for name, row in rows.items()}, keys)


def _seed_table(stats: dict, keys=TABLE_KEYS) -> str:
    """Mean ± std per category over seeds (percent, from :func:`summarize_seeds`)."""
    return _markdown_table({row: [f"{stats[row][k][0]:.1f} ± {stats[row][k][1]:.1f}" for k in keys]
                            for row in ("mean", *CATEGORY_NAMES) if row in stats}, keys)


def render_overlays(config: ExperimentConfig, frames: list[dict], out_dir: Path, count: int, split: str) -> list[Path]:
    """Ground-truth boxes in white and predictions in green on the colour images (the paper's figure)."""
    from PIL import Image

    from hspose.data.nocs import intrinsics_for
    from hspose.evaluation.visualize import draw_pose_boxes

    source = EvalDataset.SPLITS[split][0]
    intrinsics = intrinsics_for(Path(config.data.root), source)
    K = intrinsics.as_matrix()
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for result in frames[:count]:
        color_path = frame_file(config.data.root, source, result["image_path"], COLOR)
        if not color_path.is_file():
            log.warning("no colour image %s; overlay skipped", color_path)
            continue
        image = np.asarray(Image.open(color_path).convert("RGB"))
        scale = np.cbrt(np.linalg.det(result["gt_RTs"][:, :3, :3])) if len(result["gt_RTs"]) else np.zeros(0)
        gt_rot = result["gt_RTs"][:, :3, :3] / scale[:, None, None] if len(scale) else np.zeros((0, 3, 3))
        image = draw_pose_boxes(image, K, gt_rot, result["gt_RTs"][:, :3, 3], result["gt_scales"] * scale[:, None],
                                color=(255, 255, 255), draw_axes=False)
        image = draw_pose_boxes(image, K, result["pred_RTs"][:, :3, :3], result["pred_RTs"][:, :3, 3],
                                result["pred_scales"], color=(0, 255, 0))
        path = out_dir / (result["image_path"].replace("/", "_") + ".png")
        Image.fromarray(image).save(path)
        written.append(path)
    return written


@dataclass(frozen=True)
class EvaluationStudy:
    """What ``hspose evaluate`` measures for each checkpoint, beyond the main run.

    ``seeds`` evaluation seeds (mean ± std when above 1), the noise study at ``outlier_ratios``,
    ``visualize`` overlay images, and ``fixed_keep_sets``: a run with the exported graph's default
    keep-sets, reported beside the random (seeded) ones. ``split``, ``detections`` and
    ``max_frames`` select the frames of every run.
    """

    split: str = "real_test"
    detections: str | Path | None = None
    max_frames: int | None = None
    seeds: int = 1
    outlier_ratios: tuple[float, ...] = ()
    visualize: int = 0
    fixed_keep_sets: bool = False
    progress: bool = True


def _write_json(path: Path, data) -> None:
    path.write_text(json.dumps(data, indent=2, ensure_ascii=False))


def _seed_study(run, main: dict, study: EvaluationStudy, seed: int, target: Path, sections: dict) -> dict:
    """Metrics at ``study.seeds`` consecutive seeds from ``seed`` (the main run is the first): mean ± std."""
    per_seed = [main["metrics"].summary()]
    per_seed += [run(seed=seed + extra)["metrics"].summary() for extra in range(1, study.seeds)]
    stats = summarize_seeds(per_seed)
    sections[f"Mean ± std over {study.seeds} evaluation seeds ({seed}…{seed + study.seeds - 1}), NOCS IoU"] = \
        _seed_table(stats)
    _write_json(target / "metrics_seeds.json", stats)
    return stats


def _fixed_keep_sets_study(run, main: dict, seed: int, target: Path, sections: dict) -> dict:
    """The main run again with the exported graph's fixed default keep-sets."""
    fixed_summary = run(seed=seed, fixed_keep_sets=True)["metrics"].summary()
    rows = {f"random keep-sets (seed {seed})": main["metrics"].summary()["mean"],
            "fixed keep-sets (exported default)": fixed_summary["mean"]}
    sections["Pooling keep-sets: random per frame vs the exported graph's fixed default (NOCS IoU, mean)"] = \
        _rows_table(rows)
    _write_json(target / "metrics_fixed_keep_sets.json", fixed_summary)
    return fixed_summary


def _outlier_curve(run, main: dict, ratios, seed: int) -> dict[float, dict]:
    """Mean metrics at each outlier ratio (ratio 0 is the main run)."""
    return {float(ratio): (main if ratio == 0 else run(seed=seed, outlier_ratio=ratio))["metrics"].summary()["mean"]
            for ratio in ratios}


def _evaluate_checkpoint(model, config: ExperimentConfig, study: EvaluationStudy, target: Path, label: str,
                         summary: dict) -> dict:
    """Every study of one checkpoint into ``target``, its report, and its entries of ``summary``.

    Returns the mean metrics at each outlier ratio ({} without the noise study).
    """
    run = functools.partial(evaluate_model, model, config, split=study.split, detections=study.detections,
                            max_frames=study.max_frames, progress=study.progress)
    seed = config.eval.seed
    main = run(seed=seed, results_dir=target / "results")
    sections: dict[str, str] = {}
    if study.seeds > 1:
        summary.setdefault("seeds", {})[label] = _seed_study(run, main, study, seed, target, sections)
    if study.fixed_keep_sets:
        summary.setdefault("fixed_keep_sets", {})[label] = _fixed_keep_sets_study(run, main, seed, target, sections)
    curve = _outlier_curve(run, main, study.outlier_ratios, seed) if study.outlier_ratios else {}
    if study.visualize:
        overlays = render_overlays(config, main["frames"], target / "overlays", study.visualize, study.split)
        if overlays:
            sections["Qualitative results (ground truth white, prediction green)"] = "\n".join(
                f"![{p.stem}](overlays/{p.name})" for p in overlays)
    report = write_report(target, main["metrics"], main["box_metrics"], title=f"hspose evaluation: {label}",
                          extra_sections=sections, speed=main["speed"])
    log.info("%s\n%s", label, format_table(main["metrics"], main["box_metrics"]))
    summary.setdefault("reports", {})[label] = str(report)
    summary.setdefault("speed", {})[label] = main["speed"]
    summary.setdefault("metrics", {})[label] = main["metrics"].summary()
    return curve


def _write_outlier_study(out_dir: Path, outlier_results: dict, summary: dict) -> None:
    keys = ["IoU50", "IoU75", "5°2cm", "5°5cm", "10°2cm", "10°5cm"]
    plot = plot_metric_vs_outlier_ratio(outlier_results, keys, out_dir / "outlier_robustness.png")
    _write_json(out_dir / "outlier_robustness.json",
                {k: {str(r): v for r, v in c.items()} for k, c in outlier_results.items()})
    summary["outlier_plot"] = str(plot)
    summary["outliers"] = outlier_results


def evaluate_checkpoints(config: ExperimentConfig, checkpoints: list[str], out_dir: str | Path,
                         study: EvaluationStudy = EvaluationStudy(), *, labels: list[str] | None = None,
                         device: str = "cpu") -> dict:
    """The ``hspose evaluate`` job: per checkpoint its results, report and the studies of ``study``;
    then the outlier plot of all of them and ``evaluate_summary.json``. Returns that summary."""
    from hspose.checkpoint import load_model

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    labels = labels or [Path(c).stem for c in checkpoints]
    if len(labels) != len(checkpoints):
        raise ValueError(f"{len(labels)} labels for {len(checkpoints)} checkpoints")
    summary: dict = {"checkpoints": dict(zip(labels, checkpoints)), "split": study.split}
    outlier_results: dict = {}
    for label, checkpoint in zip(labels, checkpoints):
        target = out_dir if len(checkpoints) == 1 else out_dir / label
        curve = _evaluate_checkpoint(load_model(checkpoint, device=device), config, study, target, label, summary)
        if curve:
            outlier_results[label] = curve
    if outlier_results:
        _write_outlier_study(out_dir, outlier_results, summary)
    (out_dir / "evaluate_summary.json").write_text(json.dumps(summary, indent=2, ensure_ascii=False, default=str))
    return summary
