"""3D boxes for the NOCS metric: corners, the legacy NOCS "3D IoU", the exact oriented-box IoU.

A box is described the NOCS way: extents ``scales`` (3,) in an object frame, mapped by a full
4x4 matrix ``RT`` (either s·R|t with unit-diagonal scales or R|t with metric scales; both give
the same box). All functions are batched over a leading axis N (pairs of boxes).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "box_corners",
    "posed_corners",
    "y_rotations",
    "nocs_iou",
    "box_iou",
    "SYMMETRY_SWEEP_STEPS",
]

# The reference rotates the prediction about its own y axis in 20 equal steps (18°).
SYMMETRY_SWEEP_STEPS = 20

# Sign pattern of the 8 corners in the NOCS order (y+ first, then x, then z alternate).
_CORNER_SIGNS = np.array(
    [
        [+1, +1, +1],
        [+1, +1, -1],
        [-1, +1, +1],
        [-1, +1, -1],
        [+1, -1, +1],
        [+1, -1, -1],
        [-1, -1, +1],
        [-1, -1, -1],
    ],
    dtype=np.float64,
)

# The 6 faces as cyclic corner quads (into the order above): +x, -x, +y, -y, +z, -z.
_FACES = np.array(
    [[0, 1, 5, 4], [2, 3, 7, 6], [0, 1, 3, 2], [4, 5, 7, 6], [0, 2, 6, 4], [1, 3, 7, 5]],
    dtype=np.int64,
)


def box_corners(size: np.ndarray) -> np.ndarray:
    """Corners of an axis-aligned box centred at the origin.

    Args:
        size: (3,) or (..., 3) full extents x/y/z.
    Returns:
        (8, 3) or (..., 8, 3) corners (±x/2, ±y/2, ±z/2) in the NOCS corner order.
    """
    size = np.asarray(size, dtype=np.float64)
    return size[..., None, :] / 2.0 * _CORNER_SIGNS


def posed_corners(rt: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """(N, 4, 4) matrices and (N, 3) extents → (N, 8, 3) corners in the camera frame."""
    local = box_corners(scales)
    return np.matmul(local, np.swapaxes(rt[:, :3, :3], 1, 2)) + rt[:, None, :3, 3]


def y_rotations(steps: int = SYMMETRY_SWEEP_STEPS) -> np.ndarray:
    """(steps, 3, 3) rotations about y by 2πi/steps, i = 0..steps-1 (the symmetry sweep)."""
    theta = 2.0 * np.pi * np.arange(steps) / float(steps)
    c, s = np.cos(theta), np.sin(theta)
    out = np.zeros((steps, 3, 3))
    out[:, 0, 0] = c
    out[:, 0, 2] = s
    out[:, 1, 1] = 1.0
    out[:, 2, 0] = -s
    out[:, 2, 2] = c
    return out


def _sweep(rt_pred: np.ndarray, symmetric: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Expand pairs for the symmetry sweep.

    Returns the (M, 4, 4) prediction matrices to evaluate and the (M,) index of the pair each
    belongs to: symmetric pairs get the 20 y-rotated copies RT_pred·Ry(2πi/20), the others one.
    """
    n = rt_pred.shape[0]
    sym_idx = np.flatnonzero(symmetric)
    plain_idx = np.flatnonzero(~symmetric)
    rot = y_rotations()
    swept = np.repeat(rt_pred[sym_idx][:, None], SYMMETRY_SWEEP_STEPS, axis=1).copy()
    swept[:, :, :3, :3] = np.matmul(rt_pred[sym_idx, None, :3, :3], rot[None])
    matrices = np.concatenate([rt_pred[plain_idx], swept.reshape(-1, 4, 4)], axis=0)
    owner = np.concatenate([plain_idx, np.repeat(sym_idx, SYMMETRY_SWEEP_STEPS)])
    assert matrices.shape[0] == owner.shape[0] and (n == 0 or owner.max() < n)
    return matrices, owner


def _max_ignoring_nan(values: np.ndarray, owner: np.ndarray, n: int) -> np.ndarray:
    # The reference keeps a running max that starts at 0 and never takes a nan (nan > x is
    # False), so a symmetric pair is max(0, non-nan values). A single evaluation keeps its nan.
    out = np.zeros(n, dtype=np.float64)
    np.maximum.at(out, owner, np.where(np.isnan(values), 0.0, values))
    return out


def _legacy_iou(corners_pred: np.ndarray, corners_gt: np.ndarray) -> np.ndarray:
    """The reference "3D IoU": per corner the interval [min(x,y,z), max(x,y,z)] (axis-0 bug)."""
    hi1, lo1 = corners_pred.max(axis=-1), corners_pred.min(axis=-1)
    hi2, lo2 = corners_gt.max(axis=-1), corners_gt.min(axis=-1)
    overlap = np.minimum(hi1, hi2) - np.maximum(lo1, lo2)  # (N, 8)
    intersection = np.where(overlap.min(axis=-1) < 0, 0.0, np.prod(overlap, axis=-1))
    union = np.prod(hi1 - lo1, axis=-1) + np.prod(hi2 - lo2, axis=-1) - intersection
    with np.errstate(invalid="ignore", divide="ignore"):
        return intersection / union


def nocs_iou(rt_pred, scales_pred, rt_gt, scales_gt, symmetric) -> np.ndarray:
    """The reference NOCS 3D IoU of N box pairs, bug for bug (float64; callers store float32).

    Args:
        rt_pred, rt_gt: (N, 4, 4). scales_pred, scales_gt: (N, 3). symmetric: (N,) bool, pairs
            scored with the 20-step y sweep of the prediction (max, nan ignored, floor 0).
    Returns:
        (N,) IoU; nan where a non-swept pair has a zero union (degenerate corners).
    """
    rt_pred, rt_gt = np.asarray(rt_pred, np.float64), np.asarray(rt_gt, np.float64)
    symmetric = np.asarray(symmetric, bool)
    n = rt_pred.shape[0]
    matrices, owner = _sweep(rt_pred, symmetric)
    values = _legacy_iou(posed_corners(matrices, scales_pred[owner]), posed_corners(rt_gt, scales_gt)[owner])
    out = np.empty(n)
    plain = ~symmetric
    n_plain = int(plain.sum())
    out[np.flatnonzero(plain)] = values[:n_plain]
    if n_plain < values.shape[0]:
        out[symmetric] = _max_ignoring_nan(values[n_plain:], owner[n_plain:], n)[symmetric]
    return out


# ---------------------------------------------------------------------------------------------
# Exact oriented-box IoU.
#
# Volume of A∩B by the divergence theorem: V = 1/3 Σ_facets h_f · area_f, with h_f the signed
# distance of the facet's plane from an origin along its outward normal. Every facet of A∩B is a
# face of A clipped by B's six half-spaces or a face of B clipped by A's. A face of B that lies
# in a plane of A with the same outward normal would be counted twice; such faces are clipped
# strictly (they are dropped), while opposite-normal coplanar faces (touching boxes) keep both
# and cancel. Clipping is Sutherland–Hodgman on padded polygons, vectorised over all faces.

_MAX_POLY = 4 + 6  # a quad clipped by 6 planes gains at most one vertex per plane


def _planes(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 8, 3) corners → outward unit normals (N, 6, 3) and offsets h = n·x (N, 6)."""
    quads = corners[:, _FACES]  # (N, 6, 4, 3)
    normal = np.cross(quads[:, :, 1] - quads[:, :, 0], quads[:, :, 3] - quads[:, :, 0])
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    centre = corners.mean(axis=1)
    flip = np.einsum("nfi,nfi->nf", normal, centre[:, None] - quads[:, :, 0]) > 0
    normal = np.where(flip[..., None], -normal, normal)
    return normal, np.einsum("nfi,nfi->nf", normal, quads[:, :, 0])


def _clip(poly, count, normal, offset, strict, tol):
    """Clip convex polygons by one half-space each (n·x ≤ h).

    poly (F, V, 3), count (F,), normal (F, 3), offset (F,), strict (F,) bool, tol (F,).
    Inclusive planes are pushed out by tol, strict ones pulled in by tol.
    """
    f, v = poly.shape[:2]
    k = np.arange(v)
    valid = k[None, :] < count[:, None]
    shift = np.where(strict, tol, -tol)
    dist = np.einsum("fvi,fi->fv", poly, normal) - offset[:, None] + shift[:, None]
    inside = dist <= 0
    nxt = (k[None, :] + 1) % np.maximum(count, 1)[:, None]
    nxt_poly = np.take_along_axis(poly, nxt[..., None], axis=1)
    nxt_dist = np.take_along_axis(dist, nxt, axis=1)
    nxt_inside = np.take_along_axis(inside, nxt, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = dist / (dist - nxt_dist)
    crossing = np.clip(np.nan_to_num(t), 0.0, 1.0)[..., None]
    cut = poly + crossing * (nxt_poly - poly)
    candidates = np.stack([poly, cut], axis=2).reshape(f, 2 * v, 3)
    keep = np.stack([valid & inside, valid & (inside != nxt_inside)], axis=2).reshape(f, 2 * v)
    order = np.argsort(~keep, axis=1, kind="stable")[:, :v]
    new_count = np.minimum(keep.sum(axis=1), v)
    return np.take_along_axis(candidates, order[..., None], axis=1), new_count


def _clipped_face_volume(faces, face_normal, face_offset, planes_n, planes_h, same_direction_strict, tol):
    """Σ over faces of 1/3·h·area after clipping each face of one box by the other's 6 planes.

    faces (N, 6, 4, 3) in coordinates relative to the chosen origin; face_normal (N, 6, 3);
    face_offset (N, 6); planes_n (N, 6, 3), planes_h (N, 6); tol (N,).
    """
    n = faces.shape[0]
    poly = np.zeros((n * 6, _MAX_POLY, 3))
    poly[:, :4] = faces.reshape(n * 6, 4, 3)
    count = np.full(n * 6, 4)
    fn = face_normal.reshape(n * 6, 3)
    tol_f = np.repeat(tol, 6)
    for p in range(6):
        pn = np.repeat(planes_n[:, p], 6, axis=0)
        ph = np.repeat(planes_h[:, p], 6)
        if same_direction_strict:
            strict = np.einsum("fi,fi->f", fn, pn) > 1.0 - 1e-9
        else:
            strict = np.zeros(n * 6, bool)
        poly, count = _clip(poly, count, pn, ph, strict, tol_f)
    # Vector area of each polygon (fan from vertex 0), projected on the face normal.
    k = np.arange(_MAX_POLY)
    rel = poly - poly[:, :1]
    nxt = np.minimum(k + 1, _MAX_POLY - 1)
    edge_ok = (k[None, :] >= 1) & (k[None, :] + 1 < count[:, None])
    cross = np.cross(rel, rel[:, nxt])
    area = 0.5 * np.abs(np.einsum("fvi,fi->f", np.where(edge_ok[..., None], cross, 0.0), fn))
    return (area * face_offset.reshape(-1)).reshape(n, 6).sum(axis=1) / 3.0


def _exact_iou(corners_a: np.ndarray, corners_b: np.ndarray, chunk: int = 8192) -> np.ndarray:
    out = np.empty(corners_a.shape[0])
    for start in range(0, corners_a.shape[0], chunk):
        a = corners_a[start : start + chunk]
        b = corners_b[start : start + chunk]
        origin = a.mean(axis=1, keepdims=True)  # small coordinates keep the sum well conditioned
        a, b = a - origin, b - origin
        na, ha = _planes(a)
        nb, hb = _planes(b)
        vol_a = np.abs(np.linalg.det(np.stack([a[:, 0] - a[:, 2], a[:, 0] - a[:, 4], a[:, 0] - a[:, 1]], 1)))
        vol_b = np.abs(np.linalg.det(np.stack([b[:, 0] - b[:, 2], b[:, 0] - b[:, 4], b[:, 0] - b[:, 1]], 1)))
        scale = np.maximum(np.abs(a).max(axis=(1, 2)), np.abs(b).max(axis=(1, 2)))
        tol = 1e-10 * np.maximum(scale, 1e-300)
        with np.errstate(invalid="ignore", divide="ignore"):
            inter = _clipped_face_volume(a[:, _FACES], na, ha, nb, hb, False, tol)
            inter += _clipped_face_volume(b[:, _FACES], nb, hb, na, ha, True, tol)
            inter = np.clip(inter, 0.0, np.minimum(vol_a, vol_b))
            iou = inter / (vol_a + vol_b - inter)
        degenerate = ~((vol_a > 0) & (vol_b > 0)) | ~np.isfinite(iou)
        out[start : start + chunk] = np.where(degenerate, 0.0, iou)
    return out


def box_iou(rt_pred, scales_pred, rt_gt, scales_gt, symmetric) -> np.ndarray:
    """True volumetric IoU of N oriented box pairs, with the same symmetry sweep as the reference.

    Args/Returns as :func:`nocs_iou`; degenerate (zero-volume) boxes give IoU 0.
    """
    rt_pred, rt_gt = np.asarray(rt_pred, np.float64), np.asarray(rt_gt, np.float64)
    symmetric = np.asarray(symmetric, bool)
    n = rt_pred.shape[0]
    matrices, owner = _sweep(rt_pred, symmetric)
    values = _exact_iou(posed_corners(matrices, scales_pred[owner]), posed_corners(rt_gt, scales_gt)[owner])
    out = np.zeros(n)
    np.maximum.at(out, owner, values)
    return out
