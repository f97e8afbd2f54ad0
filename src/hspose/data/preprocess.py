"""From a depth image and an instance mask to the network's input cloud: one path for training,
evaluation and the inference API.

The crop follows the official pipeline: a square window on a 40-pixel grid around the 2D box
(``get_bbox``), optionally jittered by dynamic zoom-in (training), resampled to 256² with nearest
neighbour. Because the warp has no rotation, the source pixel of each crop row/column is computed
analytically (as OpenCV's nearest ``warpAffine`` rounds it), instead of warping a coordinate map.
Valid pixels (mask and finite depth > 0) of the crop are back-projected with their original-image
u, v and sampled to ``num_points``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from hspose.geometry.camera import Intrinsics
from hspose.geometry.image_boxes import bbox_from_mask

__all__ = [
    "Crop",
    "NotEnoughPoints",
    "square_window",
    "window_crop",
    "dzi_crop",
    "crop_indices",
    "crop_image",
    "mask_border_noise",
    "check_depth",
    "sample_points",
    "crop_points",
    "object_points",
    "frame_object_points",
    "CROP_SIZE",
    "NUM_POINTS",
]

CROP_SIZE = 256
NUM_POINTS = 1028


class Crop(NamedTuple):
    """A square crop: centre (pixels, x = column, y = row) and side length in pixels."""

    center_x: float
    center_y: float
    scale: float


class NotEnoughPoints(ValueError):
    """Fewer valid depth points than required (``count`` says how many there were)."""

    def __init__(self, message: str, count: int):
        super().__init__(message)
        self.count = count


def square_window(bbox_y1x1y2x2, height: int = 480, width: int = 640) -> tuple[int, int, int, int]:
    """The official ``get_bbox``: square window (rmin, rmax, cmin, cmax), side (max(h, w)//40 + 1)·40 ≤ 440,
    centred on the box and shifted to lie inside the image."""
    y1, x1, y2, x2 = (int(v) for v in bbox_y1x1y2x2)
    window = min((max(y2 - y1, x2 - x1) // 40 + 1) * 40, 440)
    center_r, center_c = (y1 + y2) // 2, (x1 + x2) // 2
    half = int(window / 2)
    rmin, rmax, cmin, cmax = center_r - half, center_r + half, center_c - half, center_c + half
    if rmin < 0:
        rmax, rmin = rmax - rmin, 0
    if cmin < 0:
        cmax, cmin = cmax - cmin, 0
    if rmax > height:
        rmin, rmax = rmin - (rmax - height), height
    if cmax > width:
        cmin, cmax = cmin - (cmax - width), width
    return rmin, rmax, cmin, cmax


def window_crop(window, height: int = 480, width: int = 640) -> Crop:
    """Evaluation crop: the window itself (no zoom-in, no padding)."""
    rmin, rmax, cmin, cmax = window
    scale = min(float(max(rmax - rmin, cmax - cmin)), float(max(height, width)))
    return Crop(0.5 * (cmin + cmax), 0.5 * (rmin + rmax), scale)


def dzi_crop(
    window,
    rng: np.random.Generator,
    height: int = 480,
    width: int = 640,
    *,
    scale_ratio: float = 0.25,
    shift_ratio: float = 0.25,
    pad_scale: float = 1.5,
) -> Crop:
    """Training crop, dynamic zoom-in (``DZI_TYPE='uniform'``): centre shift U(±0.25)·(w, h),
    side max(h, w)·U(0.75, 1.25)·1.5, capped at max(H, W)."""
    rmin, rmax, cmin, cmax = window
    bh, bw = rmax - rmin, cmax - cmin
    ratio = 1.0 + scale_ratio * (2.0 * rng.random() - 1.0)
    shift = shift_ratio * (2.0 * rng.random(2) - 1.0)
    cx = 0.5 * (cmin + cmax) + bw * shift[0]
    cy = 0.5 * (rmin + rmax) + bh * shift[1]
    scale = min(max(bh, bw) * ratio * pad_scale, float(max(height, width)))
    return Crop(float(cx), float(cy), float(scale))


def crop_indices(crop: Crop, height: int, width: int, size: int = CROP_SIZE):
    """Source row and column of every crop row/column: floor(c + (i − size/2)·scale/size + 0.5).

    Returns (rows (size,), cols (size,)) int64; entries outside the image are −1.
    """
    step = crop.scale / size
    offsets = (np.arange(size, dtype=np.float64) - size / 2.0) * step
    rows = np.floor(crop.center_y + offsets + 0.5).astype(np.int64)
    cols = np.floor(crop.center_x + offsets + 0.5).astype(np.int64)
    rows[(rows < 0) | (rows >= height)] = -1
    cols[(cols < 0) | (cols >= width)] = -1
    return rows, cols


def crop_image(image: np.ndarray, rows: np.ndarray, cols: np.ndarray, fill=0) -> np.ndarray:
    """Nearest resampling of (H, W, ...) ``image`` at the given rows/cols; −1 gives ``fill``."""
    out = image[np.ix_(np.maximum(rows, 0), np.maximum(cols, 0))]
    outside = (rows < 0)[:, None] | (cols < 0)[None, :]
    if outside.any():
        out = out.copy()
        out[outside] = fill
    return out


def mask_border_noise(mask: np.ndarray, rng: np.random.Generator, p: float = 0.5) -> np.ndarray:
    """Official ``defor_2D`` with probability ``p``: the band where a 1-pixel erosion and dilation
    with OpenCV's 2×2 elliptical kernel (pixel, left and upper neighbours) differ is set at random
    half to 0 and half to 1. Returns a new (S, S) bool mask."""
    mask = np.asarray(mask, dtype=bool)
    draw = rng.random()
    if draw > p:
        return mask.copy()
    up = np.vstack([mask[:1], mask[:-1]])  # out-of-image neighbours repeat the pixel: ignored
    left = np.hstack([mask[:, :1], mask[:, :-1]])
    erode = mask & up & left
    dilate = mask | up | left
    band = np.flatnonzero(erode != dilate)
    out = mask.copy()
    if band.size == 0:
        return out
    values = np.ones(band.size, dtype=bool)
    values[rng.choice(band.size, band.size // 2, replace=False)] = False
    out.reshape(-1)[band] = values
    return out


def sample_points(points: np.ndarray, num_points: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) → (num_points, 3): a random subset without replacement when n ≥ num_points, else
    exact tiling (n // k copies of the list, then its first n % k points)."""
    count = len(points)
    if count == 0:
        raise NotEnoughPoints("cannot sample from an empty cloud", 0)
    if count >= num_points:
        return points[rng.choice(count, num_points, replace=False)]
    repeats, rest = divmod(num_points, count)
    return np.concatenate([np.tile(points, (repeats, 1)), points[:rest]], axis=0)


def _intrinsics(K) -> tuple[float, float, float, float]:
    if isinstance(K, Intrinsics):
        return K.fx, K.fy, K.cx, K.cy
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be an Intrinsics or a (3, 3) matrix, got shape {K.shape}")
    return float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])


def check_depth(depth, *, require_valid: bool = False) -> np.ndarray:
    """``depth`` as an (H, W) integer or float array; ValueError otherwise.

    ``require_valid``: also refuse an image with no valid pixel (every value zero, negative or NaN).
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {depth.shape}")
    if depth.dtype == bool or not (np.issubdtype(depth.dtype, np.integer) or np.issubdtype(depth.dtype, np.floating)):
        raise ValueError(f"depth must be an integer or float image, got dtype {depth.dtype}")
    if require_valid:
        valid = np.isfinite(depth) & (depth > 0) if np.issubdtype(depth.dtype, np.floating) else depth > 0
        if not valid.any():
            raise ValueError("depth has no valid pixel: every value is zero, negative or NaN")
    return depth


def crop_points(
    depth_mm: np.ndarray,
    mask: np.ndarray,
    K,
    crop: Crop,
    *,
    size: int = CROP_SIZE,
    depth_scale: float = 1000.0,
    rng: np.random.Generator | None = None,
    mask_noise_p: float = 0.0,
) -> np.ndarray:
    """All back-projected valid pixels of the ``size``² nearest crop, row-major, (n, 3) float32 metres.

    ``mask_noise_p > 0`` applies :func:`mask_border_noise` to the crop mask (needs ``rng``).
    """
    fx, fy, cx, cy = _intrinsics(K)
    height, width = depth_mm.shape
    rows, cols = crop_indices(crop, height, width, size)
    depth_crop = crop_image(depth_mm, rows, cols)
    mask_crop = crop_image(mask, rows, cols, fill=False)
    if mask_noise_p > 0:
        if rng is None:
            raise ValueError("mask noise needs an rng")
        mask_crop = mask_border_noise(mask_crop, rng, mask_noise_p)
    if np.issubdtype(depth_crop.dtype, np.floating):
        # NaN and negative depth are missing measurements, never points.
        valid = mask_crop & (np.nan_to_num(depth_crop, nan=0.0, posinf=0.0, neginf=0.0) > 0)
    else:
        valid = mask_crop & (depth_crop > 0)
    r, c = np.nonzero(valid)
    z = depth_crop[r, c].astype(np.float32) / np.float32(depth_scale)
    u = cols[c].astype(np.float32)
    v = rows[r].astype(np.float32)
    return np.stack(
        [(u - np.float32(cx)) * z / np.float32(fx), (v - np.float32(cy)) * z / np.float32(fy), z], axis=-1
    )


def object_points(
    depth_mm: np.ndarray,
    mask: np.ndarray,
    K,
    window,
    *,
    num_points: int = NUM_POINTS,
    rng: np.random.Generator,
    min_points: int = 50,
    depth_scale: float = 1000.0,
    mask_noise_p: float = 0.0,
    size: int = CROP_SIZE,
) -> np.ndarray:
    """(num_points, 3) float32 metres of one object.

    Args:
        depth_mm: (H, W) depth in units of 1/``depth_scale`` m (mm by default); NaN/≤0 invalid.
        mask: (H, W) bool instance mask.
        K: ``Intrinsics`` or (3, 3).
        window: a :class:`Crop`, or an (rmin, rmax, cmin, cmax) window (cropped as in evaluation).
    Raises:
        NotEnoughPoints: fewer than ``min_points`` valid pixels in the crop.
    """
    depth_mm = check_depth(depth_mm)
    mask = np.asarray(mask)
    if mask.shape != depth_mm.shape:
        raise ValueError(f"mask shape {mask.shape} does not match depth shape {depth_mm.shape}")
    if mask.dtype != bool:
        raise ValueError(f"mask must be bool, got dtype {mask.dtype} (use mask != 0)")
    crop = window if isinstance(window, Crop) else window_crop(window, *depth_mm.shape)
    points = crop_points(
        depth_mm, mask, K, crop, size=size, depth_scale=depth_scale, rng=rng, mask_noise_p=mask_noise_p
    )
    if len(points) < max(min_points, 1):
        raise NotEnoughPoints(
            f"{len(points)} points with depth in the crop, need at least {max(min_points, 1)}", len(points)
        )
    return sample_points(points, num_points, rng)


def mix_outliers(object_cloud: np.ndarray, background_cloud: np.ndarray, ratio: float, num_points: int,
                 rng: np.random.Generator) -> np.ndarray:
    """The supplementary's noise study: ``round(ratio·N)`` background points and the rest object points.

    Both parts are sampled like any cloud (random subset, or tiling when too few); without any
    background point in the crop the cloud stays clean.
    """
    if not 0.0 <= ratio < 1.0:
        raise ValueError(f"outlier ratio must be in [0, 1), got {ratio}")
    outliers = int(round(ratio * num_points)) if len(background_cloud) else 0
    parts = [sample_points(object_cloud, num_points - outliers, rng)]
    if outliers:
        parts.append(sample_points(background_cloud, outliers, rng))
    cloud = np.concatenate(parts, axis=0)
    return cloud[rng.permutation(len(cloud))]


def frame_object_points(
    depth_mm: np.ndarray,
    K,
    masks: np.ndarray,
    bboxes: np.ndarray | None = None,
    num_points: int = NUM_POINTS,
    rng: np.random.Generator | None = None,
    *,
    min_points: int = 2,
    depth_scale: float = 1000.0,
    outlier_ratio: float = 0.0,
):
    """Evaluation / inference input of every object of one frame.

    Args:
        depth_mm: (H, W) depth; masks: (M, H, W) bool; bboxes: (M, 4) y1x1y2x2 or None (from the masks).
        min_points: fewer valid crop pixels skips the object (the official evaluation needs 2).
        outlier_ratio: share of each cloud drawn from the crop's background pixels with depth
            (everything outside the object's mask), for the noise-resistance study.
    Returns:
        points (M', N, 3) float32, kept_indices (M',) int64, skipped: list of (index, reason).
    """
    if rng is None:
        raise ValueError("frame_object_points needs an explicit numpy Generator (rng=...)")
    depth_mm = check_depth(depth_mm)
    masks = np.asarray(masks)
    if masks.ndim != 3 or masks.shape[1:] != depth_mm.shape:
        raise ValueError(f"masks must be (M, {depth_mm.shape[0]}, {depth_mm.shape[1]}), got {masks.shape}")
    if masks.dtype != bool:
        raise ValueError(f"masks must be bool, got dtype {masks.dtype} (use masks != 0)")
    if bboxes is not None:
        bboxes = np.asarray(bboxes)
        if bboxes.shape != (len(masks), 4):
            raise ValueError(f"bboxes must be ({len(masks)}, 4) y1x1y2x2, got {bboxes.shape}")
    height, width = depth_mm.shape
    clouds, kept, skipped = [], [], []
    for index in range(len(masks)):
        box = bboxes[index] if bboxes is not None else bbox_from_mask(masks[index])
        if box is None:
            skipped.append((index, "empty mask"))
            continue
        crop = window_crop(square_window(box, height, width), height, width)
        try:
            cloud = object_points(
                depth_mm,
                masks[index],
                K,
                crop,
                num_points=num_points,
                rng=rng,
                min_points=min_points,
                depth_scale=depth_scale,
            )
        except NotEnoughPoints as error:
            skipped.append((index, f"too few points with depth: {error}"))
            continue
        if outlier_ratio:
            inside = crop_points(depth_mm, masks[index], K, crop, depth_scale=depth_scale)
            background = crop_points(depth_mm, ~masks[index], K, crop, depth_scale=depth_scale)
            cloud = mix_outliers(inside, background, outlier_ratio, num_points, rng)
        clouds.append(cloud)
        kept.append(index)
    points = np.stack(clouds) if clouds else np.zeros((0, num_points, 3), dtype=np.float32)
    return points, np.asarray(kept, dtype=np.int64), skipped
