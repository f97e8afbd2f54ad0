"""CPU ray casting of triangle meshes placed in the camera frame.

One ray per pixel through the *integer* pixel centre (u, v), the convention of the NOCS/OpenCV
back-projection x = (u - cx) z / fx. Ray directions have z = 1, so the hit distance along the
ray is the z-depth itself. ``embree`` (embreex, called directly) is the production backend; the
numpy z-buffer computes the same exact ray-plane intersections with no dependency and serves as
the test oracle.

The embree backend only casts the rays that can hit a mesh: for every mesh, the pixels of the
rows it covers between its leftmost and rightmost projected triangle. A mesh that is one convex
planar polygon fanned from its first vertex (what :func:`table_triangles` returns) is not ray
cast at all but intersected analytically, ray by ray, in float64. Meshes given as
:class:`PosedMesh` are ray cast in their own frame, so the acceleration structure of a mesh that
moves from frame to frame is built once per process (``key``) instead of once per frame.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

__all__ = [
    "RenderResult",
    "PosedMesh",
    "pixel_directions",
    "pixel_axes",
    "render",
    "rows_times",
    "clip_polygon_near",
    "table_triangles",
]

NEAR = 0.02
_MARGIN = 0.01  # pixels: projected triangle extents are widened by this much before rounding
_SCENE_CACHE_SIZE = 48


@dataclass
class RenderResult:
    """``depth`` (H, W) float64 metres (0 = no hit); ``index`` (H, W) int32 mesh index (-1 = none);
    ``normal`` (H, W, 3) float32 geometric normal in the camera frame (unit length on hits, either
    orientation; 0 elsewhere); the embree backend returns it as a view of (3, H, W) planes."""

    depth: np.ndarray
    index: np.ndarray
    normal: np.ndarray


@dataclass(frozen=True)
class PosedMesh:
    """``triangles`` (F, 3, 3) in the mesh's own frame, placed by X_cam = rotation @ X + translation.

    ``key`` (hashable, optional) names the triangles for the per-process cache of embree scenes:
    the scene is reused while the same key comes with the same ``triangles`` object.
    """

    triangles: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    key: object = None

    def camera_triangles(self) -> np.ndarray:
        """(F, 3, 3) float32 triangles in the camera frame."""
        r = np.asarray(self.rotation, np.float64)
        t = np.asarray(self.translation, np.float64)
        return rows_times(self.triangles, r.T, t).astype(np.float32)


def rows_times(points: np.ndarray, matrix: np.ndarray, offset=None) -> np.ndarray:
    """``points @ matrix + offset`` for (..., 3) points and a 3x3 matrix, in float64, column by column.

    Not through BLAS: for long point lists OpenBLAS would wake its thread pool, whose threads then
    spin and take CPU from the other worker processes.
    """
    p = np.asarray(points, np.float64)
    m = np.asarray(matrix, np.float64)
    out = np.empty(p.shape, np.float64)
    for j in range(3):
        col = out[..., j]
        np.multiply(p[..., 0], m[0, j], out=col)
        col += p[..., 1] * m[1, j]
        col += p[..., 2] * m[2, j]
        if offset is not None:
            col += offset[j]
    return out


@lru_cache(maxsize=8)
def pixel_directions(fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> np.ndarray:
    """(H*W, 3) float32 ray directions (z = 1) through integer pixel centres, row-major."""
    dx, dy = pixel_axes(fx, fy, cx, cy, width, height)
    d = np.empty((height, width, 3), np.float32)
    d[..., 0] = dx[None, :]
    d[..., 1] = dy[:, None]
    d[..., 2] = 1.0
    d = d.reshape(-1, 3)
    d.setflags(write=False)
    return d


@lru_cache(maxsize=8)
def pixel_axes(fx: float, fy: float, cx: float, cy: float, width: int, height: int):
    """(W,) x/z and (H,) y/z float64 of the rays: direction of pixel (u, v) = (dx[u], dy[v], 1)."""
    dx = (np.arange(width) - cx) / fx
    dy = (np.arange(height) - cy) / fy
    dx.setflags(write=False)
    dy.setflags(write=False)
    return dx, dy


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


def _convex_fan(tris: np.ndarray):
    """The polygon (K, 3) float64 of a convex planar fan in front of the near plane, else None."""
    if not 1 <= len(tris) <= 64:
        return None
    t = np.asarray(tris, np.float64)
    if np.any(t[:, 0] != t[0, 0]) or np.any(t[1:, 1] != t[:-1, 2]):
        return None
    poly = np.concatenate([t[:, 0][:1], t[:, 1], t[-1:, 2]])
    if poly[:, 2].min() < NEAR * 0.999:
        return None
    normal = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]).sum(axis=0)
    length = np.linalg.norm(normal)
    scale = max(1.0, float(np.abs(poly).max()))
    if length < 1e-12 * scale * scale:
        return None
    normal /= length
    tol = 1e-6 * scale
    if np.abs((poly - poly[0]) @ normal).max() > tol:
        return None
    edges = np.roll(poly, -1, axis=0) - poly
    turn = np.cross(edges, np.roll(edges, -1, axis=0)) @ normal
    if turn.min() < -tol * tol:
        return None
    return poly


def _polygon_spans(poly, dx, dy):
    """Per row v, the pixel columns [lo, hi) whose rays pass through the convex polygon."""
    edges = np.cross(poly, np.roll(poly, -1, axis=0))  # e.d >= 0 (up to one sign) inside
    edges *= np.sign(edges @ poly.mean(axis=0))[:, None]
    a = edges[:, 0][None, :]
    b = edges[:, 1][None, :] * dy[:, None] + edges[:, 2][None, :]  # (H, K): a dx + b >= 0
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = -b / a
    lower = np.where(a > 0, bound, -np.inf).max(axis=1)
    upper = np.where(a < 0, bound, np.inf).min(axis=1)
    empty = np.any((a == 0) & (b < 0), axis=1)
    lo = np.searchsorted(dx, lower, side="left")
    hi = np.searchsorted(dx, upper, side="right")
    hi[empty] = lo[empty]
    return lo, np.maximum(hi, lo)


def _mesh_spans(cam: np.ndarray, fx, fy, cx, cy, width, height):
    """Per row v, the columns [lo, hi) between the leftmost and rightmost point of the projected
    triangles of ``cam`` (F, 3, 3) on the line through the pixel centres of that row."""
    z = cam[:, :, 2]
    front = (z[:, 0] > 1e-9) & (z[:, 1] > 1e-9) & (z[:, 2] > 1e-9)
    if not front.all():
        behind = (z <= 0).all(axis=1)  # no ray (t > 0) reaches these
        if not (front | behind).all():  # crosses the camera plane: unbounded projection, cast every ray
            return np.zeros(height, np.int64), np.full(height, width, np.int64)
        cam, z = cam[front], z[front]
        if not len(cam):
            return None
    u = fx * cam[:, :, 0] / z + cx
    v = fy * cam[:, :, 1] / z + cy
    umin = np.minimum(np.minimum(u[:, 0], u[:, 1]), u[:, 2])
    umax = np.maximum(np.maximum(u[:, 0], u[:, 1]), u[:, 2])
    vmin = np.minimum(np.minimum(v[:, 0], v[:, 1]), v[:, 2])
    vmax = np.maximum(np.maximum(v[:, 0], v[:, 1]), v[:, 2])
    r0 = np.clip(np.ceil(vmin - _MARGIN), 0, height).astype(np.int64)
    r1 = np.clip(np.floor(vmax + _MARGIN) + 1, 0, height).astype(np.int64)
    keep = (r1 > r0) & (umax > -1) & (umin < width)
    if not keep.any():
        return None  # projects outside the image
    if not keep.all():
        u, v, umin, umax, vmin, vmax, r0, r1 = (a[keep] for a in (u, v, umin, umax, vmin, vmax, r0, r1))
    lo = np.full(height, width, np.int64)
    hi = np.zeros(height, np.int64)
    n = r1 - r0
    # One entry per (triangle, row it covers). Small triangles add their box; large ones (coarse
    # meshes close to the camera) the exact crossing of the row's line with their edges.
    tri = np.repeat(np.arange(len(r0)), n)
    rows = np.repeat(r0 - np.cumsum(n) + n, n) + np.arange(int(n.sum()))
    left, right = umin[tri], umax[tri]
    large = np.flatnonzero(((n > 8) & (umax - umin > 8))[tri])
    if len(large):
        t = tri[large]
        y = np.clip(rows[large], vmin[t], vmax[t])
        ut, vt = u[t], v[t]
        lo_x = np.full(len(t), np.inf)
        hi_x = np.full(len(t), -np.inf)
        for a, b in ((0, 1), (1, 2), (2, 0)):
            ua, ub, va, vb = ut[:, a], ut[:, b], vt[:, a], vt[:, b]
            crosses = (np.minimum(va, vb) <= y) & (y <= np.maximum(va, vb))
            dv = vb - va
            level = dv == 0
            with np.errstate(divide="ignore", invalid="ignore"):
                x = ua + (y - va) * ((ub - ua) / np.where(level, 1.0, dv))
            np.minimum(lo_x, np.where(level, np.minimum(ua, ub), x), out=lo_x, where=crosses)
            np.maximum(hi_x, np.where(level, np.maximum(ua, ub), x), out=hi_x, where=crosses)
        left[large], right[large] = lo_x, hi_x
    c0 = np.clip(np.ceil(left - _MARGIN), 0, width).astype(np.int64)
    c1 = np.clip(np.floor(right + _MARGIN) + 1, 0, width).astype(np.int64)
    np.minimum.at(lo, rows, c0)
    np.maximum.at(hi, rows, c1)
    return lo, np.maximum(hi, lo)


def _span_pixels(lo, hi):
    """(rows, cols) int64 of the pixels in the row spans [lo, hi)."""
    n = hi - lo
    total = int(n.sum())
    rows = np.repeat(np.arange(len(lo)), n)
    cols = np.arange(total) - np.repeat(np.cumsum(n) - n - lo, n)
    return rows, cols


_SCENES: OrderedDict = OrderedDict()
_SCENES_PID = [None]
_STALE: list = []


def _embree_scene(triangles: np.ndarray, key):
    """An embree scene of one mesh; cached per process under ``key`` (LRU, bounded)."""
    from embreex import rtcore_scene
    from embreex.mesh_construction import TriangleMesh

    global _SCENES
    if _SCENES_PID[0] != os.getpid():
        # A forked worker keeps (never releases) the scenes it inherited: releasing embree objects
        # of the parent's device in the child is not safe. It happens once per process.
        if _SCENES:
            _STALE.append(_SCENES)
            _SCENES = OrderedDict()
        _SCENES_PID[0] = os.getpid()
    if key is not None:
        entry = _SCENES.get(key)
        if entry is not None and entry[0] is triangles:
            _SCENES.move_to_end(key)
            return entry[1]
    scene = rtcore_scene.EmbreeScene()
    TriangleMesh(scene, np.ascontiguousarray(triangles, dtype=np.float32))
    if key is not None:
        _SCENES[key] = (triangles, scene)
        _SCENES.move_to_end(key)
        while len(_SCENES) > _SCENE_CACHE_SIZE:
            _SCENES.popitem(last=False)
    return scene


def _render_embree(meshes, fx, fy, cx, cy, width, height) -> RenderResult:
    dx, dy = pixel_axes(fx, fy, cx, cy, width, height)
    shape = (height, width)
    depth = np.zeros(height * width)
    index = np.full(height * width, -1, np.int32)
    planes = np.zeros((3, height * width), np.float32)  # the normal, one channel per plane
    cols = np.arange(width)
    posed, empty = [], True
    for i, mesh in enumerate(meshes):
        if not isinstance(mesh, PosedMesh):
            if not len(mesh):
                continue
            poly = _convex_fan(mesh)
            if poly is None:
                posed.append((i, PosedMesh(np.asarray(mesh, np.float32), np.eye(3), np.zeros(3))))
                continue
            # Analytic: t = (n.p0) / (n.d) for the rays whose pixel lies inside the projection.
            lo, hi = _polygon_spans(poly, dx, dy)
            inside = (cols[None, :] >= lo[:, None]) & (cols[None, :] < hi[:, None])
            n = np.cross(poly[1] - poly[0], poly[2] - poly[0])
            n /= np.linalg.norm(n)
            t = np.empty(shape)
            np.add((n[0] * dx)[None, :], (n[1] * dy + n[2])[:, None], out=t)
            with np.errstate(divide="ignore", invalid="ignore"):
                np.divide(float(n @ poly[0]), t, out=t)
            inside &= t > 0
            inside, t = inside.reshape(-1), t.reshape(-1)
            if not empty:
                inside &= (depth == 0) | (t < depth)
            np.copyto(depth, t, where=inside)
            np.copyto(index, np.int32(i), where=inside)
            for k in range(3):
                np.copyto(planes[k], np.float32(n[k]), where=inside)
            empty = False
        elif len(mesh.triangles):
            posed.append((i, mesh))
    for i, mesh in posed:
        r = np.asarray(mesh.rotation, np.float64)
        tr = np.asarray(mesh.translation, np.float64)
        cam = rows_times(mesh.triangles, r.T, tr)
        spans = _mesh_spans(cam, fx, fy, cx, cy, width, height)
        if spans is None:
            continue
        rows, cc = _span_pixels(*spans)
        if not len(rows):
            continue
        # Rays in the mesh frame: origin R^T (0 - t), direction R^T (dx, dy, 1); same t along both.
        ddx, ddy = dx[cc], dy[rows]
        d = np.empty((len(rows), 3), np.float32)
        for j in range(3):
            d[:, j] = r[0, j] * ddx + r[1, j] * ddy + r[2, j]
        origin = np.broadcast_to((-(r.T @ tr)).astype(np.float32), d.shape)
        hit = _embree_scene(mesh.triangles, mesh.key).run(origin, d, query="INTERSECT", output=1)
        ok = np.flatnonzero(hit["geomID"] >= 0)
        pix = rows[ok] * width + cc[ok]
        t = hit["tfar"][ok].astype(np.float64)
        if not empty:
            current = depth[pix]
            nearer = np.flatnonzero((current == 0) | (t < current))
            ok, pix, t = ok[nearer], pix[nearer], t[nearer]
        depth[pix] = t
        index[pix] = i
        # Unit normal in the camera frame: R Ng / |Ng| (float32 is plenty for shading).
        g = [hit["Ng"][:, j][ok] for j in range(3)]
        inv = g[0] * g[0] + g[1] * g[1] + g[2] * g[2]
        np.sqrt(inv, out=inv)
        np.divide(np.float32(1), inv, out=inv, where=inv > 0)
        r32 = r.astype(np.float32)
        for k in range(3):
            col = g[0] * r32[k, 0]
            col += g[1] * r32[k, 1]
            col += g[2] * r32[k, 2]
            col *= inv
            planes[k][pix] = col
        empty = False
    normal = np.moveaxis(planes.reshape(3, height, width), 0, -1)
    return RenderResult(depth.reshape(shape), index.reshape(shape), normal)


def _render_zbuffer(meshes, directions, shape, fx, fy, cx, cy, chunk=2_000_000) -> RenderResult:
    height, width = shape
    all_pix, all_t, all_mesh, all_normal = [], [], [], []
    for mesh_index, tris in enumerate(meshes):
        if isinstance(tris, PosedMesh):
            tris = tris.camera_triangles()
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
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)
    return RenderResult(depth.reshape(shape), index.reshape(shape), normals.reshape(height, width, 3))


def render(
    meshes: list,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    width: int,
    height: int,
    backend: str = "embree",
) -> RenderResult:
    """Ray-cast ``meshes``: each (F, 3, 3) triangles in the camera frame (z forward) or a
    :class:`PosedMesh`. The nearest hit wins; ``index`` is the position in ``meshes``.

    Triangles must lie in front of the near plane (z >= 0.02 m); clip large ones such as the table
    with :func:`table_triangles` first.
    """
    fx, fy, cx, cy, width, height = float(fx), float(fy), float(cx), float(cy), int(width), int(height)
    if backend == "embree":
        return _render_embree(meshes, fx, fy, cx, cy, width, height)
    if backend == "numpy":
        directions = pixel_directions(fx, fy, cx, cy, width, height)
        return _render_zbuffer(meshes, directions, (height, width), fx, fy, cx, cy)
    raise ValueError(f"render backend must be 'embree' or 'numpy', got {backend!r}")
