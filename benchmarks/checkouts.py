"""The check every baseline loader makes before it imports anything from another project's checkout."""

from __future__ import annotations

from pathlib import Path

__all__ = ["check_checkout"]


def check_checkout(repo, *, option: str, repository: str, commit: str, required) -> Path:
    """``repo`` resolved, if it is a folder holding every file in ``required``.

    Raises:
        FileNotFoundError: ``repo`` does not exist or is not a folder (naming ``option`` and it).
        ValueError: naming the files of ``repository`` that ``repo`` lacks.
    """
    path = Path(repo).expanduser()
    if not path.is_dir():
        raise FileNotFoundError(f"{option} {str(repo)!r}: no such folder (expected a checkout of "
                                f"{repository} at {commit})")
    missing = [name for name in required if not (path / name).is_file()]
    if missing:
        raise ValueError(f"{option} {str(repo)!r} is not a checkout of {repository} at {commit}: "
                         f"missing {', '.join(missing)}")
    return path.resolve()
