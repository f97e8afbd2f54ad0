"""Training datasets over the preprocessed NOCS layout (docs/design.md §10.1), and the index rule.

Training samples follow docs/design.md §3.2. Every sample is a pure function of (dataset seed, index):
``index`` encodes an item of the honest (frame, instance) index and a draw number,
``item = index % len(dataset)``, ``draw = index // len(dataset)``, and all randomness comes from
``np.random.default_rng([seed, item, draw])``. Samplers (:mod:`hspose.data.samplers`) emit such
indices, so training resumes exactly with any number of workers.

The modules beside this one: :mod:`~hspose.data.layout` (file names), :mod:`~hspose.data.index`
(the instance index and its cache), :mod:`~hspose.data.samplers`, :mod:`~hspose.data.eval_frames`
(the evaluation frames). Their public names are re-exported here, where callers have always
imported them.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from hspose.categories import mean_size_table, symmetry_flags
from hspose.data.camera import Intrinsics, backproject, intrinsics_for, load_depth
from hspose.data.eval_frames import EvalDataset, EvalFrame
from hspose.data.index import HANDLE_MODES, InstanceIndex, load_index
from hspose.data.layout import (
    CAMERA_DEPTHS,
    INDEX_CACHE_DIR,
    LIST_FILES,
    MASK,
    MODEL_PICKLES,
    check_camera_depth,
    check_root,
    check_source,
    depth_image_path,
    frame_file,
    list_path,
    model_pickle_path,
    mug_handle_path,
)
from hspose.data.nocs import read_list, read_mask, read_model_points, read_mug_handle
from hspose.data.preprocess import NUM_POINTS, crop_points, dzi_crop, sample_points, square_window, window_crop
from hspose.data.samplers import MixedSourceSampler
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
    "INDEX_CACHE_DIR",
    "depth_image_path",
]

log = logging.getLogger(__name__)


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
        camera_depth: "plain" or "composed" CAMERA depth (:func:`hspose.data.layout.depth_image_path`).
        index_cache: keep the (frame, instance) index in ``ROOT/.hspose_index/`` under a fingerprint
            of the list, the labels' sizes and times, the model file and the options
            (:mod:`hspose.data.index`). Measured on a 16k-frame list: 10 µs instead of 166 µs per
            listed frame (CAMERA train lists 275k).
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
        check_source(source, split)
        self.camera_depth = check_camera_depth(camera_depth)
        check_root(self.root, source)
        if handle_visibility not in HANDLE_MODES:
            raise ValueError(f"handle_visibility must be auto/file/visible, got {handle_visibility!r}")
        self.source, self.split = source, split
        self.num_points, self.seed, self.min_points = int(num_points), int(seed), int(min_points)
        self.depth_scale = float(depth_scale)  # depth units per metre (NOCS PNGs: mm)
        self.mask_noise_p, self.dzi, self.max_attempts = float(mask_noise_p), bool(dzi), int(max_attempts)
        self.intrinsics = intrinsics or intrinsics_for(self.root, source)
        self.mean_sizes = mean_size_table(mean_size_source)
        self.models = read_model_points(model_pickle_path(self.root, source, split))
        listed = Path(list_file) if list_file else list_path(self.root, source, split)
        self.frames = read_list(listed)
        handle_file = mug_handle_path(self.root)
        use_file = source == "Real" and split == "train" and handle_visibility != "visible" and handle_file.is_file()
        self.index: InstanceIndex = load_index(
            self.root, source, split, listed, self.frames, self.models, min_points=self.min_points,
            handle_mode=handle_visibility, handle_table=read_mug_handle(handle_file) if use_file else None,
            handle_file=handle_file if use_file else None, cache=index_cache,
        )
        if self.index.excluded:
            frames_out = sum(1 for _, instance, _ in self.index.excluded if instance == -1)
            whole = f", {frames_out} whole frames refused" if frames_out else ""
            log.info("%s/%s: %d instances excluded from the index%s", source, split,
                     len(self.index.excluded) - frames_out, whole)
        if len(self.index) == 0:
            refused = [reason for _, instance, reason in self.index.excluded if instance == -1]
            why = f" ({len(refused)} frames refused; the first: {refused[0]})" if refused else ""
            raise ValueError(f"{self.root / source}: no usable instance in {len(self.frames)} listed frames{why}")

    @property
    def excluded(self) -> list[tuple[str, int, str]]:
        """(frame, instance id, reason) of every listed instance left out of the index."""
        return self.index.excluded

    @property
    def model_names(self) -> list[str]:
        return self.index.model_names

    def __len__(self) -> int:
        return len(self.index)

    @property
    def categories(self) -> np.ndarray:
        """(len,) 0-based category of every item."""
        return self.index.category

    def item_name(self, item: int) -> str:
        return f"{self.source}/{self.frames[self.index.frame[item]]} instance {self.index.instance_id[item]}"

    def __getitem__(self, index: int) -> PoseSample:
        index = int(index)
        if index < 0:
            raise IndexError(index)
        return self.sample(index % len(self), index // len(self))

    def _points(self, item: int, rng: np.random.Generator) -> np.ndarray:
        rel = self.frames[self.index.frame[item]]
        mask_path = frame_file(self.root, self.source, rel, MASK)
        depth = load_depth(depth_image_path(self.root, self.source, rel, self.camera_depth))
        mask = read_mask(mask_path) == self.index.instance_id[item]
        if mask.shape != depth.shape:
            raise ValueError(f"{mask_path}: shape {mask.shape} differs from its depth {depth.shape}")
        height, width = depth.shape
        window = square_window(self.index.bbox[item], height, width)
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
                f"{mask_path}: instance {self.index.instance_id[item]} has {len(points)} pixels "
                f"with depth (< {self.min_points}); the label does not match the images"
            )
        return points

    def sample(self, item: int, draw: int = 0) -> PoseSample:
        """Item ``item`` of the index, randomness ``default_rng([seed, item, draw])``."""
        rng = np.random.default_rng([self.seed, int(item), int(draw)])
        points = sample_points(self._points(item, rng), self.num_points, rng)
        category = int(self.index.category[item])
        scale = float(self.index.scale[item])
        model = self.models[self.index.model_names[self.index.model[item]]].astype(np.float32)
        size = (model.max(axis=0) - model.min(axis=0)) * scale
        return PoseSample(
            points=torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32)),
            category=torch.tensor(category, dtype=torch.int64),
            rotation=torch.from_numpy(self.index.rotation[item].copy()),
            translation=torch.from_numpy(self.index.translation[item].copy()),
            size=torch.from_numpy(size.astype(np.float32)),
            mean_size=torch.from_numpy(self.mean_sizes[category].copy()),
            symmetry=torch.from_numpy(symmetry_flags(category, bool(self.index.handle[item]))),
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

