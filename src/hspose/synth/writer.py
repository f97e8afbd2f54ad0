"""Atomic, deterministic writers for the NOCS on-disk encodings (docs/synthetic-data.md).

Every file is written to a temporary name in its folder and renamed into place, so a killed run
never leaves a half-written file under a final name.
"""

from __future__ import annotations

import json
import pickle
import struct
import zlib
from pathlib import Path

import numpy as np

from hspose.fileio import atomic_write_bytes

__all__ = [
    "atomic_write_bytes",
    "PNG_STYLES",
    "png_bytes",
    "write_png",
    "write_pickle",
    "write_json",
    "write_text",
    "obj_text",
    "encode_coord",
    "encode_mask",
]


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# PNG row filters (the byte before every row), applied here with numpy.
FILTER_NONE, FILTER_SUB, FILTER_UP = 0, 1, 2
# Sensor grain and depth noise leave little for LZ77 matches to find: after a Sub filter, Huffman
# coding alone is as small and several times faster. Label-like images (mask, coord) are runs.
PNG_STYLES = {
    "photo": (FILTER_SUB, zlib.Z_HUFFMAN_ONLY),
    "labels": (FILTER_UP, zlib.Z_DEFAULT_STRATEGY),
    "runs": (FILTER_UP, zlib.Z_RLE),
}


def _png_chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(data, zlib.crc32(tag)))


def png_bytes(array: np.ndarray, compress_level: int = 3, style: str = "labels") -> bytes:
    """PNG of an (H, W) uint16 (16-bit grey) or (H, W, 3) uint8 (RGB) array; no timestamps.

    ``compress_level`` is the zlib level (0 = stored); ``style`` picks the row filter and zlib
    strategy (:data:`PNG_STYLES`). The bytes depend only on the arguments.
    """
    if array.dtype == np.uint16 and array.ndim == 2:
        height, width = array.shape
        rows = array.astype(">u2").view(np.uint8).reshape(height, 2 * width)
        bpp, header = 2, struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    elif array.dtype == np.uint8 and array.ndim == 3 and array.shape[2] == 3:
        height, width = array.shape[:2]
        rows = np.ascontiguousarray(array).reshape(height, 3 * width)
        bpp, header = 3, struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    else:
        raise ValueError(f"png_bytes takes (H,W) uint16 or (H,W,3) uint8, got {array.shape} {array.dtype}")
    if style not in PNG_STYLES:
        raise ValueError(f"png style must be one of {sorted(PNG_STYLES)}, got {style!r}")
    if not 0 <= compress_level <= 9:
        raise ValueError(f"compress_level must be in 0..9, got {compress_level}")
    kind, strategy = PNG_STYLES[style]
    if compress_level == 0:
        kind = FILTER_NONE
    filtered = np.empty((height, rows.shape[1] + 1), np.uint8)
    filtered[:, 0] = kind
    body = filtered[:, 1:]
    if kind == FILTER_SUB:
        body[:, :bpp] = rows[:, :bpp]
        np.subtract(rows[:, bpp:], rows[:, :-bpp], out=body[:, bpp:])
    elif kind == FILTER_UP:
        body[:1] = rows[:1]
        np.subtract(rows[1:], rows[:-1], out=body[1:])
    else:
        body[:] = rows
    deflate = zlib.compressobj(compress_level, zlib.DEFLATED, 15, 9, strategy)
    data = deflate.compress(filtered) + deflate.flush()
    return b"".join(
        [PNG_SIGNATURE, _png_chunk(b"IHDR", header), _png_chunk(b"IDAT", data), _png_chunk(b"IEND", b"")]
    )


def write_png(path: Path, array: np.ndarray, compress_level: int = 3, style: str = "labels") -> None:
    atomic_write_bytes(path, png_bytes(array, compress_level, style), fsync=False)


def write_pickle(path: Path, obj) -> None:
    atomic_write_bytes(path, pickle.dumps(obj, protocol=4), fsync=False)


def write_json(path: Path, obj) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode(), fsync=False)


def write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode(), fsync=False)


def obj_text(vertices: np.ndarray, faces: np.ndarray) -> str:
    """Wavefront OBJ (1-based faces), 6 decimals in metres: the layout of NOCS's real_* models."""
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    f = np.asarray(faces, np.int64).reshape(-1, 3) + 1
    if not len(v) and not len(f):
        return "\n"
    # One %-format over the whole table: the same text as per-line f"{x:.6f}", several times faster.
    return ("v %.6f %.6f %.6f\n" * len(v)) % tuple(v.ravel().tolist()) + ("f %d %d %d\n" * len(f)) % tuple(
        f.ravel().tolist()
    )


def encode_coord(nocs: np.ndarray) -> np.ndarray:
    """(..., 3) NOCS coordinates in [0, 1] → uint8 RGB as NOCS stores them: z flipped (1 - z).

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
    out = np.empty((*instance_map.shape, 3), np.uint8)
    for c in range(3):
        out[..., c] = instance_map
    return out
