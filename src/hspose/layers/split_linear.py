"""A linear layer over a list of feature parts, each at its own resolution (docs/design.md §9).

Every head of HS-Pose starts with a linear layer on a concatenation whose parts live at different
resolutions: per-point features, features of pooled points copied to their nearest input points
(an upsampling), and per-object vectors repeated over the points (the category one-hot, the
global feature). A linear map splits over a concatenation and commutes with the copy,

    W [x_1, …, x_P] + b = Σ_p W_p x_p + b,    W_p up(x_p) = up(W_p x_p),

so each part is multiplied at its own resolution and the results are gathered and broadcast:
the same numbers (up to float rounding) for a fraction of the work, and the same identity gives
the gradient. The parameters are one ``weight`` (out, Σ in) and ``bias``, as ``nn.Linear`` on the
concatenation, so checkpoints and the optimiser (Ranger centralises each weight row over all its
columns) see the same layer.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from hspose.ops.graph import add_parts_, upsample_nearest

__all__ = ["SplitLinear", "Upsampled", "Part"]


class Upsampled(NamedTuple):
    """A part given at coarse points: features (B, M, C) and each fine point's coarse index (B, N)."""

    features: Tensor
    index: Tensor


# A part is a per-point tensor (B, N, C), a per-object tensor (B, C) shared by every point, or an
# Upsampled coarse tensor.
Part = Tensor | Upsampled


class SplitLinear(nn.Module):
    """``nn.Linear`` on the concatenation of parts, computed part by part at each part's resolution."""

    def __init__(self, in_parts: Sequence[int], out_features: int, bias: bool = True):
        super().__init__()
        if not in_parts or any(int(c) <= 0 for c in in_parts):
            raise ValueError(f"in_parts must be positive channel counts, got {tuple(in_parts)}")
        self.in_parts = tuple(int(c) for c in in_parts)
        self.in_features = sum(self.in_parts)
        self.out_features = out_features
        self.weight = nn.Parameter(torch.empty(out_features, self.in_features))
        self.bias = nn.Parameter(torch.empty(out_features)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # nn.Linear's initialisation, so a SplitLinear starts where the Linear it replaces would.
        nn.Linear.reset_parameters(self)

    def extra_repr(self) -> str:
        return f"in_parts={self.in_parts}, out_features={self.out_features}, bias={self.bias is not None}"

    def forward(self, parts: Tensor | Sequence[Part], weight: Tensor | None = None,
                bias: Tensor | None = None, relu: bool = False) -> Tensor:
        """parts in the order of ``in_parts`` → (B, N, out); a single tensor is the concatenation itself.

        ``weight`` and ``bias`` replace the layer's own for this call (a BatchNorm folded into
        them, :func:`hspose.layers.norm.linear_batch_norm_relu`); ``relu`` applies a ReLU to the
        result, within the closing sum's pass.
        """
        weight = self.weight if weight is None else weight
        bias = self.bias if bias is None else bias
        if isinstance(parts, Tensor):
            out = F.linear(parts, weight, bias)
            return out.relu_() if relu else out
        if len(parts) != len(self.in_parts):
            raise ValueError(f"SplitLinear expects {len(self.in_parts)} parts, got {len(parts)}")
        # One split of the weight: its backward assembles the weight gradient once, where a slice
        # per part would zero-fill and copy a full-size gradient for each.
        part_weights = weight.split(self.in_parts, dim=1)
        # Group the parts by resolution: per point, per object, and one group per upsampling index
        # (parts copied through the same index are multiplied together before one gather).
        groups: dict[object, tuple[list[Tensor], list[Tensor], Tensor | None]] = {}
        for p, part in enumerate(parts):
            features = part.features if isinstance(part, Upsampled) else part
            if features.shape[-1] != self.in_parts[p]:
                raise ValueError(f"part {p} has {features.shape[-1]} channels, expected {self.in_parts[p]}")
            key = ("up", id(part.index)) if isinstance(part, Upsampled) else ("point" if part.dim() == 3 else "object")
            entry = groups.setdefault(key, ([], [], part.index if isinstance(part, Upsampled) else None))
            entry[0].append(features)
            entry[1].append(part_weights[p])
        out = None
        per_object = bias
        coarse = []
        for key, (features, weights, index) in groups.items():
            x = features[0] if len(features) == 1 else torch.cat(features, dim=-1)
            w = weights[0] if len(weights) == 1 else torch.cat(weights, dim=1)
            if key == "object":
                product = F.linear(x, w)  # (B, out)
                per_object = product if per_object is None else product + per_object
            elif key == "point":
                out = F.linear(x, w)
            else:
                coarse.append((F.linear(x, w), index))
        # In-place sums: ``out`` is always a fresh product or gather, which no backward reads, so
        # the (B, N, out) result is written once (one pass for all terms without gradients).
        if out is None:
            if not coarse:
                raise ValueError("SplitLinear needs at least one per-point or upsampled part")
            out = upsample_nearest(*coarse.pop(0))
        return add_parts_(out, coarse, per_object, relu)
