"""Fused CPU kernels for the gather-max ops, compiled on first use with the system C compiler.

The kernels (``sparse_max.c``) are plain C with no PyTorch headers, so a build takes about a
second; the shared library is cached per source, compiler and CPU under
``$HSPOSE_CACHE_DIR`` (default ``$XDG_CACHE_HOME/hspose`` or ``~/.cache/hspose``) and loaded with
ctypes. ctypes releases the GIL during a call, so a pool of Python threads runs disjoint row (or
column) ranges in parallel, as many as ``torch.get_num_threads()``.

Everything here is optional: without a C compiler, with ``HSPOSE_NATIVE=0``, for CUDA tensors or
other dtypes, :func:`available` is false and :mod:`hspose.ops.sparse_max` uses its PyTorch path,
which computes the same values (the products may round differently in the last bit).
"""

from __future__ import annotations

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

__all__ = ["available", "supports", "response_forward", "response_backward", "gather_max_forward",
           "gather_max_backward", "cache_dir"]

SOURCE = Path(__file__).with_name("sparse_max.c")
ABI = 1  # hspose_native_abi() of the current source
FLAGS = ["-O3", "-ffp-contract=off", "-fPIC", "-shared", "-std=c11"]
# Work items below this many multiply-adds run on the calling thread: a pool hand-off costs ~50 µs.
PARALLEL_MIN_WORK = 1 << 18

_lock = threading.Lock()
_library: ctypes.CDLL | None = None
_tried = False
_pool: ThreadPoolExecutor | None = None
_pool_size = 0

_i64, _ptr = ctypes.c_int64, ctypes.c_void_p
_SIGNATURES = {
    "response_forward": [_i64, _i64, _i64, _i64, _ptr, _ptr, _ptr, _ptr, _ptr, _ptr],
    "response_backward": [_i64, _i64, _i64, _i64, _i64, _ptr, _ptr, _ptr, _ptr, _ptr, _ptr, _ptr, _ptr],
    "gather_max_forward": [_i64, _i64, _i64, _i64, _ptr, _ptr, _ptr, _ptr],
    "gather_max_backward": [_i64, _i64, _i64, _i64, _i64, _ptr, _ptr, _ptr, _ptr],
}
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
            run = subprocess.run([compiler, *FLAGS, *extra, "-o", tmp, str(SOURCE), "-lm"],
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
    key = hashlib.blake2b("\0".join([SOURCE.read_text(), compiler, version, " ".join(FLAGS),
                                     _cpu_signature()]).encode(), digest_size=10).hexdigest()
    target = cache_dir() / f"sparse_max-{key}.so"
    if not target.exists():
        _build(compiler, target)
    library = ctypes.CDLL(str(target))
    if library.hspose_native_abi() != ABI:
        raise RuntimeError(f"{target} is a build of another source version")
    for name, argtypes in _SIGNATURES.items():
        for suffix in _SUFFIX.values():
            function = getattr(library, f"{name}_{suffix}")
            function.argtypes, function.restype = argtypes, ctypes.c_int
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


def supports(*tensors: Tensor | None) -> bool:
    """Whether the native kernels can take these tensors (CPU, float32 or float64, not exporting)."""
    first = next(t for t in tensors if t is not None)
    return (first.device.type == "cpu" and first.dtype in _SUFFIX and not torch.compiler.is_exporting()
            and all(t is None or (t.device.type == "cpu" and t.dtype == first.dtype) for t in tensors)
            and available())


def _parallel(function, total: int, work: int, *args) -> None:
    """Run ``function(start, stop, *args)`` over [0, total) split into one range per thread."""
    global _pool, _pool_size
    threads = max(1, min(torch.get_num_threads(), total))
    if threads == 1 or work < PARALLEL_MIN_WORK:
        if function(0, total, *args) != 0:
            raise MemoryError("native kernel: out of memory")
        return
    with _lock:
        if _pool is None or _pool_size < threads:
            _pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="hspose-native")
            _pool_size = threads
        pool = _pool
    bounds = [total * i // threads for i in range(threads + 1)]
    futures = [pool.submit(function, bounds[i], bounds[i + 1], *args) for i in range(threads)]
    if any(f.result() != 0 for f in futures):
        raise MemoryError("native kernel: out of memory")


def _p(t: Tensor | None) -> int | None:
    return None if t is None else t.data_ptr()


def _fn(name: str, dtype: torch.dtype):
    return getattr(library(), f"{name}_{_SUFFIX[dtype]}")


def response_forward(directions: Tensor, kernel: Tensor, flat_neighbors: Tensor, support: Tensor | None,
                     keep_winner: bool) -> tuple[Tensor, Tensor | None]:
    """Contiguous (rows, k, 3), (3, S·C), (rows, k) int64, (M, S·C) or None → (rows, S·C), winners."""
    rows, k, _ = directions.shape
    sc = kernel.shape[1]
    out = directions.new_empty(rows, sc)
    winner = torch.empty(rows, sc, dtype=torch.uint8) if keep_winner else None
    _parallel(_fn("response_forward", directions.dtype), rows, rows * k * sc, k, sc, _p(directions),
              _p(kernel), _p(flat_neighbors), _p(support), _p(out), _p(winner))
    return out, winner


def response_backward(directions: Tensor, kernel: Tensor, flat_neighbors: Tensor, winner: Tensor,
                      support: Tensor | None, grad_out: Tensor, want_kernel: bool,
                      want_support: bool) -> tuple[Tensor | None, Tensor | None]:
    rows, k, _ = directions.shape
    sc = kernel.shape[1]
    grad_kernel = torch.empty_like(kernel) if want_kernel else None
    grad_support = torch.zeros_like(support) if want_support else None
    _parallel(_fn("response_backward", directions.dtype), sc, rows * sc, rows, k, sc, _p(directions),
              _p(kernel), _p(flat_neighbors), _p(winner), _p(support), _p(grad_out), _p(grad_kernel),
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
