"""Plots of the metric: AP-vs-threshold curves and the noise-resistance (outlier ratio) study.

matplotlib with the Agg backend (no display needed); every function writes PNG files and returns
their paths.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from hspose.categories import CATEGORY_NAMES

__all__ = ["plot_ap_curves", "plot_metric_vs_outlier_ratio"]



def _save_figure(fig, path) -> None:
    # Rendered in memory, then written atomically: an interrupted save never leaves half a PNG.
    import io

    from hspose.fileio import atomic_write_bytes

    buffer = io.BytesIO()
    fig.savefig(buffer, format=Path(path).suffix.lstrip(".") or "png")
    atomic_write_bytes(path, buffer.getvalue())

def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _curve_plot(plt, x, rows, xlabel, title, path):
    fig, ax = plt.subplots(figsize=(6, 4.2), dpi=110)
    for name, values in zip((*CATEGORY_NAMES, "mean"), rows):
        style = {"color": "black", "linewidth": 2.4} if name == "mean" else {"linewidth": 1.3}
        ax.plot(x, 100 * np.asarray(values), label=name, **style)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("AP (%)")
    ax.set_ylim(-2, 102)
    ax.set_xlim(x[0], x[-1])
    ax.grid(alpha=0.3)
    ax.set_title(title)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    _save_figure(fig, path)
    plt.close(fig)
    return path


def plot_ap_curves(metrics, out_dir: str | Path, prefix: str = "") -> list[Path]:
    """AP vs rotation threshold (translation unlimited), AP vs translation threshold (rotation
    unlimited) and AP vs IoU threshold, one line per category plus the mean.

    Args:
        metrics: a :class:`~hspose.evaluation.metrics.NocsMetrics`. prefix: file-name prefix.
    Returns:
        the three PNG paths ``{prefix}ap_vs_rotation.png``, ``…translation.png``, ``…iou.png``.
    """
    plt = _pyplot()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    label = "IoU (NOCS)" if metrics.iou == "nocs" else "IoU (box)"
    deg, cm = metrics.degree_thresholds[:-1], metrics.shift_thresholds[:-1]
    paths = []
    if deg.size > 1:
        paths.append(
            _curve_plot(
                plt,
                deg,
                metrics.pose_ap[:, :-1, -1],
                "rotation threshold (°)",
                f"AP vs rotation (pairs matched at {label} > 0.1)",
                out_dir / f"{prefix}ap_vs_rotation.png",
            )
        )
    if cm.size > 1:
        paths.append(
            _curve_plot(
                plt,
                cm,
                metrics.pose_ap[:, -1, :-1],
                "translation threshold (cm)",
                f"AP vs translation (pairs matched at {label} > 0.1)",
                out_dir / f"{prefix}ap_vs_translation.png",
            )
        )
    paths.append(
        _curve_plot(
            plt,
            metrics.iou_thresholds,
            metrics.iou_ap,
            f"{label} threshold",
            f"AP vs {label}",
            out_dir / f"{prefix}ap_vs_iou.png",
        )
    )
    return paths


def _metric_value(entry: Mapping, name: str) -> float:
    # Accept a flat {metric: value} dict or a summary() dict {row: {metric: value}} (uses "mean").
    if "mean" in entry and isinstance(entry["mean"], Mapping):
        entry = entry["mean"]
    if name not in entry:
        raise ValueError(f"metric {name!r} missing; available: {', '.join(map(str, entry))}")
    value = entry[name]
    return float("nan") if value is None else float(value)


def plot_metric_vs_outlier_ratio(
    results: Mapping[str, Mapping[float, Mapping]],
    metric_names: Sequence[str],
    out_path: str | Path,
    percent: bool = True,
) -> Path:
    """Noise-resistance study: each metric vs the outlier ratio, several checkpoints side by side.

    Args:
        results: ``{checkpoint label: {outlier ratio: metrics}}``, where metrics is a flat
            ``{name: AP}`` dict or a ``NocsMetrics.summary()`` dict (its "mean" row is used).
            AP values are in [0, 1]; ``percent`` plots them ×100.
        metric_names: e.g. ``["IoU50", "5°2cm", "10°5cm"]``, one panel each.
        out_path: PNG path.
    """
    if not results or not metric_names:
        raise ValueError("plot_metric_vs_outlier_ratio needs at least one checkpoint and one metric")
    plt = _pyplot()
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    n = len(metric_names)
    fig, axes = plt.subplots(1, n, figsize=(3.6 * n, 3.4), dpi=110, squeeze=False)
    factor = 100.0 if percent else 1.0
    for ax, name in zip(axes[0], metric_names):
        for label, by_ratio in results.items():
            ratios = sorted(by_ratio)
            values = [factor * _metric_value(by_ratio[r], name) for r in ratios]
            ax.plot(np.asarray(ratios) * 100, values, marker="o", label=label)
        ax.set_title(name)
        ax.set_xlabel("outlier ratio (%)")
        ax.set_ylabel("AP (%)" if percent else "AP")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    _save_figure(fig, out_path)
    plt.close(fig)
    return out_path
