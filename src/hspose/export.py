"""ONNX export of the inference graph: encoder, rotation and translation/size heads, pose assembly.

Graph inputs and outputs (N = 1028 by default, B dynamic)::

    points      (B, N, 3) float32   camera frame, metres (the raw sampled cloud; centring is in the graph)
    category    (B,)      int64     0-based
    pool1_keep  (N // 4,)  int64    pooling keep-set of level 1 (a random subset of 0..N-1)
    pool2_keep  (N // 16,) int64    pooling keep-set of level 2 (a random subset of 0..N//4-1)
    → rotation (B, 3, 3), translation (B, 3), size (B, 3)

Pooling randomness. HS-Pose keeps a random quarter of the points at each pooling level, at test
time too. The keep-sets are graph inputs rather than constants baked in, so the exported graph
computes exactly what the PyTorch model computes for the same draw: ``PoseEstimator.from_onnx``
draws them with :func:`hspose.inference.draw_keep_sets` from the frame's seeded generator, as the
PyTorch path does, and gives the same poses. A deterministic default (the draw of seed 0, frame
0) is stored in the model metadata (``hspose`` JSON, keys ``pool1_keep``/``pool2_keep``) for
runtimes that want fixed inputs. Measured effect of the draw (8 random keep-sets against a fixed
one, 5 ray-cast box clouds, small randomly initialised nets, so an indication of sensitivity, not
of trained accuracy): D0 rotation 0.07° median / 0.22° max, translation 0.17 / 0.35 mm, size
0.19 / 0.62 mm; E0 similar; A0 (no STE) 2.0° / 7.5°, 8.5 / 33 mm. On trained (narrow, 300-step,
synthetic-study) nets, ``hspose evaluate --fixed-keep-sets`` over 60 test frames: NOCS IoU50 with the
fixed default 26.0 (D0) and 33.8 (A0) against 27.6 ± 0.6 and 38.8 ± 1.7 over 5 seeds of random
per-frame draws — one fixed draw for every frame costs accuracy, so feed per-frame draws as
``PoseEstimator.from_onnx`` does and keep the default for smoke tests.

The model's input checks are data-dependent Python branches that ``torch.export`` cannot trace;
the exported graph leaves them to the caller (``PoseEstimator`` validates before calling it).
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from hspose.data.preprocess import NUM_POINTS
from hspose.fileio import atomic_write_bytes
from hspose.inference import default_keep_sets, draw_keep_sets, frame_generator
from hspose.ops import native

__all__ = ["InferenceGraph", "ExportMismatch", "export_onnx", "default_tolerance", "compare_onnx", "random_clouds",
           "tiled_quantised_clouds", "ONNX_OUTPUTS", "build_onnx"]

log = logging.getLogger(__name__)
ONNX_OUTPUTS = ("rotation", "translation", "size")


class ExportMismatch(ValueError):
    """The exported graph disagrees with PyTorch beyond the tolerance (``report`` holds the numbers)."""

    def __init__(self, message: str, report: dict):
        super().__init__(message)
        self.report = report


class InferenceGraph(nn.Module):
    """The inference forward with the pooling keep-sets as explicit inputs."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, points: Tensor, category: Tensor, pool1_keep: Tensor, pool2_keep: Tensor):
        out = self.model(points, category, neighbors={"pool1_keep": pool1_keep, "pool2_keep": pool2_keep})
        return out.rotation, out.translation, out.size


@contextlib.contextmanager
def _without_input_checks(model):
    # An instance attribute shadows the method only for the duration of the trace.
    model._check_inputs = lambda points, category: None
    try:
        yield
    finally:
        del model._check_inputs


def random_clouds(batch: int, num_points: int = NUM_POINTS, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Object-like random clouds (anisotropic Gaussians ~0.7 m away) and random categories."""
    rng = np.random.default_rng(seed)
    scale = rng.uniform(0.02, 0.12, size=(batch, 1, 3))
    centre = rng.uniform([-0.2, -0.2, 0.5], [0.2, 0.2, 1.2], size=(batch, 1, 3))
    points = rng.normal(size=(batch, num_points, 3)) * scale + centre
    return points.astype(np.float32), rng.integers(0, 6, size=batch).astype(np.int64)


def tiled_quantised_clouds(batch: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """300 mm-grid points tiled to 1028: exact duplicates and exactly tied grid distances everywhere,
    as clouds from quantised depth have them (the hard case for matching neighbour order)."""
    rng = np.random.default_rng(seed)
    base = np.round(rng.normal(size=(batch, 300, 3)) * [0.05, 0.05, 0.02] / 0.001) * 0.001 + [0.1, -0.05, 0.7]
    tiled = np.concatenate([base] * 3 + [base[:, :128]], axis=1).astype(np.float32)
    return tiled, (np.arange(batch) % 6).astype(np.int64)


def _torch_poses(model, points, category, keep1, keep2, use_native: bool = False):
    with torch.inference_mode(), contextlib.nullcontext() if use_native else native.disabled():
        out = model(torch.from_numpy(points), torch.from_numpy(category),
                    neighbors={"pool1_keep": keep1, "pool2_keep": keep2})
    return {name: getattr(out, name).numpy() for name in ONNX_OUTPUTS}


def compare_onnx(session, model, points: np.ndarray, category: np.ndarray, seed: int = 0,
                 use_native: bool = False) -> dict[str, float]:
    """Max |ONNX − PyTorch| per output on one batch, with keep-sets drawn from ``seed``.

    PyTorch runs its operator path, the one the graph was traced from; ``use_native`` compares
    with the native CPU kernels instead (what ``HSPose`` runs by default), whose own rounding can
    move a near-tied feature-space neighbour (``benchmarks/bench_onnx.py`` prints both)."""
    keep1, keep2 = draw_keep_sets(frame_generator(seed), points.shape[1], model.config.pool_rate)
    expected = _torch_poses(model, points, category, keep1, keep2, use_native)
    got = session.run(list(ONNX_OUTPUTS), {"points": points, "category": category,
                                           "pool1_keep": keep1.numpy(), "pool2_keep": keep2.numpy()})
    return {name: float(np.abs(g - expected[name]).max()) for name, g in zip(ONNX_OUTPUTS, got)}


def default_tolerance(config) -> float:
    """1e-4 for every preset.

    Both runtimes centre the cloud with the same float64-accumulated centroid
    (:func:`hspose.ops.graph.cloud_centroid`) and rank float64 distances with an index tie-break
    (``hspose.ops.knn``), so they pick the same neighbours — feature space (RF-F) and clouds from
    quantised depth with exact duplicates included. ``benchmarks/bench_onnx.py`` measures the worst
    differences per preset and cloud type (docs/export.md has its numbers); they are far below this
    tolerance. ``config`` is kept for callers that want a per-preset rule.
    """
    return 1e-4


def build_onnx(model, num_points: int = NUM_POINTS, seed: int = 0) -> bytes:
    """Trace ``model`` (an eval-mode HSPose on CPU) into a serialised ONNX model (unchecked)."""
    from hspose.extras import require

    onnx = require("onnx", "export", "hspose export")
    require("onnxscript", "export", "hspose export")  # torch.onnx's exporter imports it
    model = model.cpu().eval()
    minimum = model.encoder.min_points()
    if num_points < minimum:
        raise ValueError(f"num_points={num_points} is below the network's minimum {minimum}")
    rate = model.config.pool_rate
    points, category = random_clouds(2, num_points, seed)
    keep1, keep2 = draw_keep_sets(frame_generator(seed), num_points, rate)
    batch = torch.export.Dim("batch", min=1, max=4096)
    graph = InferenceGraph(model).eval()
    quiet = logging.getLogger("torch.onnx")
    level = quiet.level
    quiet.setLevel(logging.ERROR)  # the exporter logs skipped torchvision ops and progress lines
    try:
        with _without_input_checks(model), contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            program = torch.onnx.export(
                graph, (torch.from_numpy(points), torch.from_numpy(category), keep1, keep2), dynamo=True,
                dynamic_shapes={"points": {0: batch}, "category": {0: batch}, "pool1_keep": None, "pool2_keep": None},
                output_names=list(ONNX_OUTPUTS), optimize=True, verbose=False)
    finally:
        quiet.setLevel(level)
    default1, default2 = default_keep_sets(num_points, rate)
    info = {"format": "hspose-onnx", "version": 1, "num_points": num_points, "pool_rate": rate,
            "model_config": model.config.to_dict(), "outputs": list(ONNX_OUTPUTS),
            "pool1_keep": default1.tolist(), "pool2_keep": default2.tolist()}
    with tempfile.TemporaryDirectory() as tmp:
        raw = Path(tmp) / "model.onnx"
        program.save(raw)
        proto = onnx.load(raw)
    entry = proto.metadata_props.add()
    entry.key, entry.value = "hspose", json.dumps(info)
    return proto.SerializeToString()


def export_onnx(model, path, num_points: int = NUM_POINTS, check_batches=(1, 8), atol: float | None = None,
                seed: int = 0, extra_checks=()) -> dict:
    """Export ``model`` (an eval-mode HSPose on CPU) to ``path`` after checking it in onnxruntime.

    The graph is checked against PyTorch on random clouds at each of ``check_batches`` (and on any
    ``extra_checks`` (points, category) pairs); the file is written only if every output is within
    ``atol`` (default :func:`default_tolerance`). Returns the check report; raises
    :class:`ExportMismatch` otherwise.
    """
    from hspose.extras import require

    onnxruntime = require("onnxruntime", "export", "hspose export (it checks the graph in onnxruntime)")
    path = Path(path)
    model = model.cpu().eval()
    atol = default_tolerance(model.config) if atol is None else float(atol)
    data = build_onnx(model, num_points, seed)
    session = onnxruntime.InferenceSession(data, providers=["CPUExecutionProvider"])

    report = {"checks": [], "atol": atol}
    cases = [(f"random B={b}", *random_clouds(b, num_points, seed + 1 + b)) for b in check_batches]
    cases += [(f"given #{i} B={len(p)}", p, c) for i, (p, c) in enumerate(extra_checks)]
    for name, pts, cat in cases:
        diff = compare_onnx(session, model, np.ascontiguousarray(pts, dtype=np.float32),
                            np.asarray(cat, dtype=np.int64), seed)
        report["checks"].append({"case": name, **diff})
    worst = max(max(c[k] for k in ONNX_OUTPUTS) for c in report["checks"])
    report["max_abs_diff"] = worst
    if not worst < atol:
        raise ExportMismatch(f"onnxruntime differs from PyTorch by {worst:.3g} > {atol:g}; not writing {path}",
                             report)
    atomic_write_bytes(path, data)
    log.info("wrote %s (max |ONNX - PyTorch| = %.3g)", path, worst)
    return report
