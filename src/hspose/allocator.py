"""Keep freed large blocks in the process heap, so big temporaries reuse pages already mapped.

glibc serves every allocation above its mmap threshold (128 KiB, raised dynamically to at most
32 MiB) with a fresh ``mmap`` and unmaps it on free. A forward pass allocates and frees tensors of
tens to hundreds of MB (the heads' (B·N, 1024) activations, the float64 Gram blocks of the
neighbour search), so each call page-faults all of them in again, and the kernel zeroes every page.
Raising the mmap and trim thresholds makes those blocks come from the heap and stay there. The
benchmarks print hspose with and without it (benchmarks/bench_inference.py, bench_train.py; the
speed tables in docs/performance.md: against the re-implementation of the official code, D0
batch-32 inference 7.15x with it and 5.72x without, the D0 training step 4.92x and 4.51x).

The cost is that the process keeps its peak heap mapped after the peak has passed. The command line
calls :func:`retain_freed_memory`; the library (importing it, constructing a ``PoseEstimator`` or a
``Trainer``, calling ``engine.train.train``) never does, so a program embedding hspose calls it itself when it
wants the same (see :mod:`hspose.process`). Set ``HSPOSE_RETAIN_MEMORY=0`` to keep the C library's
defaults. Elsewhere (non-glibc) it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

__all__ = ["retain_freed_memory"]

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_MMAP_THRESHOLD = 1 << 30     # blocks up to 1 GiB come from the heap
_TRIM_THRESHOLD = (1 << 31) - 1  # the largest value mallopt takes: freed heap memory is kept
_applied = False


def retain_freed_memory() -> bool:
    """Apply the thresholds once per process; True when they are in effect."""
    global _applied
    if _applied:
        return True
    if os.environ.get("HSPOSE_RETAIN_MEMORY", "1") == "0" or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and other C libraries have no mallopt
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    _applied = bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD))
    return _applied
