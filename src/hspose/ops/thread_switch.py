"""A nestable on/off switch that holds for the calling thread only.

``accelerator.emulated()`` and ``native.disabled()`` are both such switches: a block turns the
switch on for the thread that entered it, nested blocks keep it on until the outermost one ends
(also when it ends with an exception), and every other thread keeps its own state, so a test or
an export check on one thread leaves concurrent work elsewhere alone.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator

__all__ = ["ThreadSwitch"]


class ThreadSwitch:
    """Off until a thread enters :meth:`on`; on for that thread while any of its blocks is open."""

    def __init__(self) -> None:
        self._state = threading.local()

    @contextlib.contextmanager
    def on(self) -> Iterator[None]:
        depth = getattr(self._state, "depth", 0)
        self._state.depth = depth + 1
        try:
            yield
        finally:
            self._state.depth = depth

    @property
    def active(self) -> bool:
        """Whether the calling thread is inside a block of :meth:`on`."""
        return getattr(self._state, "depth", 0) > 0
