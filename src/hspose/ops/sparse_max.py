"""Gather-max operations with a lean backward: the graph-conv kernel response and neighbourhood max.

Both reduce a gathered (rows, k, C) tensor by a max over the k neighbours. Autograd of the plain
expression keeps the whole (B, N, k, C) product (1.2 GB per tensor for conv1 at batch 16, k = 20),
and its backward rebuilds it several times (``eq`` masks, zero fills, ``index_put``). Only one of
the k entries per output element receives gradient — the maximal one — so these Functions keep the
index of that neighbour (one byte per output element, so k ≤ 255) and the backward touches only the winners:
a gather of the winning direction and support value, and one ``scatter_add_`` into the gathered
rows. The forward runs in row chunks that stay in cache and never holds the whole product.

Ties: the gradient goes to the first maximal neighbour, as in the official code (``max(dim)[0]``,
whose backward routes to the returned index), where ``amax`` would split it evenly. Exact ties of
a non-zero value need two neighbours with bit-identical products (duplicated points of tiled
clouds); zero-valued ties receive no gradient in either convention.

On CPU (float32, float64) the fused C kernels of :mod:`hspose.ops.native` do both passes, called
as the registered operators ``torch.ops.hspose.kernel_response_max`` and ``gather_max`` with their
winners-only backwards (:mod:`hspose.ops.native.operators`): each output is a running max in
registers, so the product never reaches memory (about 10x fewer bytes moved than the chunked
PyTorch path, which remains for CUDA, bfloat16 and machines without a C compiler; the two agree to
the last bit of the products' rounding). An export traces a third form, with no chunk loop
(:mod:`hspose.ops.paths`). Each public function below is its op's one dispatch point.

Deterministic: ``scatter_add_`` on CPU reduces each output column in one thread in index order, and
the native backward splits columns between threads, each accumulating its columns in row order.
"""

from __future__ import annotations

import torch
from torch import Tensor

from hspose.ops import accelerator, native, paths
from hspose.ops.knn import knn_gather
from hspose.ops.native import operators

__all__ = ["kernel_response_max", "gather_max", "flat_rows"]

# On CPU, floats per chunk of the (rows, k, C) product: the product and the gathered rows (2 MB each)
# stay in the L2 caches of two cores, and the Python loop over chunks costs little.
CACHE_FLOATS = 1 << 19
# A fixed number of floats per chunk for every device (tests set it to force ragged chunks); None:
# CACHE_FLOATS on CPU, and under the accelerator rules the device's budget for one temporary
# (hspose.ops.accelerator.temporary_bytes), where every chunk is a launch of each of its operators.
CHUNK_FLOATS: int | None = None


def _rows_per_chunk(k: int, channels: int, like: Tensor, temporaries: int = 2) -> int:
    """Rows of a chunk whose ``temporaries`` tensors of (rows, k, channels) elements fit the budget."""
    if CHUNK_FLOATS is not None:
        floats = CHUNK_FLOATS
    elif accelerator.is_accelerated(like):
        floats = accelerator.temporary_bytes(like.device) // (temporaries * like.element_size())
    else:
        floats = CACHE_FLOATS
    return max(1, floats // (k * channels))


def flat_rows(neighbors: Tensor, num_source: int) -> Tensor:
    """(B, N, k) or (B, N) indices into per-cloud rows → (B·N, k) or (B·N,) indices into the
    flattened (B·M) rows."""
    b = neighbors.shape[0]
    offsets = torch.arange(0, b * num_source, num_source, device=neighbors.device)
    return (neighbors + offsets.view(b, *([1] * (neighbors.dim() - 1)))).reshape(-1, *neighbors.shape[2:])


def _max_and_winner(x: Tensor) -> tuple[Tensor, Tensor]:
    """(r, k, C) → max over k (r, C) and the first maximal k (r, C) uint8.

    Under the accelerator rules ``x.max(dim=1)`` (one reduction returning the first maximal index;
    two launches where the CPU form below takes eight). On CPU the same result 2.5× faster:
    ``amax`` and a byte-wide ``amax`` over the equality mask weighted k, k−1, …, 1 are vectorised,
    the indexed max is not.
    """
    if accelerator.is_accelerated(x):
        value, index = x.max(dim=1)
        return value, index.to(torch.uint8)
    k = x.shape[1]
    value = x.amax(dim=1)
    weights = torch.arange(k, 0, -1, dtype=torch.uint8, device=x.device).view(1, k, 1)
    first = (x == value.unsqueeze(1)).view(torch.uint8).mul_(weights).amax(dim=1)
    # A NaN row matches nowhere (first = 0): clamp so the backward's gather stays in range and
    # the NaN propagates as a value instead of an index error.
    return value, (k - first).clamp_(max=k - 1)


def _by_chunks(rows: int, step: int, chunk, *row_tensors: Tensor | None) -> tuple[Tensor, Tensor | None]:
    """``chunk(*row_tensors)`` → (out, winner or None), over row chunks of ``step`` concatenated; one
    call without slicing when one chunk holds every row (the accelerator budget's usual case)."""
    if step >= rows:
        return chunk(*row_tensors)
    parts = [chunk(*(None if t is None else t[start:start + step] for t in row_tensors))
             for start in range(0, rows, step)]
    out = torch.cat([p[0] for p in parts])
    return out, None if parts[0][1] is None else torch.cat([p[1] for p in parts])


def _needs_grad(*tensors: Tensor | None) -> bool:
    return torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in tensors)


def _response_chunks(directions: Tensor, kernel: Tensor, flat_neighbors: Tensor, support: Tensor | None,
                     keep_winner: bool) -> tuple[Tensor, Tensor | None]:
    """The PyTorch forward, chunk by chunk: max over k of relu(d·kernel)[·support] and (optionally)
    the winner."""
    rows, k, _ = directions.shape
    step = _rows_per_chunk(k, kernel.shape[1], directions)

    def chunk(d: Tensor, neighbors: Tensor) -> tuple[Tensor, Tensor | None]:
        theta = d @ kernel  # (r, k, S·C)
        if support is not None:
            theta.relu_().mul_(support.index_select(0, neighbors.reshape(-1)).view_as(theta))
        return _max_and_winner(theta) if keep_winner else (theta.amax(dim=1), None)

    with torch.no_grad():
        out, winner = _by_chunks(rows, step, chunk, directions, flat_neighbors)
    if support is None:
        # Surface layer: relu is monotone, so max_j relu(d_j·K) = relu(max_j d_j·K) — one relu per
        # output instead of one per neighbour. A winner whose value is ≤ 0 gets no gradient either way.
        out.relu_()
    return out, winner


class _KernelResponseMax(torch.autograd.Function):
    """The PyTorch path with the winners-only backward (the native path's is registered with its operator)."""

    @staticmethod
    def forward(ctx, directions: Tensor, kernel: Tensor, flat_neighbors: Tensor, support: Tensor | None):
        out, winner = _response_chunks(directions, kernel, flat_neighbors, support, keep_winner=True)
        ctx.save_for_backward(directions, kernel, flat_neighbors, winner, support)
        ctx.has_support = support is not None
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        directions, kernel, flat_neighbors, winner, support = ctx.saved_tensors
        want_support = ctx.has_support and ctx.needs_input_grad[3]
        rows, k, _ = directions.shape
        sc = kernel.shape[1]
        want_kernel = ctx.needs_input_grad[1]
        # The backward's temporaries are (rows, S·C) and (rows, S·C, 3), k times smaller than the
        # forward's product.
        step = _rows_per_chunk(1, 2 * sc, directions, temporaries=7)
        grad_support = torch.zeros_like(support) if want_support else None
        grad_out = grad_out.contiguous()
        kernel_t = kernel.t()  # (S·C, 3)
        partials = []
        for start in range(0, rows, step):
            stop = min(start + step, rows)
            whole = start == 0 and stop == rows
            j = (winner if whole else winner[start:stop]).long()  # (r, S·C) winning neighbour
            d = directions if whole else directions[start:stop]
            # The winning direction of each output element: (r, S·C, 3).
            won = d.gather(1, j.unsqueeze(-1).expand(-1, -1, 3))
            pre = (won * kernel_t).sum(-1)
            g = grad_out if whole else grad_out[start:stop]
            if ctx.has_support:
                source = (flat_neighbors if whole else flat_neighbors[start:stop]).gather(1, j)  # winning row
                if want_support:
                    grad_support.scatter_add_(0, source, (g * torch.relu(pre)).to(grad_support.dtype))
                g = g * support.gather(0, source)
            if want_kernel:
                partials.append((g * (pre > 0)).unsqueeze(-1).mul(won).sum(0))  # (S·C, 3)
        grad_kernel = None
        if want_kernel:
            grad_kernel = (partials[0] if len(partials) == 1 else torch.stack(partials).sum(0)).t()
        return None, grad_kernel, None, grad_support


def kernel_response_max(directions: Tensor, kernel: Tensor, neighbors: Tensor,
                        support: Tensor | None = None) -> Tensor:
    """max over neighbours j of relu(d_ij · kernel) [· support_j], with a winners-only backward.

    Args:
        directions: (B, N, k, 3) unit vectors to the neighbours; no gradient flows into them.
        kernel: (3, S·C) normalised kernel directions.
        neighbors: (B, N, k) indices into the rows of ``support`` (each cloud's own).
        support: (B, N, S·C) neighbour support features, or None (the surface layer: all ones).
    Returns:
        (B, N, S·C), before the reduction over supports.
    """
    path = paths.choose(directions, kernel, support)
    if path == paths.EXPORT:
        return _response_by_neighbor(directions, kernel, neighbors, support)
    b, n, k, _ = directions.shape
    if k > 255:
        raise ValueError(f"at most 255 neighbours, got {k}")
    if directions.requires_grad:
        raise ValueError("kernel_response_max does not differentiate the neighbour directions")
    # A column slice of the layer's product (rows strided): the native kernels read it in place.
    flat_support = None if support is None else support.reshape(-1, support.shape[-1])
    flat = flat_rows(neighbors, n)
    native.check_index(neighbors, n)
    flat_directions = directions.reshape(b * n, k, 3).contiguous()
    needs_grad = _needs_grad(kernel, support)
    if path == paths.NATIVE:
        out = operators.kernel_response_max(flat_directions, kernel, flat, flat_support, needs_grad)[0]
    elif needs_grad:
        out = _KernelResponseMax.apply(flat_directions, kernel, flat, flat_support)
    else:
        out = _response_chunks(flat_directions, kernel, flat, flat_support, keep_winner=False)[0]
    return out.view(b, n, -1)


def _response_by_neighbor(directions: Tensor, kernel: Tensor, neighbors: Tensor, support: Tensor | None) -> Tensor:
    """For export: row chunks would fix the batch size of the graph; a static loop over the k
    neighbours with a running max gives the same numbers and never holds (B·N, k, S·C)."""
    b, n, k, _ = directions.shape
    flat_dirs = directions.reshape(b * n, k, 3)
    if support is not None:
        flat_neighbors = flat_rows(neighbors, n)
        flat_support = support.reshape(b * n, -1)
    response = None
    for j in range(k):
        theta = torch.relu(flat_dirs[:, j] @ kernel)  # (B·N, S·C)
        if support is not None:
            theta = theta * flat_support[flat_neighbors[:, j]]
        response = theta if response is None else torch.maximum(response, theta)
    return response.view(b, n, -1)


def _gather_max_chunks(features: Tensor, flat_neighbors: Tensor, keep_winner: bool) -> tuple[Tensor, Tensor | None]:
    """The PyTorch forward, chunk by chunk: max over k and (optionally) the winner."""
    rows, k = flat_neighbors.shape
    c = features.shape[1]

    def chunk(neighbors: Tensor) -> tuple[Tensor, Tensor | None]:
        gathered = features.index_select(0, neighbors.reshape(-1)).view(neighbors.shape[0], k, c)
        return _max_and_winner(gathered) if keep_winner else (gathered.amax(dim=1), None)

    with torch.no_grad():
        return _by_chunks(rows, _rows_per_chunk(k, c, features), chunk, flat_neighbors)


class _GatherMax(torch.autograd.Function):
    """The PyTorch path with the winners-only backward (the native path's is registered with its operator)."""

    @staticmethod
    def forward(ctx, features: Tensor, flat_neighbors: Tensor):
        out, winner = _gather_max_chunks(features, flat_neighbors, keep_winner=True)
        ctx.save_for_backward(flat_neighbors, winner)
        ctx.num_source = features.shape[0]
        ctx.dtype = features.dtype
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        flat_neighbors, winner = ctx.saved_tensors
        source = flat_neighbors.gather(1, winner.long())  # (rows, C) winning source row
        grad = grad_out.new_zeros(ctx.num_source, grad_out.shape[1], dtype=ctx.dtype)
        grad.scatter_add_(0, source, grad_out.contiguous().to(grad.dtype))
        return grad, None


def gather_max(features: Tensor, neighbors: Tensor) -> Tensor:
    """Channel-wise max over each point's neighbours, (B, M, C), (B, N, k) → (B, N, C), lean backward."""
    path = paths.choose(features)
    if path == paths.EXPORT:
        return knn_gather(features, neighbors).amax(dim=2)
    b, m, c = features.shape
    n, k = neighbors.shape[1:]
    if k > 255:
        raise ValueError(f"at most 255 neighbours, got {k}")
    flat_features, flat = features.reshape(b * m, c).contiguous(), flat_rows(neighbors, m)
    native.check_index(neighbors, m)
    needs_grad = _needs_grad(features)
    if path == paths.NATIVE:
        out = operators.gather_max(flat_features, flat, needs_grad)[0]
    elif needs_grad:
        out = _GatherMax.apply(flat_features, flat)
    else:
        out = _gather_max_chunks(flat_features, flat, keep_winner=False)[0]
    return out.view(b, n, c)
