"""Claiming a training run's output folder: one ``hspose train`` per ``out_dir``, nothing written
for a doomed run, and the run's log file.

Two runs started at the same moment into one folder must never both write in it (their
checkpoints, metrics and logs would interleave). :func:`claim_run_folder` takes an exclusive
``fcntl.flock`` on ``out_dir/.hspose-train.lock`` before the run writes anything: the kernel
holds the lock for the life of the open file, so a crashed or SIGKILLed run never leaves a
stale lock behind (the file may remain; it is free). After locking, the lock file is checked
to be the one at its path (a releasing run unlinks it, a ``--force`` moves it aside), and the
folder's state is checked again under the lock, since another run may have filled it between
the first look and the lock.

The lock file is unlinked on release, so a finished run's folder holds only its outputs.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import logging
import os
import re
import subprocess
import time
from pathlib import Path

from hspose.fileio import remove_orphan_temps

__all__ = ["LOCK_NAME", "RunFolder", "RunFolderBusy", "claim_run_folder", "holds_a_run", "RunLog",
           "checkpoints_newest_first", "latest_checkpoint", "git_revision"]

LOCK_NAME = ".hspose-train.lock"
CHECKPOINT_PATTERN = re.compile(r"step_(\d+)\.pt$")
log = logging.getLogger("hspose.train")


def checkpoints_newest_first(out_dir: str | os.PathLike) -> list[Path]:
    """``out_dir/checkpoints/step_*.pt``, the highest step first."""
    folder = Path(out_dir) / "checkpoints"
    found = [(int(m.group(1)), p) for p in folder.glob("step_*.pt") if (m := CHECKPOINT_PATTERN.match(p.name))]
    return [p for _, p in sorted(found, reverse=True)]


def latest_checkpoint(out_dir: str | os.PathLike) -> Path | None:
    found = checkpoints_newest_first(out_dir)
    return found[0] if found else None


def git_revision() -> str:
    """The source tree's short commit (``-dirty`` with uncommitted changes), or "unknown"."""
    try:
        root = Path(__file__).resolve().parents[3]
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=5)
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return out.stdout.strip() + ("-dirty" if dirty else "") if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


class RunFolderBusy(ValueError):
    """Another live process holds the folder's lock."""


def _entries(folder: Path) -> list[str]:
    try:
        return sorted(p.name for p in folder.iterdir() if p.name != LOCK_NAME)
    except FileNotFoundError:
        return []


def holds_a_run(folder: str | os.PathLike) -> bool:
    """Whether ``folder`` exists and holds anything besides a lock file."""
    return bool(_entries(Path(folder)))


def _holder(path: Path) -> str:
    try:
        text = path.read_text().strip()
    except OSError:
        return ""
    return f" (pid {text})" if text.isdigit() else ""


def _lock(path: Path) -> int:
    """An fd holding an exclusive flock on the file now at ``path``; RunFolderBusy if another holds it."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as error:
            os.close(fd)
            if error.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise RunFolderBusy(f"{path.parent} is in use by another hspose train{_holder(path)}; "
                                    "wait for it to finish or choose another train.out_dir") from None
            raise
        try:
            now_there = os.stat(path)
        except FileNotFoundError:
            now_there = None
        mine = os.fstat(fd)
        if now_there is not None and (now_there.st_dev, now_there.st_ino) == (mine.st_dev, mine.st_ino):
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
            return fd
        os.close(fd)  # the file was unlinked or moved after we opened it: lock the one there now


def _raise_if_busy(path: Path) -> None:
    """RunFolderBusy if a live process holds the lock at ``path`` (an existing file is not created)."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_CLOEXEC)
    except FileNotFoundError:
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as error:
        if error.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            raise RunFolderBusy(f"{path.parent} is in use by another hspose train{_holder(path)}; "
                                "wait for it to finish or choose another train.out_dir") from None
        raise
    finally:
        os.close(fd)  # closing drops the probe's own lock


class RunFolder:
    """A claimed ``out_dir``; :meth:`release` (or the ``with`` block's end) frees it."""

    def __init__(self, out_dir: Path, fd: int, created: bool):
        self.out_dir, self._fd, self._created = out_dir, fd, created

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self, remove_if_empty: bool = False) -> None:
        """Unlink the lock file (while still holding it, so no waiter locks a dead file), then unlock.

        ``remove_if_empty``: also remove the folder when this claim created it and nothing was written.
        """
        if self._fd is None:
            return
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.out_dir / LOCK_NAME)
        os.close(self._fd)
        self._fd = None
        if remove_if_empty and self._created:
            with contextlib.suppress(OSError):
                self.out_dir.rmdir()

    def __enter__(self) -> RunFolder:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def claim_run_folder(out_dir: str | os.PathLike, *, resume: bool, force: bool) -> RunFolder:
    """Lock ``out_dir`` for one run (creating it), or raise before writing anything.

    A folder that already holds a run is refused unless ``resume`` (continue it) or ``force``
    (move it aside to ``<out_dir>.previous-<time>``, then start in a fresh folder). Another live
    run in it raises :class:`RunFolderBusy`. Temporaries of interrupted checkpoint writes are removed.
    """
    out_dir = Path(out_dir)
    aside = out_dir.with_name(f"{out_dir.name}.previous-{time.strftime('%Y%m%d-%H%M%S')}")

    def refuse_if_held() -> None:
        held = _entries(out_dir)
        if held and not resume and not force:
            raise ValueError(f"{out_dir} already holds a run ({', '.join(held[:4])}…); add --resume to continue "
                             f"it, or --force to move it aside (to {aside.name})")

    lock_path = out_dir / LOCK_NAME
    if _entries(out_dir) and not resume and not force:  # the common refusal: nothing locked or touched
        _raise_if_busy(lock_path)
        refuse_if_held()
    created = not out_dir.is_dir()
    out_dir.mkdir(parents=True, exist_ok=True)
    try:
        fd = _lock(lock_path)
    except BaseException:
        if created:
            with contextlib.suppress(OSError):
                out_dir.rmdir()
        raise
    folder = RunFolder(out_dir, fd, created)
    try:
        refuse_if_held()  # again, under the lock: another run may have written meanwhile
        if force and not resume and _entries(out_dir):
            out_dir.rename(aside)  # our lock file moves with it; unlink it there, then lock afresh
            os.unlink(aside / LOCK_NAME)
            log.warning("moved the earlier run in %s aside to %s", out_dir, aside)
            out_dir.mkdir()
            old_fd, folder = fd, RunFolder(out_dir, _lock(lock_path), True)
            os.close(old_fd)
        for orphan in remove_orphan_temps(out_dir / "checkpoints"):
            log.info("removed the unfinished checkpoint write %s", orphan)
    except BaseException:
        folder.release(remove_if_empty=True)
        raise
    return folder


class RunLog:
    """Copies the ``hspose`` log into ``out_dir/train.log`` from :meth:`start` to :meth:`stop`.

    Records logged before the folder was claimed (while resuming) are kept in :attr:`early` and
    written first, so the run's log tells the whole story without writing before the claim.
    """

    FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"

    def __init__(self):
        self.handler: logging.Handler | None = None
        self.early: list[logging.LogRecord] = []
        self._collector: logging.Handler | None = None

    def collect(self) -> None:
        """Keep the ``hspose`` records from now on in memory (until :meth:`start` or :meth:`stop_collecting`)."""
        if self._collector is None:
            early = self.early

            class _Collector(logging.Handler):
                def emit(self, record: logging.LogRecord) -> None:
                    early.append(record)

            self._collector = _Collector(logging.INFO)
            root = logging.getLogger("hspose")
            root.addHandler(self._collector)
            root.setLevel(min(root.level or logging.INFO, logging.INFO))

    def stop_collecting(self) -> None:
        if self._collector is not None:
            logging.getLogger("hspose").removeHandler(self._collector)
            self._collector = None

    def start(self, out_dir: Path) -> None:
        self.stop_collecting()
        if self.handler is not None:
            return
        handler = logging.FileHandler(out_dir / "train.log")
        handler.setFormatter(logging.Formatter(self.FORMAT))
        for record in self.early:
            handler.handle(record)
        self.early.clear()
        root = logging.getLogger("hspose")
        root.addHandler(handler)
        root.setLevel(logging.INFO)
        self.handler = handler

    def stop(self) -> None:
        self.stop_collecting()
        if self.handler is not None:
            logging.getLogger("hspose").removeHandler(self.handler)
            self.handler.close()
            self.handler = None
