"""Files that are never half-written, and the worker pool that long jobs share.

Atomic writes: the data go to a unique temporary file ``.<name>.<random>.tmp`` in the destination
folder, are flushed (and fsynced unless told otherwise), get the mode a plain ``open(path, "w")``
would give (``0o666`` less the umask; ``mkstemp`` alone gives ``0o600``), and are renamed over the
destination (atomic on POSIX). On any error the temporary is removed; a process killed mid-write
leaves it behind, and :func:`remove_orphan_temps` clears such leftovers of a folder.

:func:`parallel_map` is the one loop for "run a function over many tasks, in worker processes,
with a progress bar" (``prepare``'s models and frames, ``synth``'s frames).
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import os
import pickle
import re
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any, BinaryIO

__all__ = [
    "named_os_errors",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_write_json",
    "atomic_write_pickle",
    "file_mode",
    "remove_orphan_temps",
    "parallel_map",
]

# mkstemp's random part: 8 characters of [a-z0-9_].
_TEMP_NAME = re.compile(r"^\..+\.[a-z0-9_]{8}\.tmp$")
_MODE: int | None = None


def file_mode() -> int:
    """The permission bits a new file gets from ``open()``: ``0o666`` less this process's umask."""
    global _MODE
    if _MODE is None:
        umask = None
        try:  # Linux states the umask without changing it (setting it is not thread-safe)
            for line in Path("/proc/self/status").read_text().splitlines():
                if line.startswith("Umask:"):
                    umask = int(line.split()[1], 8)
        except (OSError, ValueError):
            umask = None
        if umask is None:
            umask = os.umask(0o022)
            os.umask(umask)
        _MODE = 0o666 & ~umask
    return _MODE


@contextlib.contextmanager
def named_os_errors(path: str | os.PathLike):
    """Re-raise an OSError of the block that names no file (a failed ``write``/``flush`` of an
    open file, a full disk) as one naming ``path``."""
    try:
        yield
    except OSError as error:
        if error.filename is not None:
            raise
        raise OSError(error.errno, error.strerror or str(error), str(path)) from error


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], None], fsync: bool = True) -> Path:
    """Call ``write(file)`` on a temporary file, then rename it to ``path``.

    ``fsync=False`` skips the flush to disk: the rename still protects against a killed process
    (the case that matters for many small dataset files), not against a power cut.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, file_mode())
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            if fsync:
                handle.flush()
                os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException as error:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(error, OSError) and error.filename is None:
            # a failed write(2) names no file: name the destination, so the error reads "PATH: reason"
            raise OSError(error.errno, error.strerror or str(error), str(path)) from error
        raise
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes, fsync: bool = True) -> Path:
    return atomic_write(path, lambda handle: handle.write(data), fsync=fsync)


def atomic_write_text(path: str | os.PathLike, text: str, fsync: bool = True) -> Path:
    return atomic_write_bytes(path, text.encode(), fsync=fsync)


def atomic_write_json(path: str | os.PathLike, data, fsync: bool = True, **dumps_options) -> Path:
    """``json.dumps(data, **dumps_options)`` plus a final newline, written atomically."""
    return atomic_write_text(path, json.dumps(data, **dumps_options) + "\n", fsync=fsync)


def atomic_write_pickle(path: str | os.PathLike, data, fsync: bool = True,
                        protocol: int = pickle.HIGHEST_PROTOCOL) -> Path:
    """``pickle.dump(data, protocol=protocol)`` written atomically."""
    return atomic_write(path, lambda handle: pickle.dump(data, handle, protocol=protocol), fsync=fsync)


def remove_orphan_temps(folder: str | os.PathLike, older_than_s: float = 0.0) -> list[Path]:
    """Delete the temporaries that killed :func:`atomic_write` calls left in ``folder``.

    Only names of the form ``.<name>.<8 random characters>.tmp`` are touched, and only those last
    modified more than ``older_than_s`` seconds ago (raise it where another process may be writing
    into the folder right now). A missing folder has none. Returns the removed paths, sorted.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return []
    now, removed = time.time(), []
    for entry in sorted(folder.iterdir()):
        if not _TEMP_NAME.match(entry.name) or not entry.is_file():
            continue
        try:
            if now - entry.stat().st_mtime >= older_than_s:
                entry.unlink()
                removed.append(entry)
        except FileNotFoundError:
            continue  # its writer finished (renamed it) or another cleaner was first
    return removed


def _default_chunksize(tasks: int, workers: int) -> int:
    return max(1, min(16, tasks // (8 * workers)))


def parallel_map(
    function: Callable[[Any], Any],
    tasks: Sequence,
    *,
    workers: int = 1,
    progress: bool = False,
    desc: str | None = None,
    unit: str = "item",
    initializer: Callable | None = None,
    initargs: Iterable = (),
    chunksize: int | None = None,
) -> Iterator:
    """Yield ``function(task)`` for every task as it finishes (in completion order), with a tqdm bar.

    ``workers`` <= 1 (or a single task) runs in this process, after ``initializer(*initargs)``;
    otherwise a pool of ``workers`` processes (forked where the platform can, so the initializer's
    arguments are inherited, not pickled) each runs the initializer once. ``function`` must be a
    module-level function; ``chunksize`` defaults to ``tasks / (8 · workers)`` within 1..16.
    """
    from tqdm import tqdm

    bar = tqdm(total=len(tasks), desc=desc, disable=not progress, unit=unit)
    try:
        if workers <= 1 or len(tasks) < 2:
            if initializer is not None:
                initializer(*initargs)
            for task in tasks:
                yield function(task)
                bar.update()
            return
        method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
        context = multiprocessing.get_context(method)
        chunk = chunksize or _default_chunksize(len(tasks), workers)
        with context.Pool(workers, initializer=initializer, initargs=tuple(initargs)) as pool:
            for result in pool.imap_unordered(function, tasks, chunksize=chunk):
                yield result
                bar.update()
    finally:
        bar.close()
