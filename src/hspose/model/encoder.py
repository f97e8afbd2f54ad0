"""The HS-encoder: stacked HS-layers and graph max pools, 1028 → 257 → 64 points (HS-Pose Fig. 2).

| layer | points | channels | neighbours |
| conv0 | N      | 3 → 128  | position (RF-P), ORL on position |
| conv1 | N      | 128      | receptive field (RF-F or RF-P), ORL on position, BN + ReLU |
| pool1 | N / 4  |          | max over 4 position neighbours, random keep-set |
| conv2 | N / 4  | 256      | k clamped to N1 // 8, BN + ReLU |
| conv3 | N / 4  | 256      | BN + ReLU |
| pool2 | N / 16 |          | |
| conv4 | N / 16 | 512      | k clamped to N2 // 8 (8 at 64 points), no BN, no ReLU |

Every neighbourhood is computed once: one position kNN per resolution serves RF-P, ORL and the
pooling 4-NN (a prefix of it); the official forward runs 14 searches for 9 distinct results.
Any index can be injected through ``neighbors`` (see :meth:`HSEncoder.forward`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import torch
from torch import Tensor, nn

from hspose.layers.hs_layer import HSLayer, HSSurfaceLayer
from hspose.layers.pooling import GraphMaxPool
from hspose.layers.split_linear import Upsampled
from hspose.ops.graph import upsample_nearest
from hspose.ops.knn import knn_indices, nearest_index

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
        """The 1280 channels as SplitLinear parts in the official order: f0, f1 per point, f2, f3
        upsampled through ``upsample1``, f4 through ``upsample2`` (never copied to N points)."""
        return [self.f0, self.f1, Upsampled(self.f2, self.upsample1), Upsampled(self.f3, self.upsample1),
                Upsampled(self.f4, self.upsample2)]

    def per_point(self) -> Tensor:
        """(B, N, 1280) concatenation in the official order."""
        return torch.cat(
            [self.f0, self.f1, upsample_nearest(torch.cat([self.f2, self.f3], -1), self.upsample1),
             upsample_nearest(self.f4, self.upsample2)], dim=-1)


def _batch_norm(bn: nn.BatchNorm1d, x: Tensor) -> Tensor:
    # Channel-last BN over (B·N, C): the same statistics as the official bn(x.transpose(1, 2)).
    return bn(x.reshape(-1, x.shape[-1])).view_as(x)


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

    @property
    def out_channels(self) -> int:
        return sum(self.channels)

    def part_channels(self) -> tuple[int, ...]:
        """Channels of :meth:`EncoderFeatures.parts`, in order."""
        return self.channels

    def level_sizes(self, num_points: int) -> tuple[int, int, int]:
        n1 = num_points // self.pool1.rate
        return num_points, n1, n1 // self.pool2.rate

    def neighbor_counts(self, num_points: int) -> tuple[list[int], list[int]]:
        """(receptive-field k, context k) per level; coarse levels clamp k to points // 8."""
        sizes = self.level_sizes(num_points)
        clamp = [lambda k: k] + [lambda k, n=n: max(1, min(k, n // 8)) for n in sizes[1:]]
        return [clamp[j](self.num_neighbors) for j in range(3)], [clamp[j](self.context_neighbors) for j in range(3)]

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
        given = dict(neighbors or {})
        b, n, _ = points.shape
        sizes = self.level_sizes(n)
        rf_k, ctx_k = self.neighbor_counts(n)
        position_cache: dict[int, Tensor] = {}

        def injected(tag: str, shape: tuple[int, ...]) -> Tensor | None:
            if tag not in given:
                return None
            idx = given[tag].to(device=points.device, dtype=torch.long)
            if tuple(idx.shape) != shape:
                raise ValueError(f"injected neighbours {tag!r} have shape {tuple(idx.shape)}, expected {shape}")
            return idx

        def position(level: int, pts: Tensor, k: int, tags: tuple[str, ...]) -> Tensor:
            for tag in tags:
                idx = injected(tag, (b, sizes[level], k))
                if idx is not None:
                    return idx
            if level not in position_cache:
                widest = max(rf_k[level] if self.receptive_field == "position" or level == 0 else 0,
                             ctx_k[level] if self.context_mode == "orl" else 0,
                             self.pool1.num_neighbors if level < 2 else 0, k)
                position_cache[level] = knn_indices(pts, widest)
            return position_cache[level][..., :k]

        def receptive(i: int, level: int, pts: Tensor, feats: Tensor) -> Tensor:
            k = rf_k[level]
            if self.receptive_field == "position":
                return position(level, pts, k, (f"conv{i}_rfp", f"level{level}_xyz"))
            idx = injected(f"conv{i}_rff", (b, sizes[level], k))
            return idx if idx is not None else knn_indices(feats, k)

        def context(i: int, level: int, pts: Tensor) -> Tensor | None:
            if self.context_mode != "orl":
                return None
            return position(level, pts, ctx_k[level], (f"conv{i}_orl", f"level{level}_xyz"))

        def keep(j: int, m: int) -> Tensor:
            idx = injected(f"pool{j}_keep", (m // self.pool1.rate,))
            return idx if idx is not None else self.pool1.sample_keep(m, generator)

        v0 = points
        f0 = torch.relu(self.conv0(v0, position(0, v0, rf_k[0], ("conv0_rfp", "level0_xyz")), context(0, 0, v0)))
        f1 = self.conv1(v0, f0, receptive(1, 0, v0, f0), context(1, 0, v0))
        f1 = torch.relu(_batch_norm(self.bn1, f1))

        pool_k = self.pool1.num_neighbors
        v1, p1 = self.pool1(v0, f1, position(0, v0, pool_k, ("pool1",)), keep(1, sizes[0]))
        f2 = torch.relu(_batch_norm(self.bn2, self.conv2(v1, p1, receptive(2, 1, v1, p1), context(2, 1, v1))))
        f3 = torch.relu(_batch_norm(self.bn3, self.conv3(v1, f2, receptive(3, 1, v1, f2), context(3, 1, v1))))

        v2, p2 = self.pool2(v1, f3, position(1, v1, pool_k, ("pool2",)), keep(2, sizes[1]))
        f4 = self.conv4(v2, p2, receptive(4, 2, v2, p2), context(4, 2, v2))

        up1 = injected("upsample_nn1", (b, n))
        up2 = injected("upsample_nn2", (b, n))
        return EncoderFeatures(
            f0, f1, f2, f3, f4,
            up1 if up1 is not None else nearest_index(v0, v1),
            up2 if up2 is not None else nearest_index(v0, v2),
            f4.amax(dim=1),
        )
