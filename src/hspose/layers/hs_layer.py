"""The HS-layer (HS-Pose §3): 3D-GC on a chosen receptive field, a global-context correction
(ORL, or the average/max-pool context of the ablation rows C0/C1) and STE.

    out = context(GC_rf(f)) + STE(f),   context(g) = g + W [g, global(g)]

With ``ste=False`` and ``context=None`` the layer is the plain 3D-GC layer of GPV-Pose, so one
class serves every row of the paper's ablation table; the encoder chooses the neighbours.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from hspose.layers.graph_conv import GraphConv3d, SurfaceConv3d
from hspose.layers.norm import batch_norm_relu
from hspose.layers.split_linear import SplitLinear
from hspose.ops.graph import neighborhood_max

__all__ = ["CONTEXTS", "global_context", "GlobalContext", "HSBlock", "HSLayer", "HSSurfaceLayer"]

CONTEXTS = (None, "orl", "avg", "max")


def global_context(features: Tensor, mode: str, neighbors: Tensor | None = None) -> Tensor:
    """(B, N, C) → (B, 1, C) global feature.

    ``"orl"``: the mean over points of each position neighbourhood's max — points in reliable,
    dense parts appear in many neighbourhoods and dominate, outliers rarely do. ``"avg"`` and
    ``"max"`` pool all points equally (rows C0 and C1 of the ablation).
    """
    if mode == "orl":
        if neighbors is None:
            raise ValueError("the ORL context needs position neighbours")
        return neighborhood_max(features, neighbors).mean(dim=1, keepdim=True)
    if mode == "avg":
        return features.mean(dim=1, keepdim=True)
    if mode == "max":
        return features.amax(dim=1, keepdim=True)
    raise ValueError(f"context must be one of {CONTEXTS}, got {mode!r}")


class GlobalContext(nn.Module):
    """g + W [g, global(g)] with a bias-free W (the official ORL ``conv2``)."""

    def __init__(self, channels: int, mode: str):
        super().__init__()
        if mode not in CONTEXTS[1:]:
            raise ValueError(f"context must be one of {CONTEXTS[1:]}, got {mode!r}")
        self.mode = mode
        self.linear = SplitLinear((channels, channels), channels, bias=False)

    def forward(self, features: Tensor, neighbors: Tensor | None = None) -> Tensor:
        # W [g, glob]: the global half is the same for every point, one product per object.
        glob = global_context(features, self.mode, neighbors).squeeze(1)
        return features + self.linear([features, glob])


class _HSBase(nn.Module):
    def _finish(self, graph_feature: Tensor, ste_input: Tensor, context_neighbors: Tensor | None) -> Tensor:
        if self.context is not None:
            graph_feature = self.context(graph_feature, context_neighbors)
        if self.ste is not None:
            # STE: a linear path on the layer input carries absolute position and scale forward,
            # which 3D-GC's normalised directions discard.
            graph_feature = graph_feature + self.ste(ste_input)
        return graph_feature


class HSSurfaceLayer(_HSBase):
    """First layer: the feature-less surface 3D-GC on position neighbours, STE on the coordinates."""

    def __init__(self, out_channels: int, num_supports: int = 7, support_reduction: str = "mean",
                 ste: bool = True, context: str | None = "orl"):
        super().__init__()
        self.graph_conv = SurfaceConv3d(out_channels, num_supports, support_reduction)
        self.ste = nn.Linear(3, out_channels, bias=False) if ste else None
        self.context = GlobalContext(out_channels, context) if context else None

    def forward(self, points: Tensor, neighbors: Tensor, context_neighbors: Tensor | None = None) -> Tensor:
        """points (B, N, 3) (centred), neighbors (B, N, k) → (B, N, C)."""
        return self._finish(self.graph_conv(points, neighbors), points, context_neighbors)


class HSLayer(_HSBase):
    """General HS-layer: 3D-GC on the given receptive field, optional context and STE."""

    def __init__(self, in_channels: int, out_channels: int, num_supports: int = 7,
                 support_reduction: str = "mean", ste: bool = True, context: str | None = "orl"):
        super().__init__()
        self.graph_conv = GraphConv3d(in_channels, out_channels, num_supports, support_reduction)
        self.ste = nn.Linear(in_channels, out_channels, bias=False) if ste else None
        self.context = GlobalContext(out_channels, context) if context else None

    def forward(self, points: Tensor, features: Tensor, neighbors: Tensor,
                context_neighbors: Tensor | None = None) -> Tensor:
        """points (B, N, 3), features (B, N, C_in), neighbors (B, N, k) → (B, N, C_out)."""
        return self._finish(self.graph_conv(points, features, neighbors), features, context_neighbors)


class HSBlock:
    """HS-layer → BatchNorm → ReLU (each optional after the layer): one row of the encoder table.

    A view over modules its owner registers: the encoder keeps them as ``conv{i}`` / ``bn{i}``,
    the names of every saved and converted checkpoint, so the block holds no parameters itself.
    """

    def __init__(self, layer: HSLayer | HSSurfaceLayer, norm: nn.BatchNorm1d | None = None, relu: bool = True):
        self.layer = layer
        self.norm = norm
        self.relu = relu

    def __call__(self, points: Tensor, features: Tensor | None, neighbors: Tensor,
                 context_neighbors: Tensor | None = None) -> Tensor:
        """points (B, N, 3), features (B, N, C_in) or None for the surface layer → (B, N, C_out)."""
        if features is None:
            x = self.layer(points, neighbors, context_neighbors)
        else:
            x = self.layer(points, features, neighbors, context_neighbors)
        if self.norm is not None:
            return batch_norm_relu(self.norm, x, self.relu)
        return torch.relu(x) if self.relu else x
