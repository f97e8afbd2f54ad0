"""Image decoding: PNGs read in full with their file named on failure, colour images, and depth.

Depth images hold integer depth units (millimetres for NOCS); ``depth_scale`` is the number of
units per metre (1000 for NOCS) wherever a function turns depth into metres. Back-projection is
:func:`hspose.geometry.camera.backproject`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = [
    "decode_depth",
    "load_depth",
    "load_depth_input",
    "read_png",
    "read_color",
    "CAMERA_NO_DEPTH",
]

# CAMERA renders write this value where no object was rendered.
CAMERA_NO_DEPTH = 32001




def read_png(path, what: str = "PNG image") -> np.ndarray:
    """Decode an image fully; a missing, truncated or corrupt file raises naming the file."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    try:
        with Image.open(path) as image:
            image.load()
            if image.mode in ("I;16", "I;16B", "I;16L"):
                array = np.asarray(image, dtype=np.uint16)
            elif image.mode == "P":
                array = np.asarray(image.convert("RGB"))
            else:
                array = np.asarray(image)
    except UnidentifiedImageError:
        raise ValueError(f"{path}: corrupt {what} (not a decodable image)") from None
    except (OSError, SyntaxError, ValueError) as error:
        raise ValueError(f"{path}: truncated or corrupt {what} ({error})") from None
    return array


def read_color(path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a colour image (grey is repeated, an alpha channel dropped)."""
    image = read_png(path, "colour image")
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    if image.ndim != 3 or image.shape[2] not in (3, 4) or image.dtype != np.uint8:
        raise ValueError(f"{path}: colour image must be 8-bit RGB, got {image.shape} {image.dtype}")
    return np.ascontiguousarray(image[:, :, :3])


def decode_depth(array: np.ndarray, where: str = "depth") -> np.ndarray:
    """(H, W) uint16 depth units from a decoded depth PNG.

    Single-channel 16-bit images (REAL275) are returned as they are. Three/four-channel 8-bit
    images (CAMERA) encode ``G·256 + R`` in Pillow's RGB order (``256·c[1] + c[2]`` in OpenCV's
    BGR order); 32001 means no depth and becomes 0. The arithmetic is done in int32 because
    ``uint8 * 256`` overflows on numpy 2.
    """
    array = np.asarray(array)
    if array.ndim == 2:
        if array.dtype == np.uint16:
            return array
        if np.issubdtype(array.dtype, np.integer):
            if array.min(initial=0) < 0 or array.max(initial=0) > 65535:
                raise ValueError(f"{where}: depth values outside uint16 range")
            return array.astype(np.uint16)
        raise ValueError(f"{where}: unsupported single-channel depth dtype {array.dtype}")
    if array.ndim == 3 and array.shape[2] in (3, 4) and array.dtype == np.uint8:
        depth = array[:, :, 1].astype(np.int32) * 256 + array[:, :, 0].astype(np.int32)
        depth[depth == CAMERA_NO_DEPTH] = 0
        return depth.astype(np.uint16)
    raise ValueError(f"{where}: unsupported depth image shape {array.shape} / dtype {array.dtype}")


def load_depth(path) -> np.ndarray:
    """(H, W) uint16 depth units (mm for NOCS) from a REAL275 or CAMERA ``_depth.png``."""
    return decode_depth(read_png(path, "depth PNG"), str(path))


def load_depth_input(path, what: str = "depth image") -> np.ndarray:
    """(H, W) depth of a user's frame (``hspose predict --depth``), refusing images that are not depth.

    Accepted, by the decoded image's mode and dtype:

    * single-channel 16-bit (PNG ``I;16``, the REAL275 / RealSense / Kinect format) or 32-bit
      integer (``I``) within 0..65535: returned as uint16;
    * single-channel float (``F``, e.g. a float TIFF): returned as float32 (NaN = no depth);
    * 8-bit three/four-channel images only when they are a plausible NOCS CAMERA encoding
      (docs/design.md §10.2: depth = 256·G + R, 32001 = no depth): every decoded value at most
      32001, and not a grey image stored as RGB. A colour photo has green values above 125 almost
      everywhere and a NOCS mask PNG has 255 backgrounds, so both are refused.

    Refused with a hint: 8-bit single-channel (``L``, ``P``, ``1``; masks and grey photos), an
    8-bit colour image that is not a CAMERA encoding, anything else. The dataset readers keep
    :func:`load_depth`, which trusts the NOCS layout.
    """
    array = read_png(path, what)
    hint = ("--depth needs a single-channel 16-bit PNG of depth units (millimetres by default, see "
            "--depth-scale), a float image, or a NOCS CAMERA-encoded depth PNG")
    if array.ndim == 2:
        if array.dtype == np.uint16:
            return array
        if array.dtype == np.uint8 or array.dtype == bool:
            raise ValueError(f"{path}: an 8-bit single-channel image (a mask or a grey picture?) is not a depth "
                             f"image; {hint}")
        if np.issubdtype(array.dtype, np.integer):
            return decode_depth(array, str(path))
        if np.issubdtype(array.dtype, np.floating):
            return array.astype(np.float32)
    elif array.ndim == 3 and array.shape[2] in (3, 4) and array.dtype == np.uint8:
        rgb = array[:, :, :3]
        grey = bool((rgb[:, :, 0] == rgb[:, :, 1]).all() and (rgb[:, :, 1] == rgb[:, :, 2]).all())
        encoded = rgb[:, :, 1].astype(np.int32) * 256 + rgb[:, :, 0].astype(np.int32)
        if not grey and int(encoded.max(initial=0)) <= CAMERA_NO_DEPTH:
            return decode_depth(array, str(path))
        kind = "a grey image stored as RGB (a mask?)" if grey else "a colour image (green values above 125)"
        raise ValueError(f"{path}: {kind}, not a depth image; {hint}")
    raise ValueError(f"{path}: image of shape {array.shape} and dtype {array.dtype} is not a depth image; {hint}")
