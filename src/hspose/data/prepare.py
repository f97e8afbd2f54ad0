"""``hspose prepare``: the raw NOCS downloads (or the synthetic tree) → the SPD-style preprocessed files.

Stages (nocs.md §3): model-point pickles and ``mug_meta.pkl``; one ``<prefix>_label.pkl`` per
frame (seeded RANSAC–Umeyama for CAMERA train, PnP for Real train, NOCS GT pickles for the test
splits; mugs re-labelled to the re-centred frame); the ``*_list_all.txt`` and filtered
``*_list.txt`` files; ``prepare_manifest.json`` with every dropped frame, instance and model and
the reason. Parallel over frames, shardable (``shard=(i, n)`` takes frames i, i+n, …), resumable
(a journal per shard under ``ROOT/.hspose_prepare/``). A tree that is already preprocessed (list
files and model pickles, no journal, no raw coordinate maps) is only validated.
"""

from __future__ import annotations

import json
import logging
import os
import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from hspose.categories import CATEGORIES, MUG_ID, NUM_CATEGORIES, from_nocs_class_id
from hspose.data.camera import backproject, intrinsics_for, load_depth
from hspose.data.geometry import (
    farthest_point_sampling,
    load_obj,
    ransac_similarity,
    refine_pose,
    sample_surface,
    solve_pnp,
)
from hspose.data.layout import (
    COLOR,
    COORD,
    DEPTH,
    LABEL,
    LIST_FILES,
    MASK,
    META,
    MODEL_PICKLES,
    MUG_META,
    PREPARE_MANIFEST,
    PREPARE_STATE_DIR,
    SPLITS,
    frame_file,
    label_path,
    mug_handle_path,
)
from hspose.data.nocs import (
    BACKGROUND_ID,
    MetaEntry,
    TruthRow,
    coord_values,
    mug_handle_lookup,
    read_coord_raw,
    read_gt_pickle,
    read_label,
    read_list,
    read_mask,
    read_meta,
    read_model_points,
    read_mug_handle,
    read_mug_meta,
    write_label,
    write_list,
    write_pickle,
)
from hspose.data.preprocess import bbox_from_mask
from hspose.fileio import atomic_write_json, parallel_map
from hspose.geometry.mug import mug_recentring, recentre_mug_pose

__all__ = ["prepare", "prepare_models", "derive_handle_visibility", "PrepareConfig", "SPLITS", "frame_seed"]

log = logging.getLogger(__name__)

MUG_SYNSET = CATEGORIES[MUG_ID].synset
BROKEN_CAMERA_MUG = "b9be7cfe653740eb7633a2dd89cec754"  # skipped by SPD (improper model)
STATE_DIR = PREPARE_STATE_DIR
MANIFEST = PREPARE_MANIFEST
FRAME_INPUTS = (META, MASK, DEPTH, COORD)  # what a label is made from; their stamps join the journal


@dataclass
class PrepareConfig:
    seed: int = 0
    min_depth_pixels: int = 64  # SPD: an instance needs 64 pixels with depth
    max_box_width: int = 600  # SPD: wider/taller boxes are CAMERA rendering errors
    max_box_height: int = 440
    model_points: int = 1024
    sample_ratio: int = 3  # area samples per FPS point
    handle_margin: float = 0.006  # NOCS units beyond the body surface that count as handle (~1 mm)
    handle_min_pixels: int = 20  # observed handle pixels with depth for "visible" (at 640x480)
    bbox_match_px: int = 5  # SPD: GT box L1 distance for test matching
    ransac_iterations: int = 128
    refine_with_depth: bool = True  # Real train: PnP, then PnP + depth (False: PnP only, as SPD)


def frame_seed(seed: int, name: str) -> list[int]:
    """Per-frame seed: independent of the shard, worker and order of processing."""
    return [int(seed), zlib.crc32(name.encode())]


def _natural(text: str):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", text)]


# ------------------------------------------------------------------------------------------ models


def _model_sources(root: Path):
    """(pickle name, model name, obj path, extents or None, is_mug) for every raw mesh found."""
    models = root / "obj_models"
    for subset, pickle_name in (("real_train", "real_train.pkl"), ("real_test", "real_test.pkl")):
        for obj in sorted((models / subset).glob("*.obj")):
            yield pickle_name, obj.stem, obj, obj.with_suffix(".txt"), obj.stem.startswith("mug")
    for subset, pickle_name in (("train", "camera_train.pkl"), ("val", "camera_val.pkl")):
        for obj in sorted((models / subset).glob("*/*/model.obj")):
            synset, name = obj.parent.parent.name, obj.parent.name
            yield pickle_name, name, obj, None, synset == MUG_SYNSET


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
    out_dir = root / "obj_models"
    sources = [s for s in _model_sources(root) if redo or not (out_dir / s[0]).is_file()]
    if not sources:
        return []
    tasks = [(*s, config) for s in sources]
    results = list(parallel_map(_model_task, tasks, workers=workers, progress=progress, desc="models"))
    tables: dict[str, dict] = {}
    mug_meta = read_mug_meta(out_dir / MUG_META) if (out_dir / MUG_META).is_file() and not redo else {}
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
        write_pickle(out_dir / pickle_name, dict(sorted(table.items())))
    write_pickle(out_dir / MUG_META, {k: [np.asarray(v[0]), float(v[1])] for k, v in mug_meta.items()})
    return dropped


# ------------------------------------------------------------------------------------------ frames


def derive_handle_visibility(
    coords_centred: np.ndarray, mug_points_nocs: np.ndarray, config: PrepareConfig
) -> int:
    """1 when at least ``handle_min_pixels`` observed NOCS points lie beyond the mug body in +x.

    ``coords_centred`` (n, 3) observed coordinates in the original (un-shifted) NOCS frame;
    ``mug_points_nocs`` (M, 3) model points in that frame. The body is the cylinder whose
    diameter is the z extent, starting at the minimal x.
    """
    diameter = mug_points_nocs[:, 2].max() - mug_points_nocs[:, 2].min()
    body_max_x = mug_points_nocs[:, 0].min() + diameter
    beyond = coords_centred[:, 0] > body_max_x + config.handle_margin
    return int(beyond.sum() >= config.handle_min_pixels)


@dataclass
class FrameContext:
    root: Path
    config: PrepareConfig
    intrinsics: dict
    models: dict  # (source, split) → {name: points}
    mug_meta: dict
    gt_dirs: dict  # (source, split) → list of folders holding GT pickles
    mug_handle: dict | None
    model_extents: dict = field(default_factory=dict)


_CONTEXT: FrameContext | None = None


def _set_context(context: FrameContext) -> None:
    global _CONTEXT
    _CONTEXT = context


def _gt_candidates(context: FrameContext, source: str, split: str, rel: str) -> list[Path]:
    parts = rel.split("/")
    scene, frame = parts[-2], parts[-1]
    subset = "val" if source == "CAMERA" else "real_test"
    names = [
        f"results_{'val' if source == 'CAMERA' else 'test'}_{scene}_{frame}.pkl",
        f"results_{subset}_{scene}_{frame}.pkl",
    ]
    out = []
    for folder in context.gt_dirs.get((source, split), []):
        out.extend(folder / n for n in names if (folder / n).is_file())
    return out


def _original_mug_points(context: FrameContext, key, name: str):
    points = context.models[key].get(name)
    meta = context.mug_meta.get(name)
    if points is None or meta is None:
        return None
    return points / meta[1] - meta[0]


class FrameImages(NamedTuple):
    """Everything ``_label_frame`` reads of one frame."""

    meta: list[MetaEntry]
    mask: np.ndarray  # (H, W) uint8 instance ids
    depth: np.ndarray  # (H, W) uint16 mm
    coord: np.ndarray  # (H, W, 3) uint8 NOCS map as stored


class Candidate(NamedTuple):
    """An instance that passed the filters, before its pose is fitted."""

    entry: MetaEntry
    pixels: np.ndarray  # (H, W) bool, its mask
    with_depth: np.ndarray  # (H, W) bool, its mask where depth > 0
    box: np.ndarray  # (4,) y1 x1 y2 x2
    count: int  # pixels with depth


class FittedPose(NamedTuple):
    """A pose in the original (not re-centred) NOCS frame, and the GT handle visibility if known."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray
    handle_reference: int | None


def _process_frame(task):
    source, split, rel = task
    context = _CONTEXT
    prefix = context.root / source / rel
    record = {
        "source": source,
        "split": split,
        "frame": rel,
        "kept": False,
        "reason": None,
        "instances_dropped": [],
        "handle_checks": [],
    }
    inputs = _input_files(context, source, split, rel)
    try:
        record.update(_label_frame(context, source, split, rel, prefix, record))
    except (ValueError, FileNotFoundError) as error:
        record["reason"] = str(error)
    record["files"] = {**inputs, **(_stamps(context.root, [label_path(context.root, source, rel)])
                                    if record["kept"] else {})}
    return record


def _read_frame(prefix: Path) -> FrameImages:
    images = FrameImages(
        meta=read_meta(f"{prefix}{META}"),
        mask=read_mask(f"{prefix}{MASK}"),
        depth=load_depth(f"{prefix}{DEPTH}"),
        coord=read_coord_raw(f"{prefix}{COORD}"),  # converted per instance pixel, not per image
    )
    if not (images.mask.shape == images.depth.shape == images.coord.shape[:2]):
        raise ValueError(
            f"{prefix}: mask {images.mask.shape}, depth {images.depth.shape} and coord "
            f"{images.coord.shape[:2]} differ"
        )
    return images


def _select_instances(context: FrameContext, key, prefix, images: FrameImages, dropped: list) -> list[Candidate]:
    """The listed instances with a NOCS class, a known model, a sane box and enough depth pixels;
    the others are appended to ``dropped`` with the reason. A box beyond the size limits fails the frame."""
    config = context.config
    present = set(np.unique(images.mask).tolist()) - {BACKGROUND_ID}
    for unknown in sorted(present - {e.instance_id for e in images.meta}):
        dropped.append({"instance_id": int(unknown), "reason": "mask id not in meta.txt"})
    candidates = []
    for entry in images.meta:
        if entry.class_id == 0:
            continue  # background / distractor object, not a NOCS category
        drop = None
        if not 1 <= entry.class_id <= NUM_CATEGORIES:
            drop = f"class id {entry.class_id} outside 1..{NUM_CATEGORIES}"
        elif entry.instance_id not in present:
            drop = "listed in meta.txt but absent from the mask"
        elif entry.model_name == BROKEN_CAMERA_MUG:
            drop = "improper CAMERA mug model (skipped as in SPD)"
        elif entry.model_name not in context.models[key]:
            drop = f"model {entry.model_name!r} not in obj_models/{MODEL_PICKLES[key]}"
        if drop is None:
            pixels = images.mask == entry.instance_id
            box = bbox_from_mask(pixels)
            if box[3] - box[1] > config.max_box_width or box[2] - box[0] > config.max_box_height:
                raise ValueError(
                    f"{prefix}{MASK}: instance {entry.instance_id} box {box.tolist()} exceeds "
                    f"{config.max_box_width}x{config.max_box_height} (rendering error)"
                )
            with_depth = pixels & (images.depth > 0)
            count = int(with_depth.sum())
            if count < config.min_depth_pixels:
                drop = f"{count} pixels with depth (< {config.min_depth_pixels})"
        if drop is not None:
            dropped.append({"instance_id": entry.instance_id, "reason": drop})
            continue
        candidates.append(Candidate(entry, pixels, with_depth, box, count))
    if not candidates:
        reasons = "; ".join(f"{d['instance_id']}: {d['reason']}" for d in dropped)
        raise ValueError(f"{prefix}: no instance left" + (f" ({reasons})" if reasons else ""))
    return candidates


def _fit_pose(context: FrameContext, key, prefix, images: FrameImages, candidate: Candidate, coords, gt,
              used_gt: set, rng) -> FittedPose:
    """GT matching for the test splits, RANSAC similarity for CAMERA train, PnP for Real train."""
    v, u, nocs = coords
    K = context.intrinsics[key[0]]
    if gt is not None:
        return FittedPose(*_match_gt(gt, candidate.entry, candidate.box, nocs, u, v, K, used_gt, context.config,
                                     prefix))
    if key[0] == "CAMERA":
        s, R, T = _fit_similarity(nocs, images.depth, candidate.with_depth, K, rng, context.config, prefix,
                                  candidate.entry)
    else:
        s, R, T = _fit_pnp(context, nocs, u, v, K, candidate.entry.model_name, prefix, candidate.entry,
                           images.depth, candidate.with_depth)
    return FittedPose(s, R, T, None)


def _mug_handle(context: FrameContext, key, rel, candidate: Candidate, coords, fitted: FittedPose,
                checks: list) -> int:
    """A mug's handle visibility: the test splits keep NOCS's own (what the benchmark scores with),
    the train splits derive it from the observed coordinates; a known reference joins ``checks``."""
    v, u, nocs = coords
    name = candidate.entry.model_name
    original = _original_mug_points(context, key, name)
    observed = candidate.with_depth[v, u]  # only pixels the sensor saw count as an observed handle
    derived = derive_handle_visibility(nocs[observed], original, context.config) if original is not None else 1
    reference, reference_name = fitted.handle_reference, "gt pickle"
    if reference is None and context.mug_handle is not None and key == ("Real", "train"):
        scene, frame = rel.split("/")[-2:]
        reference, reference_name = mug_handle_lookup(context.mug_handle, scene, frame), "mug_handle.pkl"
    if reference is not None:
        checks.append({"instance_id": candidate.entry.instance_id, "derived": derived,
                       "reference": int(reference), "source": reference_name})
    return int(reference) if fitted.handle_reference is not None else derived


def _instance_coords(key, candidate: Candidate, coord: np.ndarray):
    """(v, u, centred NOCS (n, 3)) of the pixels a pose is fitted to: CAMERA train fits a similarity
    to back-projected depth, so only pixels with depth; the others use the whole mask."""
    pixels = candidate.with_depth if key == ("CAMERA", "train") else candidate.pixels
    v, u = np.nonzero(pixels)
    return v, u, coord_values(coord[v, u]) - 0.5


def _label_frame(context: FrameContext, source, split, rel, prefix, record) -> dict:
    key = (source, split)
    images = _read_frame(prefix)
    candidates = _select_instances(context, key, prefix, images, record["instances_dropped"])
    rng = np.random.default_rng(frame_seed(context.config.seed, f"{source}/{rel}"))
    test_split = split in ("val", "test")
    gt = _read_gt(context, source, split, rel) if test_split else None
    used_gt, rows = set(), []
    for candidate in candidates:
        entry = candidate.entry
        coords = _instance_coords(key, candidate, images.coord)
        try:
            fitted = _fit_pose(context, key, prefix, images, candidate, coords, gt, used_gt, rng)
        except ValueError as error:
            record["instances_dropped"].append({"instance_id": entry.instance_id, "reason": str(error)})
            continue
        scale, translation, handle = fitted.scale, fitted.translation, 1
        if from_nocs_class_id(entry.class_id) == MUG_ID:
            handle = _mug_handle(context, key, rel, candidate, coords, fitted, record["handle_checks"])
            shift, mug_scale = context.mug_meta[entry.model_name]
            scale, translation = recentre_mug_pose(scale, fitted.rotation, translation, shift, mug_scale)
        points = context.models[key][entry.model_name]
        rows.append(TruthRow(entry.class_id, entry.instance_id, entry.model_name, candidate.box, scale,
                             fitted.rotation, translation, handle, candidate.count, 2 * np.abs(points).max(axis=0)))
    if not rows:
        raise ValueError(f"{prefix}: no instance left after pose fitting")
    write_label(label_path(context.root, source, rel), rows, test_split)
    return {"kept": True}


def _fit_similarity(nocs, depth, with_depth, K, rng, config, prefix, entry):
    v, u = np.nonzero(with_depth)
    target = backproject(depth.astype(np.float64) / 1000.0, K, with_depth).astype(np.float64)
    result = ransac_similarity(nocs.astype(np.float64), target, rng, iterations=config.ransac_iterations)
    if result is None:
        raise ValueError(f"{prefix}: instance {entry.instance_id}: RANSAC found no consistent similarity")
    s, R, T, _ = result
    return s, R, T


def _fit_pnp(context, nocs, u, v, K, name, prefix, entry, depth, with_depth):
    """SPD's Real-train label: PnP of the coordinate map (scale = ‖model extents‖), then a robust
    refinement that adds the depth of the pixels that have it (the 8-bit map alone leaves a few
    millimetres of slack along the viewing ray)."""
    extents = context.model_extents.get(name)
    if extents is None:
        raise ValueError(f"{prefix}: instance {entry.instance_id}: no extents file for model {name!r}")
    scale = float(np.linalg.norm(extents))
    X = nocs.astype(np.float64) * scale
    R, T = solve_pnp(X, np.stack([u, v], 1).astype(np.float64), K.as_matrix())
    if context.config.refine_with_depth:
        seen = with_depth[v, u]
        if seen.sum() >= 6:
            keep = np.flatnonzero(seen)
            if len(keep) > 1500:
                keep = keep[np.linspace(0, len(keep) - 1, 1500).astype(np.int64)]
            norm = np.stack([(u[keep] - K.cx) / K.fx, (v[keep] - K.cy) / K.fy], 1)
            z = depth[v[keep], u[keep]].astype(np.float64) / 1000.0
            R, T, _ = refine_pose(X[keep], norm, R, T, depth=z, focal=K.fx)
    return scale, R, T


def _read_gt(context, source, split, rel):
    paths = _gt_candidates(context, source, split, rel)
    if not paths:
        folders = ", ".join(str(p) for p in context.gt_dirs.get((source, split), [])) or "none found"
        raise FileNotFoundError(f"no NOCS GT pickle for {source}/{rel} (searched: {folders})")
    merged: dict = {}
    for path in paths:
        data = read_gt_pickle(path)
        n = len(data["gt_RTs"])
        if merged and n != len(merged["gt_RTs"]):
            continue
        for k, value in data.items():
            if k.startswith("gt_") and k not in merged:
                merged[k] = value
        merged.setdefault("_path", str(path))
    return merged


def _match_gt(gt, entry, box, nocs, u, v, K, used, config, prefix):
    """SPD matching (same class, 2D box L1 ≤ 5 px) when the GT pickle has classes and boxes, else the
    GT pose that reprojects the instance's NOCS map onto its pixels."""
    rts = gt["gt_RTs"]
    candidates = [j for j in range(len(rts)) if j not in used]
    if "gt_class_ids" in gt:
        candidates = [j for j in candidates if int(gt["gt_class_ids"][j]) == entry.class_id]
    match = None
    if "gt_bboxes" in gt:
        for j in candidates:
            if np.abs(np.asarray(gt["gt_bboxes"][j]) - box).sum() <= config.bbox_match_px:
                match = j
                break
    else:
        best = np.inf
        Km = K.as_matrix()
        for j in candidates:
            cam = nocs @ rts[j][:3, :3].T + rts[j][:3, 3]
            if (cam[:, 2] <= 0).any():
                continue
            proj = cam @ Km.T
            error = np.median(np.hypot(proj[:, 0] / proj[:, 2] - u, proj[:, 1] / proj[:, 2] - v))
            if error < best and error < 3.0:
                best, match = error, j
    if match is None:
        raise ValueError(f"{gt['_path']}: no GT pose matches instance {entry.instance_id} of {prefix}")
    used.add(match)
    sRT = rts[match]
    s = float(np.cbrt(np.linalg.det(sRT[:3, :3])))
    R = sRT[:3, :3] / s
    hv = int(gt["gt_handle_visibility"][match]) if "gt_handle_visibility" in gt else None
    return s, R, sRT[:3, 3].copy(), hv


# ------------------------------------------------------------------------------------------ driver


def _frames_on_disk(root: Path, source: str, split: str) -> list[str]:
    base = root / source / split
    if not base.is_dir():
        return []
    prefixes = set()
    for folder in base.iterdir():
        if folder.is_dir():
            for p in folder.iterdir():
                for suffix in (META, COLOR):
                    if p.name.endswith(suffix):
                        prefixes.add(f"{split}/{folder.name}/{p.name[: -len(suffix)]}")
    return sorted(prefixes, key=_natural)


def _read_extents(root: Path) -> dict:
    out = {}
    for subset in ("real_train", "real_test"):
        for txt in (root / "obj_models" / subset).glob("*.txt"):
            try:
                out[txt.stem] = np.loadtxt(txt).reshape(3)
            except ValueError:
                log.warning("%s: cannot read model extents", txt)
    return out


def _gt_dirs(root: Path) -> dict:
    found = {}
    for key, subsets in ((("CAMERA", "val"), ("val",)), (("Real", "test"), ("real_test",))):
        dirs = []
        for base in (
            root / "results" / "nocs_results",
            root.parent / "results" / "nocs_results",
            root / "gts",
        ):
            for subset in subsets:
                if (base / subset).is_dir():
                    dirs.append(base / subset)
        found[key] = dirs
    return found


def _is_preprocessed(root: Path) -> bool:
    if (root / STATE_DIR).is_dir():
        return False
    present = [(s, sp) for s, sp in SPLITS if (root / s / sp).is_dir()]
    if not present:
        return False
    for source, split in present:
        if not (root / source / LIST_FILES[(source, split)]).is_file():
            return False
        if not (root / "obj_models" / MODEL_PICKLES[(source, split)]).is_file():
            return False
        if any((root / source / split).glob("*/*_coord.png")):
            return False
    return True


def validate(root: Path, progress: bool = True) -> dict:
    """Check an already-preprocessed tree: lists, labels (keys, shapes), model names, image files."""
    problems = []
    counts = {}
    for source, split in SPLITS:
        if not (root / source / split).is_dir():
            continue
        list_path = root / source / LIST_FILES[(source, split)]
        try:
            frames = read_list(list_path)
            models = read_model_points(root / "obj_models" / MODEL_PICKLES[(source, split)])
        except (ValueError, FileNotFoundError) as error:
            problems.append({"file": str(list_path), "reason": str(error)})
            continue
        counts[f"{source}/{split}"] = len(frames)
        from tqdm import tqdm

        for rel in tqdm(frames, desc=f"validate {source}/{split}", disable=not progress):
            prefix = root / source / rel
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
                if split in ("val", "test") and not {"poses", "size"} <= set(label):
                    raise ValueError(f"{prefix}{LABEL}: test label lacks poses/size")
            except (ValueError, FileNotFoundError) as error:
                problems.append({"file": str(prefix), "reason": str(error)})
    return {"mode": "validate", "frames_listed": counts, "problems": problems}


def _journal_path(root: Path, shard: tuple[int, int]) -> Path:
    return root / STATE_DIR / f"shard-{shard[0]}-of-{shard[1]}.jsonl"


def _read_journal(path: Path) -> dict:
    done = {}
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut by an interrupted run; that frame is redone
            done[(record["source"], record["frame"])] = record
    return done


def _stamps(root: Path, paths) -> dict:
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


def _input_files(context: FrameContext, source: str, split: str, rel: str) -> dict:
    """Stamps of everything a frame's label is made from: its images and meta, and its GT pickles."""
    paths = [frame_file(context.root, source, rel, suffix) for suffix in FRAME_INPUTS]
    if split in ("val", "test"):
        paths += _gt_candidates(context, source, split, rel)
    return _stamps(context.root, paths)


def stale_reason(root: Path, record: dict) -> str | None:
    """Why a journal record no longer describes the files on disk, or None when it still does.

    Cheap: one ``stat`` per recorded file (inputs and label: size and mtime must match the journal),
    and for a kept frame the label must load. A record from before the journal kept stamps is stale.
    """
    files = record.get("files")
    if files is None:
        return "the journal has no file stamps for it (written by an older hspose)"
    current = _stamps(root, [root / name for name in files])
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


def _frames_to_do(root: Path, tasks: list, done: dict) -> tuple[list, list]:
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
    if not any((root / s).is_dir() for s in ("CAMERA", "Real")):
        raise FileNotFoundError(f"{root} holds neither CAMERA/ nor Real/: not a NOCS root")
    if merge:
        return _merge(root, config)
    if _is_preprocessed(root):
        manifest = validate(root, progress)
        atomic_write_json(root / "prepare_validation.json", manifest, indent=1)
        return manifest
    dropped_models = prepare_models(root, workers=workers, config=config, progress=progress, redo=redo)
    context = _frame_context(root, config, intrinsics)
    all_frames = {key: _frames_on_disk(root, *key) for key in context.models}
    tasks = [(s, sp, rel) for (s, sp), frames in all_frames.items() for rel in frames][index::count]
    journal_path = _journal_path(root, shard)
    journal_path.parent.mkdir(exist_ok=True)
    done = {} if redo else _read_journal(journal_path)
    todo, redone = _frames_to_do(root, tasks, done)
    log.info(
        "prepare: %d frames in shard %d/%d, %d already done", len(tasks), index, count, len(tasks) - len(todo)
    )
    # The journal is the one file appended to rather than replaced: one JSON line per finished frame,
    # flushed at once; a line cut by a kill is ignored on reading, so that frame is simply redone.
    with open(journal_path, "w" if redo else "a") as journal:
        for result in parallel_map(_process_frame, todo, workers=workers, progress=progress, desc="frames",
                                   unit="frame", initializer=_set_context, initargs=(context,),
                                   chunksize=max(1, min(8, len(todo) // (4 * max(1, workers))))):
            journal.write(json.dumps(result) + "\n")
            journal.flush()
            done[(result["source"], result["frame"])] = result
    manifest_extra = {"models_dropped": dropped_models, "frames_redone": redone}
    if count == 1:
        return _finish(root, [done[(t[0], t[2])] for t in tasks if (t[0], t[2]) in done], all_frames, manifest_extra)
    atomic_write_json(root / STATE_DIR / f"models-{index}-of-{count}.json", manifest_extra)
    return {"mode": "shard", "shard": f"{index}/{count}", "frames": len(tasks)}


def _frame_context(root: Path, config: PrepareConfig, intrinsics: dict | None) -> FrameContext:
    """What every frame task needs, read once: model points of the splits present, mug meta, GT folders."""
    models = {}
    for key in SPLITS:
        if (root / key[0] / key[1]).is_dir():
            path = root / "obj_models" / MODEL_PICKLES[key]
            models[key] = read_model_points(path) if path.is_file() else {}
    mug_meta_path, handle_path = root / "obj_models" / MUG_META, mug_handle_path(root)
    return FrameContext(
        root=root,
        config=config,
        intrinsics=intrinsics or {s: intrinsics_for(root, s) for s in ("Real", "CAMERA")},
        models=models,
        mug_meta=read_mug_meta(mug_meta_path) if mug_meta_path.is_file() else {},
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
        write_list(root / source / f"{split}_list_all.txt", frames)
        results = {r["frame"]: r for r in by_key.get(key, [])}
        kept = [f for f in frames if results.get(f, {}).get("kept")]
        write_list(root / source / LIST_FILES[key], kept)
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
    atomic_write_json(root / MANIFEST, manifest, indent=1, default=str)
    return manifest


def _merge(root: Path, config: PrepareConfig) -> dict:
    journals = sorted((root / STATE_DIR).glob("shard-*-of-*.jsonl"))
    if not journals:
        raise FileNotFoundError(f"no shard journals under {root / STATE_DIR} to merge")
    records = {}
    for path in journals:
        records.update(_read_journal(path))
    extra = {"models_dropped": [], "frames_redone": []}
    for path in sorted((root / STATE_DIR).glob("models-*-of-*.json")):
        for key in extra:
            extra[key].extend(read_json(path).get(key, []))
    all_frames = {key: _frames_on_disk(root, *key) for key in SPLITS if (root / key[0] / key[1]).is_dir()}
    return _finish(root, list(records.values()), all_frames, extra)


def read_json(path: Path) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: corrupt JSON ({error})") from None
