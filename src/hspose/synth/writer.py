"""Atomic, deterministic writers for the NOCS on-disk encodings (docs/synthetic-data.md).

Every file is written to a temporary name in its folder and renamed into place, so a killed run
never leaves a half-written file under a final name.
"""

from __future__ import annotations

import io
import json
import pickle
from pathlib import Path

import numpy as np
from PIL import Image

from hspose.fileio import atomic_write_bytes

__all__ = [
    "atomic_write_bytes",
    "png_bytes",
    "write_png",
    "write_pickle",
    "write_json",
    "write_text",
    "obj_text",
    "encode_coord",
    "encode_mask",
]


def png_bytes(array: np.ndarray, compress_level: int = 3) -> bytes:
    """PNG of an (H, W) uint16 (16-bit grey) or (H, W, 3) uint8 (RGB) array; no timestamps."""
    if array.dtype == np.uint16 and array.ndim == 2:
        image = Image.fromarray(array)
    elif array.dtype == np.uint8 and array.ndim == 3 and array.shape[2] == 3:
        image = Image.fromarray(array, mode="RGB")
    else:
        raise ValueError(f"png_bytes takes (H,W) uint16 or (H,W,3) uint8, got {array.shape} {array.dtype}")
    buffer = io.BytesIO()
    image.save(buffer, format="PNG", compress_level=compress_level)
    return buffer.getvalue()


def write_png(path: Path, array: np.ndarray, compress_level: int = 3) -> None:
    atomic_write_bytes(path, png_bytes(array, compress_level), fsync=False)


def write_pickle(path: Path, obj) -> None:
    atomic_write_bytes(path, pickle.dumps(obj, protocol=4), fsync=False)


def write_json(path: Path, obj) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode(), fsync=False)


def write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode(), fsync=False)


def obj_text(vertices: np.ndarray, faces: np.ndarray) -> str:
    """Wavefront OBJ (1-based faces), 6 decimals in metres: the layout of NOCS's real_* models."""
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    return "\n".join(lines) + "\n"


def encode_coord(nocs: np.ndarray) -> np.ndarray:
    """(H, W, 3) NOCS coordinates in [0, 1] → uint8 RGB as NOCS stores them: z flipped (1 - z).

    A reader that loads the PNG as RGB, divides by 255 and sets z ← 1 − z gets ``nocs`` back
    to within 1/510.
    """
    stored = np.clip(nocs, 0.0, 1.0).copy()
    stored[..., 2] = 1.0 - stored[..., 2]
    return np.round(stored * 255.0).astype(np.uint8)


def encode_mask(instance_map: np.ndarray) -> np.ndarray:
    """(H, W) uint8 instance ids (255 background) → (H, W, 3) uint8 with the id in every channel.

    NOCS loaders read the mask as 3 channels and take channel 2; a grey reader gets the same id.
    """
    return np.repeat(instance_map[:, :, None], 3, axis=2)
