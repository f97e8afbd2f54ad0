"""The (frame, instance) index of a training split, and its cache under a fingerprint.

Building the index of CAMERA train reads 275k label pickles (~45 s here at the measured 166 µs
per frame, far more on a network file system). It is cached next to the data,
``ROOT/.hspose_index/<source>_<split>_<list>_<fingerprint>.npz``, under a fingerprint of everything
it depends on (the list, every label's size and mtime, the model pickle, the mug-handle file and
the options), so a changed label, list, model file or option never reads a stale one. A corrupt
cache is rebuilt, never trusted; a read-only root indexes every time.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import logging
from pathlib import Path

import numpy as np

from hspose.categories import MUG_ID, from_nocs_class_id
from hspose.data.layout import INDEX_CACHE_DIR, MODEL_PICKLES, file_stamp, label_path, model_pickle_path
from hspose.data.nocs import mug_handle_lookup, read_label
from hspose.fileio import atomic_write_bytes
from hspose.safe_pickle import UnsafePickleError

__all__ = ["InstanceIndex", "INDEX_ARRAYS", "HANDLE_MODES", "build_index", "load_index", "INDEX_CACHE_DIR"]

log = logging.getLogger(__name__)

INDEX_ARRAYS = ("frame", "instance_id", "category", "bbox", "rotation", "translation", "scale", "model", "handle")
INDEX_VERSION = 2
HANDLE_MODES = ("auto", "file", "visible")
_DTYPES = {"frame": np.int64, "instance_id": np.int64, "category": np.int64, "bbox": np.int64,
           "rotation": np.float32, "translation": np.float32, "scale": np.float32, "model": np.int64,
           "handle": np.int64}
_SHAPES = {"bbox": (4,), "rotation": (3, 3), "translation": (3,)}
_NAMED_REFUSALS = 3  # refused labels logged one by one; the rest are counted


@dataclasses.dataclass
class InstanceIndex:
    """One row per usable instance; arrays of equal length (``frame`` indexes the list)."""

    frame: np.ndarray  # (n,) int64 position in the list
    instance_id: np.ndarray  # (n,) int64 mask id
    category: np.ndarray  # (n,) int64 0-based
    bbox: np.ndarray  # (n, 4) int64 y1 x1 y2 x2
    rotation: np.ndarray  # (n, 3, 3) float32
    translation: np.ndarray  # (n, 3) float32
    scale: np.ndarray  # (n,) float32
    model: np.ndarray  # (n,) int64 into model_names
    handle: np.ndarray  # (n,) int64 mug handle visible (1 for every other category)
    model_names: list[str]
    excluded: list[tuple[str, int, str]]  # (frame, instance id (-1: the whole frame), reason)

    def __len__(self) -> int:
        return len(self.frame)

    def arrays(self) -> dict[str, np.ndarray]:
        return {key: getattr(self, key) for key in INDEX_ARRAYS}


def _handle(label: dict, i: int, rel: str, handle_mode: str, handle_table) -> int:
    """Handle visibility of mug ``i``: the label's key and the hand-labelled file, in ``handle_mode``'s
    order ("auto": label first, "file": file first); visible when neither knows."""
    label_hv = label.get("handle_visibility")
    from_label = None if label_hv is None else int(np.asarray(label_hv).reshape(-1)[i])
    scene, _, frame = rel.rpartition("/")
    from_file = None if handle_table is None else mug_handle_lookup(handle_table, scene.split("/")[-1], frame)
    order = (from_file, from_label) if handle_mode == "file" else (from_label, from_file)
    return next((h for h in order if h is not None), 1)


def build_index(root: Path, source: str, split: str, frames: list[str], models: dict, *, min_points: int,
                handle_mode: str, handle_table=None) -> InstanceIndex:
    """Read every listed frame's label; keep instances whose model is known and that have at least
    ``min_points`` depth pixels (when the label counts them)."""
    rows = {key: [] for key in INDEX_ARRAYS}
    excluded = []
    model_names = sorted(models)
    model_index = {name: i for i, name in enumerate(model_names)}
    refused = 0
    for f, rel in enumerate(frames):
        try:
            label = read_label(label_path(root, source, rel))
        except UnsafePickleError as error:  # a label that would run code: the frame is left out, loudly
            excluded.append((rel, -1, f"refused label pickle: {error}"))
            refused += 1
            if refused <= _NAMED_REFUSALS:
                log.warning("%s", error)
            continue
        counts = label.get("depth_pixels")
        counts = None if counts is None else np.asarray(counts).reshape(-1)
        for i in range(len(label["class_ids"])):
            inst = int(label["instance_ids"][i])
            name = label["model_list"][i]
            if name not in model_index:
                excluded.append((rel, inst, f"model {name!r} not in {MODEL_PICKLES[(source, split)]}"))
                continue
            if counts is not None and int(counts[i]) < min_points:
                excluded.append((rel, inst, f"{int(counts[i])} pixels with depth < {min_points}"))
                continue
            category = from_nocs_class_id(int(label["class_ids"][i]))
            mug = category == MUG_ID and handle_mode != "visible"
            for key, value in (
                ("frame", f), ("instance_id", inst), ("category", category), ("bbox", label["bboxes"][i]),
                ("rotation", label["rotations"][i]), ("translation", label["translations"][i]),
                ("scale", label["scales"][i]), ("model", model_index[name]),
                ("handle", _handle(label, i, rel, handle_mode, handle_table) if mug else 1),
            ):
                rows[key].append(value)
    if refused:
        log.warning("%s/%s: %d of %d frames left out: their label pickles name code, not data (the first %d "
                    "named above; all are in the index's excluded list)", source, split, refused, len(frames),
                    min(refused, _NAMED_REFUSALS))
    n = len(rows["frame"])
    arrays = {key: np.asarray(rows[key], dtype=_DTYPES[key]).reshape(n, *_SHAPES.get(key, ())) for key in rows}
    return InstanceIndex(**arrays, model_names=model_names, excluded=excluded)


def cache_path(root: Path, source: str, split: str, list_file: Path, frames: list[str], *, min_points: int,
               handle_mode: str, handle_file: Path | None) -> Path:
    digest = hashlib.sha256()
    header = {"version": INDEX_VERSION, "source": source, "split": split, "min_points": min_points,
              "handle_mode": handle_mode, "handle_table": file_stamp(handle_file) if handle_file is not None else None,
              "models": file_stamp(model_pickle_path(root, source, split)), "list": file_stamp(list_file)}
    digest.update(json.dumps(header, sort_keys=True).encode())
    for rel in frames:
        path = label_path(root, source, rel)
        try:
            digest.update(f"{rel}:{file_stamp(path)}\n".encode())
        except FileNotFoundError:
            raise FileNotFoundError(f"label not found: {path} (run hspose prepare)") from None
    name = f"{source}_{split}_{list_file.stem}_{digest.hexdigest()[:20]}.npz"
    return Path(root) / INDEX_CACHE_DIR / name


def _load_cache(path: Path, models: dict) -> InstanceIndex | None:
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in (*INDEX_ARRAYS, "model_names", "excluded")}
    except Exception as error:  # a corrupt cache is rebuilt, never trusted
        log.warning("ignoring unreadable index cache %s (%s)", path, error)
        return None
    model_names = [str(name) for name in arrays.pop("model_names")]
    if model_names != sorted(models):
        return None
    excluded = [tuple(row) for row in json.loads(str(arrays.pop("excluded")))]
    return InstanceIndex(**arrays, model_names=model_names, excluded=excluded)


def _save_cache(path: Path, index: InstanceIndex) -> None:
    buffer = io.BytesIO()
    np.savez(buffer, **index.arrays(), model_names=np.asarray(index.model_names, dtype=str),
             excluded=np.asarray(json.dumps(index.excluded)))
    try:
        path.parent.mkdir(exist_ok=True)
        for old in path.parent.glob(f"{path.name.rsplit('_', 1)[0]}_*.npz"):
            if old != path:
                old.unlink(missing_ok=True)  # superseded fingerprints of this split and list
        atomic_write_bytes(path, buffer.getvalue())
    except OSError as error:  # a read-only dataset still trains, it just indexes every time
        log.warning("could not write the index cache %s (%s)", path, error)


def load_index(root: Path, source: str, split: str, list_file: Path, frames: list[str], models: dict, *,
               min_points: int, handle_mode: str, handle_table=None, handle_file: Path | None = None,
               cache: bool = True) -> InstanceIndex:
    """The index from its cache when the fingerprint matches, else built (and cached when ``cache``).

    ``handle_file`` is the file ``handle_table`` was read from (its size and mtime join the fingerprint).
    """
    options = dict(min_points=min_points, handle_mode=handle_mode)
    path = cache_path(root, source, split, list_file, frames, **options, handle_file=handle_file) if cache else None
    index = _load_cache(path, models) if path is not None else None
    if index is not None:
        log.info("%s/%s: index loaded from %s", source, split, path)
        return index
    index = build_index(root, source, split, frames, models, **options, handle_table=handle_table)
    if path is not None:
        _save_cache(path, index)
    return index
