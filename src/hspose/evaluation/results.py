"""Per-frame result dicts (the field's result-pickle format): validation, saving, loading.

A frame dict holds, for one image, ``gt_class_ids`` (G,) NOCS ids 1..6, ``gt_RTs`` (G, 4, 4),
``gt_scales`` (G, 3), ``gt_handle_visibility`` (G,), ``pred_class_ids`` (P,), ``pred_RTs``
(P, 4, 4), ``pred_scales`` (P, 3), ``pred_scores`` (P,) and optionally ``pred_bboxes`` (P, 4).
RTs may be s·R|t with unit-diagonal scales or R|t with metric scales; the bottom row must be
exactly [0, 0, 0, 1]. Other keys (``image_path``, ``pred_masks``, …) are carried along untouched.
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from hspose import safe_pickle
from hspose.categories import NUM_CATEGORIES
from hspose.fileio import atomic_write

__all__ = ["REQUIRED_KEYS", "validate_frame", "save_frame_result", "load_frame_results"]

REQUIRED_KEYS = (
    "gt_class_ids",
    "gt_RTs",
    "gt_scales",
    "gt_handle_visibility",
    "pred_class_ids",
    "pred_RTs",
    "pred_scales",
    "pred_scores",
)

_BOTTOM_ROW = np.array([0.0, 0.0, 0.0, 1.0])


def _array(frame: Mapping, key: str, where: str, dtype, trailing: tuple[int, ...]) -> np.ndarray:
    value = frame[key]
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{where}: key {key!r} cannot be read as {np.dtype(dtype).name}: {error}") from None
    if arr.size == 0:
        return np.zeros((0, *trailing), dtype=dtype)
    if arr.ndim != 1 + len(trailing) or arr.shape[1:] != trailing:
        want = "(N" + "".join(f", {t}" for t in trailing) + ")"
        raise ValueError(f"{where}: key {key!r} has shape {arr.shape}, expected {want}")
    if dtype is np.float64 and not np.isfinite(arr).all():
        raise ValueError(f"{where}: key {key!r} contains non-finite values")
    return arr


def validate_frame(frame: Mapping, index: int | str = 0) -> dict:
    """Check one frame dict and return a normalised copy (float64/int64 arrays, consistent lengths).

    Args:
        frame: the per-frame dict. index: frame index or file name, used in error messages.
    Raises:
        ValueError naming the frame and the key (missing key, wrong shape, length mismatch,
        bottom row not [0, 0, 0, 1], class id out of 1..6, non-finite values).
    """
    where = f"frame {index}"
    if not isinstance(frame, Mapping):
        raise ValueError(f"{where}: expected a dict, got {type(frame).__name__}")
    missing = [k for k in REQUIRED_KEYS if k not in frame]
    if missing:
        raise ValueError(f"{where}: missing key(s) {', '.join(repr(k) for k in missing)}")
    out = dict(frame)
    for side, n_key in (("gt", "gt_class_ids"), ("pred", "pred_class_ids")):
        ids = _array(frame, n_key, where, np.int64, ())
        n = ids.shape[0]
        if n and (ids.min() < 1 or ids.max() > NUM_CATEGORIES):
            bad = ids[(ids < 1) | (ids > NUM_CATEGORIES)][0]
            raise ValueError(
                f"{where}: key {n_key!r} has class id {bad}, expected NOCS ids 1..{NUM_CATEGORIES}"
            )
        out[n_key] = ids
        specs = [(f"{side}_RTs", np.float64, (4, 4)), (f"{side}_scales", np.float64, (3,))]
        if side == "gt":
            specs.append(("gt_handle_visibility", np.int64, ()))
        else:
            specs.append(("pred_scores", np.float64, ()))
            if frame.get("pred_bboxes") is not None:
                specs.append(("pred_bboxes", np.float64, (4,)))
        for key, dtype, trailing in specs:
            arr = _array(frame, key, where, dtype, trailing)
            if arr.shape[0] != n:
                raise ValueError(f"{where}: key {key!r} has {arr.shape[0]} rows but {n_key!r} has {n}")
            if trailing == (4, 4) and n:
                bad_rows = ~np.all(arr[:, 3, :] == _BOTTOM_ROW, axis=1)
                if bad_rows.any():
                    row = int(np.flatnonzero(bad_rows)[0])
                    raise ValueError(
                        f"{where}: key {key!r} row {row} has bottom row {arr[row, 3].tolist()}, "
                        "expected exactly [0, 0, 0, 1]"
                    )
            out[key] = arr
    return out


def save_frame_result(path: str | os.PathLike, frame: Mapping) -> Path:
    """Validate ``frame`` and pickle it to ``path`` atomically (temp file + os.replace)."""
    path = Path(path)
    validate_frame(frame, path.name)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda handle: pickle.dump(dict(frame), handle, protocol=pickle.HIGHEST_PROTOCOL))
    return path


def load_frame_results(directory: str | os.PathLike, pattern: str = "*.pkl") -> list[dict]:
    """Load and validate every per-frame pickle in ``directory`` (sorted by file name).

    Each returned dict gets a ``"_file"`` entry with its file name. Raises FileNotFoundError if the
    directory is missing or holds no matching file, ValueError naming the file for a bad frame.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"result directory {directory} does not exist")
    files = sorted(p for p in directory.glob(pattern) if p.is_file())
    if not files:
        raise FileNotFoundError(f"no result files matching {pattern!r} in {directory}")
    frames = []
    for file in files:
        with open(file, "rb") as handle:
            try:
                frame = safe_pickle.load(handle, source=file, encoding="latin1")
            except safe_pickle.UnsafePickleError:
                raise  # it names the file and the refused global
            except Exception as error:  # a truncated or foreign file: name it
                raise ValueError(f"{file}: cannot unpickle: {error}") from None
        frame = validate_frame(frame, file.name)
        frame["_file"] = file.name
        frames.append(frame)
    return frames
