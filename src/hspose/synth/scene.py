"""Tabletop layouts and camera viewpoints.

World frame: y up, the table top is the plane y = 0. Objects rest on it (their lowest vertex
at y = 0), their footprint discs do not overlap, so meshes never intersect. Cameras follow
OpenCV (x right, y down, z forward) and look at the layout from REAL275-like viewpoints.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hspose.categories import CATEGORY_NAMES, MUG_ID
from hspose.geometry.camera import CAMERA25, REAL275, Intrinsics

from .meshes import InstanceModel

__all__ = [
    "Intrinsics",
    "PlacedObject",
    "SceneLayout",
    "CameraView",
    "sample_layout",
    "sample_view",
    "look_at",
    "INTRINSICS",
]

INTRINSICS = {"real": REAL275, "camera": CAMERA25}


@dataclass
class PlacedObject:
    """A pool model resting on the table: X_world = rotation @ X_obj + position."""

    model: InstanceModel
    rotation: np.ndarray
    position: np.ndarray
    is_distractor: bool


@dataclass
class SceneLayout:
    objects: list[PlacedObject]
    table_half_size: float
    table_color: np.ndarray
    wall_color: np.ndarray


@dataclass
class CameraView:
    """World → camera: X_cam = rotation @ (X_world - eye)."""

    rotation: np.ndarray
    eye: np.ndarray


def _rot(axis: str, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _rest_orientation(
    model: InstanceModel, rng: np.random.Generator, tilt_prob: float, lying_prob: float
) -> np.ndarray:
    yaw = _rot("y", rng.uniform(0, 2 * np.pi))
    name = CATEGORY_NAMES[model.category] if model.category >= 0 else "distractor"
    u = rng.random()
    if name in ("bottle", "can") and u < lying_prob:
        return yaw @ _rot("z", np.pi / 2)  # lying on its side
    if name != "laptop" and u < lying_prob + tilt_prob:
        axis = rng.normal(size=3)
        axis[1] = 0
        axis /= np.linalg.norm(axis) + 1e-12
        angle = rng.uniform(np.deg2rad(5), np.deg2rad(25))
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        tilt = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
        return tilt @ yaw
    return yaw


def sample_layout(
    pool: list[InstanceModel],
    distractor_pool: list[InstanceModel],
    rng: np.random.Generator,
    min_objects: int = 3,
    max_objects: int = 6,
    max_distractors: int = 2,
    tilt_prob: float = 0.12,
    lying_prob: float = 0.12,
    one_mug: bool = False,
) -> SceneLayout:
    """A random tabletop: ``min_objects``..``max_objects`` distinct category instances plus distractors.

    ``one_mug`` keeps at most one mug per scene (REAL275 train scenes have one, which is what
    ``mug_handle.pkl`` assumes).
    """
    if not 1 <= min_objects <= max_objects:
        raise ValueError(f"need 1 <= min_objects <= max_objects, got {min_objects}, {max_objects}")
    count = int(rng.integers(min_objects, max_objects + 1))
    order = rng.permutation(len(pool))
    chosen, mugs = [], 0
    for i in order:
        if pool[i].category == MUG_ID and one_mug and mugs:
            continue
        mugs += pool[i].category == MUG_ID
        chosen.append(pool[i])
        if len(chosen) == count:
            break
    n_distractors = int(rng.integers(0, max_distractors + 1)) if distractor_pool else 0
    extras = (
        [distractor_pool[i] for i in rng.choice(len(distractor_pool), n_distractors, replace=False)]
        if n_distractors
        else []
    )
    placed, discs = [], []
    for model in chosen + extras:
        rotation = _rest_orientation(model, rng, tilt_prob, lying_prob)
        world = model.vertices @ rotation.T
        footprint = float(np.max(np.linalg.norm(world[:, [0, 2]], axis=1))) + 0.005
        spread = 0.12
        for _attempt in range(200):
            xz = rng.uniform(-spread, spread, size=2)
            if all(np.hypot(*(xz - c)) > footprint + r for c, r in discs):
                break
            spread = min(0.45, spread * 1.03)  # widen the table area until everything fits
        else:
            continue  # no room left: leave this one out rather than intersect
        discs.append((xz, footprint))
        position = np.array([xz[0], -world[:, 1].min(), xz[1]])
        placed.append(PlacedObject(model, rotation, position, model.category < 0))
    table_color = np.clip(np.array([0.55, 0.4, 0.28]) + rng.normal(0, 0.08, 3), 0.05, 1)
    wall_color = np.clip(np.array([0.7, 0.72, 0.75]) + rng.normal(0, 0.08, 3), 0.05, 1)
    return SceneLayout(placed, 1.2, table_color, wall_color)


def look_at(eye: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """World → OpenCV camera rotation for a camera at ``eye`` looking at ``target`` (world y up)."""
    forward = target - eye
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])
    return _rot("z", roll) @ rotation


def _projected_box(obj: PlacedObject, view: CameraView, intr: Intrinsics):
    cam = (obj.model.vertices @ obj.rotation.T + obj.position - view.eye) @ view.rotation.T
    if np.any(cam[:, 2] < 0.05):
        return None
    u = intr.fx * cam[:, 0] / cam[:, 2] + intr.cx
    v = intr.fy * cam[:, 1] / cam[:, 2] + intr.cy
    return u.min(), v.min(), u.max(), v.max()


def sample_view(
    layout: SceneLayout,
    intr: Intrinsics,
    rng: np.random.Generator,
    distance: tuple[float, float] = (0.4, 1.5),
    elevation_deg: tuple[float, float] = (20, 75),
    tries: int = 60,
) -> CameraView:
    """A viewpoint at ``distance`` metres and ``elevation_deg`` above the table that sees the scene.

    Accepted when at least two category objects (or all, if fewer) have their centre in the image,
    every category object is in front of the camera, and no object's clipped 2-D box is wider than
    600 or taller than 440 px at 640x480 (the limits SPD's preprocessing drops frames for).
    """
    objects = [o for o in layout.objects if not o.is_distractor]
    centre = np.mean([o.position for o in objects], axis=0) if objects else np.zeros(3)
    need = min(2, len(objects))
    sx, sy = intr.width / 640.0, intr.height / 480.0
    view = None
    for _ in range(tries):
        d = rng.uniform(*distance)
        elevation = np.deg2rad(rng.uniform(*elevation_deg))
        azimuth = rng.uniform(0, 2 * np.pi)
        target = centre + np.array([rng.normal(0, 0.04), 0.0, rng.normal(0, 0.04)])
        eye = target + d * np.array(
            [np.cos(elevation) * np.sin(azimuth), np.sin(elevation), np.cos(elevation) * np.cos(azimuth)]
        )
        view = CameraView(look_at(eye, target, rng.normal(0, np.deg2rad(3))), eye)
        boxes = [_projected_box(o, view, intr) for o in objects]
        if any(b is None for b in boxes):
            continue
        inside = 0
        ok = True
        for b in boxes:
            cu, cv = (b[0] + b[2]) / 2, (b[1] + b[3]) / 2
            inside += 8 <= cu <= intr.width - 8 and 8 <= cv <= intr.height - 8
            w = min(b[2], intr.width) - max(b[0], 0)
            h = min(b[3], intr.height) - max(b[1], 0)
            ok &= w <= 590 * sx and h <= 430 * sy
        if ok and inside >= need:
            return view
    return view
