"""The rules hspose follows on an accelerator (CUDA), and a switch that applies them to CPU tensors.

Two things differ from CPU:

- **Value checks run on the device.** Reading a tensor's value on the host (``if (x < 0).any()``)
  waits for the GPU's queue; on an accelerator input checks become ``torch._assert_async`` (a
  device-side assertion that stops the next synchronisation with an error) and index checks are
  left to the indexing kernels' own device asserts. On CPU a bad input keeps raising
  ``ValueError`` at once. Inside ``torch.compile`` the checks run on the device too, so the
  graph needs no break.
- **Chunks from free memory.** Where the PyTorch path splits a large temporary into chunks, a chunk
  may take a quarter of the device's free memory (``torch.cuda.mem_get_info``), so at the batch
  sizes of training every loop runs once; see :func:`temporary_bytes`.
- **Neighbour ranking in float32.** Consumer GPUs run float64 at 1/32 to 1/64 of the float32 rate;
  :mod:`hspose.ops.knn` ranks in float32 there and re-ranks near-ties exactly (see
  :func:`hspose.ops.knn.knn_indices`). CPU and exported graphs rank in float64, as their parity
  tests require.

:func:`emulated` makes CPU tensors follow the accelerator rules in this thread, so CPU tests can
run the code a GPU runs (with :func:`hspose.ops.native.disabled` for the PyTorch operator path).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

import torch
from torch import Tensor

from hspose.ops.thread_switch import ThreadSwitch

__all__ = ["emulated", "is_accelerated", "device_checks", "float32_ranking", "temporary_bytes", "CPU_TEMPORARY_BYTES"]

# What one chunked temporary of the PyTorch operator path may take on CPU and inside torch.compile
# (where the free memory cannot be read while tracing): the largest product of a D0 training step at
# batch 16 (conv1's (B·N, k, S·C) float32 response, 590 MB) fits in one chunk.
CPU_TEMPORARY_BYTES = 1 << 30
# The smallest budget on a GPU whatever its free memory says (a chunk must hold a few rows).
MIN_TEMPORARY_BYTES = 64 << 20

_emulation = ThreadSwitch()


@contextlib.contextmanager
def emulated() -> Iterator[None]:
    """Apply the accelerator rules to CPU tensors in this thread (nestable)."""
    with _emulation.on():
        yield


def is_accelerated(tensor: Tensor) -> bool:
    """Whether ``tensor`` follows the accelerator rules: any non-CPU device, or CPU inside :func:`emulated`."""
    return tensor.device.type != "cpu" or _emulation.active


def device_checks(tensor: Tensor) -> bool:
    """Whether value checks on ``tensor`` must stay on the device (accelerator, or being compiled)."""
    return is_accelerated(tensor) or torch.compiler.is_compiling()


def float32_ranking(tensor: Tensor) -> bool:
    """Whether neighbour searches over ``tensor`` rank in float32 (accelerators, not exported graphs)."""
    return is_accelerated(tensor) and not torch.compiler.is_exporting()


def temporary_bytes(device: torch.device) -> int:
    """Bytes that one chunk of a temporary of the PyTorch operator path may take on ``device``.

    CUDA: a quarter of the free memory at the call (the rest is left to the activations the
    backward keeps and to the allocator's fragmentation), at least 64 MiB. CPU, other devices and
    ``torch.compile``: :data:`CPU_TEMPORARY_BYTES`. ``$HSPOSE_TEMPORARY_BYTES``, when set, is the
    budget on every device.
    """
    override = os.environ.get("HSPOSE_TEMPORARY_BYTES")
    if override:
        return max(1, int(override))
    if device.type == "cuda" and not torch.compiler.is_compiling():
        free, _ = torch.cuda.mem_get_info(device)
        return max(MIN_TEMPORARY_BYTES, free // 4)
    return CPU_TEMPORARY_BYTES
