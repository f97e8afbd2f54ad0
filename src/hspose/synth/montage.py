"""A picture of generated frames: one row per frame, columns colour | depth | mask | NOCS map."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from hspose.fileio import atomic_write
from hspose.nocs_layout import COLOR, COORD, DEPTH, MASK

__all__ = ["make_montage"]


def _mask_colors(ids: np.ndarray) -> np.ndarray:
    out = np.full((*ids.shape, 3), 30, np.uint8)
    for value in np.unique(ids):
        if value == 255:
            continue
        rng = np.random.default_rng(int(value) * 7919)
        out[ids == value] = rng.integers(60, 256, size=3)
    return out


def _depth_colors(depth_mm: np.ndarray) -> np.ndarray:
    valid = depth_mm > 0
    out = np.zeros((*depth_mm.shape, 3), np.uint8)
    if valid.any():
        lo, hi = np.percentile(depth_mm[valid], [1, 99])
        t = np.clip((depth_mm.astype(np.float64) - lo) / max(hi - lo, 1.0), 0, 1)
        ramp = np.stack([255 * (1 - t), 255 * (0.3 + 0.7 * np.sin(np.pi * t)), 255 * t], axis=-1)
        out[valid] = ramp[valid].astype(np.uint8)
    return out


def make_montage(frame_prefixes: list[str | Path], out_png: str | Path, tile_width: int = 200) -> Path:
    """Write a montage PNG of the frames at ``frame_prefixes`` (``.../scene_1/0000``); returns its path."""
    rows = []
    for prefix in frame_prefixes:
        prefix = str(prefix)
        color = np.asarray(Image.open(f"{prefix}{COLOR}").convert("RGB"))
        depth = np.asarray(Image.open(f"{prefix}{DEPTH}"))
        mask = np.asarray(Image.open(f"{prefix}{MASK}").convert("RGB"))[:, :, 2]
        coord = np.asarray(Image.open(f"{prefix}{COORD}").convert("RGB")).copy()
        coord[mask == 255] = 0
        tiles = [color, _depth_colors(depth), _mask_colors(mask), coord]
        h = int(round(tile_width * color.shape[0] / color.shape[1]))
        tiles = [np.asarray(Image.fromarray(t).resize((tile_width, h), Image.BILINEAR)) for t in tiles]
        rows.append(np.concatenate(tiles, axis=1))
    picture = np.concatenate(rows, axis=0)
    return atomic_write(out_png, lambda handle: Image.fromarray(picture).save(handle, "PNG", optimize=True),
                        fsync=False)
