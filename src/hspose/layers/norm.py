"""Channel-last BatchNorm followed by ReLU: after the encoder's HS-layers and the heads' linears.

Both normalise (B, N, C) features over B·N (the official code's ``bn`` on (B, C, N)), so one
function serves the encoder rows (:class:`~hspose.layers.hs_layer.HSBlock`) and every head.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from hspose.layers.split_linear import SplitLinear

__all__ = ["batch_norm_relu", "linear_batch_norm_relu"]


def batch_norm_relu(norm: nn.BatchNorm1d, x: Tensor, relu: bool = True) -> Tensor:
    """(..., C) → (..., C): BatchNorm over every leading position, then ReLU (when ``relu``).

    The statistics are those of the official ``bn(x.transpose(1, 2))`` on (B, C, N).
    """
    x = norm(x.reshape(-1, x.shape[-1])).view_as(x)
    # In place: BatchNorm's backward reads its input, never its output, so the ReLU may overwrite it.
    return x.relu_() if relu else x


def _folded(linear: nn.Linear | SplitLinear, norm: nn.BatchNorm1d) -> tuple[Tensor, Tensor]:
    """(a·W, a·b + c) of the running statistics."""
    scale = torch.rsqrt(norm.running_var + norm.eps)
    if norm.weight is not None:
        scale = scale * norm.weight
    shift = -norm.running_mean * scale
    if norm.bias is not None:
        shift = shift + norm.bias
    weight = linear.weight * scale.unsqueeze(1)
    bias = shift if linear.bias is None else linear.bias * scale + shift
    return weight, bias


def _fold_key(linear: nn.Linear | SplitLinear, norm: nn.BatchNorm1d) -> tuple | None:
    """What the fold depends on: each tensor's storage and in-place version (an optimiser step,
    ``load_state_dict`` or ``.to()`` changes one), and eps; None where it cannot be read."""
    tensors = (linear.weight, linear.bias, norm.running_mean, norm.running_var, norm.weight, norm.bias)
    try:
        return (norm.eps, *((None, 0) if t is None else (t.data_ptr(), t._version, t.device) for t in tensors))
    except RuntimeError:  # inference tensors keep no version counter
        return None


def linear_batch_norm_relu(linear: nn.Linear | SplitLinear, norm: nn.BatchNorm1d, x, relu: bool = True) -> Tensor:
    """``batch_norm_relu(norm, linear(x), relu)``; in evaluation the BatchNorm is folded into the linear.

    With running statistics BatchNorm is the per-channel affine map y ↦ a·y + c, so
    a·(W x + b) + c = (a·W) x + (a·b + c): one (out, in) rescaling of the weight replaces a pass
    over the (B·N, out) activations. Same numbers up to float rounding. In training (batch
    statistics) the layers run as they are. Without gradients the folded weight is kept on the
    BatchNorm module and reused while its inputs are unchanged (eight small operators less per
    layer and call: on a GPU, launches).
    """
    if norm.training or norm.running_mean is None:
        norm.__dict__.pop("_folded_cache", None)  # training changes what it was folded from
        return batch_norm_relu(norm, linear(x), relu)
    key = None if torch.is_grad_enabled() or torch.compiler.is_compiling() else _fold_key(linear, norm)
    cached = getattr(norm, "_folded_cache", None)
    if key is not None and cached is not None and cached[0] == key:
        weight, bias = cached[1]
    else:
        weight, bias = _folded(linear, norm)
        if key is not None:
            object.__setattr__(norm, "_folded_cache", (key, (weight, bias)))  # not a buffer: never saved
    if isinstance(linear, SplitLinear):
        return linear(x, weight, bias, relu=relu)  # the ReLU within its closing sum's pass
    y = F.linear(x, weight, bias)
    return y.relu_() if relu else y
