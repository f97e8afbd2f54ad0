"""Where stream frames come from: an ordered folder of colour/depth pairs, or a RealSense camera.

A source yields :class:`Frame` objects, or :class:`BadFrame` for a frame that could not be read,
so that one bad file is reported and the stream goes on.

Folder layouts (frames in natural name order: ``2.png`` before ``10.png``):

* ``DIR/<frame>_color.png`` (or ``.jpg``) beside ``DIR/<frame>_depth.png`` — the NOCS layout and
  what ``hspose predict --realsense --record DIR`` writes;
* ``DIR/color/<frame>.png`` (or ``.jpg``) and ``DIR/depth/<frame>.png``.

The camera: ``--intrinsics`` / ``--depth-scale`` of the command line when given, else
``DIR/intrinsics.json`` ({fx, fy, cx, cy}, optional ``depth_scale`` in depth units per metre),
else (depth scale only) millimetres.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

import numpy as np

from hspose.data.images import load_depth_input, read_color
from hspose.extras import require
from hspose.geometry.camera import Intrinsics
from hspose.nocs_layout import natural_key

__all__ = ["Frame", "BadFrame", "folder_pairs", "folder_frames", "RealSenseSource"]

log = logging.getLogger(__name__)
_COLOR_SUFFIXES = (".png", ".jpg", ".jpeg")


class Frame(NamedTuple):
    name: str
    color: np.ndarray          # (H, W, 3) uint8 RGB
    depth: np.ndarray          # (H, W) depth units
    K: np.ndarray              # (3, 3)
    depth_scale: float         # depth units per metre
    source: str = ""           # where it came from (for messages)


class BadFrame(NamedTuple):
    name: str
    error: str
    source: str = ""


def folder_pairs(folder) -> list[tuple[str, Path, Path]]:
    """(frame name, colour path, depth path) of every pair of ``folder``, in natural order."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"--stream folder not found: {folder}")
    pairs = []
    if (folder / "color").is_dir() and (folder / "depth").is_dir():
        for depth in (folder / "depth").glob("*.png"):
            colors = [folder / "color" / f"{depth.stem}{s}" for s in _COLOR_SUFFIXES]
            pairs.append((depth.stem, next((c for c in colors if c.is_file()), colors[0]), depth))
    else:
        for depth in folder.glob("*_depth.png"):
            name = depth.name[: -len("_depth.png")]
            colors = [folder / f"{name}_color{s}" for s in _COLOR_SUFFIXES]
            pairs.append((name, next((c for c in colors if c.is_file()), colors[0]), depth))
    if not pairs:
        raise ValueError(f"--stream {folder}: no frames (expected <frame>_color.png + <frame>_depth.png, or "
                         f"color/<frame>.png + depth/<frame>.png)")
    return sorted(pairs, key=lambda p: natural_key(p[0]))


def folder_camera(folder, K=None, depth_scale: float | None = None) -> tuple[np.ndarray, float]:
    """K and depth units per metre of a folder: the given ones first, else its intrinsics.json
    (``depth_scale`` key optional), else 1000 (millimetres)."""
    path = Path(folder) / "intrinsics.json"
    data = {}
    if path.is_file() and (K is None or depth_scale is None):
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as error:
            raise ValueError(f"{path}: not valid JSON ({error})") from None
        if K is None:
            K = Intrinsics.from_json(path).as_matrix()
    if K is None:
        raise ValueError(f"--stream {folder}: no intrinsics.json in the folder; give --intrinsics")
    if depth_scale is None and isinstance(data, dict) and "depth_scale" in data:
        try:
            depth_scale = float(data["depth_scale"])
        except (TypeError, ValueError):
            raise ValueError(f"{path}: key 'depth_scale' must be a number, got {data['depth_scale']!r}") from None
        if not depth_scale > 0:
            raise ValueError(f"{path}: key 'depth_scale' must be positive, got {depth_scale}")
    return np.asarray(K, np.float64), 1000.0 if depth_scale is None else float(depth_scale)


def folder_frames(folder, K=None, depth_scale: float | None = None) -> Iterator[Frame | BadFrame]:
    """The frames of a folder, in order; a frame that fails to read is a :class:`BadFrame`."""
    K, scale = folder_camera(folder, K, depth_scale)
    for name, color_path, depth_path in folder_pairs(folder):
        try:
            color = read_color(color_path)
            depth = load_depth_input(depth_path, "depth PNG")
            if color.shape[:2] != depth.shape:
                raise ValueError(f"{color_path}: colour {color.shape[:2]} and depth {depth.shape} sizes differ")
        except (ValueError, OSError) as error:
            yield BadFrame(name, str(error), str(depth_path))
            continue
        yield Frame(name, color, depth, K, scale, str(depth_path))


class RealSenseSource:
    """Colour + depth aligned to colour from an Intel RealSense camera (extra ``hspose[camera]``).

    The depth scale and the intrinsics (of the colour stream, since depth is aligned to it) are read
    from the device. ``rs`` is the ``pyrealsense2`` module; tests pass a fake with the same API.
    """

    MAX_FAILURES = 30  # one second of frames at 30 frames/s

    def __init__(self, width: int = 640, height: int = 480, fps: int = 30, rs=None, max_frames: int | None = None):
        rs = rs if rs is not None else require("pyrealsense2", "camera", "hspose predict --realsense")
        self.rs = rs
        self.max_frames = max_frames
        self.pipeline = rs.pipeline()
        config = rs.config()
        config.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        config.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        try:
            profile = self.pipeline.start(config)
        except RuntimeError as error:
            raise ValueError(f"--realsense: could not start the camera ({error}); is it plugged in (USB 3)?") from None
        metres_per_unit = float(profile.get_device().first_depth_sensor().get_depth_scale())
        if not np.isfinite(metres_per_unit) or metres_per_unit <= 0:
            raise ValueError(f"--realsense: the device reports a depth scale of {metres_per_unit}")
        self.depth_scale = 1.0 / metres_per_unit
        intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        self.intrinsics = Intrinsics(float(intr.fx), float(intr.fy), float(intr.ppx), float(intr.ppy),
                                     int(intr.width), int(intr.height))
        self.K = self.intrinsics.as_matrix()
        self.align = rs.align(rs.stream.color)

    def __iter__(self) -> Iterator[Frame | BadFrame]:
        index, failures = 0, 0
        try:
            while self.max_frames is None or index < self.max_frames:
                if failures >= self.MAX_FAILURES:
                    raise ValueError(f"--realsense: {failures} frames in a row failed; is the camera still connected?")
                name = f"{index:06d}"
                index += 1
                try:
                    frames = self.align.process(self.pipeline.wait_for_frames())
                    depth_frame, color_frame = frames.get_depth_frame(), frames.get_color_frame()
                    if not depth_frame or not color_frame:
                        raise ValueError("the camera delivered an incomplete frame set")
                    depth = np.array(depth_frame.get_data(), dtype=np.uint16, copy=True)
                    color = np.array(color_frame.get_data(), dtype=np.uint8, copy=True)
                    if depth.shape != color.shape[:2]:
                        raise ValueError(f"aligned depth {depth.shape} and colour {color.shape[:2]} differ")
                except (RuntimeError, ValueError) as error:
                    failures += 1
                    yield BadFrame(name, str(error), "realsense")
                    continue
                failures = 0
                yield Frame(name, color, depth, self.K, self.depth_scale, "realsense")
        finally:
            self.stop()

    def stop(self) -> None:
        if self.pipeline is not None:
            self.pipeline.stop()
            self.pipeline = None
