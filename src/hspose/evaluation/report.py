"""The evaluation report: the paper's table (legacy NOCS IoU and box IoU, labelled), report.md,
metrics.json and the AP curves."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path

from hspose.categories import CATEGORY_NAMES
from hspose.evaluation.plots import plot_ap_curves
from hspose.fileio import atomic_write_bytes, atomic_write_text

__all__ = ["format_table", "write_report", "IOU_LABELS", "POSE_COLUMNS"]

IOU_LABELS = {"nocs": "IoU (NOCS)", "box": "IoU (box)"}
IOU_COLUMNS = ("IoU25", "IoU50", "IoU75")
POSE_COLUMNS = ("5°2cm", "5°5cm", "10°2cm", "10°5cm", "10°10cm", "5°", "10°", "2cm", "5cm", "10cm")


def _fmt(value) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "nan"
    return f"{100 * value:.1f}"


def format_table(metrics, box_metrics=None, per_category: bool = True) -> str:
    """The paper's table as Markdown: AP×100, ``%.1f``.

    Args:
        metrics: NocsMetrics (normally ``iou="nocs"``); its IoU columns are labelled by its IoU
            kind and its pose columns are the reported ones (pose AP is conditional on IoU > 0.1
            matches, so it follows this metric's IoU).
        box_metrics: optional second NocsMetrics (``iou="box"``) whose IoU columns are added.
        per_category: add one row per category under the mean.
    """
    summaries = [(metrics, metrics.summary())]
    if box_metrics is not None:
        summaries.append((box_metrics, box_metrics.summary()))
    first = summaries[0][1]["mean"]
    pose_cols = [c for c in POSE_COLUMNS if c in first]
    header = ["category"]
    for m, s in summaries:
        header += [f"{c} {IOU_LABELS[m.iou]}" for c in IOU_COLUMNS if c in s["mean"]]
    header += pose_cols
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|"]
    rows = ("mean", *CATEGORY_NAMES) if per_category else ("mean",)
    for row in rows:
        cells = [row]
        for _, s in summaries:
            cells += [_fmt(s[row][c]) for c in IOU_COLUMNS if c in s["mean"]]
        cells += [_fmt(summaries[0][1][row][c]) for c in pose_cols]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _json_safe(obj):
    if isinstance(obj, float) and math.isnan(obj):
        return None
    if isinstance(obj, Mapping):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    return obj


def write_report(
    out_dir: str | Path,
    metrics_nocs,
    metrics_box=None,
    title: str = "HS-Pose evaluation",
    extra_sections: Mapping[str, str] | None = None,
    speed: Mapping | None = None,
) -> Path:
    """Write ``report.md``, ``metrics.json`` and the AP-curve PNGs into ``out_dir``.

    Args:
        metrics_nocs: NocsMetrics with the legacy NOCS IoU (the comparable numbers), or None.
        metrics_box: NocsMetrics with the true box IoU, or None (at least one must be given).
        extra_sections: ``{heading: markdown body}`` appended in order.
        speed: e.g. ``{"hardware": "...", "network_ms": 4.1, "end_to_end_ms": 9.8, "fps": 102}``.
    Returns:
        the path of ``report.md``.
    """
    if metrics_nocs is None and metrics_box is None:
        raise ValueError("write_report needs at least one of metrics_nocs, metrics_box")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    primary = metrics_nocs if metrics_nocs is not None else metrics_box
    secondary = metrics_box if metrics_nocs is not None else None
    lines = [f"# {title}", ""]
    lines.append(
        f"{primary.num_frames} frames, {int(primary.num_gt.sum())} ground-truth objects, "
        f"{int(primary.num_pred.sum())} predictions. AP × 100. IoU (NOCS) is the field's legacy "
        "3D IoU (kept for comparability with published numbers); IoU (box) is the true oriented-box "
        "IoU. Pose APs use pairs matched at "
        f'{IOU_LABELS[primary.iou]} > 0.1; "5°" allows any translation, "2cm" any rotation.'
    )
    lines += ["", "## Results", "", format_table(primary, secondary), ""]
    if metrics_nocs is not None and metrics_box is not None:
        lines += ["### Pose AP with box-IoU matching", "", format_table(metrics_box, per_category=False), ""]
    if speed:
        lines += ["## Speed", "", "| quantity | value |", "|---|---:|"]
        lines += [
            f"| {k} | {v:.3f} |" if isinstance(v, float) else f"| {k} | {v} |" for k, v in speed.items()
        ]
        lines.append("")
    plots = []
    for m in (metrics_nocs, metrics_box):
        if m is not None:
            plots += plot_ap_curves(m, out_dir, prefix=f"{m.iou}_")
    lines += ["## AP curves", ""] + [f"![{p.stem}]({p.name})" for p in plots] + [""]
    for heading, body in (extra_sections or {}).items():
        lines += [f"## {heading}", "", body.rstrip(), ""]
    report = out_dir / "report.md"
    atomic_write_text(report, "\n".join(lines))
    payload = {"title": title}
    for m in (metrics_nocs, metrics_box):
        if m is not None:
            payload[m.iou] = m.to_dict()
    if speed:
        payload["speed"] = dict(speed)
    atomic_write_bytes(out_dir / "metrics.json", json.dumps(_json_safe(payload), indent=1, ensure_ascii=False).encode())
    return report
