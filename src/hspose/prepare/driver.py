"""``hspose prepare``: the raw NOCS downloads (or the synthetic tree) → the SPD-style preprocessed files.

Stages (docs/design.md §11): model-point pickles and ``mug_meta.pkl``; one ``<prefix>_label.pkl`` per
frame (seeded RANSAC–Umeyama for CAMERA train, PnP for Real train, NOCS GT pickles for the test
splits; mugs re-labelled to the re-centred frame); the ``*_list_all.txt`` and filtered
``*_list.txt`` files; ``prepare_manifest.json`` with every dropped frame, instance and model and
the reason. Parallel over frames, shardable (``shard=(i, n)`` takes frames i, i+n, …), resumable
(a journal per shard under ``ROOT/.hspose_prepare/``). A tree that is already preprocessed (list
files and model pickles, no journal, no raw coordinate maps) is only validated.

This module is the driver; the stages live beside it: :mod:`~hspose.prepare.models`,
:mod:`~hspose.prepare.frames` (with :mod:`~hspose.prepare.poses`) and
:mod:`~hspose.prepare.journal`.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from hspose.data.nocs import (
    intrinsics_for,
    read_label,
    read_list,
    read_model_points,
    read_mug_handle,
    read_mug_meta,
    write_list,
)
from hspose.fileio import atomic_write_json, parallel_map
from hspose.nocs_label import TEST_LABEL_KEYS
from hspose.nocs_layout import (
    COLOR,
    COORD,
    DEPTH,
    EXTENTS,
    LABEL,
    MASK,
    META,
    MODEL_PICKLES,
    PREPARE_MANIFEST,
    PREPARE_VALIDATION,
    SOURCES,
    SPLITS,
    TEST_SPLITS,
    frame_prefix,
    gt_pickle_dirs,
    list_all_path,
    list_path,
    model_pickle_path,
    model_subset_dir,
    mug_handle_path,
    mug_meta_path,
    natural_key,
    prepare_state_dir,
    shard_journals,
    shard_models_files,
    shard_models_path,
    source_dir,
    split_dir,
)
from hspose.prepare.frames import FrameContext, PrepareConfig, process_frame, set_context
from hspose.prepare.journal import frames_to_do, journal_path, read_journal
from hspose.prepare.models import prepare_models

__all__ = ["prepare", "validate"]

log = logging.getLogger(__name__)

def _frames_on_disk(root: Path, source: str, split: str) -> list[str]:
    base = split_dir(root, source, split)
    if not base.is_dir():
        return []
    prefixes = set()
    for folder in base.iterdir():
        if folder.is_dir():
            for p in folder.iterdir():
                for suffix in (META, COLOR):
                    if p.name.endswith(suffix):
                        prefixes.add(f"{split}/{folder.name}/{p.name[: -len(suffix)]}")
    return sorted(prefixes, key=natural_key)


def _read_extents(root: Path) -> dict:
    """Real meshes' metric box extents (``<name>.txt`` beside ``<name>.obj``), by model name."""
    out = {}
    for key in (k for k in SPLITS if k[0] == "Real"):
        for txt in model_subset_dir(root, *key).glob(f"*{EXTENTS}"):
            try:
                out[txt.stem] = np.loadtxt(txt).reshape(3)
            except ValueError:
                log.warning("%s: cannot read model extents", txt)
    return out


def _gt_dirs(root: Path) -> dict:
    """(source, split) of each test split → the folders holding its GT pickles, in the order read."""
    return {key: [folder for folder in gt_pickle_dirs(root, *key) if folder.is_dir()]
            for key in SPLITS if key[1] in TEST_SPLITS}


def _is_preprocessed(root: Path) -> bool:
    if prepare_state_dir(root).is_dir():
        return False
    present = [(s, sp) for s, sp in SPLITS if split_dir(root, s, sp).is_dir()]
    if not present:
        return False
    for source, split in present:
        if not list_path(root, source, split).is_file():
            return False
        if not model_pickle_path(root, source, split).is_file():
            return False
        if any(split_dir(root, source, split).glob(f"*/*{COORD}")):
            return False
    return True


def validate(root: Path, progress: bool = True) -> dict:
    """Check an already-preprocessed tree: lists, labels (keys, shapes), model names, image files."""
    problems = []
    counts = {}
    for source, split in SPLITS:
        if not split_dir(root, source, split).is_dir():
            continue
        listed = list_path(root, source, split)
        try:
            frames = read_list(listed)
            models = read_model_points(model_pickle_path(root, source, split))
        except (ValueError, FileNotFoundError) as error:
            problems.append({"file": str(listed), "reason": str(error)})
            continue
        counts[f"{source}/{split}"] = len(frames)
        from tqdm import tqdm

        for rel in tqdm(frames, desc=f"validate {source}/{split}", disable=not progress):
            prefix = frame_prefix(root, source, rel)
            try:
                label = read_label(f"{prefix}{LABEL}")
                for suffix in (DEPTH, MASK):
                    if not Path(f"{prefix}{suffix}").is_file():
                        raise FileNotFoundError(f"missing {prefix}{suffix}")
                missing = [m for m in label["model_list"] if m not in models]
                if missing:
                    raise ValueError(
                        f"{prefix}{LABEL}: models not in {MODEL_PICKLES[(source, split)]}: {missing}"
                    )
                if split in TEST_SPLITS and not set(TEST_LABEL_KEYS) <= set(label):
                    raise ValueError(f"{prefix}{LABEL}: test label lacks poses/size")
            except (ValueError, FileNotFoundError) as error:
                problems.append({"file": str(prefix), "reason": str(error)})
    return {"mode": "validate", "frames_listed": counts, "problems": problems}


def prepare(
    root,
    *,
    workers: int = 1,
    shard: tuple[int, int] = (0, 1),
    merge: bool = False,
    config: PrepareConfig | None = None,
    progress: bool = True,
    intrinsics: dict | None = None,
    redo: bool = False,
) -> dict:
    """Prepare (or validate) the tree at ``root``; returns the manifest dict (also written to disk).

    Frames the shard's journal records as done are re-checked (:func:`stale_reason`) and redone when
    an input or the label changed, went missing or came back; ``redo`` ignores the journal and the
    model pickles and processes everything again.
    """
    root, config = Path(root), config or PrepareConfig()
    if not root.is_dir():
        raise FileNotFoundError(f"dataset root not found: {root}")
    index, count = shard
    if not (0 <= index < count):
        raise ValueError(f"shard must be I/N with 0 <= I < N, got {index}/{count}")
    if not any(source_dir(root, s).is_dir() for s in SOURCES):
        raise FileNotFoundError(f"{root} holds neither CAMERA/ nor Real/: not a NOCS root")
    if merge:
        return _merge(root, config)
    if _is_preprocessed(root):
        manifest = validate(root, progress)
        atomic_write_json(root / PREPARE_VALIDATION, manifest, indent=1)
        return manifest
    dropped_models = prepare_models(root, workers=workers, config=config, progress=progress, redo=redo)
    context = _frame_context(root, config, intrinsics)
    all_frames = {key: _frames_on_disk(root, *key) for key in context.models}
    tasks = [(s, sp, rel) for (s, sp), frames in all_frames.items() for rel in frames][index::count]
    path = journal_path(root, shard)
    path.parent.mkdir(exist_ok=True)
    done = {} if redo else read_journal(path)
    todo, redone = frames_to_do(root, tasks, done, workers)
    log.info(
        "prepare: %d frames in shard %d/%d, %d already done", len(tasks), index, count, len(tasks) - len(todo)
    )
    # The journal is the one file appended to rather than replaced: one JSON line per finished frame,
    # flushed at once; a line cut by a kill is ignored on reading, so that frame is simply redone.
    with open(path, "w" if redo else "a") as journal:
        for result in parallel_map(process_frame, todo, workers=workers, progress=progress, desc="frames",
                                   unit="frame", initializer=set_context, initargs=(context,),
                                   chunksize=max(1, min(8, len(todo) // (4 * max(1, workers))))):
            journal.write(json.dumps(result) + "\n")
            journal.flush()
            done[(result["source"], result["frame"])] = result
    manifest_extra = {"models_dropped": dropped_models, "frames_redone": redone}
    if count == 1:
        return _finish(root, [done[(t[0], t[2])] for t in tasks if (t[0], t[2]) in done], all_frames, manifest_extra)
    atomic_write_json(shard_models_path(root, shard), manifest_extra)
    return {"mode": "shard", "shard": f"{index}/{count}", "frames": len(tasks)}


def _frame_context(root: Path, config: PrepareConfig, intrinsics: dict | None) -> FrameContext:
    """What every frame task needs, read once: model points of the splits present, mug meta, GT folders."""
    models = {}
    for key in SPLITS:
        if split_dir(root, *key).is_dir():
            path = model_pickle_path(root, *key)
            models[key] = read_model_points(path) if path.is_file() else {}
    meta_path, handle_path = mug_meta_path(root), mug_handle_path(root)
    return FrameContext(
        root=root,
        config=config,
        intrinsics=intrinsics or {s: intrinsics_for(root, s) for s in ("Real", "CAMERA")},
        models=models,
        mug_meta=read_mug_meta(meta_path) if meta_path.is_file() else {},
        gt_dirs=_gt_dirs(root),
        mug_handle=read_mug_handle(handle_path) if handle_path.is_file() else None,
        model_extents=_read_extents(root),
    )


def _finish(root: Path, records: list[dict], all_frames: dict, extra: dict) -> dict:
    by_key: dict = {}
    for r in records:
        by_key.setdefault((r["source"], r["split"]), []).append(r)
    manifest = {
        "mode": "prepare",
        "splits": {},
        "frames_dropped": [],
        "instances_dropped": [],
        "handle_visibility": {},
        **extra,
    }
    checks = {}
    for key, frames in all_frames.items():
        source, split = key
        write_list(list_all_path(root, source, split), frames)
        results = {r["frame"]: r for r in by_key.get(key, [])}
        kept = [f for f in frames if results.get(f, {}).get("kept")]
        write_list(list_path(root, source, split), kept)
        manifest["splits"][f"{source}/{split}"] = {"frames": len(frames), "kept": len(kept)}
        for f in frames:
            r = results.get(f)
            if r is None:
                manifest["frames_dropped"].append({"frame": f"{source}/{f}", "reason": "not processed"})
                continue
            if not r["kept"]:
                manifest["frames_dropped"].append({"frame": f"{source}/{f}", "reason": r["reason"]})
            for inst in r["instances_dropped"]:
                manifest["instances_dropped"].append({"frame": f"{source}/{f}", **inst})
            for c in r["handle_checks"]:
                entry = checks.setdefault(f"{source}/{split} vs {c['source']}", [0, 0])
                entry[0] += int(c["derived"] == c["reference"])
                entry[1] += 1
    for name, (agree, total) in checks.items():
        manifest["handle_visibility"][name] = {"agree": agree, "total": total, "agreement": agree / total}
        log.info("mug handle visibility, derived %s: %d/%d agree", name, agree, total)
    atomic_write_json(root / PREPARE_MANIFEST, manifest, indent=1, default=str)
    return manifest


def _merge(root: Path, config: PrepareConfig) -> dict:
    journals = shard_journals(root)
    if not journals:
        raise FileNotFoundError(f"no shard journals under {prepare_state_dir(root)} to merge")
    records = {}
    for path in journals:
        records.update(read_journal(path))
    extra = {"models_dropped": [], "frames_redone": []}
    for path in shard_models_files(root):
        for key in extra:
            extra[key].extend(read_json(path).get(key, []))
    all_frames = {key: _frames_on_disk(root, *key) for key in SPLITS if split_dir(root, *key).is_dir()}
    return _finish(root, list(records.values()), all_frames, extra)


def read_json(path: Path) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: corrupt JSON ({error})") from None
