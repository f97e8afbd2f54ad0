"""Fused CPU kernels, compiled on first use with the system C compiler: the gather-max ops
(``sparse_max.c``) and the neighbour selection (``knn.c``).

The kernels are plain C with no PyTorch headers, so a build takes about a
second; the shared library is cached per source, compiler and CPU under
``$HSPOSE_CACHE_DIR`` (default ``$XDG_CACHE_HOME/hspose`` or ``~/.cache/hspose``) and loaded with
ctypes. ctypes releases the GIL during a call, so a pool of Python threads runs disjoint row (or
column) ranges in parallel, as many as ``torch.get_num_threads()``.

Everything here is optional: without a C compiler, with ``HSPOSE_NATIVE=0``, for CUDA tensors or
other dtypes, :func:`available` is false and :mod:`hspose.ops.sparse_max` uses its PyTorch path,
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
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch
from torch import Tensor

from hspose.ops import accelerator

__all__ = ["available", "supports", "disabled", "response_forward", "response_backward", "gather_max_forward",
           "gather_max_backward", "gather_add_", "add_rows_", "knn_select", "knn_select_points", "check_index",
           "cache_dir"]

SOURCES = tuple(Path(__file__).with_name(name) for name in ("sparse_max.c", "knn.c"))
ABI = 1  # hspose_native_abi() of the current source
FLAGS = ["-O3", "-ffp-contract=off", "-fPIC", "-shared", "-std=c11"]
# Work items below this many multiply-adds run on the calling thread: a pool hand-off costs ~50 µs.
PARALLEL_MIN_WORK = 1 << 18

_lock = threading.Lock()
_library: ctypes.CDLL | None = None
_tried = False
_switched_off = threading.local()  # per thread: a caller's disabled() block leaves other threads alone
_pool: ThreadPoolExecutor | None = None
_pool_size = 0

_i64, _ptr = ctypes.c_int64, ctypes.c_void_p
_SIGNATURES = {
    "response_forward": [_i64, _i64, _i64, _i64, _ptr, _ptr, _ptr, _ptr, _i64, _ptr, _ptr],
    "response_backward": [_i64, _i64, _i64, _i64, _i64, _ptr, _ptr, _ptr, _ptr, _ptr, _i64, _ptr, _ptr, _ptr],
    "gather_max_forward": [_i64, _i64, _i64, _i64, _ptr, _ptr, _ptr, _ptr],
    "gather_max_backward": [_i64, _i64, _i64, _i64, _i64, _ptr, _ptr, _ptr, _ptr],
    "gather_add": [_i64, _i64, _i64, _ptr, _ptr, _ptr],
    "add_rows": [_i64, _i64, _i64, _i64, _ptr, _ptr, _ptr, _ptr, _ptr, _ptr, _i64, _i64],
}
_SINGLE = {"knn_select_f64": [_i64, _i64, _i64, _i64, _i64, _i64, _ptr, _ptr, _ptr, _ptr],
           "knn_select_points_f64": [_i64] * 7 + [_ptr] * 5}
_SUFFIX = {torch.float32: "f32", torch.float64: "f64"}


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
    if library.hspose_native_abi() != ABI:
        raise RuntimeError(f"{target} is a build of another source version")
    for name, argtypes in _SIGNATURES.items():
        for suffix in _SUFFIX.values():
            function = getattr(library, f"{name}_{suffix}")
            function.argtypes, function.restype = argtypes, ctypes.c_int
    for name, argtypes in _SINGLE.items():
        getattr(library, name).argtypes, getattr(library, name).restype = argtypes, ctypes.c_int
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
    differently. ``hspose.export`` checks a graph against the path it was traced from."""
    depth = getattr(_switched_off, "depth", 0)
    _switched_off.depth = depth + 1
    try:
        yield
    finally:
        _switched_off.depth = depth


def supports(*tensors: Tensor | None) -> bool:
    """Whether the native kernels can take these tensors (CPU, float32 or float64, not exporting,
    not inside :func:`disabled`)."""
    first = next(t for t in tensors if t is not None)
    if getattr(_switched_off, "depth", 0):
        return False
    return (first.device.type == "cpu" and first.dtype in _SUFFIX and not torch.compiler.is_exporting()
            and all(t is None or (t.device.type == "cpu" and t.dtype == first.dtype) for t in tensors)
            and available())


def _parallel(function, total: int, work: int, *args) -> None:
    """Run ``function(start, stop, *args)`` over [0, total) split into one range per thread."""
    global _pool, _pool_size
    threads = max(1, min(torch.get_num_threads(), total))
    if threads == 1 or work < PARALLEL_MIN_WORK:
        _check(function(0, total, *args))
        return
    with _lock:
        if _pool is None or _pool_size < threads:
            if _pool is not None:
                _pool.shutdown(wait=False)  # a wider pool replaces it; its idle threads exit
            _pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="hspose-native")
            _pool_size = threads
        pool = _pool
    bounds = [total * i // threads for i in range(threads + 1)]
    futures = [pool.submit(function, bounds[i], bounds[i + 1], *args) for i in range(threads)]
    for future in futures:
        _check(future.result())


def _check(code: int) -> None:
    if code == 1:
        raise MemoryError("native kernel: out of memory")
    if code != 0:
        raise ValueError(f"native kernel refused its arguments (code {code})")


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


def _fn(name: str, dtype: torch.dtype):
    return getattr(library(), f"{name}_{_SUFFIX[dtype]}")


def response_forward(directions: Tensor, kernel: Tensor, flat_neighbors: Tensor, support: Tensor | None,
                     keep_winner: bool) -> tuple[Tensor, Tensor | None]:
    """Contiguous (rows, k, 3), (3, S·C), (rows, k) int64, (M, S·C) with contiguous rows or None →
    (rows, S·C), winners."""
    rows, k, _ = directions.shape
    sc = kernel.shape[1]
    out = directions.new_empty(rows, sc)
    winner = torch.empty(rows, sc, dtype=torch.uint8) if keep_winner else None
    _parallel(_fn("response_forward", directions.dtype), rows, rows * k * sc, k, sc, _p(directions),
              _p(kernel), _p(flat_neighbors), *_rows(support), _p(out), _p(winner))
    return out, winner


def response_backward(directions: Tensor, kernel: Tensor, flat_neighbors: Tensor, winner: Tensor,
                      support: Tensor | None, grad_out: Tensor, want_kernel: bool,
                      want_support: bool) -> tuple[Tensor | None, Tensor | None]:
    rows, k, _ = directions.shape
    sc = kernel.shape[1]
    grad_kernel = torch.empty_like(kernel) if want_kernel else None
    grad_support = support.new_zeros(support.shape) if want_support else None  # contiguous
    _parallel(_fn("response_backward", directions.dtype), sc, rows * sc, rows, k, sc, _p(directions),
              _p(kernel), _p(flat_neighbors), _p(winner), *_rows(support), _p(grad_out), _p(grad_kernel),
              _p(grad_support))
    return grad_kernel, grad_support


def gather_max_forward(features: Tensor, flat_neighbors: Tensor, keep_winner: bool) -> tuple[Tensor, Tensor | None]:
    """Contiguous (M, C), (rows, k) int64 → (rows, C) max over the k rows, and the winners."""
    rows, k = flat_neighbors.shape
    c = features.shape[1]
    out = features.new_empty(rows, c)
    winner = torch.empty(rows, c, dtype=torch.uint8) if keep_winner else None
    _parallel(_fn("gather_max_forward", features.dtype), rows, rows * k * c, k, c, _p(features),
              _p(flat_neighbors), _p(out), _p(winner))
    return out, winner


def gather_max_backward(flat_neighbors: Tensor, winner: Tensor, grad_out: Tensor, num_source: int) -> Tensor:
    rows, k = flat_neighbors.shape
    c = grad_out.shape[1]
    grad = grad_out.new_zeros(num_source, c)
    _parallel(_fn("gather_max_backward", grad_out.dtype), c, rows * c, rows, k, c, _p(flat_neighbors),
              _p(winner), _p(grad_out), _p(grad))
    return grad


def gather_add_(out: Tensor, source: Tensor, index: Tensor) -> Tensor:
    """out (R, C) += source[index] (index (R,) int64 into the rows of source (M, C)), in place."""
    rows, c = out.shape
    _parallel(_fn("gather_add", out.dtype), rows, rows * c, c, _p(out), _p(source), _p(index))
    return out


def add_rows_(out: Tensor, upsampled: list[tuple[Tensor, Tensor]], per_object: Tensor | None,
              rows_per_object: int, relu: bool) -> Tensor:
    """out (R, C) += Σ source[index] (≤ 2 terms) + per_object ((C,) or (R / rows_per_object, C)),
    then ReLU when ``relu``; in place, one pass."""
    rows, c = out.shape
    if len(upsampled) > 2:
        raise ValueError("add_rows_ takes at most two upsampled terms")
    (first, first_index), (second, second_index) = [*upsampled, (None, None), (None, None)][:2]
    stride = 0 if per_object is None or per_object.dim() == 1 else c
    _parallel(_fn("add_rows", out.dtype), rows, rows * c, c, rows_per_object, _p(out), _p(first), _p(first_index),
              _p(second), _p(second_index), _p(per_object), stride, int(relu))
    return out


def knn_select(gram: Tensor, row_norm: Tensor, col_term: Tensor, k: int, exclude_self: bool) -> Tensor:
    """Float64 (C, N, M) inner products, (C, N) row norms, (C, M) column terms → (C, N, k) indices
    of the k smallest fma(-2, G, |x|² + c), ascending (see knn.c)."""
    clouds, n, m = gram.shape
    gram, row_norm, col_term = gram.contiguous(), row_norm.contiguous(), col_term.contiguous()
    out = torch.empty(clouds, n, k, dtype=torch.long)
    _parallel(library().knn_select_f64, clouds * n, clouds * n * m, n, m, k, int(exclude_self),
              _p(gram), _p(row_norm), _p(col_term), _p(out))
    return out


def knn_select_points(x: Tensor, y_t: Tensor, row_norm: Tensor, col_term: Tensor, k: int,
                      exclude_self: bool) -> Tensor:
    """As :func:`knn_select` for low-dimensional float64 points x (C, N, D), y_t (C, D, M): the
    inner products are formed inside the kernel, with no GEMM and no (N, M) matrix."""
    clouds, n, dim = x.shape
    m = y_t.shape[2]
    x, y_t, row_norm, col_term = x.contiguous(), y_t.contiguous(), row_norm.contiguous(), col_term.contiguous()
    out = torch.empty(clouds, n, k, dtype=torch.long)
    _parallel(library().knn_select_points_f64, clouds * n, clouds * n * m * dim, n, m, dim, k,
              int(exclude_self), _p(x), _p(y_t), _p(row_norm), _p(col_term), _p(out))
    return out
