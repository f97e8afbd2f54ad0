"""The fused CPU kernels as registered PyTorch operators, namespace ``hspose`` (``torch.ops.hspose.*``).

Each operator is a :func:`torch.library.custom_op` with a fake (meta) implementation, which gives
shapes and dtypes without running anything, so ``torch.compile``, ``torch.export`` and the profiler
see one opaque node per kernel call instead of a ctypes call they cannot trace. The differentiable
ones carry their autograd formula (``register_autograd``): the winners-only backward, itself an
operator. ``tests/ops/test_operators.py`` checks every one with :func:`torch.library.opcheck`.

==============================================  ============================================
operator                                        kernel (``native.*``)
==============================================  ============================================
``kernel_response_max(d, K, idx, s?, keep)``    ``response_forward``; backward
``kernel_response_max_backward``                ``response_backward``
``gather_max(f, idx, keep)``                    ``gather_max_forward``; backward
``gather_max_backward``                         ``gather_max_backward``
``add_gathered(out!, source, index)``           ``gather_add_`` (in place, no autograd formula)
``add_rows(out!, ...)``                         ``add_rows_`` (in place, no autograd formula)
``knn_select`` / ``knn_select_points``          neighbour selection (integer results)
==============================================  ============================================

The forwards return the winners as a second output (uint8, one per output element); without
``keep_winner`` it is an empty tensor, since an operator's outputs are tensors, never None. The
same holds for a backward's unwanted gradient. PyTorch allows an autograd formula only on
operators without mutated arguments; the two in-place operators run without gradients
(``add_rows``) or inside an ``autograd.Function`` that owns their gradient (``add_gathered``, see
:func:`hspose.ops.graph.add_upsampled_`).

These run on CPU only, in float32 or float64, with the native kernels built: the ops of
:mod:`hspose.ops` call them after :func:`hspose.ops.native.supports`, each from its one dispatch
point, and use their PyTorch expressions everywhere else.
"""

from __future__ import annotations

import torch
from torch import Tensor

from hspose.ops import native

__all__ = ["kernel_response_max", "kernel_response_max_backward", "gather_max", "gather_max_backward",
           "add_gathered", "add_rows", "knn_select", "knn_select_points"]


def _nothing(like: Tensor, dtype: torch.dtype | None = None) -> Tensor:
    """The empty tensor that stands for an output not asked for."""
    return like.new_empty(0, dtype=dtype)


# ---------------------------------------------------------------------------- kernel response max
@torch.library.custom_op("hspose::kernel_response_max", mutates_args=(), device_types="cpu")
def kernel_response_max(directions: Tensor, kernel: Tensor, flat_neighbors: Tensor, support: Tensor | None,
                        keep_winner: bool) -> tuple[Tensor, Tensor]:
    """(rows, k, 3) contiguous directions, (3, S·C) kernel, (rows, k) flat indices, (M, S·C) support
    (rows contiguous) or None → ((rows, S·C) max over k of relu(d·K)[·s], (rows, S·C) uint8 winners)."""
    out, winner = native.response_forward(directions, kernel.contiguous(), flat_neighbors, support, keep_winner)
    return out, _nothing(directions, torch.uint8) if winner is None else winner


@kernel_response_max.register_fake
def _(directions, kernel, flat_neighbors, support, keep_winner):
    rows, sc = directions.shape[0], kernel.shape[1]
    winner = directions.new_empty((rows, sc) if keep_winner else (0,), dtype=torch.uint8)
    return directions.new_empty(rows, sc), winner


@torch.library.custom_op("hspose::kernel_response_max_backward", mutates_args=(), device_types="cpu")
def kernel_response_max_backward(directions: Tensor, kernel: Tensor, flat_neighbors: Tensor, winner: Tensor,
                                 support: Tensor | None, grad_out: Tensor, want_kernel: bool,
                                 want_support: bool) -> tuple[Tensor, Tensor]:
    """(grad of the kernel (3, S·C), grad of the support (M, S·C)); an empty tensor for one not wanted."""
    grad_kernel, grad_support = native.response_backward(directions, kernel.contiguous(), flat_neighbors, winner,
                                                         support, grad_out.contiguous(), want_kernel, want_support)
    return (_nothing(kernel) if grad_kernel is None else grad_kernel,
            _nothing(directions) if grad_support is None else grad_support)


@kernel_response_max_backward.register_fake
def _(directions, kernel, flat_neighbors, winner, support, grad_out, want_kernel, want_support):
    grad_kernel = kernel.new_empty(kernel.shape) if want_kernel else _nothing(kernel)
    grad_support = support.new_empty(support.shape) if want_support else _nothing(directions)
    return grad_kernel, grad_support


def _response_setup(ctx, inputs, output) -> None:
    directions, kernel, flat_neighbors, support, _ = inputs
    ctx.save_for_backward(directions, kernel, flat_neighbors, output[1], support)
    ctx.has_support = support is not None


def _response_backward(ctx, grad_out: Tensor, _grad_winner):
    directions, kernel, flat_neighbors, winner, support = ctx.saved_tensors
    want_kernel = ctx.needs_input_grad[1]
    want_support = ctx.has_support and ctx.needs_input_grad[3]
    grad_kernel, grad_support = kernel_response_max_backward(directions, kernel, flat_neighbors, winner, support,
                                                             grad_out, want_kernel, want_support)
    return (None, grad_kernel if want_kernel else None, None, grad_support if want_support else None, None)


kernel_response_max.register_autograd(_response_backward, setup_context=_response_setup)


# ---------------------------------------------------------------------------- neighbourhood max
@torch.library.custom_op("hspose::gather_max", mutates_args=(), device_types="cpu")
def gather_max(features: Tensor, flat_neighbors: Tensor, keep_winner: bool) -> tuple[Tensor, Tensor]:
    """Contiguous (M, C) features, (rows, k) flat indices → ((rows, C) max over the k rows, uint8 winners)."""
    out, winner = native.gather_max_forward(features, flat_neighbors, keep_winner)
    return out, _nothing(features, torch.uint8) if winner is None else winner


@gather_max.register_fake
def _(features, flat_neighbors, keep_winner):
    rows, c = flat_neighbors.shape[0], features.shape[1]
    winner = features.new_empty((rows, c) if keep_winner else (0,), dtype=torch.uint8)
    return features.new_empty(rows, c), winner


@torch.library.custom_op("hspose::gather_max_backward", mutates_args=(), device_types="cpu")
def gather_max_backward(flat_neighbors: Tensor, winner: Tensor, grad_out: Tensor, num_source: int) -> Tensor:
    """The (num_source, C) gradient of the features: each output's gradient to its winning row."""
    return native.gather_max_backward(flat_neighbors, winner, grad_out.contiguous(), num_source)


@gather_max_backward.register_fake
def _(flat_neighbors, winner, grad_out, num_source):
    return grad_out.new_empty(num_source, grad_out.shape[1])


def _gather_setup(ctx, inputs, output) -> None:
    features, flat_neighbors, _ = inputs
    ctx.save_for_backward(flat_neighbors, output[1])
    ctx.num_source = features.shape[0]


def _gather_backward(ctx, grad_out: Tensor, _grad_winner):
    flat_neighbors, winner = ctx.saved_tensors
    return gather_max_backward(flat_neighbors, winner, grad_out, ctx.num_source), None, None


gather_max.register_autograd(_gather_backward, setup_context=_gather_setup)


# ---------------------------------------------------------------------------- in-place sums
@torch.library.custom_op("hspose::add_gathered", mutates_args=("out",), device_types="cpu")
def add_gathered(out: Tensor, source: Tensor, index: Tensor) -> None:
    """out (R, C) += source[index] in place: (M, C) contiguous source, (R,) int64 row indices."""
    native.gather_add_(out, source, index)


@add_gathered.register_fake
def _(out, source, index):
    return None


@torch.library.custom_op("hspose::add_rows", mutates_args=("out",), device_types="cpu")
def add_rows(out: Tensor, first: Tensor | None, first_index: Tensor | None, second: Tensor | None,
             second_index: Tensor | None, per_object: Tensor | None, rows_per_object: int, relu: bool) -> None:
    """out (R, C) += first[first_index] + second[second_index] + per_object, then ReLU; in place, one pass."""
    upsampled = [(f, i) for f, i in ((first, first_index), (second, second_index)) if f is not None]
    native.add_rows_(out, upsampled, per_object, rows_per_object, relu)


@add_rows.register_fake
def _(out, first, first_index, second, second_index, per_object, rows_per_object, relu):
    return None


# ---------------------------------------------------------------------------- neighbour selection
@torch.library.custom_op("hspose::knn_select", mutates_args=(), device_types="cpu")
def knn_select(gram: Tensor, row_norm: Tensor, col_term: Tensor, k: int, exclude_self: bool) -> Tensor:
    """Float64 (C, N, M) inner products, (C, N) row norms, (C, M) column terms → (C, N, k) indices."""
    return native.knn_select(gram, row_norm, col_term, k, exclude_self)


@knn_select.register_fake
def _(gram, row_norm, col_term, k, exclude_self):
    return gram.new_empty(gram.shape[0], gram.shape[1], k, dtype=torch.long)


@torch.library.custom_op("hspose::knn_select_points", mutates_args=(), device_types="cpu")
def knn_select_points(x: Tensor, y_t: Tensor, row_norm: Tensor, col_term: Tensor, k: int,
                      exclude_self: bool) -> Tensor:
    """Float64 points x (C, N, D), y_t (C, D, M) and the ranking terms → (C, N, k) indices."""
    return native.knn_select_points(x, y_t, row_norm, col_term, k, exclude_self)


@knn_select_points.register_fake
def _(x, y_t, row_norm, col_term, k, exclude_self):
    return x.new_empty(x.shape[0], x.shape[1], k, dtype=torch.long)
