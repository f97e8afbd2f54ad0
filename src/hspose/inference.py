"""Single-frame inference: depth + instance masks + categories → 6D poses and sizes.

```python
from hspose import PoseEstimator
estimator = PoseEstimator.from_checkpoint("model.pt", device="cpu")   # ours, or an official model.pth
poses = estimator.estimate(depth, "real275", masks, ["mug", "bowl"])   # depth (H, W) in mm
poses[0].rotation, poses[0].translation, poses[0].size               # (3, 3), (3,) m, (3,) m
poses.skipped                                                        # [SkippedObject(index, category, reason)]
```

The preprocessing is the evaluation one (:func:`hspose.data.preprocess.frame_object_points`), and
the randomness is that of evaluation frame ``frame_index``: point sampling draws from
``numpy.random.default_rng([seed, frame_index])`` (as :class:`~hspose.data.datasets.EvalDataset`)
and the two pooling keep-sets from :func:`frame_generator` ``(seed, frame_index)``, so a call
repeats exactly and matches evaluating the same frame (the evaluation counts its minimum of points
on the crop, this estimator on the mask: a frame with an object the two rules judge differently
draws differently after it). All objects of a frame share one forward
(and, as in the official batched evaluation, one pair of keep-sets).

``precision="bf16"`` (:meth:`PoseEstimator.from_checkpoint`, :meth:`PoseEstimator.from_model`)
runs the heads' matrix products in bfloat16 (:mod:`hspose.precision`); the encoder, the neighbour
search, pooling and the pose assembly stay float32/float64, and the poses come out as in float32.

The same estimator runs an exported ONNX graph (:meth:`PoseEstimator.from_onnx`, see
:mod:`hspose.export`); the keep-sets are then graph inputs drawn by the same code.
"""

from __future__ import annotations

import json
import logging
import os
import time
from typing import NamedTuple

import numpy as np
import torch

from hspose.categories import CATEGORY_NAMES, category_ids
from hspose.data.preprocess import NUM_POINTS, check_depth, frame_object_points
from hspose.geometry.camera import CAMERA25, REAL275, Intrinsics
from hspose.ops.graph import random_subsample
from hspose.precision import check_precision, network_products, warn_if_emulated
from hspose.process import torch_threads
from hspose.seeding import frame_generator
from hspose.structures import ObjectPose

__all__ = [
    "PoseEstimator",
    "FramePoses",
    "SkippedObject",
    "MIN_POINTS",
    "MAX_DEPTH",
    "NAMED_INTRINSICS",
    "frame_generator",
    "draw_keep_sets",
    "default_keep_sets",
    "resolve_intrinsics",
]

log = logging.getLogger(__name__)

# Fewer valid depth pixels inside its mask than this and an object is skipped (a pose from a
# handful of points is noise; the official evaluation only refuses below 2). Counted on the mask
# in the original image, not on the resampled 256x256 crop, whose nearest-neighbour upsampling
# repeats the pixels of a small object.
MIN_POINTS = 50
# Depth beyond this many metres is out of range and dropped: commodity RGB-D cameras (RealSense
# D400, Kinect, the REAL275 Structure sensor) measure at most about 10 m, and NOCS scenes lie within
# 2 m. The largest value of an integer depth type (65535 in a uint16 PNG) means "saturated".
MAX_DEPTH = 10.0
NAMED_INTRINSICS = {"real275": REAL275, "camera25": CAMERA25}


class SkippedObject(NamedTuple):
    """An input object that produced no pose."""

    index: int       # position in the masks given to ``estimate``
    category: int    # 0-based
    reason: str


class FramePoses(list):
    """The ``ObjectPose`` list of one frame, plus which inputs they came from and what was skipped.

    ``indices[i]`` is the mask index of ``self[i]``; ``skipped`` lists the other masks with a reason.
    """

    def __init__(self, poses=(), indices=(), skipped=(), warnings=()):
        super().__init__(poses)
        self.indices: list[int] = list(indices)
        self.skipped: list[SkippedObject] = list(skipped)
        self.warnings: list[str] = list(warnings)

    def __repr__(self) -> str:
        return (f"FramePoses({list.__repr__(self)}, indices={self.indices}, skipped={self.skipped}, "
                f"warnings={self.warnings})")


def draw_keep_sets(generator: torch.Generator, num_points: int, rate: int = 4) -> tuple[torch.Tensor, torch.Tensor]:
    """The two pooling keep-sets (N // rate,), (N // rate², ), in the order the encoder draws them."""
    first = random_subsample(num_points, rate, generator)
    second = random_subsample(num_points // rate, rate, generator)
    return first, second


def default_keep_sets(num_points: int = NUM_POINTS, rate: int = 4) -> tuple[torch.Tensor, torch.Tensor]:
    """The fixed keep-sets an exported graph stores as its default: the draw of seed 0, frame 0."""
    return draw_keep_sets(frame_generator(0), num_points, rate)


def resolve_intrinsics(K) -> np.ndarray:
    """(3, 3) float64 K from an ``Intrinsics``, a (3, 3) array or a name ("real275", "camera25").

    Raises ValueError for an unknown name, a wrong shape, non-finite entries, a last row other
    than [0, 0, 1] or non-positive focal lengths (a non-invertible K).
    """
    if isinstance(K, str):
        key = K.strip().lower()
        if key not in NAMED_INTRINSICS:
            raise ValueError(f"unknown intrinsics {K!r}; named ones: {', '.join(NAMED_INTRINSICS)}")
        return NAMED_INTRINSICS[key].as_matrix()
    if isinstance(K, Intrinsics):
        K = K.as_matrix()
    try:
        K = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"K must be an Intrinsics, a (3, 3) matrix or a name, got {type(K).__name__}") from None
    if K.shape != (3, 3):
        raise ValueError(f"K must be a (3, 3) matrix, got shape {K.shape}")
    if not np.isfinite(K).all():
        raise ValueError("K contains NaN or inf")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise ValueError(f"K's last row must be [0, 0, 1], got {K[2].tolist()}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(np.linalg.det(K)) < 1e-12:
        raise ValueError(f"K is not invertible / has non-positive focal lengths: fx={K[0, 0]}, fy={K[1, 1]}")
    return K


def _usable_depth(depth: np.ndarray, depth_scale: float, max_depth: float):
    """``depth`` with saturated and out-of-range pixels set to 0 (missing), and the two masks dropped.

    Saturated: the largest value of an integer dtype (a sensor's "too far / no return" code).
    Out of range: beyond ``max_depth`` metres, or (float images) ±inf.
    """
    if np.issubdtype(depth.dtype, np.integer):
        saturated = depth == np.iinfo(depth.dtype).max
        metres = depth.astype(np.float64) / depth_scale
        far = ~saturated & (metres > max_depth)
    else:
        saturated = np.zeros(depth.shape, bool)
        with np.errstate(invalid="ignore"):
            far = np.isinf(depth) | (depth.astype(np.float64) / depth_scale > max_depth)
    if saturated.any() or far.any():
        depth = depth.copy()
        depth[saturated | far] = 0
    return depth, saturated, far


def _valid_pixels(depth: np.ndarray) -> np.ndarray:
    if np.issubdtype(depth.dtype, np.floating):
        return np.isfinite(depth) & (depth > 0)
    return depth > 0


def _dropped_text(saturated: int, far: int, max_depth: float) -> str:
    parts = []
    if saturated:
        parts.append(f"{saturated} saturated")
    if far:
        parts.append(f"{far} out-of-range (> {max_depth:g} m)")
    return " and ".join(parts) + " depth pixels dropped" if parts else ""


def _check_masks(masks, shape: tuple[int, int]) -> np.ndarray:
    masks = np.asarray(masks)
    if masks.ndim != 3 or masks.shape[1:] != shape:
        raise ValueError(f"masks must be (M, {shape[0]}, {shape[1]}) to match the depth image, got {masks.shape}")
    if masks.dtype != bool:
        raise ValueError(f"masks must be bool, got dtype {masks.dtype} (use masks != 0, or instance_ids == id)")
    return masks


def _check_vector(values, count: int, name: str, width: int | None = None) -> np.ndarray:
    shape = (count,) if width is None else (count, width)
    try:
        values = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be numeric, shape {shape}") from None
    if values.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {values.shape}")
    if not np.isfinite(values).all():
        raise ValueError(f"{name} contains NaN or inf")
    return values


def _checked_inputs(depth, K, masks, categories, depth_scale, scores, bboxes):
    """The arguments of :meth:`PoseEstimator.estimate`, checked and converted (ValueError naming the bad one)."""
    depth = check_depth(depth, require_valid=True)
    if not np.isfinite(depth_scale) or depth_scale <= 0:
        raise ValueError(f"depth_scale must be a positive number (depth units per metre), got {depth_scale}")
    K = resolve_intrinsics(K)
    masks = _check_masks(masks, depth.shape)
    count = len(masks)
    category = category_ids(categories, count)
    scores = np.ones(count) if scores is None else _check_vector(scores, count, "scores")
    if bboxes is not None:
        bboxes = _check_vector(bboxes, count, "bboxes", 4).astype(np.int64)
    return depth, K, masks, category, scores, bboxes


def _assemble(outputs, kept, category, scores, skipped: list) -> tuple[list[ObjectPose], list[int]]:
    """One ``ObjectPose`` per network row; a non-finite pose is appended to ``skipped`` instead."""
    rotation, translation, size = outputs
    poses, indices = [], []
    for row, index in enumerate(kept.tolist()):
        r, t, s = (np.asarray(a[row], dtype=np.float64) for a in (rotation, translation, size))
        if not (np.isfinite(r).all() and np.isfinite(t).all() and np.isfinite(s).all()):
            skipped.append(SkippedObject(index, int(category[index]), "the network returned a non-finite pose"))
            continue
        poses.append(ObjectPose(int(category[index]), r, t, s, float(scores[index])))
        indices.append(index)
    return poses, indices


class _TorchBackend:
    def __init__(self, model, device, threads: int | None = None, precision: str = "float32"):
        self.model = model
        self.threads = threads
        self.device = torch.device(device)
        self.precision = check_precision(precision)
        if self.precision == "bf16":
            warn_if_emulated(self.device)
        self.pool_rate = model.config.pool_rate
        self.min_points = model.encoder.min_points()
        self.num_points = None  # any N the model accepts

    def __call__(self, points, category, keep1, keep2):
        with torch_threads(self.threads), torch.inference_mode(), network_products(self.precision, self.model):
            out = self.model(torch.from_numpy(points).to(self.device), torch.from_numpy(category).to(self.device),
                             neighbors={"pool1_keep": keep1, "pool2_keep": keep2})
            return tuple(t.float().cpu().numpy() for t in (out.rotation, out.translation, out.size))


class _OnnxBackend:
    precision = "float32"

    def __init__(self, path, threads: int | None):
        from hspose.extras import require

        onnxruntime = require("onnxruntime", "export", "running an exported ONNX graph")

        options = onnxruntime.SessionOptions()
        if threads is not None:
            options.intra_op_num_threads = int(threads)
            options.inter_op_num_threads = 1
        self.session = onnxruntime.InferenceSession(os.fspath(path), options, providers=["CPUExecutionProvider"])
        meta = self.session.get_modelmeta().custom_metadata_map
        if "hspose" not in meta:
            raise ValueError(f"{path} is not an hspose ONNX export (no 'hspose' metadata)")
        info = json.loads(meta["hspose"])
        self.pool_rate = int(info["pool_rate"])
        self.num_points = int(info["num_points"])
        self.min_points = self.num_points

    def __call__(self, points, category, keep1, keep2):
        return tuple(self.session.run(["rotation", "translation", "size"], {
            "points": points, "category": category, "pool1_keep": keep1.numpy(), "pool2_keep": keep2.numpy()}))


class PoseEstimator:
    """Category-level pose and size of every segmented object of a depth frame."""

    def __init__(self, backend, num_points: int = NUM_POINTS, seed: int = 0, min_points: int = MIN_POINTS,
                 max_depth: float = MAX_DEPTH):
        if backend.num_points is not None and num_points != backend.num_points:
            raise ValueError(f"this backend takes exactly {backend.num_points} points per object, got {num_points}")
        if num_points < backend.min_points:
            raise ValueError(f"num_points={num_points} is below the network's minimum {backend.min_points}")
        if min_points < 1:
            raise ValueError(f"min_points must be >= 1, got {min_points}")
        if not np.isfinite(max_depth) or max_depth <= 0:
            raise ValueError(f"max_depth must be a positive number of metres, got {max_depth}")
        self.max_depth = float(max_depth)
        self.backend = backend
        self.num_points = int(num_points)
        self.seed = int(seed)
        self.min_points = int(min_points)
        self.last_timings: dict[str, float] = {}

    @property
    def precision(self) -> str:
        """``"float32"`` or ``"bf16"``: the precision of the network's learned products (an ONNX graph: float32)."""
        return getattr(self.backend, "precision", "float32")

    @classmethod
    def from_checkpoint(cls, path, device: str | torch.device = "cpu", num_points: int = NUM_POINTS, seed: int = 0,
                        threads: int | None = None, min_points: int = MIN_POINTS,
                        max_depth: float = MAX_DEPTH, *, precision: str = "float32") -> PoseEstimator:
        """An hspose checkpoint, or an official HS-Pose / GPV-Pose ``model.pth`` (converted on load).

        ``threads``: torch's thread count during each forward, the caller's count restored after it
        (:func:`hspose.process.torch_threads`); ``None`` runs with the process's count.
        ``precision``: ``"float32"`` (the default), or ``"bf16"``: the heads' matrix products in
        bfloat16; the encoder, the neighbour search, pooling and pose assembly as in float32
        (:mod:`hspose.precision`); on a device without native bfloat16 products it logs one
        warning and runs, slower than float32.
        """
        from hspose.checkpoint import load_model

        check_precision(precision)  # before the load: a typo costs no checkpoint read
        return cls.from_model(load_model(path, device), device, num_points, seed, min_points, max_depth,
                              threads=threads, precision=precision)

    @classmethod
    def from_model(cls, model, device: str | torch.device = "cpu", num_points: int = NUM_POINTS, seed: int = 0,
                   min_points: int = MIN_POINTS, max_depth: float = MAX_DEPTH, *,
                   threads: int | None = None, precision: str = "float32") -> PoseEstimator:
        """Wrap an in-memory :class:`~hspose.model.hspose.HSPose` (put in eval mode on ``device``).

        ``threads`` and ``precision`` as in :meth:`from_checkpoint`.
        """
        backend = _TorchBackend(model.to(device).eval(), device, threads, precision)
        return cls(backend, num_points, seed, min_points, max_depth)

    @classmethod
    def from_onnx(cls, path, seed: int = 0, threads: int | None = None, min_points: int = MIN_POINTS,
                  max_depth: float = MAX_DEPTH) -> PoseEstimator:
        """An ONNX graph written by ``hspose export`` (run by onnxruntime on CPU).

        ``threads`` sizes this session's own pool (onnxruntime's, not torch's).
        """
        backend = _OnnxBackend(path, threads)
        return cls(backend, backend.num_points, seed, min_points, max_depth)

    def warmup(self, batch_size: int = 2, repeats: int = 2) -> None:
        """Run the network on random clouds so the first real frame does not pay for allocations."""
        rng = np.random.default_rng(0)
        points = (rng.normal(size=(batch_size, self.num_points, 3)) * [0.05, 0.05, 0.05] + [0, 0, 0.7])
        category = np.arange(batch_size, dtype=np.int64) % len(CATEGORY_NAMES)
        for _ in range(repeats):
            keep1, keep2 = draw_keep_sets(frame_generator(self.seed), self.num_points, self.backend.pool_rate)
            self.backend(points.astype(np.float32), category, keep1, keep2)

    def estimate(self, depth, K, masks, categories, depth_scale: float = 1000.0, scores=None, bboxes=None, *,
                 frame_index: int = 0) -> FramePoses:
        """Poses of the objects of one frame.

        Args:
            depth: (H, W) integer or float depth in units of 1/``depth_scale`` m (mm by default; pass
                ``depth_scale=1`` for metres); zero, negative and NaN pixels are missing depth.
            K: (3, 3) intrinsics, an :class:`~hspose.geometry.camera.Intrinsics`, or "real275" / "camera25".
            masks: (M, H, W) bool instance masks.
            categories: M names ("mug") or 0-based ids.
            scores: (M,) detection scores (copied to the poses; 1.0 when omitted).
            bboxes: (M, 4) y1, x1, y2, x2 detection boxes for the crop window (from the masks when omitted).
            frame_index: mixes into the seed, as frame ``frame_index`` of an evaluation run.
        Returns:
            :class:`FramePoses`, one ``ObjectPose`` per object with at least ``min_points`` valid
            depth pixels inside its mask; the others are in ``.skipped`` with the reason. Saturated
            pixels (the dtype's largest value) and depth beyond ``max_depth`` metres are dropped
            first, counted in the skip reason or in ``.warnings``. No objects → empty.
        """
        start = time.perf_counter()
        depth, K, masks, category, scores, bboxes = _checked_inputs(depth, K, masks, categories, depth_scale,
                                                                    scores, bboxes)
        depth, saturated, far = _usable_depth(depth, float(depth_scale), self.max_depth)
        candidates, skipped, warnings = self._screen(masks, category, _valid_pixels(depth), saturated, far)
        rng = np.random.default_rng([self.seed, int(frame_index)])
        chosen = np.asarray(candidates, dtype=np.int64)
        # The crop stage still refuses a crop with fewer than 2 points (the official minimum), which a
        # sparse mask can reach after resampling even with enough pixels in the image.
        points, kept, skipped_raw = frame_object_points(depth, K, masks[chosen], None if bboxes is None else
                                                        bboxes[chosen], self.num_points, rng, min_points=2,
                                                        depth_scale=float(depth_scale))
        kept = chosen[kept]
        skipped += [SkippedObject(int(chosen[i]), int(category[chosen[i]]), reason) for i, reason in skipped_raw]
        for message in warnings:
            log.warning("%s", message)
        timings = {"preprocess": time.perf_counter() - start, "network": 0.0, "assembly": 0.0}
        poses, indices = [], []
        if len(kept):
            tic = time.perf_counter()
            keep1, keep2 = draw_keep_sets(frame_generator(self.seed, frame_index), self.num_points,
                                          self.backend.pool_rate)
            outputs = self.backend(np.ascontiguousarray(points, dtype=np.float32), category[kept], keep1, keep2)
            timings["network"] = time.perf_counter() - tic
            tic = time.perf_counter()
            poses, indices = _assemble(outputs, kept, category, scores, skipped)
            timings["assembly"] = time.perf_counter() - tic
        skipped.sort(key=lambda s: s.index)
        self.last_timings = timings
        for item in skipped:
            log.info("object %d (%s) skipped: %s", item.index, CATEGORY_NAMES[item.category], item.reason)
        return FramePoses(poses, indices, skipped, warnings)

    def _screen(self, masks, category, valid, saturated, far):
        """The objects with at least ``min_points`` valid depth pixels in their masks; the others skipped.

        Returns (candidate mask indices, skipped objects, warnings about dropped depth inside kept masks).
        """
        skipped, warnings, candidates = [], [], []
        for index in range(len(masks)):
            pixels = int(np.count_nonzero(masks[index]))
            if pixels == 0:
                skipped.append(SkippedObject(index, int(category[index]), "empty mask"))
                continue
            with_depth = int(np.count_nonzero(valid & masks[index]))
            dropped = _dropped_text(int(np.count_nonzero(saturated & masks[index])),
                                    int(np.count_nonzero(far & masks[index])), self.max_depth)
            if with_depth < self.min_points:
                reason = (f"too few points with depth: {with_depth} of the mask's {pixels} pixels have valid "
                          f"depth, need at least {self.min_points}")
                reason += f" ({dropped})" if dropped else ""
                skipped.append(SkippedObject(index, int(category[index]), reason))
                continue
            if dropped:
                warnings.append(f"object {index} ({CATEGORY_NAMES[category[index]]}): {dropped} inside its mask")
            candidates.append(index)
        return candidates, skipped, warnings
