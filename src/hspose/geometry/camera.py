"""Pinhole camera intrinsics as data (the REAL275 and CAMERA25 cameras, or any user K), back-projection."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["Intrinsics", "REAL275", "CAMERA25", "backproject"]


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels, image size in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int = 640
    height: int = 480

    def as_matrix(self) -> np.ndarray:
        """(3, 3) float64 K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def as_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width,
                "height": self.height}

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same camera at another image size (pixel units scale with the image)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, width, height)

    @classmethod
    def from_matrix(cls, K, width: int = 640, height: int = 480) -> Intrinsics:
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"intrinsics matrix must be (3, 3), got {K.shape}")
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    @classmethod
    def from_dict(cls, data: dict, where: str = "intrinsics") -> Intrinsics:
        def number(key, kind=float, default=None):
            if key not in data and default is None:
                raise ValueError(f"{where}: needs fx, fy, cx, cy (or K), missing {key!r}")
            value = data.get(key, default)
            try:
                if isinstance(value, bool):
                    raise TypeError
                return kind(value)
            except (TypeError, ValueError):
                raise ValueError(f"{where}: key {key!r} must be a number, got {value!r}") from None

        if "K" in data:
            try:
                return cls.from_matrix(data["K"], number("width", int, 640), number("height", int, 480))
            except (TypeError, ValueError) as error:
                raise ValueError(f"{where}: key 'K' must be a 3x3 matrix of numbers ({error})") from None
        return cls(number("fx"), number("fy"), number("cx"), number("cy"), number("width", int, 640),
                   number("height", int, 480))

    @classmethod
    def from_json(cls, path, key: str | None = None) -> Intrinsics:
        """Read ``{"fx":…, "fy":…, "cx":…, "cy":…, "width":…, "height":…}`` (or ``"K"``).

        A file with one entry per dataset (e.g. ``{"Real": {...}, "CAMERA": {...}}``) is read with
        ``key``; without ``key`` a file holding a single such entry is accepted.
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"intrinsics file not found: {path}")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as error:
            raise ValueError(f"{path}: not valid JSON ({error})") from None
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a JSON object")
        if "fx" in data or "K" in data:
            return cls.from_dict(data, str(path))
        if key is not None and key in data and isinstance(data[key], dict):
            return cls.from_dict(data[key], f"{path}[{key!r}]")
        entries = [v for v in data.values() if isinstance(v, dict)]
        if key is None and len(entries) == 1:
            return cls.from_dict(entries[0], str(path))
        raise ValueError(f"{path}: no intrinsics for {key!r}; keys: {sorted(data)}")


REAL275 = Intrinsics(591.0125, 590.16775, 322.525, 244.11084, 640, 480)
CAMERA25 = Intrinsics(577.5, 577.5, 319.5, 239.5, 640, 480)


def _as_K(K) -> np.ndarray:
    if isinstance(K, Intrinsics):
        return K.as_matrix()
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be an Intrinsics or a (3, 3) matrix, got shape {K.shape}")
    return K


def backproject(depth_m: np.ndarray, K, mask: np.ndarray | None = None) -> np.ndarray:
    """Camera-frame points of the valid pixels, row-major order.

    Args:
        depth_m: (H, W) depth in metres; NaN, inf and values <= 0 are invalid.
        K: ``Intrinsics`` or (3, 3) matrix.
        mask: optional (H, W) bool, pixels to keep.
    Returns:
        (N, 3) float32, x = (u − cx)·z/fx, y = (v − cy)·z/fy.
    """
    depth_m = np.asarray(depth_m)
    if depth_m.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {depth_m.shape}")
    K = _as_K(K)
    valid = np.isfinite(depth_m) & (depth_m > 0)
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != depth_m.shape:
            raise ValueError(f"mask shape {mask.shape} does not match depth shape {depth_m.shape}")
        valid &= mask.astype(bool)
    v, u = np.nonzero(valid)
    z = depth_m[v, u].astype(np.float64)
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    return np.stack([x, y, z], axis=-1).astype(np.float32)
