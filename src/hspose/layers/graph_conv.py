"""The 3D-GC kernels of 3D-GCN (Lin et al., CVPR 2020), as GPV-Pose and HS-Pose use them.

Each (support, output channel) pair owns a learnable direction. A neighbour's response is the
ReLU of the cosine between its direction from the centre point and the kernel direction, times
the neighbour's support feature; the layer takes the max over neighbours, then reduces over the
S supports — a mean in HS-Pose, a sum in 3D-GCN / GPV-Pose (a factor 1/S the paper never states).

Parameter layouts are the official ones on purpose: Ranger's gradient centralisation averages
over every dimension but the first, so a transposed layout would change the optimisation.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from hspose.ops.graph import neighbor_directions, unit_vectors
from hspose.ops.knn import knn_gather
from hspose.ops.sparse_max import kernel_response_max

__all__ = ["graph_conv_response", "GraphConv3d", "SurfaceConv3d", "SUPPORT_REDUCTIONS"]

SUPPORT_REDUCTIONS = ("mean", "sum")


def graph_conv_response(
    directions: Tensor,
    kernel_directions: Tensor,
    neighbors: Tensor,
    num_supports: int,
    reduction: str,
    support_features: Tensor | None = None,
) -> Tensor:
    """Support-reduced max over neighbours of relu(d · kernel) [· neighbour support feature].

    Args:
        directions: (B, N, k, 3) unit vectors from each point to its neighbours.
        kernel_directions: (3, S·C) normalised kernel directions, support-major columns.
        neighbors: (B, N, k) indices into the rows of ``support_features``.
        support_features: (B, N, S·C) or None (the surface layer: all features are 1).
    Returns:
        (B, N, C).
    """
    b, n, k, _ = directions.shape
    c = kernel_directions.shape[1] // num_supports
    if directions.requires_grad:
        # Differentiating through the point positions: the plain expression, which autograd handles.
        theta = torch.relu(directions @ kernel_directions)
        if support_features is not None:
            theta = theta * knn_gather(support_features, neighbors)
        response = theta.amax(dim=2)
    else:
        # Row chunks in cache (a running max over the neighbours in an export), and in training a
        # winners-only backward (hspose.ops.sparse_max): the (B, N, k, S·C) product is never held.
        response = kernel_response_max(directions, kernel_directions, neighbors, support_features)
    response = response.view(b, n, num_supports, c)
    return response.mean(dim=2) if reduction == "mean" else response.sum(dim=2)


def _check_reduction(reduction: str) -> str:
    if reduction not in SUPPORT_REDUCTIONS:
        raise ValueError(f"support_reduction must be one of {SUPPORT_REDUCTIONS}, got {reduction!r}")
    return reduction


class SurfaceConv3d(nn.Module):
    """First 3D-GC layer: geometry only ("all features set to 1"), on position neighbours."""

    def __init__(self, out_channels: int, num_supports: int = 7, support_reduction: str = "mean"):
        super().__init__()
        self.out_channels = out_channels
        self.num_supports = num_supports
        self.support_reduction = _check_reduction(support_reduction)
        self.directions = nn.Parameter(torch.empty(3, num_supports * out_channels))
        bound = 1.0 / math.sqrt(num_supports * out_channels)
        nn.init.uniform_(self.directions, -bound, bound)

    def forward(self, points: Tensor, neighbors: Tensor) -> Tensor:
        """points (B, N, 3), neighbors (B, N, k) → (B, N, C)."""
        return graph_conv_response(
            neighbor_directions(points, neighbors),
            unit_vectors(self.directions, dim=0),
            neighbors,
            self.num_supports,
            self.support_reduction,
        )


class GraphConv3d(nn.Module):
    """General 3D-GC layer: centre term plus the kernel-weighted max of neighbours' support features."""

    def __init__(self, in_channels: int, out_channels: int, num_supports: int = 7, support_reduction: str = "mean"):
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.num_supports = num_supports
        self.support_reduction = _check_reduction(support_reduction)
        # Columns: the centre term first, then S support blocks of C (support-major).
        self.weights = nn.Parameter(torch.empty(in_channels, (num_supports + 1) * out_channels))
        self.bias = nn.Parameter(torch.empty((num_supports + 1) * out_channels))
        self.directions = nn.Parameter(torch.empty(3, num_supports * out_channels))
        bound = 1.0 / math.sqrt(out_channels * (num_supports + 1))
        for p in (self.weights, self.bias, self.directions):
            nn.init.uniform_(p, -bound, bound)

    def forward(self, points: Tensor, features: Tensor, neighbors: Tensor) -> Tensor:
        """points (B, N, 3), features (B, N, C_in), neighbors (B, N, k) → (B, N, C_out).

        The neighbours may come from feature space (RF-F); the kernel still acts on the
        xyz directions to them, which may point far across the object.
        """
        transformed = torch.addmm(self.bias, features.reshape(-1, self.in_channels), self.weights)
        transformed = transformed.view(*features.shape[:2], -1)
        # split, not two slices: its backward writes the (B, N, (S+1)·C) gradient once (one cat)
        # where each slice's backward zero-fills and copies a tensor of that size.
        center, support = transformed.split([self.out_channels, transformed.shape[-1] - self.out_channels], -1)
        return center + graph_conv_response(
            neighbor_directions(points, neighbors),
            unit_vectors(self.directions, dim=0),
            neighbors,
            self.num_supports,
            self.support_reduction,
            support_features=support,
        )

