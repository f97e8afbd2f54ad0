"""The colour image of a rendered frame: Lambert-shaded instance colours, a wood-grain table, a graded wall.

Works on (H, W) planes, one colour channel at a time (numpy is slow on a trailing axis of 3), in
float32, as the columns of :func:`~hspose.synth.render.pixel_directions` hold them.
"""

from __future__ import annotations

import numpy as np

from .render import RenderResult, pixel_axes
from .scene import CameraView, Intrinsics, SceneLayout
from .writer import rgb_image

__all__ = ["shade", "grain_texture", "GRAIN_MARGIN"]

GRAIN_MARGIN = 64  # the texture is this much larger than the image; each frame reads a random window
_LIGHT = np.array([0.35, 1.0, 0.45])  # direction towards the light, world frame (y up), not normalised


def grain_texture(seed: int, shape: tuple[int, int]) -> np.ndarray:
    """(3, H + 64, W + 64) float32 sensor-grain planes in 8-bit units, plus 0.5 for rounding.

    Drawing 0.9 M normals per frame would cost more than the ray casting, so a process draws them
    once and every frame reads a random window.
    """
    rng = np.random.default_rng([seed, 99])
    noise = rng.standard_normal((shape[0] + GRAIN_MARGIN, shape[1] + GRAIN_MARGIN, 3), dtype=np.float32)
    texture = np.ascontiguousarray(noise.transpose(2, 0, 1)) * np.float32(0.012 * 255)
    texture += np.float32(0.5)
    return texture


def _light_factor(view: CameraView, result: RenderResult, dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """(H, W) float32 brightness of hit pixels: 0.35 ambient + 0.65 Lambert, with the (unit) normal
    turned towards the camera (|n·l| where n faces the viewer)."""
    nx, ny, nz = (result.normal[..., k] for k in range(3))
    light = (view.rotation @ _LIGHT / np.linalg.norm(_LIGHT)).astype(np.float32)
    facing = nx * dx[None, :]
    facing += ny * dy[:, None]
    facing += nz
    lambert = nx * light[0]
    lambert += ny * light[1]
    lambert += nz * light[2]
    np.negative(lambert, out=lambert, where=facing > 0)
    np.clip(lambert, 0.0, 1.0, out=lambert)
    lambert *= np.float32(0.65)
    lambert += np.float32(0.35)
    return lambert


def _wood_grain(view: CameraView, result: RenderResult, dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """(H, W) float32 wood-grain factor in world coordinates, so it stays put across views.

    world = (depth · d) @ R + eye, with d = (dx[u], dy[v], 1).
    """
    f32 = np.float32
    rotation = view.rotation.astype(f32)
    z = result.depth.astype(f32)
    wx = (rotation[0, 0] * dx)[None, :] + (rotation[1, 0] * dy + rotation[2, 0])[:, None]
    wx *= z
    wx += f32(view.eye[0])
    wz = (rotation[0, 2] * dx)[None, :] + (rotation[1, 2] * dy + rotation[2, 2])[:, None]
    wz *= z
    wz += f32(view.eye[2])
    wz *= f32(11)
    np.sin(wz, out=wz)
    wz *= f32(4)
    wx *= f32(160)
    wx += wz
    np.sin(wx, out=wx)
    wx *= f32(0.07)
    wx += f32(0.93)
    return wx


def shade(layout: SceneLayout, view: CameraView, result: RenderResult, intr: Intrinsics, texture: np.ndarray,
          rng: np.random.Generator, object_pixels: np.ndarray, owner: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB image of a rendered frame.

    ``texture`` from :func:`grain_texture`; ``object_pixels`` (flat indices of the object pixels) and
    ``owner`` (their object) as the frame assembly groups them; mesh ``len(layout.objects)`` is the table.
    """
    shape = (intr.height, intr.width)
    n = len(layout.objects)
    dx, dy = (a.astype(np.float32) for a in pixel_axes(intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height))
    factor = _light_factor(view, result, dx, dy)
    np.copyto(factor, np.linspace(0.85, 1.1, shape[0], dtype=np.float32)[:, None], where=result.index < 0)
    on_table = result.index == n
    if on_table.any():
        np.multiply(factor, _wood_grain(view, result, dx, dy), out=factor, where=on_table)
    palette = np.array(
        [obj.model.color for obj in layout.objects] + [layout.table_color, layout.wall_color], np.float64
    )
    palette = (palette * 255).astype(np.float32)
    oy, ox = int(rng.integers(0, GRAIN_MARGIN)), int(rng.integers(0, GRAIN_MARGIN))
    image = rgb_image(shape)
    channel = np.empty(shape, np.float32)
    for c in range(3):
        np.copyto(channel, palette[n + 1, c])  # the wall
        np.copyto(channel, palette[n, c], where=on_table)
        channel.reshape(-1)[object_pixels] = palette[owner, c]
        channel *= factor
        channel += texture[c, oy : oy + shape[0], ox : ox + shape[1]]  # holds the +0.5 of rounding
        np.clip(channel, 0.5, 255.5, out=channel)
        image[..., c] = channel  # truncation: clip(x, 0, 1) * 255 rounded to nearest
    return image
