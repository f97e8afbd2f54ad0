"""The HS-encoder: stacked HS-layers and graph max pools, 1028 → 257 → 64 points (HS-Pose Fig. 2).

| layer | points | channels | neighbours |
| conv0 | N      | 3 → 128  | position (RF-P), ORL on position |
| conv1 | N      | 128      | receptive field (RF-F or RF-P), ORL on position, BN + ReLU |
| pool1 | N / 4  |          | max over 4 position neighbours, random keep-set |
| conv2 | N / 4  | 256      | k clamped to N1 // 8, BN + ReLU |
| conv3 | N / 4  | 256      | BN + ReLU |
| pool2 | N / 16 |          | |
| conv4 | N / 16 | 512      | k clamped to N2 // 8 (8 at 64 points), no BN, no ReLU |

Every neighbourhood is computed once (:class:`~hspose.model.neighborhoods.Neighborhoods`): one
position kNN per resolution serves RF-P, ORL and the pooling 4-NN (a prefix of it); the official
forward runs 14 searches for 9 distinct results. Any index can be injected through ``neighbors``
(see :meth:`HSEncoder.forward`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import torch
from torch import Tensor, nn

from hspose.layers.hs_layer import HSBlock, HSLayer, HSSurfaceLayer
from hspose.layers.pooling import GraphMaxPool
from hspose.layers.split_linear import Upsampled
from hspose.model.neighborhoods import Neighborhoods
from hspose.ops.graph import upsample_nearest

__all__ = ["EncoderFeatures", "HSEncoder", "RECEPTIVE_FIELDS"]

RECEPTIVE_FIELDS = ("position", "feature")


class EncoderFeatures(NamedTuple):
    """Per-level features; the 1280 encoder channels per point are f0, f1, up1(f2, f3), up2(f4)."""

    f0: Tensor          # (B, N, 128)
    f1: Tensor          # (B, N, 128)
    f2: Tensor          # (B, N1, 256) at the pooled points
    f3: Tensor          # (B, N1, 256)
    f4: Tensor          # (B, N2, 512)
    upsample1: Tensor   # (B, N) index of each input point's nearest point among the N1
    upsample2: Tensor   # (B, N) … among the N2
    global_feature: Tensor  # (B, 512) max of f4 over points

    def parts(self) -> list:
        """The 1280 channels as SplitLinear parts in the official order, one part per resolution:
        [f0, f1] per point, [f2, f3] upsampled through ``upsample1``, f4 through ``upsample2``
        (never copied to N points). Each level's features are joined once here, for every head."""
        return [torch.cat([self.f0, self.f1], dim=-1), Upsampled(torch.cat([self.f2, self.f3], dim=-1), self.upsample1),
                Upsampled(self.f4, self.upsample2)]

    def per_point(self) -> Tensor:
        """(B, N, 1280): :meth:`parts` copied to every point and concatenated."""
        return torch.cat([upsample_nearest(part.features, part.index) if isinstance(part, Upsampled) else part
                          for part in self.parts()], dim=-1)


class HSEncoder(nn.Module):
    def __init__(
        self,
        channels: tuple[int, int, int, int, int] = (128, 128, 256, 256, 512),
        num_neighbors: int = 10,
        context_neighbors: int = 10,
        num_supports: int = 7,
        support_reduction: str = "mean",
        ste: bool = True,
        receptive_field: str = "feature",
        context: str | None = "orl",
        pool_rate: int = 4,
        pool_neighbors: int = 4,
    ):
        super().__init__()
        if receptive_field not in RECEPTIVE_FIELDS:
            raise ValueError(f"receptive_field must be one of {RECEPTIVE_FIELDS}, got {receptive_field!r}")
        self.channels = tuple(channels)
        self.num_neighbors = num_neighbors
        self.context_neighbors = context_neighbors
        self.receptive_field = receptive_field
        self.context_mode = context
        c0, c1, c2, c3, c4 = channels
        common = dict(num_supports=num_supports, support_reduction=support_reduction, ste=ste, context=context)
        self.conv0 = HSSurfaceLayer(c0, **common)
        self.conv1 = HSLayer(c0, c1, **common)
        self.conv2 = HSLayer(c1, c2, **common)
        self.conv3 = HSLayer(c2, c3, **common)
        self.conv4 = HSLayer(c3, c4, **common)
        self.bn1 = nn.BatchNorm1d(c1)
        self.bn2 = nn.BatchNorm1d(c2)
        self.bn3 = nn.BatchNorm1d(c3)
        self.pool1 = GraphMaxPool(pool_rate, pool_neighbors)
        self.pool2 = GraphMaxPool(pool_rate, pool_neighbors)
        # The rows of the encoder table (views over the modules above, whose names checkpoints keep).
        self.block0 = HSBlock(self.conv0)
        self.block1 = HSBlock(self.conv1, self.bn1)
        self.block2 = HSBlock(self.conv2, self.bn2)
        self.block3 = HSBlock(self.conv3, self.bn3)
        self.block4 = HSBlock(self.conv4, relu=False)

    @property
    def out_channels(self) -> int:
        return sum(self.channels)

    def part_channels(self) -> tuple[int, ...]:
        """Channels of :meth:`EncoderFeatures.parts`, in order."""
        c0, c1, c2, c3, c4 = self.channels
        return c0 + c1, c2 + c3, c4

    def level_sizes(self, num_points: int) -> tuple[int, int, int]:
        n1 = num_points // self.pool1.rate
        return num_points, n1, n1 // self.pool2.rate

    def neighbor_counts(self, num_points: int) -> tuple[list[int], list[int]]:
        """(receptive-field k, context k) per level; coarse levels clamp k to points // 8."""
        sizes = self.level_sizes(num_points)
        clamp = [lambda k: k] + [lambda k, n=n: max(1, min(k, n // 8)) for n in sizes[1:]]
        return [clamp[j](self.num_neighbors) for j in range(3)], [clamp[j](self.context_neighbors) for j in range(3)]

    def _position_widths(self, num_points: int) -> list[int]:
        """Per level, the widest position neighbourhood a consumer takes (one search serves all)."""
        rf_k, ctx_k = self.neighbor_counts(num_points)
        return [max(rf_k[j] if self.receptive_field == "position" or j == 0 else 0,
                    ctx_k[j] if self.context_mode == "orl" else 0,
                    self.pool1.num_neighbors if j < 2 else 0) for j in range(3)]

    def _receptive_field(self, hood: Neighborhoods, i: int, level: int, points: Tensor,
                         features: Tensor | None) -> Tensor:
        """Layer i's receptive field: RF-P (position) or RF-F (its input features); conv0 has none."""
        k = self.neighbor_counts(hood.sizes[0])[0][level]
        if self.receptive_field == "position" or features is None:
            return hood.position(level, points, k, f"conv{i}_rfp", f"level{level}_xyz")
        return hood.features(f"conv{i}_rff", features, k)

    def _context(self, hood: Neighborhoods, i: int, level: int, points: Tensor) -> Tensor | None:
        """Layer i's ORL neighbours (position), or None for the other contexts."""
        if self.context_mode != "orl":
            return None
        k = self.neighbor_counts(hood.sizes[0])[1][level]
        return hood.position(level, points, k, f"conv{i}_orl", f"level{level}_xyz")

    def _pool(self, hood: Neighborhoods, j: int, level: int, points: Tensor, features: Tensor,
              generator: torch.Generator | None) -> tuple[Tensor, Tensor]:
        layer = self.pool1 if j == 1 else self.pool2
        size = hood.sizes[level]
        near = hood.position(level, points, layer.num_neighbors, f"pool{j}")
        keep = hood.keep(f"pool{j}_keep", size // layer.rate, lambda: layer.sample_keep(size, generator), size)
        return layer(points, features, near, keep)

    def min_points(self) -> int:
        """Smallest cloud for which every level has more points than neighbours."""
        n = 8
        while True:
            sizes = self.level_sizes(n)
            rf, ctx = self.neighbor_counts(n)
            needed = [max(rf[j], ctx[j], self.pool1.num_neighbors if j < 2 else 0) for j in range(3)]
            if all(sizes[j] > needed[j] for j in range(3)) and sizes[2] >= 8:
                return n
            n += 1

    def forward(
        self,
        points: Tensor,
        generator: torch.Generator | None = None,
        neighbors: Mapping[str, Tensor] | None = None,
    ) -> EncoderFeatures:
        """Encode a centred cloud.

        Args:
            points: (B, N, 3) cloud minus its centroid.
            generator: drives the two pooling keep-sets (official: the global CPU RNG).
            neighbors: optional injected indices, keyed by the official tags: ``conv{i}_rfp`` /
                ``conv{i}_rff`` (receptive field of layer i), ``conv{i}_orl`` (its context
                neighbours), ``level{j}_xyz`` (GPV-Pose's position kNN at resolution j),
                ``pool1``, ``pool2`` (B, M, 4), ``pool1_keep``, ``pool2_keep`` (M',),
                ``upsample_nn1``, ``upsample_nn2`` (B, N).
        """
        b, n, _ = points.shape
        hood = Neighborhoods(b, self.level_sizes(n), self._position_widths(n), neighbors, points.device)
        rf, ctx, pool = self._receptive_field, self._context, self._pool
        v0 = points
        f0 = self.block0(v0, None, rf(hood, 0, 0, v0, None), ctx(hood, 0, 0, v0))
        f1 = self.block1(v0, f0, rf(hood, 1, 0, v0, f0), ctx(hood, 1, 0, v0))
        v1, p1 = pool(hood, 1, 0, v0, f1, generator)
        f2 = self.block2(v1, p1, rf(hood, 2, 1, v1, p1), ctx(hood, 2, 1, v1))
        f3 = self.block3(v1, f2, rf(hood, 3, 1, v1, f2), ctx(hood, 3, 1, v1))
        v2, p2 = pool(hood, 2, 1, v1, f3, generator)
        f4 = self.block4(v2, p2, rf(hood, 4, 2, v2, p2), ctx(hood, 4, 2, v2))
        return EncoderFeatures(
            f0, f1, f2, f3, f4,
            hood.nearest("upsample_nn1", v0, v1),
            hood.nearest("upsample_nn2", v0, v2),
            f4.amax(dim=1),
        )
