"""Fused CPU kernels, compiled on first use with the system C compiler: the gather-max ops
(``sparse_max.c``) and the neighbour selection (``knn.c``).

The kernels are plain C with no PyTorch headers, so a build takes about a
second; the shared library is cached per source, compiler and CPU under
``$HSPOSE_CACHE_DIR`` (default ``$XDG_CACHE_HOME/hspose`` or ``~/.cache/hspose``) and loaded with
ctypes, every entry point typed from one table (:mod:`.signatures`). ctypes releases the GIL during
a call, so the process's thread pool (:mod:`.pool`) runs disjoint row (or column) ranges in
parallel, as many as ``torch.get_num_threads()``. :mod:`.operators` registers the kernels as
PyTorch operators (``torch.ops.hspose.*``), which is how the ops of :mod:`hspose.ops` call them.

Everything here is optional: without a C compiler, with ``HSPOSE_NATIVE=0``, for CUDA tensors or
other dtypes, :func:`supports` is false and each op of :mod:`hspose.ops` uses its PyTorch path,
which computes the same values (the products may round differently in the last bit).
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import warnings
from pathlib import Path

import torch
from torch import Tensor

from hspose.ops import accelerator
from hspose.ops.native import signatures
from hspose.ops.native.pool import run_split
from hspose.ops.thread_switch import ThreadSwitch

__all__ = ["available", "supports", "disabled", "response_forward", "response_backward", "gather_max_forward",
           "gather_max_backward", "gather_add_", "add_rows_", "knn_select", "knn_select_points", "check_index",
           "cache_dir", "kernel"]

SOURCES = tuple(Path(__file__).with_name(name) for name in ("sparse_max.c", "knn.c"))
ABI = 1  # hspose_native_abi() of the current source
FLAGS = ["-O3", "-ffp-contract=off", "-fPIC", "-shared", "-std=c11"]

_lock = threading.Lock()
_library: ctypes.CDLL | None = None
_kernels: dict[str, signatures.Kernel] = {}
_tried = False
_switched_off = ThreadSwitch()  # per thread: a caller's disabled() block leaves other threads alone
_SUFFIX = {torch.float32: "f32", torch.float64: "f64"}


def _reset_lock_in_child() -> None:
    global _lock
    _lock = threading.Lock()  # a build in another thread of the parent holds no lock in the child


os.register_at_fork(after_in_child=_reset_lock_in_child)
def cache_dir() -> Path:
    root = os.environ.get("HSPOSE_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "hspose")
    return Path(root) / "native"


def _cpu_signature() -> str:
    """The CPU's feature flags: a -march=native build must not be loaded on another CPU."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor() + platform.machine()


def _compiler() -> str | None:
    return shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc") or shutil.which("clang")


def _build(compiler: str, target: Path) -> None:
    """Compile into a temporary file beside ``target`` and rename it into place (atomic)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=".build-", suffix=".so")
    os.close(fd)
    try:
        errors = ""
        # -march=native vectorises for this CPU; a compiler that refuses it still gets a portable build.
        for extra in (["-march=native"], []):
            run = subprocess.run([compiler, *FLAGS, *extra, "-o", tmp, *map(str, SOURCES), "-lm"],
                                 capture_output=True, text=True)
            if run.returncode == 0:
                os.replace(tmp, target)
                return
            errors = run.stderr.strip()
        raise RuntimeError(errors or f"{compiler} failed")
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _load() -> ctypes.CDLL | None:
    if os.environ.get("HSPOSE_NATIVE", "1") == "0":
        return None
    compiler = _compiler()
    if compiler is None:
        return None
    version = subprocess.run([compiler, "--version"], capture_output=True, text=True).stdout
    key = hashlib.blake2b("\0".join([*(source.read_text() for source in SOURCES), compiler, version, " ".join(FLAGS),
                                     _cpu_signature()]).encode(), digest_size=10).hexdigest()
    target = cache_dir() / f"kernels-{key}.so"
    if not target.exists():
        _build(compiler, target)
    library = ctypes.CDLL(str(target))
    library.hspose_native_abi.restype = ctypes.c_int
    if library.hspose_native_abi() != ABI:
        raise RuntimeError(f"{target} is a build of another source version")
    _kernels.clear()
    _kernels.update(signatures.bind(library))
    return library


def library() -> ctypes.CDLL | None:
    """The loaded kernels, or None (built once per process; a failed build warns once)."""
    global _library, _tried
    if not _tried:
        with _lock:
            if not _tried:
                try:
                    _library = _load()
                except (OSError, RuntimeError, subprocess.SubprocessError) as error:
                    warnings.warn(f"hspose native kernels unavailable, using the PyTorch path: {error}",
                                  RuntimeWarning, stacklevel=3)
                    _library = None
                _tried = True
    return _library


def available() -> bool:
    return library() is not None


@contextlib.contextmanager
def disabled():
    """Run the PyTorch operator path in this thread, as an exported graph computes it.

    The native kernels sum in their own order, so their float32 features differ from the operator
    path's in the last bits; feature-space neighbour selection (RF-F) can then order a near-tie
    differently. ``hspose.export`` checks a graph against the path it was traced from. A graph that
    ``torch.compile`` traced outside this switch keeps the native path inside it (the switch is a
    constant of the trace); compile inside the switch for the PyTorch path."""
    with _switched_off.on():
        yield


def _enabled() -> bool:
    """Built and not switched off in this thread. ``torch.compile`` evaluates it once while tracing
    (a compiled graph keeps the path it was traced with), instead of breaking the graph on the
    loader's lock and ctypes objects."""
    return not _switched_off.active and available()


# What torch.compiler.assume_constant_result sets, without its import of torch._dynamo (about a
# second at `import hspose`); tests/ops/test_operators.py checks that the decorator still sets it.
_enabled._dynamo_marked_constant = True  # type: ignore[attr-defined]


def supports(*tensors: Tensor | None) -> bool:
    """Whether the native kernels can take these tensors (CPU, float32 or float64, built, not inside
    :func:`disabled`). An export never reaches them: :func:`hspose.ops.paths.choose` picks the
    export path first."""
    first = next(t for t in tensors if t is not None)
    return (first.device.type == "cpu" and first.dtype in _SUFFIX
            and all(t is None or (t.device.type == "cpu" and t.dtype == first.dtype) for t in tensors)
            and _enabled())


def kernel(name: str, dtype: torch.dtype | None = None) -> signatures.Kernel:
    """The loaded entry point ``name`` (``name_f32`` / ``name_f64`` for ``dtype``), typed from the table."""
    if library() is None:
        raise RuntimeError("the native kernels are not built")
    return _kernels[name if dtype is None else f"{name}_{_SUFFIX[dtype]}"]


def _run(name: str, dtype: torch.dtype | None, total: int, work: int, **arguments) -> None:
    """Kernel ``name`` over [0, total) on the pool, its arguments by parameter name."""
    entry = kernel(name, dtype)
    run_split(entry.function, total, work, entry.arguments(arguments))


def check_index(index: Tensor, bound: int, what: str = "neighbour indices") -> None:
    """Out-of-range indices are an IndexError before any kernel runs (the kernels read unchecked).

    Under the accelerator rules (:mod:`hspose.ops.accelerator`: CUDA, or being compiled) this reads
    nothing on the host: there the indices come from hspose's own searches, or from
    ``Neighborhoods.injected``, which checks injected ones on the device once per forward.
    """
    if accelerator.device_checks(index):
        return
    if index.numel() and (int(index.min()) < 0 or int(index.max()) >= bound):
        raise IndexError(f"{what} must lie in [0, {bound}), got [{int(index.min())}, {int(index.max())}]")


def _p(t: Tensor | None) -> int | None:
    """The address of a contiguous tensor that the caller keeps alive for the call."""
    if t is None:
        return None
    if not t.is_contiguous():
        raise ValueError("native kernels take contiguous tensors")
    return t.data_ptr()


def _rows(t: Tensor | None) -> tuple[int | None, int]:
    """(address, row stride) of a matrix whose rows are contiguous (a column slice is fine)."""
    if t is None:
        return None, 0
    if t.dim() != 2 or (t.stride(1) != 1 and t.shape[1] > 1):
        raise ValueError("native kernels take matrices with contiguous rows")
    return t.data_ptr(), t.stride(0)


def _check_dtype(dtype: torch.dtype, *tensors: Tensor | None) -> None:
    """Every float operand in ``dtype``: the kernel reads their memory as that C type."""
    for t in tensors:
        if t is not None and t.dtype != dtype:
            raise ValueError(f"native kernels take operands of one dtype, got {t.dtype} with {dtype}")


def response_forward(directions: Tensor, kernel: Tensor, flat_neighbors: Tensor, support: Tensor | None,
                     keep_winner: bool) -> tuple[Tensor, Tensor | None]:
    """Contiguous (rows, k, 3), (3, S·C), (rows, k) int64, (M, S·C) with contiguous rows or None →
    (rows, S·C), winners."""
    rows, k, _ = directions.shape
    sc = kernel.shape[1]
    _check_dtype(directions.dtype, kernel, support)
    out = directions.new_empty(rows, sc)
    winner = torch.empty(rows, sc, dtype=torch.uint8) if keep_winner else None
    support_rows, support_stride = _rows(support)
    _run("response_forward", directions.dtype, rows, rows * k * sc, k=k, sc=sc, dirs=_p(directions),
         kernel=_p(kernel), idx=_p(flat_neighbors), support=support_rows, ss=support_stride, out=_p(out),
         winner=_p(winner))
    return out, winner


def response_backward(directions: Tensor, kernel: Tensor, flat_neighbors: Tensor, winner: Tensor,
                      support: Tensor | None, grad_out: Tensor, want_kernel: bool,
                      want_support: bool) -> tuple[Tensor | None, Tensor | None]:
    rows, k, _ = directions.shape
    sc = kernel.shape[1]
    _check_dtype(directions.dtype, kernel, support, grad_out)
    grad_kernel = torch.empty_like(kernel) if want_kernel else None
    grad_support = support.new_zeros(support.shape) if want_support else None  # contiguous
    support_rows, support_stride = _rows(support)
    _run("response_backward", directions.dtype, sc, rows * sc, rows=rows, k=k, sc=sc, dirs=_p(directions),
         kernel=_p(kernel), idx=_p(flat_neighbors), winner=_p(winner), support=support_rows, ss=support_stride,
         grad_out=_p(grad_out), grad_kernel=_p(grad_kernel), grad_support=_p(grad_support))
    return grad_kernel, grad_support


def gather_max_forward(features: Tensor, flat_neighbors: Tensor, keep_winner: bool) -> tuple[Tensor, Tensor | None]:
    """Contiguous (M, C), (rows, k) int64 → (rows, C) max over the k rows, and the winners."""
    rows, k = flat_neighbors.shape
    c = features.shape[1]
    out = features.new_empty(rows, c)
    winner = torch.empty(rows, c, dtype=torch.uint8) if keep_winner else None
    _run("gather_max_forward", features.dtype, rows, rows * k * c, k=k, ch=c, features=_p(features),
         idx=_p(flat_neighbors), out=_p(out), winner=_p(winner))
    return out, winner


def gather_max_backward(flat_neighbors: Tensor, winner: Tensor, grad_out: Tensor, num_source: int) -> Tensor:
    rows, k = flat_neighbors.shape
    c = grad_out.shape[1]
    grad = grad_out.new_zeros(num_source, c)
    _run("gather_max_backward", grad_out.dtype, c, rows * c, rows=rows, k=k, ch=c, idx=_p(flat_neighbors),
         winner=_p(winner), grad_out=_p(grad_out), grad_features=_p(grad))
    return grad


def gather_add_(out: Tensor, source: Tensor, index: Tensor) -> Tensor:
    """out (R, C) += source[index] (index (R,) int64 into the rows of source (M, C)), in place."""
    rows, c = out.shape
    _check_dtype(out.dtype, source)
    _run("gather_add", out.dtype, rows, rows * c, ch=c, out=_p(out), source=_p(source), index=_p(index))
    return out


def add_rows_(out: Tensor, upsampled: list[tuple[Tensor, Tensor]], per_object: Tensor | None,
              rows_per_object: int, relu: bool) -> Tensor:
    """out (R, C) += Σ source[index] (≤ 2 terms) + per_object ((C,) or (R / rows_per_object, C)),
    then ReLU when ``relu``; in place, one pass."""
    rows, c = out.shape
    if len(upsampled) > 2:
        raise ValueError("add_rows_ takes at most two upsampled terms")
    (first, first_index), (second, second_index) = [*upsampled, (None, None), (None, None)][:2]
    _check_dtype(out.dtype, first, second, per_object)
    stride = 0 if per_object is None or per_object.dim() == 1 else c
    _run("add_rows", out.dtype, rows, rows * c, ch=c, rows_per_object=rows_per_object, out=_p(out),
         first=_p(first), first_index=_p(first_index), second=_p(second), second_index=_p(second_index),
         per_object=_p(per_object), per_object_stride=stride, relu=int(relu))
    return out


def knn_select(gram: Tensor, row_norm: Tensor, col_term: Tensor, k: int, exclude_self: bool) -> Tensor:
    """Float64 (C, N, M) inner products, (C, N) row norms, (C, M) column terms → (C, N, k) indices
    of the k smallest fma(-2, G, |x|² + c), ascending (see knn.c)."""
    clouds, n, m = gram.shape
    _check_dtype(torch.float64, gram, row_norm, col_term)
    gram, row_norm, col_term = gram.contiguous(), row_norm.contiguous(), col_term.contiguous()
    out = torch.empty(clouds, n, k, dtype=torch.long)
    _run("knn_select_f64", None, clouds * n, clouds * n * m, n=n, m=m, k=k, exclude_self=int(exclude_self),
         gram=_p(gram), row_norm=_p(row_norm), col_term=_p(col_term), out=_p(out))
    return out


def knn_select_points(x: Tensor, y_t: Tensor, row_norm: Tensor, col_term: Tensor, k: int,
                      exclude_self: bool) -> Tensor:
    """As :func:`knn_select` for low-dimensional float64 points x (C, N, D), y_t (C, D, M): the
    inner products are formed inside the kernel, with no GEMM and no (N, M) matrix."""
    clouds, n, dim = x.shape
    m = y_t.shape[2]
    _check_dtype(torch.float64, x, y_t, row_norm, col_term)
    x, y_t, row_norm, col_term = x.contiguous(), y_t.contiguous(), row_norm.contiguous(), col_term.contiguous()
    out = torch.empty(clouds, n, k, dtype=torch.long)
    _run("knn_select_points_f64", None, clouds * n, clouds * n * m * dim, n=n, m=m, dim=dim, k=k,
         exclude_self=int(exclude_self), x=_p(x), y_t=_p(y_t), row_norm=_p(row_norm), col_term=_p(col_term),
         out=_p(out))
    return out
