"""``prepare``'s first stage: the model-point pickles (``obj_models/*.pkl``) and ``mug_meta.pkl``.

Each mesh is sampled (area-weighted, then farthest-point) to ``model_points`` NOCS-unit points,
seeded per model; mugs are re-centred on their body axis (:func:`hspose.geometry.mug_recentring`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hspose.categories import CATEGORIES, MUG_ID
from hspose.data.nocs import read_mug_meta
from hspose.fileio import atomic_write_pickle, parallel_map
from hspose.geometry.mug import mug_recentring
from hspose.nocs_layout import (
    CAMERA_MESH,
    MESH,
    MODEL_PICKLES,
    SPLITS,
    model_dir,
    model_extents_path,
    model_subset_dir,
    mug_meta_path,
)
from hspose.prepare.frames import PrepareConfig, frame_seed
from hspose.prepare.meshes import farthest_point_sampling, load_obj, sample_surface

__all__ = ["prepare_models"]

MUG_SYNSET = CATEGORIES[MUG_ID].synset


def _model_sources(root: Path):
    """(pickle name, model name, obj path, extents or None, is_mug) for every raw mesh found: Real's
    ``<subset>/<name>.obj`` with its extents, then CAMERA's ``<subset>/<synset>/<name>/model.obj``."""
    for key in (k for k in SPLITS if k[0] == "Real"):
        for obj in sorted(model_subset_dir(root, *key).glob(f"*{MESH}")):
            yield (MODEL_PICKLES[key], obj.stem, obj, model_extents_path(root, *key, obj.stem),
                   obj.stem.startswith("mug"))
    for key in (k for k in SPLITS if k[0] == "CAMERA"):
        for obj in sorted(model_subset_dir(root, *key).glob(f"*/*/{CAMERA_MESH}")):
            synset, name = obj.parent.parent.name, obj.parent.name
            yield MODEL_PICKLES[key], name, obj, None, synset == MUG_SYNSET


def _model_task(task):
    pickle_name, name, obj, extents_path, is_mug, config = task
    try:
        vertices, faces = load_obj(obj)
        rng = np.random.default_rng(frame_seed(config.seed, name))
        dense = sample_surface(vertices, faces, config.model_points * config.sample_ratio, rng)
        points = farthest_point_sampling(dense, config.model_points, start=int(rng.integers(len(dense))))
        if extents_path is None:
            flip = np.array([1.0, 1.0, -1.0])  # CAMERA meshes: z-flip into the NOCS frame
            points, vertices = points * flip, vertices * flip
        else:
            if not extents_path.is_file():
                raise FileNotFoundError(f"model extents file not found: {extents_path}")
            try:
                extents = np.loadtxt(extents_path).reshape(3)
            except ValueError as error:
                raise ValueError(f"{extents_path}: expected 3 box extents ({error})") from None
            points, vertices = points / np.linalg.norm(extents), vertices / np.linalg.norm(extents)
        meta = None
        if is_mug:  # from the vertices the faces use: the exact tight box
            shift, scale = mug_recentring(vertices[np.unique(faces)])
            points = (points + shift) * scale
            meta = [shift, scale]
        return pickle_name, name, points, meta, None
    except (ValueError, FileNotFoundError) as error:
        return pickle_name, name, None, None, str(error)


def prepare_models(root, *, workers: int = 1, config: PrepareConfig | None = None, progress: bool = True,
                   redo: bool = False):
    """Write ``obj_models/{camera_train,camera_val,real_train,real_test}.pkl`` and ``mug_meta.pkl``.

    Pickles that exist are kept (resume) unless ``redo``. Returns the list of dropped models (name, reason)."""
    root, config = Path(root), config or PrepareConfig()
    out_dir, meta_path = model_dir(root), mug_meta_path(root)
    sources = [s for s in _model_sources(root) if redo or not (out_dir / s[0]).is_file()]
    if not sources:
        return []
    tasks = [(*s, config) for s in sources]
    results = list(parallel_map(_model_task, tasks, workers=workers, progress=progress, desc="models"))
    tables: dict[str, dict] = {}
    mug_meta = read_mug_meta(meta_path) if meta_path.is_file() and not redo else {}
    dropped = []
    for pickle_name, name, points, meta, error in results:
        tables.setdefault(pickle_name, {})
        if error is not None:
            dropped.append({"model": name, "pickle": pickle_name, "reason": error})
            continue
        tables[pickle_name][name] = points
        if meta is not None:
            mug_meta[name] = meta
    for pickle_name, table in tables.items():
        atomic_write_pickle(out_dir / pickle_name, dict(sorted(table.items())), fsync=False)
    atomic_write_pickle(meta_path, {k: [np.asarray(v[0]), float(v[1])] for k, v in mug_meta.items()}, fsync=False)
    return dropped
