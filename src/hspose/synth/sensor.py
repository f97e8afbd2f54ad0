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
    Edge artifacts and grazing dropout draw random numbers only for the pixels they can change, the
    axial noise one per pixel, in a fixed order: the result is a pure function of the inputs and
    ``rng``. Works in float32, far finer than the 1 mm output step.
    """
    height, width = depth.shape
    z = np.asarray(depth).astype(np.float32)  # the working copy
    valid = z > 0
    if options.edge_artifacts:
        _edge_artifacts(z, valid, rng)
    z = z.reshape(-1)
    if options.grazing_dropout:
        _grazing_dropout(z, valid, normal, directions, rng)
    if options.holes:
        _holes(z.reshape(height, width), options.mean_holes, rng)
    # Dense from here on (most pixels have depth); pixels without depth are masked out at the end.
    has = z > 0
    if options.axial_noise:
        z += _axial_noise(z, rng)
    with np.errstate(divide="ignore", invalid="ignore"):
        if options.disparity_quantization:
            z = _quantize_disparity(z, np.float32(8.0 * fx * options.baseline))  # in 1/8 px
        z *= np.float32(1000.0)
        np.round(z, out=z)
        np.clip(z, 0, 65535, out=z)
    mm = np.zeros(height * width, np.uint16)
    np.copyto(mm, z, where=has, casting="unsafe")
    return mm.reshape(height, width)


def _edge_artifacts(z: np.ndarray, valid: np.ndarray, rng: np.random.Generator) -> None:
    """In place on (H, W) ``z``: at depth jumps, 25 % of the pixels fly towards the farther side and
    30 % lose their depth."""
    height, width = z.shape
    ey, ex = np.nonzero(valid & _jumps(z))
    u = rng.random(len(ey))
    here = z[ey, ex]
    # The farthest 4-neighbour (the image border repeats the edge pixel).
    far = np.maximum(
        np.maximum(z[np.maximum(ey - 1, 0), ex], z[np.minimum(ey + 1, height - 1), ex]),
        np.maximum(z[ey, np.maximum(ex - 1, 0)], z[ey, np.minimum(ex + 1, width - 1)]),
    )
    flying = np.flatnonzero((u < 0.25) & (far > here))
    mix = rng.uniform(0.1, 0.9, size=len(flying))
    moved = here.copy()
    moved[flying] += mix * (far[flying] - here[flying])
    moved[(u >= 0.25) & (u < 0.55)] = 0.0
    z[ey, ex] = moved


def _grazing_dropout(z: np.ndarray, valid: np.ndarray, normal: np.ndarray, directions: np.ndarray,
                     rng: np.random.Generator) -> None:
    """In place on flat ``z``: pixels whose |cos| between surface normal and ray is below 0.3 drop
    out with a probability rising to 0.9."""
    f32 = np.float32
    height, width = valid.shape
    d = directions.reshape(height, width, 3)
    n = [normal[..., k].astype(f32, copy=False) for k in range(3)]
    e = [d[..., k].astype(f32, copy=False) for k in range(3)]
    dot = n[0] * e[0]
    dot += n[1] * e[1]
    dot += n[2] * e[2]
    dot *= dot
    norms = n[0] * n[0]
    norms += n[1] * n[1]
    norms += n[2] * n[2]
    norms *= _squared_lengths(directions, e)
    candidates = np.flatnonzero(valid.reshape(-1) & (dot.reshape(-1) < f32(0.09) * norms.reshape(-1)))
    cos = np.sqrt(dot.reshape(-1)[candidates]) / (np.sqrt(norms.reshape(-1)[candidates]) + f32(1e-12))
    p = np.clip((0.3 - cos) / 0.25, 0.0, 1.0) * 0.9
    z[candidates[rng.random(len(candidates)) < p]] = 0.0


def _holes(image: np.ndarray, mean_holes: float, rng: np.random.Generator) -> None:
    """In place on (H, W) ``image``: a Poisson number of elliptic holes, 2-12 px radii at 640x480."""
    height, width = image.shape
    for _ in range(int(rng.poisson(mean_holes))):
        cy, cx = rng.uniform(0, height), rng.uniform(0, width)
        ry, rx = rng.uniform(2, 12, size=2) * (height / 480.0)
        y0, y1 = int(max(0, cy - ry)), int(min(height, cy + ry + 1))
        x0, x1 = int(max(0, cx - rx)), int(min(width, cx + rx + 1))
        yy, xx = np.mgrid[y0:y1, x0:x1]
        blob = ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 <= 1.0
        image[y0:y1, x0:x1][blob] = 0.0


def _axial_noise(z: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One normal draw per pixel times :func:`axial_sigma` (computed in float32, in place)."""
    f32 = np.float32
    sigma = z - f32(0.4)
    sigma *= sigma
    sigma *= f32(0.0019)
    sigma += f32(0.0012)  # axial_sigma(z)
    sigma *= rng.standard_normal(len(z), dtype=f32)
    return sigma


def _quantize_disparity(z: np.ndarray, focal_baseline: np.float32) -> np.ndarray:
    """Depth snapped to whole steps of ``focal_baseline / z`` (1/8-px disparity), at least one step."""
    disparity = np.divide(focal_baseline, z)
    np.round(disparity, out=disparity)
    np.maximum(disparity, np.float32(1.0), out=disparity)  # at least 1/8 px
    return np.divide(focal_baseline, disparity, out=disparity)


_LENGTHS: list = [None, None]  # (directions, |d|^2 as (H, W) float32) of the last read-only directions


def _squared_lengths(directions: np.ndarray, e: list) -> np.ndarray:
    """|d|^2 per pixel; cached for a read-only ``directions`` array (pixel_directions is one)."""
    if _LENGTHS[0] is directions:
        return _LENGTHS[1]
    dd = e[0] * e[0]
    dd += e[1] * e[1]
    dd += e[2] * e[2]
    if not directions.flags.writeable:
        _LENGTHS[:] = [directions, dd]
    return dd


def _jumps(z: np.ndarray) -> np.ndarray:
    """Pixels with a 4-neighbour more than 2 cm away in depth or without depth."""
    jump = np.zeros(z.shape, bool)
    for a, b, ja, jb in (
        (z[:-1], z[1:], jump[:-1], jump[1:]),
        (z[:, :-1], z[:, 1:], jump[:, :-1], jump[:, 1:]),
    ):
        pair = np.abs(a - b) > 0.02
        pair |= a == 0
        pair |= b == 0
        ja |= pair
        jb |= pair
    return jump
