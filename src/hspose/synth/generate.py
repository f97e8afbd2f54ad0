"""The dataset driver: instance pools → scenes → rendered, noised, labelled frames on disk.

Each frame is a pure function of (seed, split, frame index), so the output does not depend on
the number of workers or on interruptions; a frame is finished once its ``_truth.pkl`` exists
(written last, atomically), which is what resuming checks.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import multiprocessing
import os
import pickle
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

import hspose
from hspose.categories import MUG_ID, from_nocs_class_id, to_nocs_class_id
from hspose.fileio import parallel_map
from hspose.geometry.mug import mug_recentring, recentre_mug_pose
from hspose.nocs_label import TruthRow, label_dict, similarity_matrix

from . import writer
from .detections import DetectionOptions, mask_bbox, simulate_detections
from .meshes import InstanceModel, build_pool
from .render import PosedMesh, RenderResult, pixel_directions, render, rows_times, table_triangles
from .scene import INTRINSICS, CameraView, Intrinsics, SceneLayout, sample_layout, sample_view
from .sensor import SensorOptions, apply_sensor
from .shade import grain_texture, shade

__all__ = ["SynthOptions", "generate_dataset", "FrameMaker", "frame_prefix"]

log = logging.getLogger(__name__)
FORMAT = "hspose-synth/1"
SPLIT_CODES = {"train": 1, "test": 2}
MIN_PIXELS = 64  # SPD drops instances with fewer depth pixels; truth follows the same rule
_IMAGE_STYLES = {"color": "photo", "depth": "photo", "mask": "runs", "coord": "labels"}  # writer.PNG_STYLES


@dataclasses.dataclass(frozen=True)
class SynthOptions:
    """Every knob of the generator (documented in docs/synthetic-data.md)."""

    frames_per_scene: int = 20
    train_instances: int = 8
    test_instances: int = 3
    distractor_models: int = 12
    min_objects: int = 3
    max_objects: int = 6
    max_distractors: int = 2
    tilt_prob: float = 0.12
    lying_prob: float = 0.12
    distance: tuple[float, float] = (0.4, 1.5)
    elevation_deg: tuple[float, float] = (20.0, 75.0)
    width: int = 640
    height: int = 480
    backend: str = "embree"
    noise: bool = True
    axial_noise: bool = True
    disparity_quantization: bool = True
    grazing_dropout: bool = True
    edge_artifacts: bool = True
    holes: bool = True
    outlier_ratio: float = 0.0
    miss_rate: float = 0.04
    confusion_rate: float = 0.03
    false_positives: float = 0.25
    handle_min_pixels: int = 20
    png_compression: int = 1

    def validate(self) -> None:
        if self.frames_per_scene < 1:
            raise ValueError(f"frames_per_scene must be >= 1, got {self.frames_per_scene}")
        if self.train_instances < 1 or self.test_instances < 1:
            raise ValueError("train_instances and test_instances must be >= 1")
        if not 1 <= self.min_objects <= self.max_objects:
            raise ValueError(
                f"need 1 <= min_objects <= max_objects, got {self.min_objects}, {self.max_objects}"
            )
        if not 0.0 <= self.outlier_ratio <= 10.0:
            raise ValueError(f"outlier_ratio must be in [0, 10], got {self.outlier_ratio}")
        if self.width < 32 or self.height < 24:
            raise ValueError(f"image size {self.width}x{self.height} is too small")
        if self.backend not in ("embree", "numpy"):
            raise ValueError(f"backend must be 'embree' or 'numpy', got {self.backend!r}")
        if not 0 <= self.png_compression <= 9:
            raise ValueError(f"png_compression must be a zlib level in 0..9, got {self.png_compression}")

    def sensor(self) -> SensorOptions:
        if not self.noise:
            return SensorOptions.off()
        return SensorOptions(
            self.axial_noise,
            self.disparity_quantization,
            self.grazing_dropout,
            self.edge_artifacts,
            self.holes,
        )

    def detection(self) -> DetectionOptions:
        return DetectionOptions(
            miss_rate=self.miss_rate,
            confusion_rate=self.confusion_rate,
            false_positives=self.false_positives,
            outlier_ratio=self.outlier_ratio,
        )


def frame_prefix(out_dir: Path, split: str, index: int, frames_per_scene: int) -> tuple[Path, int, int]:
    """(``DIR/Real/<split>/scene_<k>/<ffff>``, scene k (1-based), frame within the scene)."""
    scene, frame = index // frames_per_scene + 1, index % frames_per_scene
    return Path(out_dir) / "Real" / split / f"scene_{scene}" / f"{frame:04d}", scene, frame


class FrameKey(NamedTuple):
    split: str
    index: int  # frame number within the split
    scene: int  # 1-based
    frame: int  # within the scene


class ObjectPose(NamedTuple):
    """X_cam = rotation @ X_obj + translation."""

    rotation: np.ndarray
    translation: np.ndarray


@dataclasses.dataclass
class RenderedView:
    """One accepted view of a layout: the object poses, the ray cast and the sensor's depth."""

    layout: SceneLayout
    view: CameraView
    poses: list[ObjectPose]
    result: RenderResult
    depth_mm: np.ndarray  # (H, W) uint16, after the sensor model
    counts: list[int]  # pixels with depth per object (0 for distractors)


class VisibleObject(NamedTuple):
    """A category object with enough depth pixels: what its label row is made from."""

    instance_id: int
    model: InstanceModel
    pose: ObjectPose
    pixels: np.ndarray  # (H, W) bool
    handle_visibility: int


class FrameMaker:
    """Renders and writes frames; holds the pools and a per-scene layout cache (one per worker)."""

    def __init__(self, out_dir, seed: int, intrinsics: Intrinsics, options: SynthOptions, pools: dict):
        self.out_dir = Path(out_dir)
        self.seed = int(seed)
        self.intr = intrinsics
        self.options = options
        self.pools = pools
        self._layouts: dict = {}
        self._grain_texture: np.ndarray | None = None  # grain_texture(seed, shape), drawn once per process

    def layout(self, split: str, scene: int) -> SceneLayout:
        key = (split, scene)
        if key not in self._layouts:
            if len(self._layouts) > 8:
                self._layouts.clear()  # memory stays flat over long runs
            rng = np.random.default_rng([self.seed, SPLIT_CODES[split], scene, 1_000_003])
            o = self.options
            self._layouts[key] = sample_layout(
                self.pools[split],
                self.pools["distractor"],
                rng,
                o.min_objects,
                o.max_objects,
                o.max_distractors,
                o.tilt_prob,
                o.lying_prob,
                one_mug=(split == "train"),
            )
        return self._layouts[key]

    def render_frame(self, split: str, index: int) -> dict:
        """Everything about one frame, in memory: images, poses, truth, detections."""
        o, intr = self.options, self.intr
        _, scene, frame = frame_prefix(self.out_dir, split, index, o.frames_per_scene)
        key = FrameKey(split, index, scene, frame)
        layout = self.layout(split, scene)
        rng = np.random.default_rng([self.seed, SPLIT_CODES[split], scene, frame])
        directions = pixel_directions(intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height)
        for _attempt in range(6):
            rendered = self._render_view(layout, directions, rng)
            if max(rendered.counts, default=0) >= MIN_PIXELS:
                break
        return self._assemble(key, rendered, directions, rng)

    def _render_view(self, layout: SceneLayout, directions: np.ndarray, rng) -> RenderedView:
        o, intr = self.options, self.intr
        view = sample_view(layout, intr, rng, o.distance, o.elevation_deg)
        poses, meshes = [], []
        for obj in layout.objects:
            pose = ObjectPose(view.rotation @ obj.rotation, view.rotation @ (obj.position - view.eye))
            poses.append(pose)
            # Posed rather than transformed: embree keeps one acceleration structure per model.
            meshes.append(PosedMesh(obj.model.triangles, pose.rotation, pose.translation, key=obj.model.name))
        h = layout.table_half_size
        corners = np.array([[-h, 0, -h], [h, 0, -h], [h, 0, h], [-h, 0, h]], np.float64)
        meshes.append(table_triangles((corners - view.eye) @ view.rotation.T))
        result = render(meshes, intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height, o.backend)
        depth_mm = apply_sensor(result.depth, result.normal, directions, intr.fx, o.sensor(), rng)
        n = len(layout.objects)
        seen = np.bincount(result.index[depth_mm > 0] + 1, minlength=n + 2)[1:]
        counts = [0 if obj.is_distractor else int(seen[i]) for i, obj in enumerate(layout.objects)]
        return RenderedView(layout, view, poses, result, depth_mm, counts)

    def _assemble(self, key: FrameKey, rendered: RenderedView, directions: np.ndarray, rng) -> dict:
        o, intr = self.options, self.intr
        shape = (intr.height, intr.width)
        layout, result = rendered.layout, rendered.result
        n = len(layout.objects)
        # The pixels of every object, grouped by object (ascending pixel order within each).
        label = result.index.reshape(-1)
        object_pixels = np.flatnonzero((label >= 0) & (label < n))
        owner = label[object_pixels]
        order = np.argsort(owner, kind="stable")
        object_pixels, owner = object_pixels[order], owner[order]
        bounds = np.searchsorted(owner, np.arange(n + 1))
        instance_map = np.full(shape[0] * shape[1], 255, np.uint8)
        instance_map[object_pixels] = owner + 1
        coord = writer.rgb_image((shape[0] * shape[1],), fill=0)
        depth_flat, depth_mm_flat = result.depth.reshape(-1), rendered.depth_mm.reshape(-1)
        visible, distractor_masks, meta_lines = [], [], []
        for i, obj in enumerate(layout.objects):
            model = obj.model
            pix = object_pixels[bounds[i] : bounds[i + 1]]
            pixels = np.zeros(shape[0] * shape[1], bool)
            pixels[pix] = True
            pixels = pixels.reshape(shape)
            class_id = 0 if obj.is_distractor else to_nocs_class_id(model.category)
            meta_lines.append(f"{i + 1} {class_id} {model.name}")
            if obj.is_distractor:
                distractor_masks.append(pixels)
                continue
            pose = rendered.poses[i]
            points = depth_flat[pix, None] * directions[pix]
            local = rows_times(points, pose.rotation, -(pose.translation @ pose.rotation))  # R^T (p - t)
            coord[pix] = writer.encode_coord(local / float(np.linalg.norm(model.extents)) + 0.5)
            if rendered.counts[i] < MIN_PIXELS:
                continue
            handle = 1
            if model.category == MUG_ID:
                observed = (depth_mm_flat[pix] > 0) & (local[:, 0] > model.handle_x_min)
                handle = int(observed.sum() >= o.handle_min_pixels * (intr.width * intr.height) / (640 * 480))
            visible.append(VisibleObject(i + 1, obj.model, pose, pixels, handle))
        if self._grain_texture is None:
            self._grain_texture = grain_texture(self.seed, shape)
        color = shade(layout, rendered.view, result, intr, self._grain_texture, rng, object_pixels, owner)
        out = {
            "color": color,
            "depth": rendered.depth_mm,
            "mask": writer.encode_mask(instance_map.reshape(shape)),
            "coord": coord.reshape(*shape, 3),
            "meta": "\n".join(meta_lines) + "\n",
            "truth": _truth(visible, key.split == "test"),
        }
        if key.split == "test":
            out.update(self._test_files(key, visible, rendered.depth_mm, distractor_masks, out["truth"], rng))
        return out

    def _test_files(self, key: FrameKey, visible: list[VisibleObject], depth_mm, distractor_masks, truth, rng):
        """The NOCS GT pickle (original mug frame) and the simulated detections (label poses)."""
        rel = f"Real/{key.split}/scene_{key.scene}/{key.frame:04d}"
        n = len(visible)
        class_ids = np.asarray(truth["class_ids"], np.int32)
        handle = np.asarray(truth["handle_visibility"], np.int32)
        gt_rts, gt_scales = [], []
        for obj in visible:
            diagonal = float(np.linalg.norm(obj.model.extents))
            gt_rts.append(similarity_matrix(diagonal, obj.pose.rotation, obj.pose.translation))
            gt_scales.append(obj.model.extents / diagonal)
        gts = {  # NOCS gts/real_test: the original (not re-centred) mug frame
            "gt_RTs": np.asarray(gt_rts, np.float64).reshape(n, 4, 4),
            "gt_class_ids": class_ids,
            "gt_bboxes": truth["bboxes"].copy(),
            "gt_scales": np.asarray(gt_scales, np.float32).reshape(n, 3),
            "gt_handle_visibility": handle,
            "obj_list": list(truth["model_list"]),
            "image_path": rel,
            "image_id": key.index,
        }
        detections = simulate_detections(
            [obj.pixels for obj in visible],
            [to_nocs_class_id(obj.model.category) for obj in visible],
            depth_mm,
            distractor_masks,
            rng,
            self.options.detection(),
        )
        detections.update(  # DualPoseNet/SPD convention: the label poses and sizes
            gt_class_ids=class_ids.copy(),
            gt_bboxes=truth["bboxes"].copy(),
            gt_RTs=truth["poses"].copy(),
            gt_scales=truth["size"].copy(),
            gt_handle_visibility=handle.copy(),
            image_path=rel,
        )
        return {"gts": gts, "detections": detections}

    def write_frame(self, split: str, index: int) -> str:
        """Render frame ``index`` of ``split`` and write its files; returns 'skipped' or 'written'."""
        prefix, scene, frame = frame_prefix(self.out_dir, split, index, self.options.frames_per_scene)
        truth_path = Path(f"{prefix}_truth.pkl")
        if truth_path.exists():
            return "skipped"
        data = self.render_frame(split, index)
        level = self.options.png_compression
        for key, style in _IMAGE_STYLES.items():
            writer.write_png(Path(f"{prefix}_{key}.png"), data[key], level, style)
        writer.write_text(Path(f"{prefix}_meta.txt"), data["meta"])
        if split == "test":
            writer.write_pickle(
                self.out_dir / "gts" / "real_test" / f"results_real_test_scene_{scene}_{frame:04d}.pkl",
                data["gts"],
            )
            writer.write_pickle(
                self.out_dir
                / "segmentation_results"
                / "REAL275"
                / f"results_test_scene_{scene}_{frame:04d}.pkl",
                data["detections"],
            )
        writer.write_pickle(truth_path, data["truth"])  # last: marks the frame finished
        return "written"


def _truth(visible: list[VisibleObject], test_split: bool) -> dict:
    """Truth in the schema, units and frame of SPD's ``_label.pkl`` (mugs re-centred), plus ``sizes``,
    the metric box extents of each model."""
    rows = []
    for obj in visible:
        model = obj.model
        diagonal = float(np.linalg.norm(model.extents))
        scale, translation, unit_size = diagonal, obj.pose.translation.copy(), model.extents / diagonal
        if model.category == MUG_ID:
            shift, mug_scale = mug_recentring(model.vertices / diagonal)
            scale, translation = recentre_mug_pose(diagonal, obj.pose.rotation, translation, shift, mug_scale)
            unit_size = 2 * np.abs((model.vertices / diagonal + shift) * mug_scale).max(axis=0)
        rows.append(TruthRow(to_nocs_class_id(model.category), obj.instance_id, model.name, mask_bbox(obj.pixels),
                             scale, obj.pose.rotation, translation, obj.handle_visibility, size=unit_size))
    truth = label_dict(rows, test_split)
    truth["sizes"] = np.asarray([obj.model.extents for obj in visible], np.float32).reshape(len(rows), 3)
    return truth


_WORKER: FrameMaker | None = None


def _init_worker(maker: FrameMaker | None) -> None:
    global _WORKER
    if multiprocessing.parent_process() is not None:  # a pool worker, not the in-process run
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    _WORKER = maker


def _work(task) -> str:
    return _WORKER.write_frame(*task)


def _write_models(out_dir: Path, pools: dict) -> None:
    for split in ("train", "test"):
        folder = out_dir / "obj_models" / f"real_{split}"
        for model in pools[split]:
            obj_path = folder / f"{model.name}.obj"
            if not obj_path.exists():
                writer.write_text(obj_path, writer.obj_text(model.vertices, model.faces))
            # NOCS's <name>.txt: the metric box extents x y z (metres).
            writer.write_text(
                folder / f"{model.name}.txt", " ".join(f"{v:.6f}" for v in model.extents) + "\n"
            )


def _write_mug_handle(out_dir: Path, frames: int, fps: int) -> None:
    """``Real/train/mug_handle.pkl`` in GPV-Pose's layout: per scene, per frame, the mug's 0/1."""
    table: dict = {}
    for index in range(frames):
        prefix, scene, frame = frame_prefix(out_dir, "train", index, fps)
        with open(f"{prefix}_truth.pkl", "rb") as f:
            truth = pickle.load(f)
        vis = [int(v) for c, v in zip(truth["class_ids"], truth["handle_visibility"])
               if from_nocs_class_id(c) == MUG_ID]
        table.setdefault(scene, []).append(float(vis[0]) if vis else 1.0)
    handle = {}
    for scene, values in sorted(table.items()):
        handle[f"scene_{scene}"] = np.arange(len(values), dtype=np.int64)
        handle[f"scene_{scene}_res"] = np.asarray(values, np.float64)
    writer.write_pickle(out_dir / "Real" / "train" / "mug_handle.pkl", handle)


def _versions() -> dict:
    import embreex
    import scipy
    import trimesh

    return {
        "hspose": hspose.__version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "trimesh": trimesh.__version__,
        "embreex": getattr(embreex, "__version__", "unknown"),
    }


_POOL_CACHE: dict = {}


def _pools(seed: int, train: int, test: int, distractors: int) -> dict:
    """Instance pools, built once per process and arguments (meshes are never made per frame)."""
    key = (seed, train, test, distractors)
    if key not in _POOL_CACHE:
        _POOL_CACHE.clear()
        _POOL_CACHE[key] = {
            "train": build_pool("train", train, seed),
            "test": build_pool("test", test, seed),
            "distractor": build_pool("distractor", 0, seed, distractors=distractors),
        }
    return _POOL_CACHE[key]


def generate_dataset(
    out_dir,
    train_frames: int,
    test_frames: int,
    seed: int,
    workers: int = 2,
    intrinsics: str = "real",
    progress: bool = False,
    **options,
) -> dict:
    """Write a synthetic REAL275-format dataset under ``out_dir`` and return its manifest.

    ``intrinsics`` is ``"real"`` (REAL275) or ``"camera"`` (CAMERA25); ``options`` are the fields
    of :class:`SynthOptions`. Re-running with the same arguments resumes: finished frames are
    skipped. ``workers`` <= 1 runs in this process.
    """
    if intrinsics not in INTRINSICS:
        raise ValueError(f"intrinsics must be one of {sorted(INTRINSICS)}, got {intrinsics!r}")
    if train_frames < 0 or test_frames < 0:
        raise ValueError(f"frame counts must be >= 0, got train={train_frames}, test={test_frames}")
    known = {f.name for f in dataclasses.fields(SynthOptions)}
    unknown = sorted(set(options) - known)
    if unknown:
        raise ValueError(f"unknown synth option(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    for key in ("distance", "elevation_deg"):
        if key in options:
            options[key] = tuple(float(v) for v in options[key])
    opts = SynthOptions(**options)
    opts.validate()
    out_dir = Path(out_dir)
    intr = INTRINSICS[intrinsics].scaled(opts.width, opts.height)
    recorded = {"seed": int(seed), "intrinsics": intrinsics, "options": dataclasses.asdict(opts)}
    manifest_path = out_dir / "manifest.json"
    if manifest_path.exists():
        previous = json.loads(manifest_path.read_text())
        old = {k: previous.get(k) for k in recorded}
        if json.loads(json.dumps(old)) != json.loads(json.dumps(recorded)):
            raise ValueError(f"{manifest_path} was written with other settings ({old}); use a fresh --out")
    start = time.perf_counter()
    pools = _pools(int(seed), opts.train_instances, opts.test_instances, opts.distractor_models)
    _write_models(out_dir, pools)
    writer.write_json(out_dir / "intrinsics.json", intr.as_dict())
    tasks = [("train", i) for i in range(train_frames)] + [("test", i) for i in range(test_frames)]
    maker = FrameMaker(out_dir, seed, intr, opts, pools)
    status = {"written": 0, "skipped": 0}
    for result in parallel_map(_work, tasks, workers=workers, progress=progress, desc="synth", unit="frame",
                               initializer=_init_worker, initargs=(maker,), chunksize=4):
        status[result] += 1
    _init_worker(None)  # the in-process run leaves no reference to the pools behind
    if train_frames:
        _write_mug_handle(out_dir, train_frames, opts.frames_per_scene)
    seconds = time.perf_counter() - start
    fps = opts.frames_per_scene
    manifest = {
        "format": FORMAT,
        **recorded,
        "camera_intrinsics": intr.as_dict(),
        "counts": {
            "train_frames": train_frames,
            "test_frames": test_frames,
            "train_scenes": -(-train_frames // fps),
            "test_scenes": -(-test_frames // fps),
            "train_instances": len(pools["train"]),
            "test_instances": len(pools["test"]),
            "distractor_models": len(pools["distractor"]),
            "frames_written": status["written"],
            "frames_skipped": status["skipped"],
        },
        "versions": _versions(),
        "timing": {
            "seconds": round(seconds, 3),
            "workers": int(workers),
            "frames_per_second": round(status["written"] / seconds, 3) if status["written"] else None,
        },
    }
    writer.write_json(manifest_path, manifest)
    log.info("synth: %d frames written, %d skipped in %.1f s", status["written"], status["skipped"], seconds)
    return manifest
