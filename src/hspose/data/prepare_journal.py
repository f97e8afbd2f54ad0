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

from hspose.data.layout import PREPARE_STATE_DIR, label_path
from hspose.data.nocs import read_label

__all__ = ["journal_path", "read_journal", "stamps", "stale_reason", "frames_to_do"]

log = logging.getLogger(__name__)


def journal_path(root: Path, shard: tuple[int, int]) -> Path:
    return root / PREPARE_STATE_DIR / f"shard-{shard[0]}-of-{shard[1]}.jsonl"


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
    """{path relative to root (GT folders may lie beside it): [size, mtime_ns], or None when missing}."""
    out = {}
    for path in paths:
        name = Path(os.path.relpath(path, root)).as_posix()
        try:
            stat = Path(path).stat()
            out[name] = [stat.st_size, stat.st_mtime_ns]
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


def frames_to_do(root: Path, tasks: list, done: dict) -> tuple[list, list]:
    """Tasks without a journal record or whose record is stale, and ``{"frame", "reason"}`` of each
    stale one (also logged, named)."""
    todo, redone = [], []
    for task in tasks:
        source, _, rel = task
        record = done.get((source, rel))
        reason = "not yet prepared" if record is None else stale_reason(root, record)
        if reason is None:
            continue
        if record is not None:
            log.warning("prepare: redoing %s/%s: %s", source, rel, reason)
            redone.append({"frame": f"{source}/{rel}", "reason": reason})
            done.pop((source, rel))
        todo.append(task)
    return todo, redone
