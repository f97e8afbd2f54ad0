"""Neighbourhoods of one encoder forward: resolved once, cached, or injected (PyTorch3D keeps the
search apart from the layers that consume its indices; so does hspose).

The official forward runs 14 neighbour searches for 9 distinct results. Here one position kNN per
resolution, as wide as its widest consumer, serves the surface layer's RF-P, every ORL context and
the pooling 4-NN (each a prefix of it); feature-space searches (RF-F) are one per layer. Any index
can instead be injected under the official tags (parity tests replay the official indices), and
an injected index is checked for its shape before use. No search needs a gradient.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import torch
from torch import Tensor

from hspose.ops import accelerator
from hspose.ops.knn import knn_indices, nearest_index

__all__ = ["Neighborhoods"]


class Neighborhoods:
    """Index provider of one forward pass.

    Args:
        batch: B.
        sizes: points per resolution level (N, N1, N2).
        position_widths: per level, the widest position neighbourhood any consumer takes (0: none).
        injected: optional indices keyed by tag (see :meth:`HSEncoder.forward` for the tags).
        device: where injected indices are moved to.
    """

    def __init__(self, batch: int, sizes: Sequence[int], position_widths: Sequence[int],
                 injected: Mapping[str, Tensor] | None = None, device: torch.device | None = None):
        self.batch = batch
        self.sizes = tuple(sizes)
        self.position_widths = tuple(position_widths)
        self.device = device
        self._given = dict(injected or {})
        self._position: dict[int, Tensor] = {}

    def injected(self, tag: str, shape: tuple[int, ...], bound: int) -> Tensor | None:
        """The index injected under ``tag`` (long, on the device), or None; wrong shapes raise, and
        so do values outside [0, bound) (on an accelerator as a device-side assertion, read at the
        next synchronisation, so that the forward never waits for the device)."""
        if tag not in self._given:
            return None
        # non_blocking: a host index reaches the device without a stream synchronisation.
        idx = self._given[tag].to(device=self.device, dtype=torch.long, non_blocking=True)
        if tuple(idx.shape) != tuple(shape):
            raise ValueError(f"injected neighbours {tag!r} have shape {tuple(idx.shape)}, expected {tuple(shape)}")
        if idx.numel():
            in_range = ((idx >= 0) & (idx < bound)).all()
            if accelerator.device_checks(idx):
                torch._assert_async(in_range, f"injected neighbours {tag!r} must lie in [0, {bound})")
            elif not in_range:
                raise ValueError(f"injected neighbours {tag!r} must lie in [0, {bound}), got "
                                 f"[{int(idx.min())}, {int(idx.max())}]")
        return idx

    def position(self, level: int, points: Tensor, k: int, *tags: str) -> Tensor:
        """(B, N_level, k) nearest other points by position: the first injected tag, else a prefix of
        the level's cached search (computed on first use, ``position_widths[level]`` wide)."""
        for tag in tags:
            idx = self.injected(tag, (self.batch, self.sizes[level], k), self.sizes[level])
            if idx is not None:
                return idx
        if level not in self._position:
            width = max(self.position_widths[level], k)
            with torch.no_grad():
                self._position[level] = knn_indices(points, width)  # no_grad: no detach needed
        cached = self._position[level]
        return cached if cached.shape[-1] == k else cached[..., :k]

    def features(self, tag: str, features: Tensor, k: int) -> Tensor:
        """(B, M, k) nearest other points in feature space (RF-F), or the index injected under ``tag``."""
        idx = self.injected(tag, (self.batch, features.shape[1], k), features.shape[1])
        if idx is not None:
            return idx
        with torch.no_grad():
            return knn_indices(features, k)

    def keep(self, tag: str, num_kept: int, sample: Callable[[], Tensor], num_points: int | None = None) -> Tensor:
        """(num_kept,) pooling keep-set among ``num_points`` (default: the finest level's size):
        injected under ``tag``, else ``sample()``."""
        idx = self.injected(tag, (num_kept,), self.sizes[0] if num_points is None else num_points)
        return idx if idx is not None else sample()

    def nearest(self, tag: str, target: Tensor, source: Tensor) -> Tensor:
        """(B, N) index of each target point's nearest source point (upsampling), or the injected one."""
        idx = self.injected(tag, (self.batch, target.shape[1]), source.shape[1])
        if idx is not None:
            return idx
        with torch.no_grad():
            return nearest_index(target, source)
