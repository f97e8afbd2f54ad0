"""Hand-built tiny NOCS trees: box objects ray-cast exactly, so every label has a known answer."""

from __future__ import annotations

import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image
from scipy.spatial.transform import Rotation

from hspose.geometry.camera import CAMERA25, REAL275, Intrinsics

H, W = 480, 640


@dataclass
class Model:
    name: str
    class_id: int
    boxes: list  # [(centre (3,), half (3,))] metric (Real) or NOCS (CAMERA), object frame
    synset: str = ""

    @property
    def extents(self) -> np.ndarray:
        lo = np.min([c - h for c, h in self.boxes], axis=0)
        hi = np.max([c + h for c, h in self.boxes], axis=0)
        return hi - lo


BOTTLE = Model("bottle_a_norm", 1, [(np.zeros(3), np.array([0.035, 0.1, 0.035]))])
CAMERA_OBJ = Model("camera_a_norm", 3, [(np.zeros(3), np.array([0.06, 0.05, 0.08]))])
# Mug: a body whose x width equals its z depth, the handle beyond it in +x (tight box centred).
MUG = Model(
    "mug_a_norm",
    6,
    [
        (np.array([-0.01, 0.0, 0.0]), np.array([0.04, 0.05, 0.04])),
        (np.array([0.04, 0.0, 0.0]), np.array([0.01, 0.03, 0.008])),
    ],
)
REAL_MODELS = [BOTTLE, CAMERA_OBJ, MUG]


def box_obj_text(boxes) -> str:
    lines, faces, offset = [], [], 0
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    for centre, half in boxes:
        for i in range(8):
            sign = np.array([(i >> 2) & 1, (i >> 1) & 1, i & 1]) * 2 - 1
            lines.append("v " + " ".join(f"{x:.6f}" for x in centre + sign * half))
        faces += [
            f"f {a + offset + 1} {b + offset + 1} {c + offset + 1} {d + offset + 1}" for a, b, c, d in quads
        ]
        offset += 8
    return "\n".join(lines + faces) + "\n"


def render(objects, K: Intrinsics):
    """objects: [(instance_id, boxes in NOCS units, s, R, T)] → depth_m (H, W), ids, nocs (H, W, 3)."""
    v, u = np.mgrid[0:H, 0:W]
    rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u, dtype=float)], -1).reshape(-1, 3)
    depth = np.full(len(rays), np.inf)
    ids = np.full(len(rays), 255, dtype=np.uint8)
    nocs = np.zeros((len(rays), 3))
    for inst, boxes, s, R, T in objects:
        origin = R.T @ (-T) / s
        direction = rays @ R / s  # R^T d / s as rows
        for centre, half in boxes:
            with np.errstate(divide="ignore", invalid="ignore"):
                t1 = (centre - half - origin) / direction
                t2 = (centre + half - origin) / direction
            tmin = np.nanmax(np.minimum(t1, t2), axis=1)
            tmax = np.nanmin(np.maximum(t1, t2), axis=1)
            hit = (tmax >= tmin) & (tmin > 0) & (tmin < depth)
            depth[hit] = tmin[hit]
            ids[hit] = inst
            nocs[hit] = origin + tmin[hit, None] * direction[hit]
    depth[~np.isfinite(depth)] = 0
    return depth.reshape(H, W), ids.reshape(H, W), nocs.reshape(H, W, 3)


def write_frame(prefix: Path, depth_m, ids, nocs, meta_lines, camera_encoding=False):
    prefix.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 255, (H, W, 3), dtype=np.uint8)).save(f"{prefix}_color.png")
    depth_mm = np.round(depth_m * 1000).astype(np.int32)
    if camera_encoding:
        depth_mm[depth_mm == 0] = 32001
        rgb = np.zeros((H, W, 3), dtype=np.uint8)
        rgb[..., 0] = depth_mm % 256
        rgb[..., 1] = depth_mm // 256
        Image.fromarray(rgb).save(f"{prefix}_depth.png")
    else:
        Image.fromarray(depth_mm.astype(np.uint16)).save(f"{prefix}_depth.png")
    Image.fromarray(np.repeat(ids[..., None], 3, axis=2)).save(f"{prefix}_mask.png")
    coord = nocs + 0.5
    coord[..., 2] = 1.0 - coord[..., 2]
    coord = np.clip(np.round(coord * 255), 0, 255).astype(np.uint8)
    coord[ids == 255] = 0
    Image.fromarray(coord).save(f"{prefix}_coord.png")
    Path(f"{prefix}_meta.txt").write_text("".join(line + "\n" for line in meta_lines))


def pose(euler_deg, T):
    return Rotation.from_euler("xyz", euler_deg, degrees=True).as_matrix(), np.asarray(T, dtype=float)


# Truth per frame: list of (instance id, model, R, T); X_cam = s·R·X_nocs + T with s = ‖extents‖.
REAL_FRAMES = {
    "train/scene_1/0000": [
        (1, BOTTLE, *pose([10, 30, 5], [-0.15, 0.02, 0.7])),
        (2, MUG, *pose([-20, 10, 0], [0.02, 0.03, 0.6])),  # handle towards +x: seen
        (3, CAMERA_OBJ, *pose([5, -40, 10], [0.17, -0.05, 0.8])),
    ],
    "train/scene_1/0001": [
        (2, MUG, *pose([0, -90, 0], [0.0, 0.0, 0.6])),  # handle away: hidden
        (3, CAMERA_OBJ, *pose([25, 60, -5], [0.12, 0.05, 0.75])),
    ],
    "test/scene_1/0000": [
        (1, BOTTLE, *pose([-15, 70, 0], [-0.12, 0.0, 0.65])),
        (2, MUG, *pose([-25, 20, 5], [0.08, 0.02, 0.62])),
    ],
}


def build_real_tree(root: Path, *, with_distractor=True) -> dict:
    """Raw REAL275-layout tree (train + test), returns the truth {frame: [(inst, model, s, R, T)]}."""
    truth = {}
    for split in ("real_train", "real_test"):
        folder = root / "obj_models" / split
        folder.mkdir(parents=True, exist_ok=True)
        for model in REAL_MODELS:
            (folder / f"{model.name}.obj").write_text(box_obj_text(model.boxes))
            np.savetxt(folder / f"{model.name}.txt", model.extents[None])
    for rel, objects in REAL_FRAMES.items():
        scene_objects, meta, frame_truth = [], [], []
        for inst, model, R, T in objects:
            s = float(np.linalg.norm(model.extents))
            boxes = [(c / s, h / s) for c, h in model.boxes]
            scene_objects.append((inst, boxes, s, R, T))
            meta.append(f"{inst} {model.class_id} {model.name}")
            frame_truth.append((inst, model, s, R, T))
        if with_distractor:
            meta.append("9 0 distractor_norm")
        depth, ids, nocs = render(scene_objects, REAL275)
        write_frame(root / "Real" / rel, depth, ids, nocs, meta)
        truth[rel] = frame_truth
        if rel.startswith("test"):
            scene, frame = rel.split("/")[1:]
            gts = root / "gts" / "real_test"
            gts.mkdir(parents=True, exist_ok=True)
            rts = []
            for _, _, s, R, T in frame_truth:
                m = np.eye(4)
                m[:3, :3], m[:3, 3] = s * R, T
                rts.append(m)
            with open(gts / f"results_real_test_{scene}_{frame}.pkl", "wb") as f:
                # Like NOCS's gts.zip: GT poses only, in reversed order (matching must not rely on it).
                pickle.dump({"gt_RTs": np.stack(rts[::-1]), "image_path": "x"}, f)
    return truth


CAMERA_BOX = Model(
    "0123abcd",
    4,
    [(np.zeros(3), np.array([0.3, 0.25, 0.2]) / np.linalg.norm([0.6, 0.5, 0.4]))],
    synset="02946921",
)


def build_camera_tree(root: Path) -> dict:
    """A one-frame CAMERA/train tree with the 3-channel depth encoding; NOCS = mesh × [1, 1, −1]."""
    folder = root / "obj_models" / "train" / CAMERA_BOX.synset / CAMERA_BOX.name
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "model.obj").write_text(box_obj_text(CAMERA_BOX.boxes))
    R, T = pose([20, -35, 10], [0.05, -0.02, 0.9])
    s = 0.25
    depth, ids, nocs = render([(3, CAMERA_BOX.boxes, s, R, T)], CAMERA25)
    write_frame(
        root / "CAMERA" / "train" / "00000" / "0000",
        depth,
        ids,
        nocs,
        [f"3 {CAMERA_BOX.class_id} {CAMERA_BOX.synset} {CAMERA_BOX.name}", "5 0 00000000 ffff"],
        camera_encoding=True,
    )
    return {"train/00000/0000": [(3, CAMERA_BOX, s, R, T)]}
