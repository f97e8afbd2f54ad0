"""Atomic, deterministic writers for the NOCS on-disk encodings (docs/synthetic-data.md); PNGs by OpenCV.

Every file is written to a temporary name in its folder and renamed into place, so a killed run
never leaves a half-written file under a final name.
"""

from __future__ import annotations

import functools
import zlib
from pathlib import Path

import numpy as np

from hspose.fileio import atomic_write_bytes, atomic_write_json, atomic_write_pickle, atomic_write_text

__all__ = [
    "PNG_STYLES",
    "png_bytes",
    "rgb_image",
    "write_png",
    "write_pickle",
    "write_json",
    "write_text",
    "obj_text",
    "encode_coord",
    "encode_mask",
]


# Row filter and zlib strategy per kind of image. Sensor grain and depth noise leave little for LZ77
# matches to find: after a Sub filter, Huffman coding alone is as small and several times faster.
# Label-like images (mask, coord) are runs.
PNG_STYLES = {
    "photo": ("sub", zlib.Z_HUFFMAN_ONLY),
    "labels": ("up", zlib.Z_DEFAULT_STRATEGY),
    "runs": ("up", zlib.Z_RLE),
}


@functools.cache
def _opencv_png_options() -> tuple:
    import cv2

    filters = {"none": cv2.IMWRITE_PNG_FILTER_NONE, "sub": cv2.IMWRITE_PNG_FILTER_SUB,
               "up": cv2.IMWRITE_PNG_FILTER_UP}
    strategies = {zlib.Z_HUFFMAN_ONLY: cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
                  zlib.Z_DEFAULT_STRATEGY: cv2.IMWRITE_PNG_STRATEGY_DEFAULT, zlib.Z_RLE: cv2.IMWRITE_PNG_STRATEGY_RLE}
    return cv2, filters, strategies


def rgb_image(shape: tuple[int, ...], fill: int | None = None) -> np.ndarray:
    """A ``(*shape, 3)`` uint8 RGB array stored in OpenCV's BGR order (a channel-reversed view).

    OpenCV encodes BGR; an image built in such an array reaches it without a copy
    (:func:`png_bytes` reverses the view back). A plain RGB array works too, after a 1-3 ms copy.
    """
    buffer = np.empty((*shape, 3), np.uint8) if fill is None else np.full((*shape, 3), fill, np.uint8)
    return buffer[..., ::-1]


def png_bytes(array: np.ndarray, compress_level: int = 3, style: str = "labels") -> bytes:
    """PNG of an (H, W) uint16 (16-bit grey) or (H, W, 3) uint8 (RGB) array, encoded by OpenCV.

    ``compress_level`` is the zlib level (0 = stored); ``style`` picks the row filter and zlib
    strategy (:data:`PNG_STYLES`). The bytes depend only on the arguments (and the OpenCV build).
    OpenCV rather than Pillow, or the numpy + zlib encoder hspose had before: on the same synth
    frames (640x480, level 1, the same filter and strategy), OpenCV took 0.96-1.03x the time of
    that encoder and Pillow 2.66-2.69x (``benchmarks/bench_png.py``, 7 interleaved rounds, three runs
    on the shared 2-core machine; Pillow cannot choose the row filter); all decode to the same arrays.
    """
    if array.dtype == np.uint16 and array.ndim == 2:
        image = array
    elif array.dtype == np.uint8 and array.ndim == 3 and array.shape[2] == 3:
        image = np.ascontiguousarray(array[:, :, ::-1])  # no copy for an rgb_image()
    else:
        raise ValueError(f"png_bytes takes (H,W) uint16 or (H,W,3) uint8, got {array.shape} {array.dtype}")
    if style not in PNG_STYLES:
        raise ValueError(f"png style must be one of {sorted(PNG_STYLES)}, got {style!r}")
    if not 0 <= compress_level <= 9:
        raise ValueError(f"compress_level must be in 0..9, got {compress_level}")
    cv2, filters, strategies = _opencv_png_options()
    kind, strategy = PNG_STYLES[style]
    # The level first: OpenCV resets the strategy when it reads the level.
    params = [cv2.IMWRITE_PNG_COMPRESSION, compress_level, cv2.IMWRITE_PNG_STRATEGY, strategies[strategy],
              cv2.IMWRITE_PNG_FILTER, filters["none" if compress_level == 0 else kind]]
    ok, data = cv2.imencode(".png", image, params)
    if not ok:
        raise ValueError(f"OpenCV could not encode a {array.shape} {array.dtype} PNG")
    return data.tobytes()


def write_png(path: Path, array: np.ndarray, compress_level: int = 3, style: str = "labels") -> None:
    atomic_write_bytes(path, png_bytes(array, compress_level, style), fsync=False)


def write_pickle(path: Path, obj) -> None:
    atomic_write_pickle(path, obj, fsync=False, protocol=4)


def write_json(path: Path, obj) -> None:
    atomic_write_json(path, obj, fsync=False, indent=2, sort_keys=True)


def write_text(path: Path, text: str) -> None:
    atomic_write_text(path, text, fsync=False)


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
    out = rgb_image(instance_map.shape)
    for c in range(3):
        out[..., c] = instance_map
    return out
