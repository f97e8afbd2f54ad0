"""``prepare``'s frame stage: one raw NOCS frame → its ``_label.pkl`` (docs/design.md §11).

The steps of :func:`process_frame`, one function each: read the images and meta, select the
instances (class, model, box, depth pixels), fit each pose (:mod:`hspose.prepare.poses`),
derive a mug's handle visibility, re-centre mugs (:func:`hspose.geometry.recentre_mug_pose`) and
write the label (:func:`hspose.data.nocs.write_label`). Every frame's randomness comes from
:func:`frame_seed`, so the labels do not depend on sharding, workers or order.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from hspose.categories import MUG_ID, NUM_CATEGORIES, from_nocs_class_id
from hspose.data.images import load_depth
from hspose.data.nocs import (
    BACKGROUND_ID,
    MetaEntry,
    TruthRow,
    coord_values,
    mug_handle_lookup,
    read_coord_raw,
    read_gt_pickle,
    read_mask,
    read_meta,
    write_label,
)
from hspose.geometry.image_boxes import bbox_from_mask
from hspose.geometry.mug import recentre_mug_pose
from hspose.nocs_layout import (
    COORD,
    DEPTH,
    MASK,
    META,
    MODEL_PICKLES,
    TEST_SPLITS,
    frame_file,
    frame_prefix,
    gt_pickle_names,
    label_path,
)
from hspose.prepare.journal import stamps
from hspose.prepare.poses import fit_pnp, fit_similarity, match_gt

__all__ = ["PrepareConfig", "FrameContext", "frame_seed", "derive_handle_visibility", "process_frame",
           "set_context", "input_files", "FRAME_INPUTS"]

BROKEN_CAMERA_MUG = "b9be7cfe653740eb7633a2dd89cec754"  # skipped by SPD (improper model)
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


def set_context(context: FrameContext) -> None:
    global _CONTEXT
    _CONTEXT = context


def gt_candidates(context: FrameContext, source: str, split: str, rel: str) -> list[Path]:
    """The NOCS GT pickles of test frame ``rel`` in the context's GT folders: SPD's ``nocs_results``
    name them ``results_<split>_…``, NOCS's ``gts`` ``results_<subset>_…`` (one name for CAMERA val)."""
    names = gt_pickle_names(source, split, rel)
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


def process_frame(task):
    source, split, rel = task
    context = _CONTEXT
    prefix = frame_prefix(context.root, source, rel)
    record = {
        "source": source,
        "split": split,
        "frame": rel,
        "kept": False,
        "reason": None,
        "instances_dropped": [],
        "handle_checks": [],
    }
    # The GT pickles are found once: the label is made from them and the journal stamps them.
    gt_paths = gt_candidates(context, source, split, rel) if split in TEST_SPLITS else None
    inputs = input_files(context, source, rel, gt_paths)
    try:
        record.update(_label_frame(context, source, split, rel, prefix, record, gt_paths))
    except (ValueError, FileNotFoundError) as error:
        record["reason"] = str(error)
    record["files"] = {**inputs, **(stamps(context.root, [label_path(context.root, source, rel)])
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
    K, entry, config = context.intrinsics[key[0]], candidate.entry, context.config
    if gt is not None:
        return FittedPose(*match_gt(gt, entry, candidate.box, nocs, u, v, K, used_gt, config, prefix))
    if key[0] == "CAMERA":
        s, R, T = fit_similarity(nocs, images.depth, candidate.with_depth, K, rng, config, prefix, entry)
    else:
        extents = context.model_extents.get(entry.model_name)
        s, R, T = fit_pnp(extents, config.refine_with_depth, nocs, u, v, K, entry.model_name, prefix, entry,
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


def _label_frame(context: FrameContext, source, split, rel, prefix, record, gt_paths: list[Path] | None) -> dict:
    """Write the frame's label; ``gt_paths`` are its GT pickles (a test split) or None (a train split)."""
    key = (source, split)
    images = _read_frame(prefix)
    candidates = _select_instances(context, key, prefix, images, record["instances_dropped"])
    rng = np.random.default_rng(frame_seed(context.config.seed, f"{source}/{rel}"))
    gt = read_gt(context, source, split, rel, gt_paths) if gt_paths is not None else None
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
    write_label(label_path(context.root, source, rel), rows, gt_paths is not None)
    return {"kept": True}


def read_gt(context, source, split, rel, paths: list[Path]):
    """The GT pickles ``paths`` of one frame merged: the first file to give a ``gt_*`` key wins, a
    file with another instance count than the first is skipped."""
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


def input_files(context: FrameContext, source: str, rel: str, gt_paths: list[Path] | None) -> dict:
    """Stamps of everything a frame's label is made from: its images and meta, and its GT pickles."""
    paths = [frame_file(context.root, source, rel, suffix) for suffix in FRAME_INPUTS]
    return stamps(context.root, paths + (gt_paths or []))
