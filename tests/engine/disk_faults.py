"""A disk that fills up under chosen files: ENOSPC injected at the writer, as a full disk gives it.

``full_disk(lambda path: path.endswith("metrics.jsonl"), after_bytes=200)`` makes every file
whose path matches accept ``after_bytes`` bytes in all (written, as a real disk writes what still
fits), then fail each write with ``OSError(ENOSPC)``. It patches ``open`` / ``io.open`` and
``os.fdopen`` (atomic writes open their temporary by descriptor), so writers that do not go
through them are untouched. Usable in-process, or in a child via :data:`CHILD_PRELUDE`.
"""

from __future__ import annotations

import builtins
import contextlib
import errno
import io
import os


class _FillingFile:
    def __init__(self, real, budget: list[int]):
        self._real, self._budget = real, budget

    def write(self, data):
        if not len(data):
            return 0
        room = self._budget[0]
        if room <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        part = data[:room]
        self._budget[0] -= len(part)
        written = self._real.write(part)
        self._real.flush()
        if len(part) < len(data):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return written

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._real.close()

    def __getattr__(self, name):
        return getattr(self._real, name)


def _descriptor_path(fd: int) -> str:
    try:
        return os.readlink(f"/proc/self/fd/{fd}")
    except OSError:
        return ""


@contextlib.contextmanager
def full_disk(matches, after_bytes: int = 0):
    budget = [int(after_bytes)]
    real_open, real_fdopen = builtins.open, os.fdopen

    def writing(mode) -> bool:
        return any(flag in str(mode) for flag in "wax+")

    def fake_open(file, mode="r", *args, **kwargs):
        handle = real_open(file, mode, *args, **kwargs)
        if writing(mode) and isinstance(file, (str, os.PathLike)) and matches(os.fspath(file)):
            return _FillingFile(handle, budget)
        return handle

    def fake_fdopen(fd, mode="r", *args, **kwargs):
        handle = real_fdopen(fd, mode, *args, **kwargs)
        if writing(mode) and matches(_descriptor_path(fd)):
            return _FillingFile(handle, budget)
        return handle

    builtins.open, io.open, os.fdopen = fake_open, fake_open, fake_fdopen
    try:
        yield budget
    finally:
        builtins.open, io.open, os.fdopen = real_open, real_open, real_fdopen


# python -c CHILD_PRELUDE.format(pattern=..., after=...) + the command: the fault inside a CLI run
CHILD_PRELUDE = """
import sys
sys.path.insert(0, {here!r})
from disk_faults import full_disk
sys.argv = ["hspose"] + sys.argv[1:]
with full_disk(lambda path: {pattern!r} in path, {after}):
    from hspose.cli import main
    code = main(sys.argv[1:])
sys.exit(code)
"""
