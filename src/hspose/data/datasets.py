"""Training and evaluation datasets over the preprocessed NOCS layout (nocs.md §1.1).

Training samples follow network.md §3.2. Every sample is a pure function of (dataset seed, index):
``index`` encodes an item of the honest (frame, instance) index and a draw number,
``item = index % len(dataset)``, ``draw = index // len(dataset)``, and all randomness comes from
``np.random.default_rng([seed, item, draw])``. Samplers (``MixedSourceSampler``) emit such
indices, so training resumes exactly with any number of workers.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from hspose.categories import mean_size_table, symmetry_flags
from hspose.data.camera import Intrinsics, backproject, intrinsics_for, load_depth
from hspose.data.nocs import (
    mug_handle_lookup,
    read_detections,
    read_label,
    read_list,
    read_mask,
    read_model_points,
    read_mug_handle,
)
from hspose.data.preprocess import (
    NUM_POINTS,
    crop_points,
    dzi_crop,
    frame_object_points,
    sample_points,
    square_window,
    window_crop,
)
from hspose.fileio import atomic_write_bytes
from hspose.structures import PoseSample

__all__ = [
    "PoseDataset",
    "MixedDataset",
    "MixedSourceSampler",
    "EvalDataset",
    "EvalFrame",
    "synthetic_dataset",
    "MODEL_PICKLES",
    "LIST_FILES",
    "CAMERA_DEPTHS",
    "depth_image_path",
]

log = logging.getLogger(__name__)

# (source, split) → model-point pickle and list file, as SPD's preprocessing names them.
MODEL_PICKLES = {
    ("CAMERA", "train"): "camera_train.pkl",
    ("CAMERA", "val"): "camera_val.pkl",
    ("Real", "train"): "real_train.pkl",
    ("Real", "test"): "real_test.pkl",
}
LIST_FILES = {
    ("CAMERA", "train"): "train_list.txt",
    ("CAMERA", "val"): "val_list.txt",
    ("Real", "train"): "train_list.txt",
    ("Real", "test"): "test_list.txt",
}
MUG_CLASS_ID = 6


CAMERA_DEPTHS = ("plain", "composed")
INDEX_CACHE_DIR = ".hspose_index"  # under the dataset root; safe to delete


def _check_camera_depth(camera_depth: str) -> str:
    if camera_depth not in CAMERA_DEPTHS:
        raise ValueError(f"camera_depth must be one of {CAMERA_DEPTHS}, got {camera_depth!r}")
    return camera_depth


def depth_image_path(root: Path, source: str, rel: str, camera_depth: str = "plain") -> Path:
    """The depth PNG of frame ``rel`` (e.g. ``train/00000/0000``).

    ``camera_depth="composed"`` reads CAMERA frames from the 2021 composed depth (synthetic objects
    over the real background, unpacked as ``ROOT/camera_full_depths/<split>/<folder>/<frame>_composed.png``)
    instead of the foreground-only ``_depth.png``; HS-Pose itself uses the plain one (it back-projects
    inside masks only), the composed one gives spilled detection masks background depth as in Real.
    """
    if _check_camera_depth(camera_depth) == "composed" and source == "CAMERA":
        path = root / "camera_full_depths" / f"{rel}_composed.png"
        if not path.is_file():
            raise FileNotFoundError(f"composed CAMERA depth not found: {path} (unpack camera_composed_depth.zip "
                                    f"as {root / 'camera_full_depths'}, or use camera_depth='plain')")
        return path
    return root / source / f"{rel}_depth.png"


def _check_source(source: str, split: str) -> None:
    if (source, split) not in MODEL_PICKLES:
        raise ValueError(
            f"unknown source/split {source}/{split}; known: "
            + ", ".join(f"{a}/{b}" for a, b in MODEL_PICKLES)
        )


def _check_root(root: Path, source: str) -> None:
    if not root.is_dir():
        raise FileNotFoundError(f"dataset root not found: {root}")
    if not (root / source).is_dir():
        raise FileNotFoundError(
            f"{root} does not look like a NOCS root: no {source}/ folder "
            f"(expected {source}/, obj_models/; run 'hspose prepare --root {root}')"
        )


class PoseDataset(Dataset):
    """Training samples of one NOCS source (``"Real"`` or ``"CAMERA"``; the synthetic set is ``"Real"``).

    Args:
        root: dataset root holding ``CAMERA/``, ``Real/``, ``obj_models/``.
        source, split: e.g. ("Real", "train"), ("CAMERA", "train").
        num_points: N, points per sample (1028).
        seed: dataset seed.
        min_points: a crop with fewer valid points is redrawn (deterministically, at most
            ``max_attempts`` times), then the plain window is used, then the full-resolution
            mask; an instance whose full-resolution mask has fewer is excluded from the index.
        mean_size_source: "real" (REAL275, CAMERA+Real) or "camera" (CAMERA-only) mean-size table;
            default "real".
        handle_visibility: "auto" (label key, else ``Real/train/mug_handle.pkl``, else visible),
            "file" (the hand-labelled file first) or "visible".
        intrinsics: default ``intrinsics_for(root, source)``.
        camera_depth: "plain" or "composed" CAMERA depth (:func:`depth_image_path`).
        index_cache: keep the (frame, instance) index in ``ROOT/.hspose_index/`` under a fingerprint
            of the list, the labels' sizes and times, the model file and the options. Measured on a
            16k-frame list: 10 µs instead of 166 µs per listed frame (CAMERA train lists 275k).
    """

    def __init__(
        self,
        root,
        source: str = "Real",
        split: str = "train",
        *,
        num_points: int = NUM_POINTS,
        seed: int = 0,
        min_points: int = 50,
        mean_size_source: str = "real",
        handle_visibility: str = "auto",
        intrinsics: Intrinsics | None = None,
        mask_noise_p: float = 0.5,
        depth_scale: float = 1000.0,
        dzi: bool = True,
        max_attempts: int = 8,
        list_file=None,
        camera_depth: str = "plain",
        index_cache: bool = True,
    ):
        self.root = Path(root)
        _check_source(source, split)
        self.camera_depth = _check_camera_depth(camera_depth)
        _check_root(self.root, source)
        if handle_visibility not in ("auto", "file", "visible"):
            raise ValueError(f"handle_visibility must be auto/file/visible, got {handle_visibility!r}")
        self.source, self.split = source, split
        self.num_points, self.seed, self.min_points = int(num_points), int(seed), int(min_points)
        self.depth_scale = float(depth_scale)  # depth units per metre (NOCS PNGs: mm)
        self.mask_noise_p, self.dzi, self.max_attempts = float(mask_noise_p), bool(dzi), int(max_attempts)
        self.intrinsics = intrinsics or intrinsics_for(self.root, source)
        self.mean_sizes = mean_size_table(mean_size_source)
        self.models = read_model_points(self.root / "obj_models" / MODEL_PICKLES[(source, split)])
        list_path = Path(list_file) if list_file else self.root / source / LIST_FILES[(source, split)]
        self.frames = read_list(list_path)
        handle_table = None
        handle_path = self.root / "Real" / "train" / "mug_handle.pkl"
        if source == "Real" and split == "train" and handle_visibility != "visible" and handle_path.is_file():
            handle_table = read_mug_handle(handle_path)
        self.excluded: list[tuple[str, int, str]] = []  # (frame, instance id, reason)
        handle_file = handle_path if handle_table is not None else None
        cache = self._index_cache_path(list_path, handle_visibility, handle_file) if index_cache else None
        if cache is None or not self._load_index(cache):
            self._build_index(handle_visibility, handle_table)
            if cache is not None:
                self._save_index(cache)
        self._report_index()

    def _build_index(self, handle_mode: str, handle_table) -> None:
        self.excluded = []
        rows = {
            k: []
            for k in (
                "frame",
                "instance_id",
                "class_id",
                "bbox",
                "rotation",
                "translation",
                "scale",
                "model",
                "handle",
            )
        }
        self.model_names = sorted(self.models)
        model_index = {name: i for i, name in enumerate(self.model_names)}
        for f, rel in enumerate(self.frames):
            label_path = self.root / self.source / f"{rel}_label.pkl"
            label = read_label(label_path)
            counts = label.get("depth_pixels")
            label_hv = label.get("handle_visibility")
            for i in range(len(label["class_ids"])):
                inst = int(label["instance_ids"][i])
                name = label["model_list"][i]
                if name not in model_index:
                    self.excluded.append(
                        (rel, inst, f"model {name!r} not in {MODEL_PICKLES[(self.source, self.split)]}")
                    )
                    continue
                if counts is not None and int(np.asarray(counts).reshape(-1)[i]) < self.min_points:
                    self.excluded.append(
                        (
                            rel,
                            inst,
                            f"{int(np.asarray(counts).reshape(-1)[i])} pixels with depth < {self.min_points}",
                        )
                    )
                    continue
                handle = 1
                if int(label["class_ids"][i]) == MUG_CLASS_ID and handle_mode != "visible":
                    from_label = None if label_hv is None else int(np.asarray(label_hv).reshape(-1)[i])
                    scene, _, frame = rel.rpartition("/")
                    from_file = (
                        None
                        if handle_table is None
                        else mug_handle_lookup(handle_table, scene.split("/")[-1], frame)
                    )
                    order = (from_file, from_label) if handle_mode == "file" else (from_label, from_file)
                    handle = next((h for h in order if h is not None), 1)
                rows["frame"].append(f)
                rows["instance_id"].append(inst)
                rows["class_id"].append(int(label["class_ids"][i]))
                rows["bbox"].append(label["bboxes"][i])
                rows["rotation"].append(label["rotations"][i])
                rows["translation"].append(label["translations"][i])
                rows["scale"].append(label["scales"][i])
                rows["model"].append(model_index[name])
                rows["handle"].append(handle)
        n = len(rows["frame"])
        self._frame = np.asarray(rows["frame"], dtype=np.int64)
        self._instance_id = np.asarray(rows["instance_id"], dtype=np.int64)
        self._category = np.asarray(rows["class_id"], dtype=np.int64) - 1
        self._bbox = np.asarray(rows["bbox"], dtype=np.int64).reshape(n, 4)
        self._rotation = np.asarray(rows["rotation"], dtype=np.float32).reshape(n, 3, 3)
        self._translation = np.asarray(rows["translation"], dtype=np.float32).reshape(n, 3)
        self._scale = np.asarray(rows["scale"], dtype=np.float32).reshape(n)
        self._model = np.asarray(rows["model"], dtype=np.int64)
        self._handle = np.asarray(rows["handle"], dtype=np.int64)

    # The index of CAMERA train reads 275k label pickles (~45 s here at the measured 166 µs per
    # frame, far more on a network file system); it is cached next to the data under a fingerprint of everything it
    # depends on, so a changed label, list, model file or option never reads a stale one.
    _INDEX_ARRAYS = ("_frame", "_instance_id", "_category", "_bbox", "_rotation", "_translation", "_scale",
                     "_model", "_handle")
    _INDEX_VERSION = 1

    def _index_cache_path(self, list_path: Path, handle_mode: str, handle_file: Path | None) -> Path:
        digest = hashlib.sha256()

        def stamp(path: Path) -> list:
            stat = path.stat()
            return [stat.st_size, stat.st_mtime_ns]

        header = {"version": self._INDEX_VERSION, "source": self.source, "split": self.split,
                  "min_points": self.min_points, "handle_mode": handle_mode,
                  "handle_table": stamp(handle_file) if handle_file is not None else None,
                  "models": stamp(self.root / "obj_models" / MODEL_PICKLES[(self.source, self.split)]),
                  "list": hashlib.sha256(list_path.read_bytes()).hexdigest()}
        digest.update(json.dumps(header, sort_keys=True).encode())
        for rel in self.frames:
            label_path = self.root / self.source / f"{rel}_label.pkl"
            try:
                digest.update(f"{rel}:{stamp(label_path)}\n".encode())
            except FileNotFoundError:
                raise FileNotFoundError(f"label not found: {label_path} (run hspose prepare)") from None
        name = f"{self.source}_{self.split}_{list_path.stem}_{digest.hexdigest()[:20]}.npz"
        return self.root / INDEX_CACHE_DIR / name

    def _load_index(self, path: Path) -> bool:
        if not path.is_file():
            return False
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {key: data[key] for key in (*self._INDEX_ARRAYS, "model_names", "excluded")}
        except Exception as error:  # a corrupt cache is rebuilt, never trusted
            log.warning("ignoring unreadable index cache %s (%s)", path, error)
            return False
        model_names = [str(name) for name in arrays["model_names"]]
        if model_names != sorted(self.models):
            return False
        for key in self._INDEX_ARRAYS:
            setattr(self, key, arrays[key])
        self.model_names = model_names
        self.excluded = [tuple(row) for row in json.loads(str(arrays["excluded"]))]
        log.info("%s/%s: index loaded from %s", self.source, self.split, path)
        return True

    def _save_index(self, path: Path) -> None:
        buffer = io.BytesIO()
        np.savez(buffer, **{key: getattr(self, key) for key in self._INDEX_ARRAYS},
                 model_names=np.asarray(self.model_names, dtype=str), excluded=np.asarray(json.dumps(self.excluded)))
        try:
            path.parent.mkdir(exist_ok=True)
            for old in path.parent.glob(f"{path.name.rsplit('_', 1)[0]}_*.npz"):
                if old != path:
                    old.unlink(missing_ok=True)  # superseded fingerprints of this split and list
            atomic_write_bytes(path, buffer.getvalue())
        except OSError as error:  # a read-only dataset still trains, it just indexes every time
            log.warning("could not write the index cache %s (%s)", path, error)

    def _report_index(self) -> None:
        if self.excluded:
            log.info(
                "%s/%s: %d instances excluded from the index", self.source, self.split, len(self.excluded)
            )
        if len(self._frame) == 0:
            raise ValueError(
                f"{self.root / self.source}: no usable instance in {len(self.frames)} listed frames"
            )

    def __len__(self) -> int:
        return len(self._frame)

    @property
    def categories(self) -> np.ndarray:
        """(len,) 0-based category of every item."""
        return self._category

    def item_name(self, item: int) -> str:
        return f"{self.source}/{self.frames[self._frame[item]]} instance {self._instance_id[item]}"

    def __getitem__(self, index: int) -> PoseSample:
        index = int(index)
        if index < 0:
            raise IndexError(index)
        return self.sample(index % len(self), index // len(self))

    def _points(self, item: int, rng: np.random.Generator) -> np.ndarray:
        rel = self.frames[self._frame[item]]
        prefix = self.root / self.source / rel
        depth = load_depth(depth_image_path(self.root, self.source, rel, self.camera_depth))
        mask = read_mask(f"{prefix}_mask.png") == self._instance_id[item]
        if mask.shape != depth.shape:
            raise ValueError(f"{prefix}_mask.png: shape {mask.shape} differs from its depth {depth.shape}")
        height, width = depth.shape
        window = square_window(self._bbox[item], height, width)
        noise = self.mask_noise_p
        for _ in range(self.max_attempts if self.dzi else 0):
            crop = dzi_crop(window, rng, height, width)
            points = crop_points(
                depth, mask, self.intrinsics, crop, rng=rng, mask_noise_p=noise, depth_scale=self.depth_scale
            )
            if len(points) >= self.min_points:
                return points
        points = crop_points(
            depth, mask, self.intrinsics, window_crop(window, height, width), depth_scale=self.depth_scale
        )
        if len(points) >= self.min_points:
            return points
        points = backproject(depth.astype(np.float32) / self.depth_scale, self.intrinsics, mask)
        if len(points) < self.min_points:
            raise ValueError(
                f"{prefix}_mask.png: instance {self._instance_id[item]} has {len(points)} pixels "
                f"with depth (< {self.min_points}); the label does not match the images"
            )
        return points

    def sample(self, item: int, draw: int = 0) -> PoseSample:
        """Item ``item`` of the index, randomness ``default_rng([seed, item, draw])``."""
        rng = np.random.default_rng([self.seed, int(item), int(draw)])
        points = sample_points(self._points(item, rng), self.num_points, rng)
        category = int(self._category[item])
        scale = float(self._scale[item])
        model = self.models[self.model_names[self._model[item]]].astype(np.float32)
        size = (model.max(axis=0) - model.min(axis=0)) * scale
        return PoseSample(
            points=torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32)),
            category=torch.tensor(category, dtype=torch.int64),
            rotation=torch.from_numpy(self._rotation[item].copy()),
            translation=torch.from_numpy(self._translation[item].copy()),
            size=torch.from_numpy(size.astype(np.float32)),
            mean_size=torch.from_numpy(self.mean_sizes[category].copy()),
            symmetry=torch.from_numpy(symmetry_flags(category, bool(self._handle[item]))),
            model_points=torch.from_numpy((model * scale).astype(np.float32)),
        )


def synthetic_dataset(root, split: str = "train", **kwargs) -> PoseDataset:
    """The synthetic set written by ``hspose synth``: the REAL275 layout, ``intrinsics.json`` intrinsics."""
    return PoseDataset(root, "Real", split, **kwargs)


class MixedDataset(Dataset):
    """Concatenation of datasets; global item = offset of its source + local item (same index rule)."""

    def __init__(self, datasets: Sequence[PoseDataset]):
        if not datasets:
            raise ValueError("MixedDataset needs at least one dataset")
        self.datasets = list(datasets)
        self.sizes = [len(d) for d in self.datasets]
        self.offsets = np.cumsum([0] + self.sizes)

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def __getitem__(self, index: int) -> PoseSample:
        index = int(index)
        item, draw = index % len(self), index // len(self)
        source = int(np.searchsorted(self.offsets, item, side="right") - 1)
        return self.datasets[source].sample(item - int(self.offsets[source]), draw)


class MixedSourceSampler(Sampler[int]):
    """Seeded sampler over sources with fixed probabilities (CAMERA+Real: sizes (Lc, Lr), 0.75/0.25).

    Position p draws from ``default_rng([seed, p])`` a source by probability and a uniform item of
    that source's (frame, instance) index, and yields ``global_item + total · p`` (see module doc),
    so every position gets fresh augmentation randomness. ``start`` resumes at a position.
    """

    def __init__(
        self,
        sizes: Sequence[int],
        probabilities: Sequence[float] = (0.75, 0.25),
        *,
        num_samples: int,
        seed: int = 0,
        start: int = 0,
    ):
        sizes = [int(s) for s in sizes]
        probabilities = np.asarray(probabilities, dtype=np.float64)
        if len(sizes) != len(probabilities) or not sizes:
            raise ValueError(f"{len(sizes)} sizes but {len(probabilities)} probabilities")
        if (probabilities < 0).any() or probabilities.sum() <= 0:
            raise ValueError(f"probabilities must be non-negative with a positive sum, got {probabilities}")
        for size, prob in zip(sizes, probabilities):
            if prob > 0 and size <= 0:
                raise ValueError("a source with positive probability has no items")
        if not 0 <= start <= num_samples:
            raise ValueError(f"start {start} outside 0..{num_samples}")
        self.sizes, self.seed, self.num_samples, self.start = sizes, int(seed), int(num_samples), int(start)
        self.cumulative = np.cumsum(probabilities / probabilities.sum())
        self.offsets = np.cumsum([0] + sizes)
        self.total = int(self.offsets[-1])

    def __len__(self) -> int:
        return self.num_samples - self.start

    def index_at(self, position: int) -> int:
        rng = np.random.default_rng([self.seed, int(position)])
        source = min(int(np.searchsorted(self.cumulative, rng.random(), side="right")), len(self.sizes) - 1)
        item = int(self.offsets[source]) + int(rng.integers(self.sizes[source]))
        return item + self.total * int(position)

    def __iter__(self) -> Iterator[int]:
        for position in range(self.start, self.num_samples):
            yield self.index_at(position)


class EvalFrame(NamedTuple):
    """All detections of one evaluation frame. Detection arrays cover all K detections; ``points``,
    ``category``, ``mean_size`` and ``symmetry`` only the K' kept ones (``kept`` indexes them)."""

    frame: str  # list entry, e.g. "test/scene_1/0000"
    points: torch.Tensor  # (K', N, 3) float32 camera frame
    category: torch.Tensor  # (K',) int64 0-based (from the predicted class)
    mean_size: torch.Tensor  # (K', 3)
    symmetry: torch.Tensor  # (K', 4) mug always handle-visible [0, 1, 0, 0] (official)
    kept: np.ndarray  # (K',) indices into the detections
    pred_class_ids: np.ndarray  # (K,) 1-based
    pred_scores: np.ndarray  # (K,)
    pred_bboxes: np.ndarray  # (K, 4) y1x1y2x2
    gt_class_ids: np.ndarray  # (G,) 1-based
    gt_RTs: np.ndarray  # (G, 4, 4) sRT
    gt_scales: np.ndarray  # (G, 3) NOCS-normalised extents
    gt_handle_visibility: np.ndarray  # (G,)
    skipped: list  # [(detection index, reason)]


class EvalDataset(Dataset):
    """Evaluation frames of ``split`` ("real_test" = Real/test, "camera_val" = CAMERA/val).

    Detections come from ``detections_dir`` (DualPoseNet's pickles:
    ``REAL275/results_test_<scene>_<frame>.pkl``,
    ``CAMERA25/results_val_<folder>_<frame>.pkl``; the folder itself may be given) or, with
    ``use_gt_masks=True``, from the GT instance masks (score 1). GT fields come from the detection
    file when it has them, else from ``_label.pkl``. A detection whose crop has fewer than
    ``min_points`` valid pixels is reported in ``skipped``; the frame is always returned.
    Frame i's randomness is ``default_rng([seed, i])``.
    """

    SPLITS = {"real_test": ("Real", "test", "REAL275"), "camera_val": ("CAMERA", "val", "CAMERA25")}

    def __init__(
        self,
        root,
        split: str = "real_test",
        detections_dir=None,
        use_gt_masks: bool = False,
        *,
        num_points: int = NUM_POINTS,
        seed: int = 0,
        min_points: int = 2,
        depth_scale: float = 1000.0,
        intrinsics: Intrinsics | None = None,
        mean_size_source: str = "real",
        list_file=None,
        outlier_ratio: float = 0.0,
        camera_depth: str = "plain",
    ):
        if split not in self.SPLITS:
            raise ValueError(f"split must be one of {sorted(self.SPLITS)}, got {split!r}")
        if (detections_dir is None) == (not use_gt_masks):
            raise ValueError("give exactly one of detections_dir=... or use_gt_masks=True")
        self.root = Path(root)
        self.source, self.subset, self.benchmark = self.SPLITS[split]
        _check_root(self.root, self.source)
        self.camera_depth = _check_camera_depth(camera_depth)
        self.use_gt_masks = use_gt_masks
        self.detections_dir = None
        if detections_dir is not None:
            det = Path(detections_dir)
            self.detections_dir = det / self.benchmark if (det / self.benchmark).is_dir() else det
            if not self.detections_dir.is_dir():
                raise FileNotFoundError(f"detections folder not found: {self.detections_dir}")
        self.num_points, self.seed, self.min_points = int(num_points), int(seed), int(min_points)
        self.depth_scale = float(depth_scale)  # depth units per metre (NOCS PNGs: mm)
        if not 0.0 <= outlier_ratio < 1.0:
            raise ValueError(f"outlier_ratio must be in [0, 1), got {outlier_ratio}")
        self.outlier_ratio = float(outlier_ratio)  # background share of every cloud (noise study)
        self.intrinsics = intrinsics or intrinsics_for(self.root, self.source)
        self.mean_sizes = mean_size_table(mean_size_source)
        list_path = (
            Path(list_file) if list_file else self.root / self.source / LIST_FILES[(self.source, self.subset)]
        )
        self.frames = read_list(list_path)

    def __len__(self) -> int:
        return len(self.frames)

    def detection_path(self, rel: str) -> Path:
        parts = rel.split("/")
        return self.detections_dir / f"results_{self.subset}_{parts[-2]}_{parts[-1]}.pkl"

    def __getitem__(self, index: int) -> EvalFrame:
        rel = self.frames[int(index)]
        prefix = self.root / self.source / rel
        rng = np.random.default_rng([self.seed, int(index)])
        depth = load_depth(depth_image_path(self.root, self.source, rel, self.camera_depth))
        label = None
        if self.use_gt_masks:
            label = read_label(f"{prefix}_label.pkl")
            ids = read_mask(f"{prefix}_mask.png")
            masks = ids[None] == label["instance_ids"].astype(np.uint8)[:, None, None]
            pred_class_ids = label["class_ids"]
            pred_scores = np.ones(len(pred_class_ids), dtype=np.float32)
            pred_bboxes = label["bboxes"]
            gt_source = {}
        else:
            gt_source = read_detections(self.detection_path(rel))
            masks = gt_source["pred_masks"]
            pred_class_ids, pred_scores = gt_source["pred_class_ids"], gt_source["pred_scores"]
            pred_bboxes = gt_source["pred_bboxes"]
            if masks.shape[1:] != depth.shape:
                raise ValueError(
                    f"{self.detection_path(rel)}: masks {masks.shape[1:]} differ from the depth "
                    f"image {depth.shape}"
                )
        points, kept, skipped = frame_object_points(
            depth,
            self.intrinsics,
            masks,
            pred_bboxes,
            self.num_points,
            rng,
            min_points=self.min_points,
            depth_scale=self.depth_scale,
            outlier_ratio=self.outlier_ratio,
        )
        if "gt_RTs" in gt_source and "gt_class_ids" in gt_source:
            gt = gt_source
            gt_handle = gt.get("gt_handle_visibility", np.ones(len(gt["gt_class_ids"]), dtype=np.int64))
            gt_scales = gt.get("gt_scales")
            if gt_scales is None:
                raise ValueError(f"{self.detection_path(rel)}: has gt_RTs but no gt_scales")
            gt_fields = (gt["gt_class_ids"], gt["gt_RTs"], gt_scales, gt_handle)
        else:
            label = label if label is not None else read_label(f"{prefix}_label.pkl")
            for key in ("poses", "size"):
                if key not in label:
                    raise ValueError(f"{prefix}_label.pkl: test label lacks {key!r} (prepare the test split)")
            hv = label.get("handle_visibility", np.ones(len(label["class_ids"])))
            gt_fields = (
                label["class_ids"],
                np.asarray(label["poses"], dtype=np.float64),
                np.asarray(label["size"], dtype=np.float64),
                np.asarray(hv, dtype=np.int64).reshape(-1),
            )
        category = np.asarray(pred_class_ids, dtype=np.int64)[kept] - 1
        symmetry = np.stack([symmetry_flags(int(c)) for c in category]) if len(category) else np.zeros((0, 4))
        return EvalFrame(
            frame=rel,
            points=torch.from_numpy(points),
            category=torch.from_numpy(category),
            mean_size=torch.from_numpy(self.mean_sizes[category].reshape(-1, 3)),
            symmetry=torch.from_numpy(symmetry.astype(np.float32)),
            kept=kept,
            pred_class_ids=np.asarray(pred_class_ids, dtype=np.int64),
            pred_scores=np.asarray(pred_scores, dtype=np.float32),
            pred_bboxes=np.asarray(pred_bboxes, dtype=np.int64),
            gt_class_ids=np.asarray(gt_fields[0], dtype=np.int64),
            gt_RTs=np.asarray(gt_fields[1], dtype=np.float64),
            gt_scales=np.asarray(gt_fields[2], dtype=np.float64),
            gt_handle_visibility=np.asarray(gt_fields[3], dtype=np.int64),
            skipped=skipped,
        )
