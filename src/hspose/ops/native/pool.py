"""The thread pool that runs the native kernels over disjoint ranges: one per process, never replaced.

ctypes releases the GIL during a call, so Python threads run the C kernels in parallel. The pool
is created on first use with as many workers as the process may use cores (threads start
lazily, only as work arrives) and is never shut down or swapped while the process lives: a
caller that holds it can always submit, whatever another thread does to ``torch``'s thread
count meanwhile. The thread count decides only how many ranges a call is split into; every
kernel accumulates in a fixed order, so the results do not depend on it.

A forked child inherits the parent's pool object but none of its threads (and possibly a lock
held by a thread that no longer exists): :func:`os.register_at_fork` gives the child a fresh
lock and no pool, and the process id is checked as well, so a child builds its own on first use.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import torch

from hspose.process import usable_cores

__all__ = ["executor", "run_split", "check_status", "PARALLEL_MIN_WORK"]

# Work items below this many multiply-adds run on the calling thread: a pool hand-off costs ~50 µs.
PARALLEL_MIN_WORK = 1 << 18

_lock = threading.Lock()
_executor: ThreadPoolExecutor | None = None
_owner_pid = 0


def executor() -> ThreadPoolExecutor:
    """This process's pool (created on first use; the same object until the process ends)."""
    global _executor, _owner_pid
    with _lock:
        # The pid check beside the at-fork reset: a fork made outside Python (a C extension calling
        # fork()) skips register_at_fork, and the child must still not wait on the parent's threads.
        if _executor is None or _owner_pid != os.getpid():
            _executor = ThreadPoolExecutor(max_workers=usable_cores(), thread_name_prefix="hspose-native")
            _owner_pid = os.getpid()
        return _executor


def _forget_in_child() -> None:
    """After fork, in the child: the parent's worker threads do not exist here."""
    global _lock, _executor
    _lock = threading.Lock()
    _executor = None


os.register_at_fork(after_in_child=_forget_in_child)


def check_status(code: int) -> None:
    """A kernel's return code: 0 is success, 1 out of memory, anything else refused arguments."""
    if code == 1:
        raise MemoryError("native kernel: out of memory")
    if code != 0:
        raise ValueError(f"native kernel refused its arguments (code {code})")


def run_split(function: Callable[..., int], total: int, work: int, arguments: tuple) -> None:
    """``function(start, stop, *arguments)`` over [0, total), one range per torch thread.

    ``work`` (multiply-adds) below :data:`PARALLEL_MIN_WORK` runs as one range on the calling thread.
    """
    threads = max(1, min(torch.get_num_threads(), total))
    if threads == 1 or work < PARALLEL_MIN_WORK:
        check_status(function(0, total, *arguments))
        return
    pool = executor()
    bounds = [total * i // threads for i in range(threads + 1)]
    futures = [pool.submit(function, bounds[i], bounds[i + 1], *arguments) for i in range(threads)]
    # Every range finishes before any status is raised: an early raise would free the output
    # tensors while the other ranges still write into them.
    statuses = [future.result() for future in futures]
    for status in statuses:
        check_status(status)
