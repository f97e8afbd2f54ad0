"""Helpers of the inference tests: a ray-cast synthetic frame with known box poses and small
randomly initialised models (the trained weights do not matter for these checks).

A uniquely named module rather than ``conftest`` so that test files of several folders can be
collected in one run without importing another folder's ``conftest``."""

import numpy as np
import torch

from hspose import HSPose, HSPoseConfig
from hspose.checkpoint import save_checkpoint
from hspose.geometry.camera import REAL275

SMALL = dict(encoder_channels=(16, 16, 32, 32, 32), head_hidden=(32, 16, 16))


def rotation_about(axis, angle):
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


# (category, rotation, centre (m), full box extents (m)) of five objects on a 640x480 REAL275 frame.
OBJECTS = [
    ("bottle", rotation_about([1, 0, 0], 2.0), (-0.18, 0.05, 0.75), (0.07, 0.20, 0.07)),
    ("bowl", rotation_about([1, 0.2, 0], 2.2), (0.0, 0.10, 0.70), (0.16, 0.06, 0.16)),
    ("camera", rotation_about([0.3, 1, 0.2], 1.0), (0.17, 0.04, 0.80), (0.12, 0.09, 0.10)),
    ("can", rotation_about([1, 0, 0.1], 1.8), (-0.05, -0.12, 0.90), (0.07, 0.12, 0.07)),
    ("mug", rotation_about([0.2, 1, 0.5], 0.7), (0.14, -0.13, 0.85), (0.12, 0.09, 0.09)),
]
CATEGORIES = [o[0] for o in OBJECTS]  # the objects' category names, in order


def render_boxes(objects=OBJECTS, K=None, height=480, width=640):
    """Ray-cast oriented boxes: depth (H, W) uint16 mm (0 = no hit) and masks (M, H, W) bool."""
    K = REAL275.as_matrix() if K is None else K
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)  # z = 1
    depth = np.full((height, width), np.inf)
    owner = np.full((height, width), -1)
    for index, (_, rotation, centre, extents) in enumerate(objects):
        # slab test in the box frame: origin o = -R^T c, direction d = R^T ray
        origin = -rotation.T @ np.asarray(centre)
        direction = rays @ rotation
        half = np.asarray(extents) / 2
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-half - origin) / direction
            t2 = (half - origin) / direction
        near = np.nanmax(np.minimum(t1, t2), axis=-1)
        far = np.nanmin(np.maximum(t1, t2), axis=-1)
        hit = (near <= far) & (near > 0) & (near < depth)
        depth[hit] = near[hit]
        owner[hit] = index
    depth_mm = np.where(np.isfinite(depth), np.round(depth * 1000), 0).astype(np.uint16)
    masks = owner[None] == np.arange(len(objects))[:, None, None]
    return depth_mm, masks


def instance_id_image(masks, ids, background=255):
    """(H, W) uint8 instance-id image, as a NOCS ``_mask.png`` holds it: ``ids[i]`` where ``masks[i]``."""
    masks = np.asarray(masks, dtype=bool)
    image = np.full(masks.shape[1:], background, np.uint8)
    for mask, instance in zip(masks, ids, strict=True):
        image[mask] = instance
    return image


def small_model(preset="D0", seed=0):
    torch.manual_seed(seed)
    model = HSPose(HSPoseConfig.preset(preset, **SMALL)).eval()
    # non-trivial BatchNorm statistics, so that eval-mode normalisation is exercised
    g = torch.Generator().manual_seed(seed + 1)
    for module in model.modules():
        if isinstance(module, torch.nn.BatchNorm1d):
            module.running_mean.copy_(torch.randn(module.num_features, generator=g) * 0.1)
            module.running_var.copy_(torch.rand(module.num_features, generator=g) + 0.5)
    return model


def saved_small_model(folder, preset="D0", seed=3):
    """(model, checkpoint path): :func:`small_model` written as ``folder/model.pt``."""
    model = small_model(preset, seed)
    path = save_checkpoint(folder / "model.pt", {"model_config": model.config.to_dict(), "model": model.state_dict()})
    return model, path


def write_frame_files(folder, scene):
    """Write a small checkpoint, the scene's depth.png and its mask.png into ``folder``: (folder, checkpoint, model)."""
    from PIL import Image

    model, checkpoint = saved_small_model(folder)
    Image.fromarray(scene["depth"]).save(folder / "depth.png")
    Image.fromarray(instance_id_image(scene["masks"], range(1, len(scene["masks"]) + 1))).save(folder / "mask.png")
    return folder, checkpoint, model
