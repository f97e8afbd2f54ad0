"""Heads: features → quantities (HS-Pose Fig. 2, right; GPV-Pose's three branches).

All heads are per-point linear stacks (the official 1×1 Conv1d) on channel-last features. Each
head's first layer is a :class:`~hspose.layers.split_linear.SplitLinear`: it takes its input as
the list of parts the official code concatenates (per-point features, upsampled coarse features,
per-object vectors), each at its own resolution, or as the concatenated tensor itself.
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor, nn

from hspose.layers.norm import linear_batch_norm_relu
from hspose.layers.split_linear import Part, SplitLinear

__all__ = ["PooledRegressionHead", "ReconstructionHead", "BoxFaceHead", "PointMLP"]


class PooledRegressionHead(nn.Module):
    """in → 1024 → 256 (per point, BN + ReLU) → max over points → 256 (BN + ReLU) → dropout → out.

    One class, three instances: the y-axis head, the x-axis head (out = 1 confidence logit + 3
    axis components) and the translation + size-residual head (out = 6).
    """

    def __init__(self, in_parts: Sequence[int], out_channels: int, hidden: tuple[int, int, int] = (1024, 256, 256),
                 dropout: float = 0.2):
        super().__init__()
        h1, h2, h3 = hidden
        self.conv1 = SplitLinear(in_parts, h1)
        self.conv2 = nn.Linear(h1, h2)
        self.conv3 = nn.Linear(h2, h3)
        self.conv4 = nn.Linear(h3, out_channels)
        self.bn1 = nn.BatchNorm1d(h1)
        self.bn2 = nn.BatchNorm1d(h2)
        self.bn3 = nn.BatchNorm1d(h3)
        self.dropout = nn.Dropout(dropout)

    def forward(self, features: Tensor | Sequence[Part]) -> Tensor:
        """(B, N, in), or its parts (see SplitLinear) → (B, out)."""
        x = linear_batch_norm_relu(self.conv1, self.bn1, features)
        x = linear_batch_norm_relu(self.conv2, self.bn2, x).amax(dim=1)
        x = linear_batch_norm_relu(self.conv3, self.bn3, x)
        return self.conv4(self.dropout(x))


class PointMLP(nn.Module):
    """Per-point Linear → BN → ReLU stack (the official ``conv1d_block``); the first layer takes parts."""

    def __init__(self, in_parts: Sequence[int] | int, widths: tuple[int, ...]):
        super().__init__()
        in_parts = (in_parts,) if isinstance(in_parts, int) else tuple(in_parts)
        first = SplitLinear(in_parts, widths[0])
        self.linears = nn.ModuleList([first, *(nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:]))])
        self.norms = nn.ModuleList(nn.BatchNorm1d(b) for b in widths)

    def forward(self, x: Tensor | Sequence[Part]) -> Tensor:
        for linear, norm in zip(self.linears, self.norms):
            x = linear_batch_norm_relu(linear, norm, x)
        return x


class ReconstructionHead(nn.Module):
    """256 → 128 (BN + ReLU) → 3: a per-point offset to the symmetry-reflected copy of the cloud."""

    def __init__(self, in_channels: int = 256, hidden: int = 128):
        super().__init__()
        self.mlp = PointMLP(in_channels, (hidden,))
        self.out = nn.Linear(hidden, 3)

    def forward(self, features: Tensor) -> Tensor:
        return self.out(self.mlp(features))


class BoxFaceHead(nn.Module):
    """[global (512), point (256), centred xyz (3)] → 512 → 256 → 128 → 30 per point.

    Outputs, per point, the normals (18 = 6×3), distances (6) and confidence logits (6) of the six
    box faces in the official order y+, x+, z+, x−, z−, y− (GPV-Pose's bounding-box voting).
    """

    def __init__(self, global_channels: int = 512, point_channels: int = 256,
                 hidden: tuple[int, int, int] = (512, 256, 128)):
        super().__init__()
        self.mlp = PointMLP((global_channels, point_channels, 3), hidden)
        self.out = nn.Linear(hidden[-1], 30)

    def forward(self, global_feature: Tensor, point_features: Tensor, centred_points: Tensor) -> Tensor:
        """(B, 512), (B, N, 256), (B, N, 3) → (B, N, 30).

        The global feature is the same for every point: SplitLinear multiplies it once per object.
        """
        return self.out(self.mlp([global_feature, point_features, centred_points]))
