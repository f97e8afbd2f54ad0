"""Pose fitting used by ``prepare``: Umeyama similarity, seeded RANSAC, PnP and its refinement
(numpy/scipy only)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "umeyama",
    "ransac_similarity",
    "solve_pnp",
    "refine_pose",
]


def umeyama(source: np.ndarray, target: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity target ≈ s·R·source + t. source, target (n, 3), n ≥ 3."""
    mu_s, mu_t = source.mean(0), target.mean(0)
    xs, xt = source - mu_s, target - mu_t
    var_s = (xs**2).sum() / len(source)
    cov = xt.T @ xs / len(source)
    u, d, vt = np.linalg.svd(cov)
    sign = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2] = -1.0
    rotation = u @ np.diag(sign) @ vt
    scale = float((d * sign).sum() / max(var_s, 1e-18))
    return scale, rotation, mu_t - scale * rotation @ mu_s


def ransac_similarity(
    source: np.ndarray,
    target: np.ndarray,
    rng: np.random.Generator,
    *,
    iterations: int = 128,
    sample_size: int = 5,
    confidence: float = 0.99,
    min_inlier_ratio: float = 0.1,
):
    """Seeded RANSAC–Umeyama as SPD's ``estimateSimilarityTransform``: inlier threshold = source
    diameter / 10 propagated by the hypothesis scale, early stop at ``confidence``, final fit on the
    best inlier set. Returns (s, R, t, inlier_ratio) or None when the best ratio is below
    ``min_inlier_ratio``."""
    n = len(source)
    if n < sample_size:
        return None
    diameter = 2.0 * np.linalg.norm(source - source.mean(0), axis=1).max()
    threshold = diameter / 10.0
    best_ratio, best = 0.0, None
    for i in range(iterations):
        pick = rng.integers(n, size=sample_size)
        s, R, t = umeyama(source[pick], target[pick])
        residual = np.linalg.norm(target - (s * source @ R.T + t), axis=1)
        inliers = residual < s * threshold
        ratio = inliers.mean()
        if ratio > best_ratio:
            best_ratio, best = ratio, inliers
        if 1.0 - (1.0 - best_ratio**sample_size) ** (i + 1) > confidence:
            break
    if best is None or best_ratio < min_inlier_ratio or best.sum() < 3:
        return None
    s, R, t = umeyama(source[best], target[best])
    return s, R, t, float(best_ratio)


def solve_pnp(
    object_points: np.ndarray, pixels: np.ndarray, K: np.ndarray, *, max_points: int = 1000
) -> tuple[np.ndarray, np.ndarray]:
    """Camera pose (R, t) with pixels ≈ π(K(R·X + t)), as ``cv2.solvePnP`` (iterative).

    Normalised DLT for the start, then Levenberg–Marquardt on the reprojection error.
    """
    X = np.asarray(object_points, dtype=np.float64)
    uv = np.asarray(pixels, dtype=np.float64)
    if len(X) < 6:
        raise ValueError(f"PnP needs at least 6 points, got {len(X)}")
    norm = np.linalg.solve(K, np.hstack([uv, np.ones((len(uv), 1))]).T).T[:, :2]
    if len(X) > max_points:
        # An evenly strided subset: deterministic, and thousands of points fix six parameters.
        keep = np.linspace(0, len(X) - 1, max_points).astype(np.int64)
        X, norm = X[keep], norm[keep]
    centred = X - X.mean(0)
    basis = np.linalg.svd(centred, full_matrices=False)[2]
    spread = np.linalg.norm(centred @ basis.T, axis=0)
    starts = []
    flatness = spread[2] / max(spread[0], 1e-12)
    # Near-planar clouds (one visible face, quantised coordinates) defeat the DLT: try both starts.
    for start, usable in ((_dlt_start, flatness > 1e-3), (_planar_start, flatness < 0.2)):
        if usable:
            try:
                starts.append(start(X, norm, basis))
            except (ValueError, np.linalg.LinAlgError):
                continue
    best = None
    for R, t in starts:
        if ((X @ R.T + t)[:, 2] < 0).mean() > 0.5:
            t = -t
        R, t, cost = refine_pose(X, norm, R, t, focal=float(K[0, 0]))
        if best is None or cost < best[2]:
            best = (R, t, cost)
    if best is None:
        raise ValueError("degenerate PnP configuration (collinear points)")
    return best[0], best[1]


def refine_pose(
    X: np.ndarray,
    norm: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    *,
    depth: np.ndarray | None = None,
    focal: float = 600.0,
    depth_weight: float = 1000.0,
    huber: float = 2.0,
    iterations: int = 20,
):
    """Robust (Huber-IRLS) Gauss–Newton on the reprojection error, in pixels (``focal`` × normalised),
    plus, with ``depth`` (n,) metres, the depth error weighted by ``depth_weight`` (1000: 1 mm ≙ 1 px).

    Returns (R, t, mean robust cost). Analytic Jacobians, left-multiplied rotation updates.
    """
    use_depth = depth is not None
    for _ in range(iterations):
        cam = X @ R.T + t
        a = cam - t  # R·X; d(cam)/d(omega) = -[a]x for the update R <- exp(omega)·R
        x, y = cam[:, 0], cam[:, 1]
        z = np.clip(cam[:, 2], 1e-9, None)
        ax, ay, az = a[:, 0], a[:, 1], a[:, 2]
        zero = np.zeros_like(z)
        d_omega = np.stack([np.stack([zero, az, -ay], 1), np.stack([-az, zero, ax], 1),
                            np.stack([ay, -ax, zero], 1)], 1)            # (n, 3 cam, 3 omega)
        du = np.stack([focal / z, zero, -focal * x / z**2], 1)          # d(u)/d(cam)
        dv = np.stack([zero, focal / z, -focal * y / z**2], 1)
        rows = [np.concatenate([np.einsum("nc,nco->no", du, d_omega), du], 1),
                np.concatenate([np.einsum("nc,nco->no", dv, d_omega), dv], 1)]
        residual = [(x / z - norm[:, 0]) * focal, (y / z - norm[:, 1]) * focal]
        if use_depth:
            rows.append(np.concatenate([d_omega[:, 2], np.broadcast_to([0.0, 0.0, 1.0], (len(z), 3))], 1)
                        * depth_weight)
            residual.append((cam[:, 2] - depth) * depth_weight)
        r = np.stack(residual, 1)                       # (n, k)
        J = np.stack(rows, 1)                           # (n, k, 6)
        magnitude = np.abs(r)
        weight = np.where(magnitude <= huber, 1.0, huber / np.maximum(magnitude, 1e-12))
        J2 = J.reshape(-1, 6)
        Jw = J2 * weight.reshape(-1, 1)
        H = Jw.T @ J2
        g = Jw.T @ r.reshape(-1)
        try:
            step = -np.linalg.solve(H + 1e-9 * np.eye(6), g)
        except np.linalg.LinAlgError:
            break
        R = Rotation.from_rotvec(step[:3]).as_matrix() @ R
        t = t + step[3:]
        if np.abs(step).max() < 1e-9:  # radians and metres: far below what the data resolve
            break
    cam = X @ R.T + t
    r = np.concatenate(
        [(cam[:, :2] / np.clip(cam[:, 2:3], 1e-9, None) - norm) * focal]
        + ([(cam[:, 2:3] - depth[:, None]) * depth_weight] if use_depth else []),
        axis=1,
    )
    a = np.abs(r)
    cost = float(np.where(a <= huber, 0.5 * a**2, huber * (a - 0.5 * huber)).mean())
    return R, t, cost


def _null_vector(A: np.ndarray) -> np.ndarray:
    # Smallest right singular vector via the small normal matrix: a tall SVD is far slower.
    return np.linalg.eigh(A.T @ A)[1][:, 0]


def _dlt_start(X: np.ndarray, norm: np.ndarray, basis=None):
    # Hartley normalisation of both point sets for a well-conditioned DLT.
    mx, sx = X.mean(0), np.sqrt(3) / max(np.linalg.norm(X - X.mean(0), axis=1).mean(), 1e-12)
    mn, sn = norm.mean(0), np.sqrt(2) / max(np.linalg.norm(norm - norm.mean(0), axis=1).mean(), 1e-12)
    Xn, xn = (X - mx) * sx, (norm - mn) * sn
    ones, zeros = np.ones((len(X), 1)), np.zeros((len(X), 4))
    Xh = np.hstack([Xn, ones])
    A = np.vstack([np.hstack([Xh, zeros, -xn[:, :1] * Xh]), np.hstack([zeros, Xh, -xn[:, 1:] * Xh])])
    P = _null_vector(A).reshape(3, 4)
    T_img = np.array([[sn, 0, -sn * mn[0]], [0, sn, -sn * mn[1]], [0, 0, 1]])
    T_obj = np.diag([sx, sx, sx, 1.0])
    T_obj[:3, 3] = -sx * mx
    P = np.linalg.solve(T_img, P) @ T_obj
    scale = np.cbrt(np.linalg.det(P[:, :3]))
    if abs(scale) < 1e-12:
        raise ValueError("degenerate PnP configuration (collinear points)")
    M, t = P[:, :3] / scale, P[:, 3] / scale
    u, _, vt = np.linalg.svd(M)
    R = u @ vt
    if np.linalg.det(R) < 0:
        R, t = -R, -t
    return R, t


def _planar_start(X: np.ndarray, norm: np.ndarray, basis: np.ndarray):
    """Homography start for (near-)coplanar object points (Zhang's decomposition)."""
    mu = X.mean(0)
    ab = (X - mu) @ basis[:2].T
    scale_ab = np.sqrt(2) / max(np.linalg.norm(ab, axis=1).mean(), 1e-12)
    mn, sn = norm.mean(0), np.sqrt(2) / max(np.linalg.norm(norm - norm.mean(0), axis=1).mean(), 1e-12)
    p, q = ab * scale_ab, (norm - mn) * sn
    ones, zeros = np.ones((len(p), 1)), np.zeros((len(p), 3))
    ph = np.hstack([p, ones])
    A = np.vstack([np.hstack([ph, zeros, -q[:, :1] * ph]), np.hstack([zeros, ph, -q[:, 1:] * ph])])
    Hn = _null_vector(A).reshape(3, 3)
    T_img = np.array([[sn, 0, -sn * mn[0]], [0, sn, -sn * mn[1]], [0, 0, 1]])
    T_pl = np.diag([scale_ab, scale_ab, 1.0])
    Hm = np.linalg.solve(T_img, Hn) @ T_pl
    lam = 2.0 / (np.linalg.norm(Hm[:, 0]) + np.linalg.norm(Hm[:, 1]))
    if Hm[2, 2] * lam < 0:
        lam = -lam
    r1, r2, tp = Hm[:, 0] * lam, Hm[:, 1] * lam, Hm[:, 2] * lam
    u, _, vt = np.linalg.svd(np.stack([r1, r2, np.cross(r1, r2)], 1))
    Rp = u @ vt
    if np.linalg.det(Rp) < 0:
        Rp = u @ np.diag([1, 1, -1]) @ vt
    B = np.stack([basis[0], basis[1], np.cross(basis[0], basis[1])], 1)  # columns e1, e2, e3
    R = Rp @ B.T
    return R, tp - R @ mu
