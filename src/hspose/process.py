"""Process-wide settings, as explicit calls: OpenMP's wait policy, torch's thread count, the heap.

Importing hspose or constructing a :class:`~hspose.inference.PoseEstimator` changes none of these,
so a program that embeds hspose keeps its own. The ``hspose`` command line applies them at start
(:func:`configure_process`); a program that wants the same speed calls the same functions:

```python
from hspose.process import prefer_passive_wait
prefer_passive_wait()          # before the first `import torch`
import torch
from hspose.process import configure_process
configure_process(threads=2)   # heap retention (hspose.allocator) and torch.set_num_threads(2)
```

- **Wait policy.** libgomp reads ``OMP_WAIT_POLICY`` once, when torch loads its OpenMP runtime; on
  a few shared cores its default spin-waiting alone makes a 2-thread forward about 10x slower.
- **Threads.** ``torch.set_num_threads`` is process-wide. :func:`torch_threads` sets it for one
  block and restores it afterwards (what ``PoseEstimator(threads=...)`` does around each forward).
  ``hspose train`` sets ``train.threads`` (else the cores left to the loader workers) for the whole
  run; ``Trainer.run`` holds that count only while it runs (as :func:`torch_threads`), and a
  program that wants the command's setting for the whole process calls
  ``configure_process(threads=training_threads(config))`` (:func:`hspose.engine.train.training_threads`).
- **Heap.** :func:`hspose.allocator.retain_freed_memory` keeps freed large blocks mapped.
"""

from __future__ import annotations

import contextlib
import numbers
import os
import sys

from hspose.allocator import retain_freed_memory

__all__ = ["prefer_passive_wait", "torch_threads", "configure_process", "retain_freed_memory", "usable_cores"]


def usable_cores() -> int:
    """The cores this process may run on: its CPU affinity (a container or ``taskset`` limit), where
    the system reports one, else the machine's count."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def prefer_passive_wait() -> bool:
    """Set ``OMP_WAIT_POLICY=PASSIVE`` unless already set; True when a passive policy will be in effect.

    It takes effect only before torch is first imported (False after, or when the user chose
    another policy, which is kept).
    """
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    return os.environ["OMP_WAIT_POLICY"].strip().upper() == "PASSIVE" and "torch" not in sys.modules


def _check_threads(threads) -> None:
    if isinstance(threads, bool) or not isinstance(threads, numbers.Integral) or threads < 1:
        raise ValueError(f"threads must be a positive integer, got {threads!r}")


@contextlib.contextmanager
def torch_threads(threads: int | None):
    """``torch.set_num_threads(threads)`` inside the block, the previous count restored after it.

    ``None`` leaves the count alone. While the block runs the count is still process-wide: other
    threads that run torch operations meanwhile use it too.
    """
    if threads is None:
        yield
        return
    _check_threads(threads)
    import torch

    before = torch.get_num_threads()
    if before == int(threads):
        yield
        return
    torch.set_num_threads(int(threads))
    try:
        yield
    finally:
        torch.set_num_threads(before)


def configure_process(threads: int | None = None, retain_memory: bool = True) -> None:
    """What the ``hspose`` command line sets at start, for a program that wants the same.

    A passive OpenMP wait policy (see :func:`prefer_passive_wait`: effective only before torch is
    imported), glibc heap retention (``retain_memory``; ``HSPOSE_RETAIN_MEMORY=0`` opts out) and,
    when ``threads`` is given, ``torch.set_num_threads(threads)`` for the rest of the process.
    """
    prefer_passive_wait()
    if retain_memory:
        retain_freed_memory()
    if threads is not None:
        _check_threads(threads)
        import torch

        torch.set_num_threads(int(threads))
