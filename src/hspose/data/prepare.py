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
import multiprocessing
import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hspose.data.camera import backproject, intrinsics_for, load_depth
from hspose.data.datasets import LIST_FILES, MODEL_PICKLES
from hspose.data.geometry import (
    farthest_point_sampling,
    load_obj,
    ransac_similarity,
    refine_pose,
    sample_surface,
    solve_pnp,
)
from hspose.data.nocs import (
    BACKGROUND_ID,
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
    write_list,
    write_pickle,
)
from hspose.data.preprocess import bbox_from_mask

__all__ = ["prepare", "prepare_models", "derive_handle_visibility", "PrepareConfig", "SPLITS", "frame_seed"]

log = logging.getLogger(__name__)

SPLITS = (("CAMERA", "train"), ("CAMERA", "val"), ("Real", "train"), ("Real", "test"))
MUG_CLASS_ID = 6
MUG_SYNSET = "03797390"
BROKEN_CAMERA_MUG = "b9be7cfe653740eb7633a2dd89cec754"  # skipped by SPD (improper model)
STATE_DIR = ".hspose_prepare"
MANIFEST = "prepare_manifest.json"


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
        if is_mug:
            # Origin onto the body's symmetry axis (handle along +x), then unit diagonal of 2·max|p|.
            # Computed from the mesh vertices (the exact tight box) rather than from the 1024 samples,
            # which under-reach the handle by about 1 %.
            used = vertices[np.unique(faces)]
            shift = np.array([(used[:, 2].min() - used[:, 2].max()) / 2 - used[:, 0].min(), 0.0, 0.0])
            scale = 1.0 / np.linalg.norm(2 * np.abs(used + shift).max(axis=0))
            points = (points + shift) * scale
            meta = [shift, float(scale)]
        return pickle_name, name, points, meta, None
    except (ValueError, FileNotFoundError) as error:
        return pickle_name, name, None, None, str(error)


def prepare_models(root, *, workers: int = 1, config: PrepareConfig | None = None, progress: bool = True):
    """Write ``obj_models/{camera_train,camera_val,real_train,real_test}.pkl`` and ``mug_meta.pkl``.

    Pickles that exist are kept (resume). Returns the list of dropped models (name, reason)."""
    root, config = Path(root), config or PrepareConfig()
    out_dir = root / "obj_models"
    sources = [s for s in _model_sources(root) if not (out_dir / s[0]).is_file()]
    if not sources:
        return []
    results = _map(_model_task, [(*s, config) for s in sources], workers, progress, "models")
    tables: dict[str, dict] = {}
    mug_meta = read_mug_meta(out_dir / "mug_meta.pkl") if (out_dir / "mug_meta.pkl").is_file() else {}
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
    write_pickle(out_dir / "mug_meta.pkl", {k: [np.asarray(v[0]), float(v[1])] for k, v in mug_meta.items()})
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
    try:
        record.update(_label_frame(context, source, split, rel, prefix, record))
    except (ValueError, FileNotFoundError) as error:
        record["reason"] = str(error)
    return record


def _label_frame(context: FrameContext, source, split, rel, prefix, record) -> dict:
    config = context.config
    key = (source, split)
    meta = read_meta(f"{prefix}_meta.txt")
    mask = read_mask(f"{prefix}_mask.png")
    depth = load_depth(f"{prefix}_depth.png")
    coord = read_coord_raw(f"{prefix}_coord.png")  # converted per instance pixel, not per image
    if not (mask.shape == depth.shape == coord.shape[:2]):
        raise ValueError(
            f"{prefix}: mask {mask.shape}, depth {depth.shape} and coord {coord.shape[:2]} differ"
        )
    K = context.intrinsics[source]
    present = set(np.unique(mask).tolist()) - {BACKGROUND_ID}
    listed = {e.instance_id for e in meta}
    for unknown in sorted(present - listed):
        record["instances_dropped"].append({"instance_id": int(unknown), "reason": "mask id not in meta.txt"})
    instances = []
    for entry in meta:
        drop = None
        if entry.class_id == 0:
            continue  # background / distractor object, not a NOCS category
        if not 1 <= entry.class_id <= 6:
            drop = f"class id {entry.class_id} outside 1..6"
        elif entry.instance_id not in present:
            drop = "listed in meta.txt but absent from the mask"
        elif entry.model_name == BROKEN_CAMERA_MUG:
            drop = "improper CAMERA mug model (skipped as in SPD)"
        elif entry.model_name not in context.models[key]:
            drop = f"model {entry.model_name!r} not in obj_models/{MODEL_PICKLES[key]}"
        if drop is None:
            inst_mask = mask == entry.instance_id
            box = bbox_from_mask(inst_mask)
            if box[3] - box[1] > config.max_box_width or box[2] - box[0] > config.max_box_height:
                raise ValueError(
                    f"{prefix}_mask.png: instance {entry.instance_id} box {box.tolist()} exceeds "
                    f"{config.max_box_width}x{config.max_box_height} (rendering error)"
                )
            with_depth = inst_mask & (depth > 0)
            count = int(with_depth.sum())
            if count < config.min_depth_pixels:
                drop = f"{count} pixels with depth (< {config.min_depth_pixels})"
        if drop is not None:
            record["instances_dropped"].append({"instance_id": entry.instance_id, "reason": drop})
            continue
        instances.append((entry, inst_mask, with_depth, box, count))
    if not instances:
        raise ValueError(
            f"{prefix}: no instance left"
            + (
                " ("
                + "; ".join(f"{d['instance_id']}: {d['reason']}" for d in record["instances_dropped"])
                + ")"
                if record["instances_dropped"]
                else ""
            )
        )
    rng = np.random.default_rng(frame_seed(config.seed, f"{source}/{rel}"))
    gt = None
    if split in ("val", "test"):
        gt = _read_gt(context, source, split, rel)
    labels = {
        k: []
        for k in (
            "class_ids",
            "bboxes",
            "scales",
            "rotations",
            "translations",
            "instance_ids",
            "model_list",
            "handle_visibility",
            "depth_pixels",
            "size",
            "poses",
        )
    }
    used_gt = set()
    for entry, inst_mask, with_depth, box, count in instances:
        name = entry.model_name
        if split in ("val", "test"):
            pixels = inst_mask
        else:
            pixels = with_depth if split == "train" and source == "CAMERA" else inst_mask
        v, u = np.nonzero(pixels)
        nocs = coord_values(coord[v, u]) - 0.5
        try:
            if gt is not None:
                s, R, T, hv_ref = _match_gt(gt, entry, box, nocs, u, v, K, used_gt, config, prefix)
            elif source == "CAMERA":
                s, R, T = _fit_similarity(nocs, depth, with_depth, K, rng, config, prefix, entry)
                hv_ref = None
            else:
                s, R, T = _fit_pnp(context, nocs, u, v, K, name, prefix, entry, depth, with_depth)
                hv_ref = None
        except ValueError as error:
            record["instances_dropped"].append({"instance_id": entry.instance_id, "reason": str(error)})
            continue
        handle = 1
        if entry.class_id == MUG_CLASS_ID:
            original = _original_mug_points(context, key, name)
            observed = with_depth[v, u]  # only pixels the sensor saw count as an observed handle
            derived = (
                derive_handle_visibility(nocs[observed], original, config) if original is not None else 1
            )
            reference = hv_ref
            reference_name = "gt pickle"
            if reference is None and context.mug_handle is not None and source == "Real" and split == "train":
                scene, frame = rel.split("/")[-2:]
                reference, reference_name = (
                    mug_handle_lookup(context.mug_handle, scene, frame),
                    "mug_handle.pkl",
                )
            if reference is not None:
                record["handle_checks"].append(
                    {
                        "instance_id": entry.instance_id,
                        "derived": derived,
                        "reference": int(reference),
                        "source": reference_name,
                    }
                )
            # The test splits keep NOCS's own visibility (what the benchmark scores with).
            handle = int(reference) if (hv_ref is not None) else derived
            shift, mug_scale = context.mug_meta[name]
            T = T - s * R @ shift
            s = s / mug_scale
        points = context.models[key][name]
        labels["class_ids"].append(entry.class_id)
        labels["bboxes"].append(box)
        labels["scales"].append(s)
        labels["rotations"].append(R)
        labels["translations"].append(T)
        labels["instance_ids"].append(entry.instance_id)
        labels["model_list"].append(name)
        labels["handle_visibility"].append(handle)
        labels["depth_pixels"].append(count)
        labels["size"].append(2 * np.abs(points).max(axis=0))
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = s * R, T
        labels["poses"].append(pose)
    if not labels["class_ids"]:
        raise ValueError(f"{prefix}: no instance left after pose fitting")
    n = len(labels["class_ids"])
    out = {
        "class_ids": [int(c) for c in labels["class_ids"]],
        "bboxes": np.asarray(labels["bboxes"], dtype=np.int32).reshape(n, 4),
        "scales": np.asarray(labels["scales"], dtype=np.float32),
        "rotations": np.asarray(labels["rotations"], dtype=np.float32),
        "translations": np.asarray(labels["translations"], dtype=np.float32),
        "instance_ids": [int(i) for i in labels["instance_ids"]],
        "model_list": labels["model_list"],
        "handle_visibility": np.asarray(labels["handle_visibility"], dtype=np.int64),
        "depth_pixels": np.asarray(labels["depth_pixels"], dtype=np.int64),
    }
    if split in ("val", "test"):
        out["class_ids"] = np.asarray(out["class_ids"], dtype=np.int64)
        out["size"] = np.asarray(labels["size"], dtype=np.float64)
        out["poses"] = np.asarray(labels["poses"], dtype=np.float32)
    write_pickle(f"{prefix}_label.pkl", out)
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


def _map(function, tasks, workers, progress, desc, initializer=None, initargs=()):
    from tqdm import tqdm

    bar = tqdm(total=len(tasks), desc=desc, disable=not progress, unit="item")
    results = []
    try:
        if workers <= 1:
            if initializer:
                initializer(*initargs)
            for task in tasks:
                results.append(function(task))
                bar.update()
        else:
            ctx = multiprocessing.get_context("fork")
            with ctx.Pool(workers, initializer=initializer, initargs=initargs) as pool:
                chunk = max(1, min(16, len(tasks) // (8 * workers)))
                for result in pool.imap_unordered(function, tasks, chunksize=chunk):
                    results.append(result)
                    bar.update()
    finally:
        bar.close()
    return results


def _frames_on_disk(root: Path, source: str, split: str) -> list[str]:
    base = root / source / split
    if not base.is_dir():
        return []
    prefixes = set()
    for folder in base.iterdir():
        if folder.is_dir():
            for p in folder.iterdir():
                for suffix in ("_meta.txt", "_color.png"):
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
                label = read_label(f"{prefix}_label.pkl")
                for suffix in ("_depth.png", "_mask.png"):
                    if not Path(f"{prefix}{suffix}").is_file():
                        raise FileNotFoundError(f"missing {prefix}{suffix}")
                missing = [m for m in label["model_list"] if m not in models]
                if missing:
                    raise ValueError(
                        f"{prefix}_label.pkl: models not in {MODEL_PICKLES[(source, split)]}: {missing}"
                    )
                if split in ("val", "test") and not {"poses", "size"} <= set(label):
                    raise ValueError(f"{prefix}_label.pkl: test label lacks poses/size")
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


def prepare(
    root,
    *,
    workers: int = 1,
    shard: tuple[int, int] = (0, 1),
    merge: bool = False,
    config: PrepareConfig | None = None,
    progress: bool = True,
    intrinsics: dict | None = None,
) -> dict:
    """Prepare (or validate) the tree at ``root``; returns the manifest dict (also written to disk)."""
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
        (root / "prepare_validation.json").write_text(json.dumps(manifest, indent=1))
        return manifest
    dropped_models = prepare_models(root, workers=workers, config=config, progress=progress)
    models, key_present = {}, []
    for key in SPLITS:
        if (root / key[0] / key[1]).is_dir():
            path = root / "obj_models" / MODEL_PICKLES[key]
            models[key] = read_model_points(path) if path.is_file() else {}
            key_present.append(key)
    mug_meta_path = root / "obj_models" / "mug_meta.pkl"
    handle_path = root / "Real" / "train" / "mug_handle.pkl"
    context = FrameContext(
        root=root,
        config=config,
        intrinsics=intrinsics or {s: intrinsics_for(root, s) for s in ("Real", "CAMERA")},
        models=models,
        mug_meta=read_mug_meta(mug_meta_path) if mug_meta_path.is_file() else {},
        gt_dirs=_gt_dirs(root),
        mug_handle=read_mug_handle(handle_path) if handle_path.is_file() else None,
        model_extents=_read_extents(root),
    )
    all_frames = {key: _frames_on_disk(root, *key) for key in key_present}
    tasks = [(s, sp, rel) for (s, sp), frames in all_frames.items() for rel in frames]
    tasks = tasks[index::count]
    journal_path = _journal_path(root, shard)
    journal_path.parent.mkdir(exist_ok=True)
    done = _read_journal(journal_path)
    todo = [
        t
        for t in tasks
        if (t[0], t[2]) not in done
        or (done[(t[0], t[2])]["kept"] and not (root / t[0] / f"{t[2]}_label.pkl").is_file())
    ]
    log.info(
        "prepare: %d frames in shard %d/%d, %d already done", len(tasks), index, count, len(tasks) - len(todo)
    )
    with open(journal_path, "a") as journal:

        def record(result):
            journal.write(json.dumps(result) + "\n")
            journal.flush()
            done[(result["source"], result["frame"])] = result

        _run_frames(todo, workers, progress, context, record)
    manifest_extra = {"models_dropped": dropped_models}
    if count == 1:
        return _finish(
            root, [done[(t[0], t[2])] for t in tasks if (t[0], t[2]) in done], all_frames, manifest_extra
        )
    (root / STATE_DIR / f"models-{index}-of-{count}.json").write_text(json.dumps(manifest_extra))
    return {"mode": "shard", "shard": f"{index}/{count}", "frames": len(tasks)}


def _run_frames(tasks, workers, progress, context, record) -> None:
    from tqdm import tqdm

    bar = tqdm(total=len(tasks), desc="frames", disable=not progress, unit="frame")
    try:
        if workers <= 1 or len(tasks) < 2:
            _set_context(context)
            for task in tasks:
                record(_process_frame(task))
                bar.update()
        else:
            ctx = multiprocessing.get_context("fork")
            chunk = max(1, min(8, len(tasks) // (4 * workers)))
            with ctx.Pool(workers, initializer=_set_context, initargs=(context,)) as pool:
                for result in pool.imap_unordered(_process_frame, tasks, chunksize=chunk):
                    record(result)
                    bar.update()
    finally:
        bar.close()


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
    (root / MANIFEST).write_text(json.dumps(manifest, indent=1, default=str))
    return manifest


def _merge(root: Path, config: PrepareConfig) -> dict:
    journals = sorted((root / STATE_DIR).glob("shard-*-of-*.jsonl"))
    if not journals:
        raise FileNotFoundError(f"no shard journals under {root / STATE_DIR} to merge")
    records = {}
    for path in journals:
        records.update(_read_journal(path))
    extra = {"models_dropped": []}
    for path in sorted((root / STATE_DIR).glob("models-*-of-*.json")):
        extra["models_dropped"].extend(read_json(path).get("models_dropped", []))
    all_frames = {key: _frames_on_disk(root, *key) for key in SPLITS if (root / key[0] / key[1]).is_dir()}
    return _finish(root, list(records.values()), all_frames, extra)


def read_json(path: Path) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: corrupt JSON ({error})") from None
