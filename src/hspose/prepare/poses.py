"""The three ways ``prepare`` finds an instance's pose (docs/design.md §11): RANSAC similarity to depth
(CAMERA train), PnP of the coordinate map refined with depth (Real train), and matching the NOCS
ground truth (the test splits). Each returns (scale, R, T) in the original NOCS frame or raises
``ValueError`` naming the frame and instance; mug re-centring happens afterwards.
"""

from __future__ import annotations

import numpy as np

from hspose.geometry.camera import backproject
from hspose.prepare.solvers import ransac_similarity, refine_pose, solve_pnp

__all__ = ["fit_similarity", "fit_pnp", "match_gt"]


def fit_similarity(nocs, depth, with_depth, K, rng, config, prefix, entry):
    """CAMERA train: seeded RANSAC–Umeyama similarity from the NOCS coordinates to the back-projected
    depth of the pixels that have it (``nocs`` holds exactly those pixels)."""
    target = backproject(depth.astype(np.float64) / 1000.0, K, with_depth).astype(np.float64)
    result = ransac_similarity(nocs.astype(np.float64), target, rng, iterations=config.ransac_iterations)
    if result is None:
        raise ValueError(f"{prefix}: instance {entry.instance_id}: RANSAC found no consistent similarity")
    s, R, T, _ = result
    return s, R, T


def fit_pnp(extents, refine_with_depth: bool, nocs, u, v, K, name, prefix, entry, depth, with_depth):
    """SPD's Real-train label: PnP of the coordinate map (scale = ‖model extents‖), then a robust
    refinement that adds the depth of the pixels that have it (the 8-bit map alone leaves a few
    millimetres of slack along the viewing ray)."""
    if extents is None:
        raise ValueError(f"{prefix}: instance {entry.instance_id}: no extents file for model {name!r}")
    scale = float(np.linalg.norm(extents))
    X = nocs.astype(np.float64) * scale
    R, T = solve_pnp(X, np.stack([u, v], 1).astype(np.float64), K.as_matrix())
    if refine_with_depth:
        seen = with_depth[v, u]
        if seen.sum() >= 6:
            keep = np.flatnonzero(seen)
            if len(keep) > 1500:
                keep = keep[np.linspace(0, len(keep) - 1, 1500).astype(np.int64)]
            norm = np.stack([(u[keep] - K.cx) / K.fx, (v[keep] - K.cy) / K.fy], 1)
            z = depth[v[keep], u[keep]].astype(np.float64) / 1000.0
            R, T, _ = refine_pose(X[keep], norm, R, T, depth=z, focal=K.fx)
    return scale, R, T


def match_gt(gt, entry, box, nocs, u, v, K, used, config, prefix):
    """SPD matching (same class, 2D box L1 ≤ 5 px) when the GT pickle has classes and boxes, else the
    GT pose that reprojects the instance's NOCS map onto its pixels."""
    rts = gt["gt_RTs"]
    candidates = [j for j in range(len(rts)) if j not in used]
    if "gt_class_ids" in gt:
        candidates = [j for j in candidates if int(gt["gt_class_ids"][j]) == entry.class_id]
    match = None
    if "gt_bboxes" in gt:
        for j in candidates:
            if np.abs(np.asarray(gt["gt_bboxes"][j]) - box).sum() <= config.bbox_match_px:
                match = j
                break
    else:
        best = np.inf
        Km = K.as_matrix()
        for j in candidates:
            cam = nocs @ rts[j][:3, :3].T + rts[j][:3, 3]
            if (cam[:, 2] <= 0).any():
                continue
            proj = cam @ Km.T
            error = np.median(np.hypot(proj[:, 0] / proj[:, 2] - u, proj[:, 1] / proj[:, 2] - v))
            if error < best and error < 3.0:
                best, match = error, j
    if match is None:
        raise ValueError(f"{gt['_path']}: no GT pose matches instance {entry.instance_id} of {prefix}")
    used.add(match)
    sRT = rts[match]
    s = float(np.cbrt(np.linalg.det(sRT[:3, :3])))
    R = sRT[:3, :3] / s
    hv = int(gt["gt_handle_visibility"][match]) if "gt_handle_visibility" in gt else None
    return s, R, sRT[:3, 3].copy(), hv
