"""Depth-sensor model: turns exact rendered depth into a uint16-millimetre depth image.

Every effect is switched by a field of :class:`SensorOptions` (see docs/synthetic-data.md):

* ``axial_noise``: Gaussian noise along the ray with sigma = 1.2 mm + 1.9 mm * (z - 0.4 m)^2
  (Kinect-style growth with distance).
* ``disparity_quantization``: depth snapped to 1/8-pixel disparity steps of a stereo/structured
  light sensor with a 7.5 cm baseline (steps of about 2.8 mm at 1 m, 6 mm at 1.5 m).
* ``grazing_dropout``: pixels whose surface is seen at a grazing angle lose their depth with a
  probability that rises from 0 at |cos| = 0.3 to 0.9 at |cos| = 0.05.
* ``edge_artifacts``: at depth discontinuities (> 2 cm to a 4-neighbour, or a neighbour with no
  depth) 30 % of pixels drop out and 25 % become flying pixels, interpolated towards the far side.
* ``holes``: a few random elliptical blobs of missing depth.
* Millimetre quantisation (always): round to the nearest mm, 0 = no depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SensorOptions", "apply_sensor", "axial_sigma"]


@dataclass(frozen=True)
class SensorOptions:
    axial_noise: bool = True
    disparity_quantization: bool = True
    grazing_dropout: bool = True
    edge_artifacts: bool = True
    holes: bool = True
    baseline: float = 0.075
    mean_holes: float = 1.5

    @classmethod
    def off(cls) -> SensorOptions:
        return cls(False, False, False, False, False)


def axial_sigma(z: np.ndarray) -> np.ndarray:
    """Standard deviation (metres) of the axial depth noise at depth ``z`` metres."""
    return 0.0012 + 0.0019 * (z - 0.4) ** 2


def apply_sensor(
    depth: np.ndarray,
    normal: np.ndarray,
    directions: np.ndarray,
    fx: float,
    options: SensorOptions,
    rng: np.random.Generator,
) -> np.ndarray:
    """(H, W) float metres (0 = none) → (H, W) uint16 millimetres after the enabled effects.

    ``normal`` (H, W, 3) geometric normals and ``directions`` (H*W, 3) ray directions, camera frame.
    """
    height, width = depth.shape
    valid = depth > 0
    z = depth.copy()
    if options.edge_artifacts:
        pad = np.pad(z, 1, mode="edge")
        neighbours = np.stack([pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:]])
        far = neighbours.max(axis=0)
        jump = (np.abs(neighbours - z).max(axis=0) > 0.02) | (neighbours == 0).any(axis=0)
        edge = valid & jump
        u = rng.random(z.shape)
        flying = edge & (u < 0.25) & (far > z)
        mix = rng.uniform(0.1, 0.9, size=z.shape)
        z = np.where(flying, z + mix * (far - z), z)
        z[edge & (u >= 0.25) & (u < 0.55)] = 0.0
    if options.grazing_dropout:
        d = directions.reshape(height, width, 3)
        cos = np.abs(np.einsum("hwi,hwi->hw", normal, d)) / (
            np.linalg.norm(normal, axis=-1) * np.linalg.norm(d, axis=-1) + 1e-12
        )
        p = np.clip((0.3 - cos) / 0.25, 0.0, 1.0) * 0.9
        z[valid & (rng.random(z.shape) < p)] = 0.0
    if options.holes:
        for _ in range(int(rng.poisson(options.mean_holes))):
            cy, cx = rng.uniform(0, height), rng.uniform(0, width)
            ry, rx = rng.uniform(2, 12, size=2) * (height / 480.0)
            y0, y1 = int(max(0, cy - ry)), int(min(height, cy + ry + 1))
            x0, x1 = int(max(0, cx - rx)), int(min(width, cx + rx + 1))
            yy, xx = np.mgrid[y0:y1, x0:x1]
            blob = ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 <= 1.0
            z[y0:y1, x0:x1][blob] = 0.0
    has = z > 0
    if options.axial_noise:
        z = np.where(has, z + rng.standard_normal(z.shape) * axial_sigma(z), 0.0)
    if options.disparity_quantization:
        focal_baseline = fx * options.baseline
        disparity = np.round(8.0 * focal_baseline / np.where(has, z, 1.0)) / 8.0
        z = np.where(has, focal_baseline / np.maximum(disparity, 1.0 / 8.0), 0.0)
    mm = np.where(has, np.round(z * 1000.0), 0.0)
    return np.clip(mm, 0, 65535).astype(np.uint16)
