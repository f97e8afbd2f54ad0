"""Audits of what a computation asks of the device: host synchronisations and operator counts.

On a GPU every ATen operator is at least one kernel launch plus its Python dispatch, and every read
of a tensor's value on the host (``.item()``, ``int(t)``, ``if t``, ``.nonzero()``, a boolean-mask
index, ``torch.unique``) waits for the whole queue to drain. Both can be seen on CPU, where the
same Python code issues the same operators:

- :func:`forbid_host_syncs` raises :class:`HostSyncError` at the first operator or tensor method
  that would synchronise a CUDA stream, so a CPU test can keep a forward and backward sync-free;
- :func:`count_operators` counts the top-level ATen operators of a call with ``torch.profiler``
  (operators that no other ATen operator called: what a GPU launches and dispatches one by one).
"""

from __future__ import annotations

import contextlib
from collections import Counter
from collections.abc import Callable, Iterator

import torch
from torch.overrides import TorchFunctionMode
from torch.utils._python_dispatch import TorchDispatchMode

__all__ = ["HostSyncError", "forbid_host_syncs", "count_operators", "SYNCING_OPERATORS", "SYNCING_METHODS"]


class HostSyncError(RuntimeError):
    """An operation that reads a tensor's value on the host ran inside :func:`forbid_host_syncs`."""


# ATen operators whose result size or value the host must know before the call returns: on CUDA each
# copies to the host and waits for the stream.
SYNCING_OPERATORS = frozenset({
    "_local_scalar_dense",          # .item(), int(t), float(t), bool(t), if t
    "is_nonzero", "equal", "allclose",
    "nonzero", "argwhere",          # nonzero_static, with its fixed size, does not sync
    "masked_select",
    "_unique", "_unique2", "unique_dim", "unique_consecutive", "unique_dim_consecutive",
    "bincount", "histc",
})

# Tensor methods that read values on the host without an ATen operator on CPU (``tolist`` reads
# the storage directly) or that leave the device.
SYNCING_METHODS = frozenset({"tolist", "item", "numpy", "__bool__", "__int__", "__float__", "__index__",
                             "__complex__", "cpu"})


def _boolean_index(args) -> bool:
    indices = args[1] if len(args) > 1 else ()
    return any(isinstance(i, torch.Tensor) and i.dtype in (torch.bool, torch.uint8) for i in (indices or ()))


class _SyncGuardDispatch(TorchDispatchMode):
    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func._schema.name.split("::", 1)[-1]
        if name in SYNCING_OPERATORS:
            raise HostSyncError(f"aten.{name} reads a tensor value on the host (a device sync on CUDA)")
        if (name == "repeat_interleave" and func._overloadname in ("Tensor", "self_Tensor")
                and (kwargs or {}).get("output_size") is None):
            raise HostSyncError("aten.repeat_interleave without output_size (its length is read on the host)")
        if name in ("index", "index_put", "index_put_", "_index_put_impl_") and _boolean_index(args):
            raise HostSyncError(f"aten.{name} with a boolean mask (its result size is read on the host: a device sync)")
        return func(*args, **(kwargs or {}))


class _SyncGuardFunction(TorchFunctionMode):
    def __torch_function__(self, func, types, args=(), kwargs=None):
        name = getattr(func, "__name__", "")
        if name in SYNCING_METHODS:
            raise HostSyncError(f"Tensor.{name} reads a tensor value on the host (a device sync on CUDA)")
        return func(*args, **(kwargs or {}))


@contextlib.contextmanager
def forbid_host_syncs() -> Iterator[None]:
    """Raise :class:`HostSyncError` on any operation that would synchronise a CUDA stream with the host.

    Works on any device (on CPU it catches the Python code that would sync on a GPU). Covers the
    autograd backward run inside the block too. ``torch._assert_async`` is allowed: it checks on the
    device without waiting.
    """
    with _SyncGuardFunction(), _SyncGuardDispatch():
        yield


def count_operators(fn: Callable[[], object]) -> tuple[int, Counter]:
    """(top-level ATen operators, their names counted) of one call of ``fn``, by ``torch.profiler``.

    An operator is top-level when no other ``aten::`` operator encloses it: a backward's operators,
    whose parents are autograd-engine events, count too. Deterministic for a fixed code path.
    """
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    names: Counter = Counter()
    for event in prof.events():
        if not event.name.startswith("aten::"):
            continue
        parent = event.cpu_parent
        while parent is not None and not parent.name.startswith("aten::"):
            parent = parent.cpu_parent
        if parent is None:
            names[event.name] += 1
    return sum(names.values()), names
