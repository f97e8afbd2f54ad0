"""The model meshes ``prepare`` samples: OBJ reading, area-uniform surface points, farthest point sampling."""

from __future__ import annotations

import numpy as np

__all__ = ["load_obj", "sample_surface", "farthest_point_sampling"]


def load_obj(path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) float64 and triangles (F, 3) int64 of a Wavefront OBJ (polygons fanned)."""
    vertices, faces = [], []
    number = 0
    try:
        with open(path, errors="replace") as f:
            for line in f:
                number += 1
                if line.startswith("v "):
                    vertices.append([float(v) for v in line.split()[1:4]])
                elif line.startswith("f "):
                    ids = [int(token.split("/")[0]) for token in line.split()[1:]]
                    ids = [i - 1 if i > 0 else len(vertices) + i for i in ids]
                    faces.extend([ids[0], ids[k], ids[k + 1]] for k in range(1, len(ids) - 1))
    except FileNotFoundError:
        raise FileNotFoundError(f"mesh not found: {path}") from None
    except (ValueError, IndexError) as error:
        raise ValueError(f"{path}:{number}: cannot parse OBJ line ({error})") from None
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    fa = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(fa) == 0 or len(v) == 0:
        raise ValueError(f"{path}: OBJ has no faces")
    if fa.min() < 0 or fa.max() >= len(v):
        raise ValueError(f"{path}: OBJ face index out of range")
    return v, fa


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, count: int, rng: np.random.Generator
) -> np.ndarray:
    """Area-uniform random points on a triangle mesh, (count, 3)."""
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if not area.sum() > 0:
        raise ValueError("mesh has zero surface area")
    pick = rng.choice(len(faces), count, p=area / area.sum())
    a, b = rng.random((2, count, 1))
    flip = a + b > 1
    a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
    t = tri[pick]
    return t[:, 0] + a * (t[:, 1] - t[:, 0]) + b * (t[:, 2] - t[:, 0])


def farthest_point_sampling(points: np.ndarray, count: int, start: int = 0) -> np.ndarray:
    """``count`` points, each the farthest from those already chosen (starting at ``start``)."""
    chosen = np.empty(count, dtype=np.int64)
    chosen[0] = start
    distance = np.linalg.norm(points - points[start], axis=1)
    for i in range(1, count):
        chosen[i] = int(np.argmax(distance))
        distance = np.minimum(distance, np.linalg.norm(points - points[chosen[i]], axis=1))
    return points[chosen]
