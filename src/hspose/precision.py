"""Inference precision: the heads' matrix products in bfloat16, everything else as it is.

``precision="bf16"`` (:class:`hspose.inference.PoseEstimator`, ``hspose predict --precision``)
runs every product of an activation with a learned weight of the heads (three quarters of the
network's FLOPs) in bfloat16 and returns its result in float32: the inputs are rounded to
bfloat16, the product accumulates in float32 inside the GEMM kernel (oneDNN on CPU, cuBLAS on
CUDA) and its output is rounded to bfloat16 once, then widened; a bias is added in float32. Those
products are every ``torch.nn.functional.linear`` and ``torch.addmm`` call with float32 operands
(:func:`matrix_products`), which is how ``nn.Linear``, ``SplitLinear`` and the BatchNorm-folded
linears of the heads multiply by their weights.

The encoder stays float32 (:func:`network_products`): its features choose the feature-space
neighbours (RF-F) of every later layer, and features rounded to bfloat16 re-pick near-tied
neighbours: on the demo model that moved a detection's pose by 0.57° and 0.95 mm (medians, 5° and
2 mm at the 95th percentile), the heads' rounding alone by a fifth of that, for about a tenth of
the frame time (docs/performance.md, "Reduced precision (bf16)").
In the heads, a product with fewer than :data:`NARROW` columns in its input or its output stays
float32, at a negligible cost: the last layers, whose outputs are the pose itself (axes,
confidences, translation and size residuals). The translation head's first layer multiplies the
centred xyz in one product with the other per-point features, so those are rounded with them.

Nothing else changes: the neighbour searches rank in float64 (their products are float64, which
this never touches), the graph-convolution maxima and the pooling run on float32 features in
their native kernels, and the pose is assembled (rotation from the two axes, translation, size)
in float32, because those use ``@``/``bmm``/``cross``, never ``linear`` or ``addmm``.

Why not ``torch.autocast``: it returns bfloat16 from each product, so every memory-bound operator
after it (BatchNorm, ReLU, the graph-convolution maxima, the gathers) runs in bfloat16, off the
float32 native kernels, and its matrix-product list also covers the rotation assembly's ``@``.
``benchmarks/bench_predict.py`` measures both side by side (docs/performance.md, "Reduced
precision (bf16)"): a D0 frame of 5 objects took 0.68-0.71x its float32 time this way and 0.81x with
autocast around the whole forward, on a 2-core AVX-512 BF16 CPU.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import threading
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn
from torch.overrides import TorchFunctionMode

__all__ = ["PRECISIONS", "NARROW", "check_precision", "bfloat16_flags", "native_bfloat16",
           "warn_if_emulated", "matrix_products", "network_products"]

log = logging.getLogger(__name__)

PRECISIONS = ("float32", "bf16")
# The CPU flags of native bfloat16 products: AVX-512 BF16 (dot products, Zen 4, Cooper Lake and
# later Xeons), AMX-BF16 (tile products, Sapphire Rapids), Arm's BF16 extension (``bf16`` in
# /proc/cpuinfo's Features). Without one of them oneDNN emulates bfloat16 through float32.
_CPU_FLAGS = ("avx512_bf16", "amx_bf16", "bf16")
# Products with fewer input or output columns stay float32: the heads' output layers (4, 4 and 6
# outputs) and any layer on bare xyz (3 inputs); module docstring. Every hidden layer is wider.
NARROW = 8
_warned: set[str] = set()


def check_precision(precision: str) -> str:
    """``precision`` if it is one of :data:`PRECISIONS`, else ValueError naming the choices."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(map(repr, PRECISIONS))}, got {precision!r}")
    return precision


@functools.cache
def bfloat16_flags() -> frozenset[str]:
    """The native-bfloat16 flags of this CPU (empty where it has none or they cannot be read)."""
    found = set()
    try:  # the CPU features PyTorch itself dispatches on (cpuinfo), on every platform it supports
        capability = torch._C._cpu._get_cpu_capability()
        found |= {name for name in _CPU_FLAGS if capability.get(name)}
    except (AttributeError, RuntimeError):
        pass
    try:  # Linux's own list, which also names Arm's extension
        with open("/proc/cpuinfo") as cpuinfo:
            for line in cpuinfo:
                if line.startswith(("flags", "Features")):
                    found |= set(line.split(":", 1)[-1].split()) & set(_CPU_FLAGS)
                    break
    except OSError:
        pass
    return frozenset(found)


def native_bfloat16(device: str | torch.device) -> bool:
    """Whether ``device`` multiplies bfloat16 natively (a CPU flag above, or a CUDA device that
    supports bfloat16 without emulation)."""
    device = torch.device(device)
    if device.type == "cpu":
        return bool(bfloat16_flags())
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported(including_emulation=False)
    return True  # another accelerator: its own runtime decides


def warn_if_emulated(device: str | torch.device) -> bool:
    """Log one warning per device type and process where bfloat16 products would be emulated.

    The poses stay valid (the same products, rounded the same way); only the speed is lost, so
    this warns rather than refuses: checking the accuracy of the bf16 path on one machine before
    deploying it on another is a use. Returns whether the device is native.
    """
    device = torch.device(device)
    native = native_bfloat16(device)
    if not native and device.type not in _warned:
        _warned.add(device.type)
        where = ("this CPU has none of the flags " + ", ".join(_CPU_FLAGS) if device.type == "cpu"
                 else f"{device} does not support bfloat16 without emulation")
        log.warning("precision='bf16': %s, so its bfloat16 matrix products are emulated and usually slower "
                    "than float32; use precision='float32' for speed on this machine", where)
    return native


class _Bfloat16Products(TorchFunctionMode):
    """Rewrites float32 ``linear`` / ``addmm`` calls into bfloat16 products with float32 results,
    except while one of ``float32_modules`` runs (in the thread that entered the context)."""

    def __init__(self, float32_modules: Sequence[nn.Module] = ()):
        super().__init__()
        self._float32_modules = tuple(float32_modules)
        self._handles: list = []
        self._paused = 0
        self._thread: int | None = None

    def __enter__(self):
        self._thread, self._paused = threading.get_ident(), 0
        for module in self._float32_modules:
            self._handles.append(module.register_forward_pre_hook(self._pause))
            # always_call: an exception inside the module still resumes the bfloat16 products.
            self._handles.append(module.register_forward_hook(self._resume, always_call=True))
        return super().__enter__()

    def __exit__(self, *exc):
        for handle in self._handles:
            handle.remove()
        self._handles.clear()
        return super().__exit__(*exc)

    def _pause(self, *_):
        if threading.get_ident() == self._thread:  # another thread's call of the same model is not ours
            self._paused += 1

    def _resume(self, *_):
        if threading.get_ident() == self._thread:
            self._paused -= 1

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if self._paused:
            return func(*args, **kwargs)
        if func is F.linear:
            x = args[0] if args else kwargs.get("input")
            weight = args[1] if len(args) > 1 else kwargs.get("weight")
            bias = args[2] if len(args) > 2 else kwargs.get("bias")
            if _float32(x, weight, bias) and weight.dim() == 2 and min(weight.shape) >= NARROW:
                product = F.linear(x.to(torch.bfloat16), weight.to(torch.bfloat16))
                # The bias in float32: add() promotes, widening and summing in one pass.
                return product.float() if bias is None else torch.add(bias, product)
        elif func is torch.addmm and len(args) == 3 and not kwargs:  # beta = alpha = 1 only
            bias, x, weight = args
            if _float32(x, weight, bias) and weight.dim() == 2 and min(weight.shape) >= NARROW:
                return torch.add(bias, torch.mm(x.to(torch.bfloat16), weight.to(torch.bfloat16)))
        return func(*args, **kwargs)


def _float32(x, weight, bias) -> bool:
    """The two operands float32 tensors, the bias a float32 tensor or None."""
    return all(isinstance(t, torch.Tensor) and t.dtype == torch.float32 for t in (x, weight)) and (
        bias is None or (isinstance(bias, torch.Tensor) and bias.dtype == torch.float32))


def matrix_products(precision: str, float32_modules: Sequence[nn.Module] = ()):
    """A context in which float32 ``linear`` / ``addmm`` products run at ``precision`` (module
    docstring), except inside ``float32_modules``. For a network, :func:`network_products`.

    ``"float32"`` is a no-op context: the code path is exactly the one without it.
    """
    if check_precision(precision) == "float32":
        return contextlib.nullcontext()
    return _Bfloat16Products(float32_modules)


def network_products(precision: str, model: nn.Module):
    """The context an :class:`~hspose.model.hspose.HSPose` forward runs in at ``precision``: its
    heads' products in bfloat16, its encoder's in float32 (module docstring)."""
    return matrix_products(precision, (model.encoder,))
