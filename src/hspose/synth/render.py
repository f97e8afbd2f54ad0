"""CPU ray casting of triangle meshes given in the camera frame.

One ray per pixel through the *integer* pixel centre (u, v), the convention of the NOCS/OpenCV
back-projection x = (u - cx) z / fx. Ray directions have z = 1, so the hit distance along the
ray is the z-depth itself. ``embree`` (embreex, called directly) is the production backend; the
numpy z-buffer computes the same exact ray-plane intersections with no dependency and serves as
the test oracle.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

__all__ = ["RenderResult", "pixel_directions", "render", "clip_polygon_near", "table_triangles"]

NEAR = 0.02


@dataclass
class RenderResult:
    """``depth`` (H, W) float64 metres (0 = no hit); ``index`` (H, W) int32 mesh index (-1 = none);
    ``normal`` (H, W, 3) float32 unnormalised geometric normal in the camera frame."""

    depth: np.ndarray
    index: np.ndarray
    normal: np.ndarray


@lru_cache(maxsize=8)
def pixel_directions(fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> np.ndarray:
    """(H*W, 3) float32 ray directions (z = 1) through integer pixel centres, row-major."""
    v, u = np.mgrid[0:height, 0:width]
    d = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u, dtype=np.float64)], axis=-1)
    d = d.reshape(-1, 3).astype(np.float32)
    d.setflags(write=False)
    return d


def clip_polygon_near(polygon: np.ndarray, near: float = NEAR) -> np.ndarray:
    """Clip a convex camera-frame polygon (K, 3) to z >= near (Sutherland-Hodgman, one plane)."""
    out = []
    for i in range(len(polygon)):
        a, b = polygon[i], polygon[(i + 1) % len(polygon)]
        a_in, b_in = a[2] >= near, b[2] >= near
        if a_in:
            out.append(a)
        if a_in != b_in:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.asarray(out, dtype=np.float64).reshape(-1, 3)


def table_triangles(corners_cam: np.ndarray) -> np.ndarray:
    """Fan triangles (T, 3, 3) float32 of the table quad after near-plane clipping (maybe empty)."""
    poly = clip_polygon_near(corners_cam)
    if len(poly) < 3:
        return np.zeros((0, 3, 3), np.float32)
    return np.stack([np.stack([poly[0], poly[i], poly[i + 1]]) for i in range(1, len(poly) - 1)]).astype(
        np.float32
    )


def _render_embree(meshes, directions, shape) -> RenderResult:
    from embreex import rtcore_scene
    from embreex.mesh_construction import TriangleMesh

    scene = rtcore_scene.EmbreeScene()
    geom_to_mesh = []
    for i, tris in enumerate(meshes):
        if len(tris):
            TriangleMesh(scene, np.ascontiguousarray(tris, dtype=np.float32))
            geom_to_mesh.append(i)
    height, width = shape
    if not geom_to_mesh:
        return RenderResult(np.zeros(shape), np.full(shape, -1, np.int32), np.zeros((*shape, 3), np.float32))
    origins = np.zeros_like(directions)
    hit = scene.run(origins, directions, query="INTERSECT", output=1)
    geom = hit["geomID"]
    ok = geom >= 0
    index = np.full(geom.shape, -1, np.int32)
    index[ok] = np.asarray(geom_to_mesh, np.int32)[geom[ok]]
    depth = np.where(ok, hit["tfar"].astype(np.float64), 0.0)
    normal = np.where(ok[:, None], hit["Ng"], 0).astype(np.float32)
    return RenderResult(depth.reshape(shape), index.reshape(shape), normal.reshape(height, width, 3))


def _render_zbuffer(meshes, directions, shape, fx, fy, cx, cy, chunk=2_000_000) -> RenderResult:
    height, width = shape
    all_pix, all_t, all_mesh, all_normal = [], [], [], []
    for mesh_index, tris in enumerate(meshes):
        tris = np.asarray(tris, dtype=np.float64)
        if not len(tris):
            continue
        tris = tris[np.all(tris[:, :, 2] >= NEAR * 0.999, axis=1)]  # callers clip; this guards division
        if not len(tris):
            continue
        u = fx * tris[:, :, 0] / tris[:, :, 2] + cx
        v = fy * tris[:, :, 1] / tris[:, :, 2] + cy
        u0 = np.clip(np.ceil(u.min(1) - 1e-6), 0, width).astype(np.int64)
        u1 = np.clip(np.floor(u.max(1) + 1e-6), -1, width - 1).astype(np.int64)
        v0 = np.clip(np.ceil(v.min(1) - 1e-6), 0, height).astype(np.int64)
        v1 = np.clip(np.floor(v.max(1) + 1e-6), -1, height - 1).astype(np.int64)
        bw, bh = np.maximum(u1 - u0 + 1, 0), np.maximum(v1 - v0 + 1, 0)
        counts = bw * bh
        normal = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
        plane = np.einsum("fi,fi->f", normal, tris[:, 0])
        edges = [np.cross(tris[:, a], tris[:, b]) for a, b in ((0, 1), (1, 2), (2, 0))]
        start = 0
        while start < len(tris):
            # Take triangles until the chunk holds about `chunk` candidate pixels.
            cum = np.cumsum(counts[start:])
            stop = start + max(1, int(np.searchsorted(cum, chunk, side="right")))
            sel = np.arange(start, stop)
            c = counts[sel]
            tri = np.repeat(sel, c)
            if len(tri):
                offset = np.arange(len(tri)) - np.repeat(np.cumsum(c) - c, c)
                pu = u0[tri] + offset % bw[tri]
                pv = v0[tri] + offset // bw[tri]
                pix = pv * width + pu
                d = directions[pix].astype(np.float64)
                s = [np.einsum("ni,ni->n", e[tri], d) for e in edges]
                # The ray passes through the triangle iff all three edge planes see it on one side.
                inside = ((s[0] >= 0) & (s[1] >= 0) & (s[2] >= 0)) | ((s[0] <= 0) & (s[1] <= 0) & (s[2] <= 0))
                denom = np.einsum("ni,ni->n", normal[tri], d)
                inside &= np.abs(denom) > 1e-15
                t = np.where(inside, plane[tri] / np.where(inside, denom, 1.0), -1.0)
                inside &= t > 0
                all_pix.append(pix[inside])
                all_t.append(t[inside])
                all_mesh.append(np.full(int(inside.sum()), mesh_index, np.int32))
                all_normal.append(normal[tri[inside]].astype(np.float32))
            start = stop
    depth = np.zeros(height * width)
    index = np.full(height * width, -1, np.int32)
    normals = np.zeros((height * width, 3), np.float32)
    if all_pix:
        pix, t = np.concatenate(all_pix), np.concatenate(all_t)
        order = np.lexsort((t, pix))  # nearest hit first within each pixel
        pix_sorted = pix[order]
        first = np.ones(len(order), dtype=bool)
        first[1:] = pix_sorted[1:] != pix_sorted[:-1]
        winner = order[first]
        depth[pix[winner]] = t[winner]
        index[pix[winner]] = np.concatenate(all_mesh)[winner]
        normals[pix[winner]] = np.concatenate(all_normal)[winner]
    return RenderResult(depth.reshape(shape), index.reshape(shape), normals.reshape(height, width, 3))


def render(
    meshes: list[np.ndarray],
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    width: int,
    height: int,
    backend: str = "embree",
) -> RenderResult:
    """Ray-cast ``meshes`` (each (F, 3, 3) triangles in the camera frame, z forward).

    Triangles must lie in front of the near plane (z >= 0.02 m); clip large ones such as the table
    with :func:`table_triangles` first.
    """
    directions = pixel_directions(float(fx), float(fy), float(cx), float(cy), int(width), int(height))
    shape = (int(height), int(width))
    if backend == "embree":
        return _render_embree(meshes, directions, shape)
    if backend == "numpy":
        return _render_zbuffer(meshes, directions, shape, fx, fy, cx, cy)
    raise ValueError(f"render backend must be 'embree' or 'numpy', got {backend!r}")
