"""Pose-box overlays: project posed 3D boxes onto the colour image (pure numpy + Pillow).

Used for the qualitative figures: ground truth in white, predictions in green.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from hspose.evaluation.boxes import box_corners

__all__ = ["project_points", "box_corners", "box_edges", "draw_pose_boxes", "draw_masks", "instance_colours"]


def project_points(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pinhole projection. points (N, 3) camera frame (z forward), K (3, 3) → (N, 2) pixels (u, v).

    u = fx·x/z + s·y/z + cx, v = fy·y/z + cy. Points with z ≤ 0 give inf/nan (callers skip them).
    """
    points = np.asarray(points, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or K.shape != (3, 3):
        raise ValueError(f"project_points expects points (N, 3) and K (3, 3), got {points.shape}, {K.shape}")
    homogeneous = points @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return homogeneous[:, :2] / homogeneous[:, 2:3]


def box_edges() -> list[tuple[int, int]]:
    """The 12 edges of a box as index pairs into the NOCS corner order (corners differing in one sign)."""
    signs = np.sign(box_corners(np.ones(3)))
    return [(i, j) for i in range(8) for j in range(i + 1, 8) if int((signs[i] != signs[j]).sum()) == 1]


_AXIS_COLOURS = ((255, 0, 0), (0, 255, 0), (0, 0, 255))  # object x, y, z


def draw_pose_boxes(
    image_rgb: np.ndarray,
    K: np.ndarray,
    rotations: np.ndarray,
    translations: np.ndarray,
    sizes: np.ndarray,
    color=(0, 255, 0),
    thickness: int = 2,
    draw_axes: bool = True,
) -> np.ndarray:
    """Draw M posed boxes (and optionally their x/y/z axes in red/green/blue) onto a copy of the image.

    Args:
        image_rgb: (H, W, 3) uint8. K: (3, 3). rotations: (M, 3, 3) object → camera.
        translations: (M, 3) box centres (metres). sizes: (M, 3) full extents.
    Returns:
        (H, W, 3) uint8 image. Edges with an endpoint at z ≤ 0 are not drawn.
    """
    image_rgb = np.asarray(image_rgb)
    if image_rgb.dtype != np.uint8 or image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3) uint8, got {image_rgb.shape} {image_rgb.dtype}")
    rotations = np.asarray(rotations, np.float64).reshape(-1, 3, 3)
    translations = np.asarray(translations, np.float64).reshape(-1, 3)
    sizes = np.asarray(sizes, np.float64).reshape(-1, 3)
    if not rotations.shape[0] == translations.shape[0] == sizes.shape[0]:
        raise ValueError("rotations, translations and sizes must have the same number of boxes")
    canvas = Image.fromarray(image_rgb.copy())
    draw = ImageDraw.Draw(canvas)
    edges = box_edges()
    colour = tuple(int(c) for c in color)

    def segment(p, q, fill):
        if p[2] <= 0 or q[2] <= 0:
            return
        uv = project_points(np.stack([p, q]), K)
        if np.isfinite(uv).all():
            draw.line([tuple(uv[0]), tuple(uv[1])], fill=fill, width=thickness)

    for r, t, s in zip(rotations, translations, sizes):
        corners = box_corners(s) @ r.T + t
        for i, j in edges:
            segment(corners[i], corners[j], colour)
        if draw_axes:
            for k in range(3):
                segment(t, t + r[:, k] * s[k] / 2, _AXIS_COLOURS[k])
    return np.asarray(canvas)


def instance_colours(count: int) -> np.ndarray:
    """(count, 3) uint8 distinct saturated colours (hues spaced by the golden angle)."""
    hues = (np.arange(count) * 0.61803398875) % 1.0
    k = (np.array([5.0, 3.0, 1.0])[None] + hues[:, None] * 6.0) % 6.0
    rgb = 1.0 - np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)  # HSV → RGB at S = V = 1
    return (rgb * 255).round().astype(np.uint8)


def draw_masks(image_rgb: np.ndarray, masks: np.ndarray, colours=None, alpha: float = 0.4) -> np.ndarray:
    """Tint each instance mask (M, H, W) bool onto a copy of an (H, W, 3) uint8 image, outline fully opaque."""
    image_rgb = np.asarray(image_rgb)
    masks = np.asarray(masks, dtype=bool)
    if image_rgb.dtype != np.uint8 or image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3) uint8, got {image_rgb.shape} {image_rgb.dtype}")
    if masks.ndim != 3 or masks.shape[1:] != image_rgb.shape[:2]:
        raise ValueError(f"masks must be (M, {image_rgb.shape[0]}, {image_rgb.shape[1]}), got {masks.shape}")
    colours = instance_colours(len(masks)) if colours is None else np.asarray(colours, np.uint8).reshape(-1, 3)
    out = image_rgb.astype(np.float32)
    for mask, colour in zip(masks, colours):
        out[mask] = (1 - alpha) * out[mask] + alpha * colour
        inner = mask.copy()
        inner[1:] &= mask[:-1]
        inner[:-1] &= mask[1:]
        inner[:, 1:] &= mask[:, :-1]
        inner[:, :-1] &= mask[:, 1:]
        out[mask & ~inner] = colour
    return out.round().astype(np.uint8)
