"""Channel-last BatchNorm followed by ReLU: after the encoder's HS-layers and the heads' linears.

Both normalise (B, N, C) features over B·N (the official code's ``bn`` on (B, C, N)), so one
function serves the encoder rows (:class:`~hspose.layers.hs_layer.HSBlock`) and every head.
"""

from __future__ import annotations

from torch import Tensor, nn

__all__ = ["batch_norm_relu"]


def batch_norm_relu(norm: nn.BatchNorm1d, x: Tensor, relu: bool = True) -> Tensor:
    """(..., C) → (..., C): BatchNorm over every leading position, then ReLU (when ``relu``).

    The statistics are those of the official ``bn(x.transpose(1, 2))`` on (B, C, N).
    """
    x = norm(x.reshape(-1, x.shape[-1])).view_as(x)
    # In place: BatchNorm's backward reads its input, never its output, so the ReLU may overwrite it.
    return x.relu_() if relu else x
