"""Neighbourhoods on (B, N, D) point or feature sets (no parameters)."""

from __future__ import annotations

import torch
from torch import Tensor

from hspose.ops import accelerator, paths
from hspose.ops.native import operators

__all__ = ["squared_distances", "knn_indices", "knn_gather", "nearest_index"]


def squared_distances(x: Tensor, y: Tensor | None = None) -> Tensor:
    """(B, N, M) squared Euclidean distances by the expansion |x|² - 2 x·y + |y|² (the official form).

    Neighbour searches rank these in float64 with an index tie-break (:func:`_ranking_distances`).
    """
    y = x if y is None else y
    inner = -2.0 * torch.matmul(x, y.transpose(1, 2))
    return inner + (x * x).sum(-1, keepdim=True) + (y * y).sum(-1).unsqueeze(1)


def _ranking_terms(x: Tensor, y: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(x, y) in float64, |x_i|² and the column terms |y_j|² + j·step of :func:`_ranking_distances`."""
    x = x.double()
    y = x if y is None else y.double()
    xx, yy = (x * x).sum(-1), (y * y).sum(-1)
    # The expansion's rounding error scales with the squared norms, not with the distance: the
    # tie-break step is 1e-13 of the largest squared norm, far above that error (~1e-15 of it)
    # and far below any gap between float32 inputs that are not tied.
    step = (xx.amax(-1) + yy.amax(-1)) * 1e-13 + 1e-300
    # Candidate j's tie-break is folded into its |y_j|²: exact ties keep their order, as the steps
    # are far above the rounding of every later addition.
    column = yy + torch.arange(y.shape[1], dtype=y.dtype, device=y.device) * step.unsqueeze(-1)
    return x, y, xx, column


def _ranking_distances(x: Tensor, y: Tensor | None = None) -> Tensor:
    """Squared distances for ranking neighbours: float64, exact ties broken by candidate index.

    Feature-space kNN is chaotic at float32 rounding level (a one-ulp change flips near-tied
    neighbours), and two runtimes (PyTorch, ONNX Runtime) round float32 matrix products
    differently. In float64 their results agree far below any gap float32 inputs can hold, and
    exact ties — duplicated points of tiled clouds, bit-identical pooled features — go to the lower
    index in every runtime instead of to whatever each top-k happens to do.
    """
    x, y, xx, column = _ranking_terms(x, y)
    # The product accumulated onto the sum in one baddbmm: one pass over the (N, M) matrix, not four.
    return torch.baddbmm(xx.unsqueeze(-1) + column.unsqueeze(1), x, y.transpose(1, 2), alpha=-2.0)


# Up to this many coordinates the native selection forms the inner products itself: a GEMM with so
# short a reduction only writes the (N, M) matrix that the selection then reads back.
POINT_DIMENSIONS = 8


def _native_select(x: Tensor, y: Tensor | None, k: int) -> Tensor:
    """The same ranking on CPU through the native operators (``torch.ops.hspose.knn_select*``): one
    float64 GEMM, then a fused selection that forms each distance as it compares it (no (N, M)
    matrix written, masked or sorted)."""
    exclude_self = y is None  # a search of a set against itself never returns the point itself
    x, y, xx, column = _ranking_terms(x, y)
    if x.shape[-1] <= POINT_DIMENSIONS:
        return operators.knn_select_points(x, y.transpose(1, 2), xx, column, k, exclude_self)
    return operators.knn_select(torch.bmm(x, y.transpose(1, 2)), xx, column, k, exclude_self)


# Candidates the float32 pass keeps beyond k for the exact re-ranking (accelerators): a neighbour of
# the float64 ranking is lost only when more than this many others lie within the float32 pass's
# rounding of the k-th distance.
RERANK_EXTRA = 8


def _reranked(x: Tensor, y: Tensor | None, k: int, exclude_self: bool) -> Tensor:
    """The neighbour ranking of a float32 pass and an exact pass over its best candidates: (B, N, k).

    1. Float32 expansion distances |x|² + |y|² − 2 x·y (one GEMM), in a stable order: the
       k + RERANK_EXTRA smallest are the candidates, exact float32 ties by index.
    2. Their squared distances in float64, Σ_d (y_d − x_d)², formed elementwise from the gathered
       candidates (no float64 matrix product), plus the index tie-break j·step of
       :func:`_ranking_terms`.

    The result is the float64 ranking's unless more than RERANK_EXTRA non-neighbours lie within the
    float32 pass's rounding of the k-th distance: a neighbour may then be swapped for one tied with
    it to that rounding. Measured on recorded, quantised and tiled clouds in tests/ops/test_knn.py.
    """
    m = (x if y is None else y).shape[1]
    self_search = y is None
    count = min(k + RERANK_EXTRA, m - int(exclude_self))
    with torch.autocast(x.device.type, enabled=False):  # a bfloat16 expansion would rank nothing
        x = x if x.dtype == torch.float32 else x.float()
        xx = (x * x).sum(-1, keepdim=True)  # (B, N, 1)
        if y is None:
            y, yy = x, xx.transpose(1, 2)
        else:
            y = y if y.dtype == torch.float32 else y.float()
            yy = (y * y).sum(-1, keepdim=True).transpose(1, 2)  # (B, 1, M)
        distance = torch.baddbmm(xx + yy, x, y.transpose(1, 2), alpha=-2.0)
    if exclude_self:
        distance.diagonal(dim1=-2, dim2=-1).fill_(float("inf"))
    candidates = distance.argsort(dim=-1, stable=True)[..., :count]
    # float32 values are exact in float64, and so are their differences: the squares round once.
    value = (knn_gather(y, candidates).double() - x.unsqueeze(2)).square_().sum(-1)
    # The float64 ranking's index tie-break (_ranking_terms), its step from the float32 norms
    # (1e-38, not 1e-300: the floor of a float32 step for all-zero sets).
    if self_search:
        step = xx.amax(1, keepdim=True).mul_(2e-13)
    else:
        step = xx.amax(1, keepdim=True).add_(yy.amax(2, keepdim=True)).mul_(1e-13)
    value.add_(candidates * step.add_(1e-38))
    return candidates.gather(-1, value.topk(k, dim=-1, largest=False, sorted=True).indices)


def _clouds_per_chunk(points: Tensor, k: int, chunk_size: int | None) -> int:
    if chunk_size is not None:
        return chunk_size
    if not accelerator.is_accelerated(points):
        return 4  # CPU: small blocks keep the (N, N) matrix in cache
    n, d = points.shape[1:]
    per_cloud = n * n * 4 + n * (k + RERANK_EXTRA) * d * 8 * 2  # float32 distances, float64 candidates
    return max(1, accelerator.temporary_bytes(points.device) // per_cloud)


def knn_indices(points: Tensor, k: int, chunk_size: int | None = None) -> Tensor:
    """Indices of the k nearest neighbours of each point, the point itself excluded.

    Self is excluded by index (never a candidate), not by dropping rank 0 as the
    official code does. The two agree unless points coincide: with exact duplicates (tiled
    clouds, or bit-identical pooled features) a duplicate of point i is at distance 0 and is
    returned as one of its neighbours, while i itself never is.

    On CPU and in exported graphs the ranking is float64 (:func:`_ranking_distances`); on an
    accelerator (:mod:`hspose.ops.accelerator`) float32 inputs are ranked by a float32 pass and an
    exact re-ranking of its best candidates (:func:`_reranked`).

    Args:
        points: (B, N, D) positions or features.
        k: neighbours per point, 1 <= k < N.
        chunk_size: clouds per distance block; default 4 on CPU (the (N, N) matrix stays in cache),
            on an accelerator as many as the device's budget for one temporary holds.
    Returns:
        (B, N, k) long; ``points[b, idx[b, i, j]]`` is the j-th nearest neighbour of ``points[b, i]``.
    """
    if points.dim() != 3:
        raise ValueError(f"points must be (B, N, D), got shape {tuple(points.shape)}")
    n = points.shape[1]
    if not 1 <= k < n:
        raise ValueError(f"need 1 <= k < N for a self-excluding kNN, got k={k}, N={n}")
    path = paths.choose(points, native_kernel=k <= 256)  # the selection buffer holds 256
    if path == paths.EXPORT:
        # A Python loop over batch chunks would fix the batch size of an exported graph.
        eye = torch.eye(n, dtype=torch.bool, device=points.device)
        distance = _ranking_distances(points).masked_fill(eye, float("inf"))
        return distance.topk(k, dim=-1, largest=False, sorted=True).indices
    use_native = path == paths.NATIVE
    use_float32 = not use_native and _float32_ranking(points)
    step = _clouds_per_chunk(points, k, chunk_size)
    eye = None if use_native or use_float32 else torch.eye(n, dtype=torch.bool, device=points.device)
    out = []
    for start in range(0, points.shape[0], step):
        chunk = points[start:start + step]
        if use_native:
            out.append(_native_select(chunk, None, k))
        elif use_float32:
            out.append(_reranked(chunk, None, k, exclude_self=True))
        else:
            distance = _ranking_distances(chunk)
            distance.masked_fill_(eye, float("inf"))
            out.append(distance.topk(k, dim=-1, largest=False, sorted=True).indices)
    return out[0] if len(out) == 1 else torch.cat(out, dim=0)


def _float32_ranking(points: Tensor) -> bool:
    """Float32 ranking: on an accelerator, for inputs of float32 or narrower (float64 stays float64)."""
    return accelerator.float32_ranking(points) and points.dtype != torch.float64


def knn_gather(features: Tensor, idx: Tensor) -> Tensor:
    """Gather neighbour rows: features (B, M, C), idx (B, N, k) into [0, M) → (B, N, k, C)."""
    batch = torch.arange(features.shape[0], device=features.device).view(-1, *([1] * (idx.dim() - 1)))
    return features[batch, idx]


def nearest_index(target: Tensor, source: Tensor) -> Tensor:
    """For each target point the index of its nearest source point: (B, N1, 3), (B, N2, 3) → (B, N1)."""
    path = paths.choose(target, source)
    if path == paths.NATIVE:
        return _native_select(target, source, 1).squeeze(-1)
    if path == paths.REFERENCE and _float32_ranking(target):
        return _reranked(target, source, 1, exclude_self=False).squeeze(-1)
    return _ranking_distances(target, source).argmin(dim=-1)
