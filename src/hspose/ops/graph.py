"""Graph operations on point sets: directions to neighbours, neighbourhood max, pooling, upsampling."""

from __future__ import annotations

import torch
from torch import Tensor

from hspose.ops import accelerator, native, paths
from hspose.ops.knn import knn_gather
from hspose.ops.native import operators
from hspose.ops.sparse_max import flat_rows, gather_max

__all__ = ["unit_vectors", "cloud_centroid", "neighbor_directions", "neighborhood_max", "random_subsample",
           "graph_max_pool", "upsample_nearest", "add_upsampled_", "add_parts_"]


def unit_vectors(x: Tensor, dim: int = -1, eps: float = 1e-12) -> Tensor:
    """``F.normalize(x, dim=dim, eps=eps)``, the same numbers in one operator fewer (no expand_as)."""
    return x / torch.linalg.vector_norm(x, dim=dim, keepdim=True).clamp_min(eps)


def cloud_centroid(points: Tensor) -> Tensor:
    """(B, N, 3) → (B, 1, 3) mean, accumulated in float64 and rounded once to the input dtype.

    Every neighbour search ranks the centred cloud, and clouds from quantised depth are full of
    exact distance ties whose order a one-ulp change of the centroid flips (measured: the
    rotation moves by 2e-4 to 3e-3). Two runtimes (PyTorch, ONNX Runtime) sum a float32 mean in
    different orders and disagree in the last bit; the float64 sum rounded once gives the same
    float32 centroid in both, so both see the same centred cloud bit for bit.
    """
    return points.double().mean(dim=1, keepdim=True).to(points.dtype)


def neighbor_directions(points: Tensor, idx: Tensor) -> Tensor:
    """Unit vectors from each point to its neighbours: (B, N, 3), (B, N, k) → (B, N, k, 3).

    A neighbour at the same position (tiled duplicates) gives the zero vector, which the 3D-GC
    kernel turns into a zero response, as in the official code.
    """
    return unit_vectors(knn_gather(points, idx) - points.unsqueeze(2))


def neighborhood_max(features: Tensor, idx: Tensor) -> Tensor:
    """Channel-wise max over each point's neighbours: (B, M, C), (B, N, k) → (B, N, C).

    Row chunks in cache; with gradients only the winning neighbour per output is kept (:func:`gather_max`).
    """
    return gather_max(features, idx)


def random_subsample(num_points: int, rate: int, generator: torch.Generator | None = None) -> Tensor:
    """The official pooling keep-set: the first N // rate entries of one permutation (shared by the batch)."""
    return torch.randperm(num_points, generator=generator)[: num_points // rate]


def graph_max_pool(points: Tensor, features: Tensor, neighbors: Tensor, keep: Tensor) -> tuple[Tensor, Tensor]:
    """3D graph max pooling: max over each kept point's neighbours, then keep the subset.

    Only the kept rows are reduced (the official code reduces all N rows and then drops 3/4).

    Args:
        points: (B, N, 3). features: (B, N, C). neighbors: (B, N, k) position neighbours.
        keep: (N',) long indices shared by the whole batch.
    Returns:
        (points[:, keep] (B, N', 3), pooled features (B, N', C)).
    """
    if keep.device != points.device:
        keep = keep.to(points.device, non_blocking=True)  # a host keep-set reaches the device without a sync
    return points[:, keep], neighborhood_max(features, neighbors[:, keep])


class _GatherRows(torch.autograd.Function):
    """out = source[index] over flat rows; the backward sums rows back with one ``index_add_``
    (autograd's ``index`` backward goes through a zero fill and an accumulating ``index_put_``,
    ten times slower on CPU; ``index_add_`` adds the rows in index order, deterministically)."""

    @staticmethod
    def forward(ctx, source: Tensor, index: Tensor):
        ctx.save_for_backward(index)
        ctx.num_rows = source.shape[0]
        return source.index_select(0, index)

    @staticmethod
    def backward(ctx, grad: Tensor):
        (index,) = ctx.saved_tensors
        out = grad.new_zeros(ctx.num_rows, *grad.shape[1:])
        return out.index_add_(0, index, grad.contiguous()), None


def upsample_nearest(features: Tensor, nearest: Tensor) -> Tensor:
    """Copy each fine point's nearest coarse feature: (B, M, C), (B, N) → (B, N, C)."""
    b, m, c = features.shape
    if paths.choose(features, native_kernel=False) == paths.EXPORT:
        batch = torch.arange(b, device=features.device).unsqueeze(1)
        return features[batch, nearest]
    if accelerator.is_accelerated(features):
        # One gather per cloud row, no flattened index: three operators where the CPU form takes seven.
        return features.gather(1, nearest.unsqueeze(-1).expand(-1, -1, c))
    flat = flat_rows(nearest, m)
    rows = features.reshape(b * m, c)
    if torch.is_grad_enabled() and features.requires_grad:
        out = _GatherRows.apply(rows, flat)
    else:
        out = rows.index_select(0, flat)  # several times faster than advanced indexing on CPU
    return out.view(b, nearest.shape[1], c)


class _AddUpsampled(torch.autograd.Function):
    """out (B, N, C) += source[index] in place over flat rows (native: one pass); the backward passes
    the gradient through to ``out`` and sums rows back into ``source`` with one ``index_add_``.
    ``out`` itself (not a view of it) is the dirty input, so autograd needs no CopySlices."""

    @staticmethod
    def forward(ctx, out: Tensor, source: Tensor, index: Tensor):
        ctx.mark_dirty(out)
        ctx.save_for_backward(index)
        ctx.num_rows = source.shape[0]
        operators.add_gathered(out.view(-1, out.shape[-1]), source, index)
        return out

    @staticmethod
    def backward(ctx, grad: Tensor):
        (index,) = ctx.saved_tensors
        rows = grad.reshape(-1, grad.shape[-1]).contiguous()
        grad_source = rows.new_zeros(ctx.num_rows, rows.shape[1]).index_add_(0, index, rows)
        return grad, grad_source, None


def add_upsampled_(out: Tensor, features: Tensor, nearest: Tensor) -> Tensor:
    """``out += upsample_nearest(features, nearest)`` in place: (B, N, C), (B, M, C), (B, N) → out.

    On CPU the gather and the sum are one pass (no (B, N, C) copy is written and read back).
    ``out`` must be a fresh result that no backward reads (a product, not a saved activation).
    """
    b, m, c = features.shape
    n = nearest.shape[1]
    if out.shape != (b, n, c):
        raise ValueError(f"out has shape {tuple(out.shape)}, expected {(b, n, c)}")
    path = paths.choose(out, features)
    if path == paths.EXPORT:  # no data-dependent checks in a traced graph
        return out.add_(upsample_nearest(features, nearest))
    native.check_index(nearest, m, "upsampling indices")
    if path == paths.REFERENCE or not out.is_contiguous():
        return out.add_(upsample_nearest(features, nearest))
    flat = flat_rows(nearest, m)
    return _AddUpsampled.apply(out, features.reshape(b * m, c).contiguous(), flat)


def add_parts_(out: Tensor, upsampled: list[tuple[Tensor, Tensor]], per_object: Tensor | None = None,
               relu: bool = False) -> Tensor:
    """``out += Σ upsample_nearest(features, nearest) + per_object``, then ReLU when ``relu``; in place.

    out (B, N, C); upsampled: (features (B, M, C), nearest (B, N)) pairs; per_object (C,) or (B, C).
    Without gradients on CPU the whole sum is one native pass over ``out`` (a row is finished
    while it is in cache); otherwise the terms are added one by one (:func:`add_upsampled_`).
    """
    b, n, c = out.shape
    tensors = [out, *(f for f, _ in upsampled), per_object]
    needs_grad = torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in tensors)
    # The one-pass kernel: no gradients, at most two upsampled terms, a contiguous out.
    one_pass = not needs_grad and len(upsampled) <= 2 and out.is_contiguous()
    if paths.choose(*tensors, native_kernel=one_pass) != paths.NATIVE:
        for features, nearest in upsampled:
            out = add_upsampled_(out, features, nearest)
        if per_object is not None:
            out.add_(per_object.unsqueeze(-2) if per_object.dim() == 2 else per_object)
        return out.relu_() if relu else out
    flat_terms = []
    for features, nearest in upsampled:
        m = features.shape[1]
        if features.shape[0] != b or features.shape[2] != c or nearest.shape != (b, n):
            raise ValueError(f"upsampled term of shape {tuple(features.shape)}, {tuple(nearest.shape)} "
                             f"does not fit out {tuple(out.shape)}")
        native.check_index(nearest, m, "upsampling indices")
        flat = flat_rows(nearest, m)
        flat_terms.append((features.reshape(b * m, c).contiguous(), flat))
    per_object = None if per_object is None else per_object.contiguous()
    (first, first_index), (second, second_index) = [*flat_terms, (None, None), (None, None)][:2]
    operators.add_rows(out.view(b * n, c), first, first_index, second, second_index, per_object, n, relu)
    return out
