"""One synthetic frame: a layout and a view → rendered, noised, labelled images and pickles, written.

:class:`FrameMaker` holds the instance pools, a per-scene layout cache and the grain texture (one
per worker process). A frame is a pure function of (seed, split, frame index); it is finished once
its ``_truth.pkl`` exists (written last, atomically), which is what resuming checks.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import NamedTuple

import numpy as np

from hspose.categories import MUG_ID, to_nocs_class_id
from hspose.geometry.image_boxes import bbox_from_mask
from hspose.geometry.mug import mug_recentring, recentre_mug_pose
from hspose.nocs_label import TruthRow, label_dict, similarity_matrix
from hspose.nocs_layout import (
    COLOR,
    COORD,
    DEPTH,
    MASK,
    META,
    TRUTH,
    default_detections_dir,
    detection_name,
    frame_image_path,
    gt_pickle_path,
    scene_frame_rel,
)
from hspose.nocs_layout import frame_prefix as layout_frame_prefix

from . import writer
from .detections import simulate_detections
from .meshes import InstanceModel
from .options import SynthOptions
from .render import PosedMesh, RenderResult, pixel_directions, render, rows_times, table_triangles
from .scene import CameraView, Intrinsics, SceneLayout, sample_layout, sample_view
from .sensor import apply_sensor
from .shade import grain_texture, shade

__all__ = ["FrameMaker", "FrameKey", "RigidPose", "RenderedView", "VisibleObject", "frame_prefix",
           "IMAGE_STYLES", "MIN_PIXELS", "SPLIT_CODES"]

SPLIT_CODES = {"train": 1, "test": 2}
MIN_PIXELS = 64  # SPD drops instances with fewer depth pixels; truth follows the same rule
IMAGE_STYLES = {"color": "photo", "depth": "photo", "mask": "runs", "coord": "labels"}  # writer.PNG_STYLES
_IMAGE_SUFFIXES = {"color": COLOR, "depth": DEPTH, "mask": MASK, "coord": COORD}


def frame_prefix(out_dir: Path, split: str, index: int, frames_per_scene: int) -> tuple[Path, int, int]:
    """(``DIR/Real/<split>/scene_<k>/<ffff>``, scene k (1-based), frame within the scene)."""
    scene, frame = index // frames_per_scene + 1, index % frames_per_scene
    return layout_frame_prefix(out_dir, "Real", scene_frame_rel(split, scene, frame)), scene, frame


class FrameKey(NamedTuple):
    split: str
    index: int  # frame number within the split
    scene: int  # 1-based
    frame: int  # within the scene


class RigidPose(NamedTuple):
    """An object's placement in the camera frame: X_cam = rotation @ X_obj + translation."""

    rotation: np.ndarray
    translation: np.ndarray


@dataclasses.dataclass
class RenderedView:
    """One accepted view of a layout: the object poses, the ray cast and the sensor's depth."""

    layout: SceneLayout
    view: CameraView
    poses: list[RigidPose]
    result: RenderResult
    depth_mm: np.ndarray  # (H, W) uint16, after the sensor model
    counts: list[int]  # pixels with depth per object (0 for distractors)


class VisibleObject(NamedTuple):
    """A category object with enough depth pixels: what its label row is made from."""

    instance_id: int
    model: InstanceModel
    pose: RigidPose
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
            pose = RigidPose(view.rotation @ obj.rotation, view.rotation @ (obj.position - view.eye))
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
        object_pixels, owner, bounds = _object_pixels(result.index, n)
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
        rel = frame_image_path("Real", scene_frame_rel(key.split, key.scene, key.frame))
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
        truth_path = Path(f"{prefix}{TRUTH}")
        if truth_path.exists():
            return "skipped"
        data = self.render_frame(split, index)
        level = self.options.png_compression
        for key, style in IMAGE_STYLES.items():
            writer.write_png(Path(f"{prefix}{_IMAGE_SUFFIXES[key]}"), data[key], level, style)
        writer.write_text(Path(f"{prefix}{META}"), data["meta"])
        if split == "test":
            rel = scene_frame_rel(split, scene, frame)
            writer.write_pickle(gt_pickle_path(self.out_dir, "Real", "test", rel), data["gts"])
            writer.write_pickle(default_detections_dir(self.out_dir, "Real", "test") / detection_name("test", rel),
                                data["detections"])
        writer.write_pickle(truth_path, data["truth"])  # last: marks the frame finished
        return "written"


def _object_pixels(index: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The flat indices of every object pixel grouped by object (ascending within each), their object,
    and the bounds: object i owns ``pixels[bounds[i]:bounds[i + 1]]``. Meshes >= n (the table) are left out."""
    label = index.reshape(-1)
    pixels = np.flatnonzero((label >= 0) & (label < n))
    owner = label[pixels]
    order = np.argsort(owner, kind="stable")
    pixels, owner = pixels[order], owner[order]
    return pixels, owner, np.searchsorted(owner, np.arange(n + 1))


def _truth(visible: list[VisibleObject], test_split: bool) -> dict:
    """Truth in the schema, units and frame of SPD's ``_label.pkl`` (mugs re-centred), plus ``sizes``,
    the metric box extents of each model."""
    rows = []
    for obj in visible:  # each with at least MIN_PIXELS pixels: its mask's box is never empty
        model = obj.model
        diagonal = float(np.linalg.norm(model.extents))
        scale, translation, unit_size = diagonal, obj.pose.translation.copy(), model.extents / diagonal
        if model.category == MUG_ID:
            shift, mug_scale = mug_recentring(model.vertices / diagonal)
            scale, translation = recentre_mug_pose(diagonal, obj.pose.rotation, translation, shift, mug_scale)
            unit_size = 2 * np.abs((model.vertices / diagonal + shift) * mug_scale).max(axis=0)
        rows.append(TruthRow(to_nocs_class_id(model.category), obj.instance_id, model.name, bbox_from_mask(obj.pixels),
                             scale, obj.pose.rotation, translation, obj.handle_visibility, size=unit_size))
    truth = label_dict(rows, test_split)
    truth["sizes"] = np.asarray([obj.model.extents for obj in visible], np.float32).reshape(len(rows), 3)
    return truth


_WORKER: FrameMaker | None = None
