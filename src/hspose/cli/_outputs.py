"""Output paths checked before the work starts, so a finished run never dies on its last write."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

__all__ = ["check_writable_file", "check_writable_folder"]


def _nearest_existing(path: Path) -> Path:
    path = path.absolute()
    while not path.exists():
        if path.parent == path:
            break
        path = path.parent
    return path


def _probe(folder: Path, option: str, target: Path) -> None:
    # Create and remove a file: os.access says yes to root on read-only mounts and knows nothing of
    # quotas, a real file tells the truth.
    try:
        fd, name = tempfile.mkstemp(prefix=".hspose-write-test.", dir=folder)
    except OSError as error:
        raise ValueError(f"{option} {target}: cannot write in {folder} ({error.strerror or error})") from None
    os.close(fd)
    os.unlink(name)


def check_writable_file(path, option: str) -> Path:
    """Raise ValueError naming ``option`` and the path unless a file can be written at ``path``."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{option} {path}: is an existing directory, expected a file name")
    ancestor = _nearest_existing(path.parent)
    if not ancestor.is_dir():
        raise ValueError(f"{option} {path}: {ancestor} is a file, not a directory")
    _probe(ancestor, option, path)
    return path


def check_writable_folder(path, option: str) -> Path:
    """Raise ValueError naming ``option`` and the path unless files can be written inside ``path``."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{option} {path}: is an existing file, expected a folder")
    ancestor = _nearest_existing(path)
    if not ancestor.is_dir():
        raise ValueError(f"{option} {path}: {ancestor} is a file, not a directory")
    _probe(ancestor, option, path)
    return path
