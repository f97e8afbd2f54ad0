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

import numpy as np

import hspose
from hspose.categories import CATEGORY_NAMES, to_nocs_class_id

from . import writer
from .detections import DetectionOptions, simulate_detections
from .meshes import InstanceModel, build_pool
from .render import PosedMesh, pixel_axes, pixel_directions, render, rows_times, table_triangles
from .scene import INTRINSICS, Intrinsics, SceneLayout, sample_layout, sample_view
from .sensor import SensorOptions, apply_sensor

__all__ = ["SynthOptions", "generate_dataset", "FrameMaker", "frame_prefix", "mug_recentring"]

log = logging.getLogger(__name__)
FORMAT = "hspose-synth/1"
SPLIT_CODES = {"train": 1, "test": 2}
MUG = CATEGORY_NAMES.index("mug")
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


def mug_recentring(model: InstanceModel) -> tuple[np.ndarray, float]:
    """SPD's mug fix in NOCS units: (shift (3,), scale) with p' = (p + shift) * scale.

    shift_x = (min z - max z)/2 - min x puts the body axis at the origin; scale makes the
    diagonal of 2*max|p + shift| equal to 1. Computed from the mesh vertices (the exact tight box).
    """
    p = model.vertices / np.linalg.norm(model.extents)
    shift = np.array([(p[:, 2].min() - p[:, 2].max()) / 2 - p[:, 0].min(), 0.0, 0.0])
    size = 2 * np.abs(p + shift).max(axis=0)
    return shift, float(1.0 / np.linalg.norm(size))


class FrameMaker:
    """Renders and writes frames; holds the pools and a per-scene layout cache (one per worker)."""

    def __init__(self, out_dir, seed: int, intrinsics: Intrinsics, options: SynthOptions, pools: dict):
        self.out_dir = Path(out_dir)
        self.seed = int(seed)
        self.intr = intrinsics
        self.options = options
        self.pools = pools
        self._layouts: dict = {}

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
        layout = self.layout(split, scene)
        rng = np.random.default_rng([self.seed, SPLIT_CODES[split], scene, frame])
        directions = pixel_directions(intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height)
        for _attempt in range(6):
            view = sample_view(layout, intr, rng, o.distance, o.elevation_deg)
            poses, meshes = [], []
            for obj in layout.objects:
                rotation = view.rotation @ obj.rotation
                translation = view.rotation @ (obj.position - view.eye)
                poses.append((rotation, translation))
                # Posed rather than transformed: embree keeps one acceleration structure per model.
                meshes.append(PosedMesh(obj.model.triangles, rotation, translation, key=obj.model.name))
            h = layout.table_half_size
            corners = np.array([[-h, 0, -h], [h, 0, -h], [h, 0, h], [-h, 0, h]], np.float64)
            meshes.append(table_triangles((corners - view.eye) @ view.rotation.T))
            result = render(meshes, intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height, o.backend)
            depth_mm = apply_sensor(result.depth, result.normal, directions, intr.fx, o.sensor(), rng)
            n = len(layout.objects)
            seen = np.bincount(result.index[depth_mm > 0] + 1, minlength=n + 2)[1:]
            counts = [0 if obj.is_distractor else int(seen[i]) for i, obj in enumerate(layout.objects)]
            if max(counts, default=0) >= MIN_PIXELS:
                break
        return self._assemble(
            split, scene, frame, index, layout, view, poses, result, depth_mm, counts, directions, rng
        )

    def _assemble(
        self, split, scene, frame, index, layout, view, poses, result, depth_mm, counts, directions, rng
    ) -> dict:
        o, intr = self.options, self.intr
        shape = (intr.height, intr.width)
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
        coord = np.zeros((shape[0] * shape[1], 3), np.uint8)
        depth_flat, depth_mm_flat = result.depth.reshape(-1), depth_mm.reshape(-1)
        truth_rows, distractor_masks = [], []
        meta_lines = []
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
            rotation, translation = poses[i]
            diagonal = float(np.linalg.norm(model.extents))
            points = depth_flat[pix, None] * directions[pix]
            local = rows_times(points, rotation, -(translation @ rotation))  # R^T (p - t), object frame
            coord[pix] = writer.encode_coord(local / diagonal + 0.5)
            if counts[i] < MIN_PIXELS:
                continue
            handle = 1
            if model.category == MUG:
                observed = (depth_mm_flat[pix] > 0) & (local[:, 0] > model.handle_x_min)
                handle = int(observed.sum() >= o.handle_min_pixels * (intr.width * intr.height) / (640 * 480))
            truth_rows.append((i, obj, rotation, translation, diagonal, pixels, handle))
        color = self._shade(layout, view, result, rng, object_pixels, owner)
        truth, gts, gt_for_detections = self._labels(split, truth_rows)
        rel = f"Real/{split}/scene_{scene}/{frame:04d}"
        out = {
            "color": color,
            "depth": depth_mm,
            "mask": writer.encode_mask(instance_map.reshape(shape)),
            "coord": coord.reshape(*shape, 3),
            "meta": "\n".join(meta_lines) + "\n",
            "truth": truth,
        }
        if split == "test":
            gts.update(image_path=rel, image_id=index)
            out["gts"] = gts
            masks = [row[5] for row in truth_rows]
            det = simulate_detections(
                masks,
                [to_nocs_class_id(r[1].model.category) for r in truth_rows],
                depth_mm,
                distractor_masks,
                rng,
                o.detection(),
            )
            det.update(gt_for_detections)
            det["image_path"] = rel
            out["detections"] = det
        return out

    def _labels(self, split, rows):
        """Truth in the units and frame of SPD's ``_label.pkl`` (mugs re-centred), and the NOCS GT."""
        bboxes, scales, rotations, translations, class_ids, inst_ids, models = [], [], [], [], [], [], []
        handle, sizes, size_nocs, poses, gt_rts, gt_scales = [], [], [], [], [], []
        from .detections import mask_bbox

        for i, obj, rotation, translation, diagonal, pixels, vis in rows:
            model = obj.model
            scale, t = diagonal, translation.copy()
            unit_size = model.extents / diagonal
            sRT = np.eye(4)
            sRT[:3, :3] = diagonal * rotation
            sRT[:3, 3] = translation
            gt_rts.append(sRT)
            gt_scales.append(unit_size)
            if model.category == MUG:
                shift, mug_scale = mug_recentring(model)
                t = translation - diagonal * rotation @ shift
                scale = diagonal / mug_scale
                unit_size = 2 * np.abs((model.vertices / diagonal + shift) * mug_scale).max(axis=0)
            pose = np.eye(4)
            pose[:3, :3] = scale * rotation
            pose[:3, 3] = t
            bboxes.append(mask_bbox(pixels))
            scales.append(scale)
            rotations.append(rotation)
            translations.append(t)
            class_ids.append(to_nocs_class_id(model.category))
            inst_ids.append(i + 1)
            models.append(model.name)
            handle.append(vis)
            sizes.append(model.extents)
            size_nocs.append(unit_size)
            poses.append(pose)
        n = len(rows)
        truth = {
            "class_ids": class_ids if split == "train" else np.asarray(class_ids, np.int64),
            "instance_ids": inst_ids,
            "model_list": models,
            "bboxes": np.asarray(bboxes, np.int32).reshape(n, 4),
            "scales": np.asarray(scales, np.float32).reshape(n),
            "rotations": np.asarray(rotations, np.float32).reshape(n, 3, 3),
            "translations": np.asarray(translations, np.float32).reshape(n, 3),
            "handle_visibility": np.asarray(handle, np.int64).reshape(n),
            "sizes": np.asarray(sizes, np.float32).reshape(n, 3),
        }
        if split == "test":
            truth["size"] = np.asarray(size_nocs, np.float64).reshape(n, 3)
            truth["poses"] = np.asarray(poses, np.float32).reshape(n, 4, 4)
        gts = {  # NOCS gts/real_test: the original (not re-centred) mug frame
            "gt_RTs": np.asarray(gt_rts, np.float64).reshape(n, 4, 4),
            "gt_class_ids": np.asarray(class_ids, np.int32),
            "gt_bboxes": truth["bboxes"].copy(),
            "gt_scales": np.asarray(gt_scales, np.float32).reshape(n, 3),
            "gt_handle_visibility": np.asarray(handle, np.int32),
            "obj_list": list(models),
        }
        gt_for_detections = {  # DualPoseNet/SPD convention: the label poses and sizes
            "gt_class_ids": np.asarray(class_ids, np.int32),
            "gt_bboxes": truth["bboxes"].copy(),
            "gt_RTs": np.asarray(poses, np.float32).reshape(n, 4, 4),
            "gt_scales": np.asarray(size_nocs, np.float64).reshape(n, 3),
            "gt_handle_visibility": np.asarray(handle, np.int32),
        }
        return truth, gts, gt_for_detections

    def _shade(self, layout, view, result, rng, object_pixels, owner) -> np.ndarray:
        """A Lambert-shaded colour image: instance colours, a wood-grain table, a graded wall.

        Works on (H, W) planes, one colour channel at a time (numpy is slow on a trailing axis of 3).
        ``object_pixels`` (flat indices of object pixels) and ``owner`` (their object) come from ``_assemble``.
        """
        intr = self.intr
        shape = (intr.height, intr.width)
        index = result.index
        n = len(layout.objects)
        hit = index >= 0
        # float32, as the columns of pixel_directions hold them
        dx, dy = (a.astype(np.float32) for a in pixel_axes(intr.fx, intr.fy, intr.cx, intr.cy, intr.width,
                                                             intr.height))
        f32 = np.float32
        rotation = view.rotation.astype(f32)
        # Lambert with the (unit) normal turned towards the camera: |n.l| where n faces the viewer.
        nx, ny, nz = (result.normal[..., k] for k in range(3))
        light = (view.rotation @ np.array([0.35, 1.0, 0.45]) / np.linalg.norm([0.35, 1.0, 0.45])).astype(f32)
        facing = nx * dx[None, :]
        facing += ny * dy[:, None]
        facing += nz
        lambert = nx * light[0]
        lambert += ny * light[1]
        lambert += nz * light[2]
        np.negative(lambert, out=lambert, where=facing > 0)
        np.clip(lambert, 0.0, 1.0, out=lambert)
        factor = lambert
        factor *= f32(0.65)
        factor += f32(0.35)
        np.copyto(factor, np.linspace(0.85, 1.1, shape[0], dtype=f32)[:, None], where=~hit)
        on_table = index == n
        if on_table.any():  # wood grain in world coordinates, so it stays put across views
            # world = (depth * d) @ R + eye, with d = (dx[u], dy[v], 1)
            z = result.depth.astype(f32)
            wx = (rotation[0, 0] * dx)[None, :] + (rotation[1, 0] * dy + rotation[2, 0])[:, None]
            wx *= z
            wx += f32(view.eye[0])
            wz = (rotation[0, 2] * dx)[None, :] + (rotation[1, 2] * dy + rotation[2, 2])[:, None]
            wz *= z
            wz += f32(view.eye[2])
            wz *= f32(11)
            np.sin(wz, out=wz)
            wz *= f32(4)
            wx *= f32(160)
            wx += wz
            np.sin(wx, out=wx)
            wx *= f32(0.07)
            wx += f32(0.93)
            np.multiply(factor, wx, out=factor, where=on_table)
        palette = np.array(
            [obj.model.color for obj in layout.objects] + [layout.table_color, layout.wall_color], np.float64
        )
        palette = (palette * 255).astype(f32)
        # Sensor grain: a random window of a per-process noise texture (drawing 0.9 M normals per
        # frame would cost more than the ray casting).
        texture = self._grain(shape)
        oy, ox = int(rng.integers(0, 64)), int(rng.integers(0, 64))
        image = np.empty((*shape, 3), np.uint8)
        channel = np.empty(shape, f32)
        for c in range(3):
            np.copyto(channel, palette[n + 1, c])  # the wall
            np.copyto(channel, palette[n, c], where=on_table)
            channel.reshape(-1)[object_pixels] = palette[owner, c]
            channel *= factor
            channel += texture[c, oy : oy + shape[0], ox : ox + shape[1]]  # holds the +0.5 of rounding
            np.clip(channel, 0.5, 255.5, out=channel)
            image[..., c] = channel  # truncation: clip(x, 0, 1) * 255 rounded to nearest
        return image

    def _grain(self, shape) -> np.ndarray:
        """(3, H + 64, W + 64) float32 noise planes in 8-bit units, plus 0.5 for rounding."""
        if getattr(self, "_grain_texture", None) is None:
            rng = np.random.default_rng([self.seed, 99])
            noise = rng.standard_normal((shape[0] + 64, shape[1] + 64, 3), dtype=np.float32)
            self._grain_texture = np.ascontiguousarray(noise.transpose(2, 0, 1)) * np.float32(0.012 * 255)
            self._grain_texture += np.float32(0.5)
        return self._grain_texture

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


_WORKER: FrameMaker | None = None


def _init_worker(maker: FrameMaker) -> None:
    global _WORKER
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
        vis = [int(v) for c, v in zip(truth["class_ids"], truth["handle_visibility"]) if c == MUG + 1]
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
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(tasks), unit="frame", desc="synth")
    if workers <= 1:
        results = map(maker.write_frame, *zip(*tasks)) if tasks else []
        for r in results:
            status[r] += 1
            if bar:
                bar.update()
    else:
        method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
        context = multiprocessing.get_context(method)
        with context.Pool(workers, initializer=_init_worker, initargs=(maker,)) as pool:
            for r in pool.imap_unordered(_work, tasks, chunksize=4):
                status[r] += 1
                if bar:
                    bar.update()
    if bar:
        bar.close()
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
