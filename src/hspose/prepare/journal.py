"""``prepare``'s journal: what each finished frame was made from, and whether that still holds.

``ROOT/.hspose_prepare/shard-<I>-of-<N>.jsonl`` holds one JSON line per finished frame (appended and
flushed as it ends; a line cut by a kill is ignored, so that frame is redone). Besides the outcome
(``kept``, ``reason``, dropped instances, handle checks) a line records ``files``: the size and
modification time of every input of the label and of the label itself (docs/synthetic-data.md).
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

from hspose.data.nocs import read_label
from hspose.fileio import parallel_map
from hspose.nocs_layout import file_stamp, label_path, shard_journal_path

__all__ = ["journal_path", "read_journal", "stamps", "stale_reason", "frames_to_do"]

log = logging.getLogger(__name__)


def journal_path(root: Path, shard: tuple[int, int]) -> Path:
    return shard_journal_path(root, shard)


def read_journal(path: Path) -> dict:
    done = {}
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut by an interrupted run; that frame is redone
            done[(record["source"], record["frame"])] = record
    return done


def stamps(root: Path, paths) -> dict:
    """{path relative to root (GT folders may lie beside it): its :func:`file_stamp`, or None when missing}."""
    out = {}
    for path in paths:
        name = Path(os.path.relpath(path, root)).as_posix()
        try:
            out[name] = file_stamp(path)
        except FileNotFoundError:
            out[name] = None
    return out


def stale_reason(root: Path, record: dict) -> str | None:
    """Why a journal record no longer describes the files on disk, or None when it still does.

    Cheap: one ``stat`` per recorded file (inputs and label: size and mtime must match the journal),
    and for a kept frame the label must load. A record from before the journal kept stamps is stale.
    """
    files = record.get("files")
    if files is None:
        return "the journal has no file stamps for it (written by an older hspose)"
    current = stamps(root, [root / name for name in files])
    for name, stamp in files.items():
        if current[name] != stamp:
            what = "missing" if current[name] is None else "restored" if stamp is None else "changed"
            return f"{root / name} {what} since it was prepared"
    if record["kept"]:
        path = label_path(root, record["source"], record["frame"])
        if Path(os.path.relpath(path, root)).as_posix() not in files:
            return f"{path} not in the journal"
        try:
            read_label(path)
        except (ValueError, FileNotFoundError) as error:
            return str(error)
    return None


def _check(task) -> tuple:
    root, key, record = task
    return key, stale_reason(root, record)


def frames_to_do(root: Path, tasks: list, done: dict, workers: int = 1) -> tuple[list, list]:
    """Tasks without a journal record or whose record is stale, and ``{"frame", "reason"}`` of each
    stale one (also logged, named). The re-checks run on ``workers`` processes (about 0.2 ms a frame)."""
    checks = [(root, (source, rel), done[(source, rel)]) for source, _, rel in tasks if (source, rel) in done]
    stale = dict(parallel_map(_check, checks, workers=workers))
    todo, redone = [], []
    for task in tasks:
        key = (task[0], task[2])
        reason = "not yet prepared" if key not in done else stale[key]
        if reason is None:
            continue
        if key in done:
            log.warning("prepare: redoing %s/%s: %s", *key, reason)
            redone.append({"frame": f"{key[0]}/{key[1]}", "reason": reason})
            done.pop(key)
        todo.append(task)
    return todo, redone
