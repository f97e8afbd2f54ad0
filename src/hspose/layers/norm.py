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


def linear_batch_norm_relu(linear: nn.Linear | SplitLinear, norm: nn.BatchNorm1d, x, relu: bool = True) -> Tensor:
    """``batch_norm_relu(norm, linear(x), relu)``; in evaluation the BatchNorm is folded into the linear.

    With running statistics BatchNorm is the per-channel affine map y ↦ a·y + c, so
    a·(W x + b) + c = (a·W) x + (a·b + c): one (out, in) rescaling of the weight replaces a pass
    over the (B·N, out) activations. Same numbers up to float rounding. In training (batch
    statistics) the layers run as they are.
    """
    if norm.training or norm.running_mean is None:
        return batch_norm_relu(norm, linear(x), relu)
    scale = torch.rsqrt(norm.running_var + norm.eps)
    if norm.weight is not None:
        scale = scale * norm.weight
    shift = -norm.running_mean * scale
    if norm.bias is not None:
        shift = shift + norm.bias
    weight = linear.weight * scale.unsqueeze(1)
    bias = shift if linear.bias is None else linear.bias * scale + shift
    if isinstance(linear, SplitLinear):
        return linear(x, weight, bias, relu=relu)  # the ReLU within its closing sum's pass
    y = F.linear(x, weight, bias)
    return y.relu_() if relu else y
