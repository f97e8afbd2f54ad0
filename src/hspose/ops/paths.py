"""The three implementations an op of :mod:`hspose.ops` can run, and the one rule that picks one.

- ``EXPORT``: while ``torch.export`` traces (the ONNX export), a plain expression whose graph
  keeps the batch size free (no Python loop over chunks, no data-dependent checks);
- ``NATIVE``: a CPU float32/float64 tensor with the fused kernels built and not switched off
  (:func:`hspose.ops.native.supports`): the registered operator ``torch.ops.hspose.*``
  (:mod:`hspose.ops.native.operators`);
- ``REFERENCE``: everywhere else (CUDA, bfloat16, ``native.disabled()``, no compiler) the
  PyTorch expression, chunked where its temporaries are large; under the accelerator rules it is
  also the code a GPU runs.

Each op calls :func:`choose` at its one dispatch point and branches on the answer there; an op
whose reference path is built from other ops (``add_parts_`` from ``add_upsampled_``) lets those
choose for themselves.
"""

from __future__ import annotations

import torch
from torch import Tensor

from hspose.ops import native

__all__ = ["EXPORT", "NATIVE", "REFERENCE", "choose"]

EXPORT, NATIVE, REFERENCE = "export", "native", "reference"


def choose(*tensors: Tensor | None, native_kernel: bool = True) -> str:
    """The implementation for an op on ``tensors``; ``native_kernel=False`` for an op (or a case of
    one) that has no native kernel."""
    if torch.compiler.is_exporting():
        return EXPORT
    if native_kernel and native.supports(*tensors):
        return NATIVE
    return REFERENCE
