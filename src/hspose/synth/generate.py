"""The dataset driver: instance pools → frames on disk (:mod:`hspose.synth.frame`), models, manifest.

Each frame is a pure function of (seed, split, frame index), so the output does not depend on
the number of workers or on interruptions; a frame is finished once its ``_truth.pkl`` exists
(written last, atomically), which is what resuming checks.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import multiprocessing
import os
import time
from pathlib import Path

import numpy as np

import hspose
from hspose import safe_pickle
from hspose.categories import MUG_ID, from_nocs_class_id
from hspose.fileio import parallel_map

from . import writer
from .frame import FrameMaker, frame_prefix
from .meshes import build_pool
from .options import SynthOptions
from .scene import INTRINSICS

__all__ = ["SynthOptions", "generate_dataset", "FrameMaker", "frame_prefix"]

log = logging.getLogger(__name__)
FORMAT = "hspose-synth/1"


def _init_worker(maker: FrameMaker | None) -> None:
    global _WORKER
    if multiprocessing.parent_process() is not None:  # a pool worker, not the in-process run
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    _WORKER = maker


def _work(task) -> str:
    return _WORKER.write_frame(*task)


def _write_models(out_dir: Path, pools: dict) -> None:
    for split in ("train", "test"):
        folder = out_dir / "obj_models" / f"real_{split}"
        for model in pools[split]:
            obj_path = folder / f"{model.name}.obj"
            if not obj_path.exists():
                writer.write_text(obj_path, writer.obj_text(model.vertices, model.faces))
            # NOCS's <name>.txt: the metric box extents x y z (metres).
            writer.write_text(
                folder / f"{model.name}.txt", " ".join(f"{v:.6f}" for v in model.extents) + "\n"
            )


def _write_mug_handle(out_dir: Path, frames: int, fps: int) -> None:
    """``Real/train/mug_handle.pkl`` in GPV-Pose's layout: per scene, per frame, the mug's 0/1."""
    table: dict = {}
    for index in range(frames):
        prefix, scene, frame = frame_prefix(out_dir, "train", index, fps)
        truth = safe_pickle.load_path(f"{prefix}_truth.pkl")
        vis = [int(v) for c, v in zip(truth["class_ids"], truth["handle_visibility"])
               if from_nocs_class_id(c) == MUG_ID]
        table.setdefault(scene, []).append(float(vis[0]) if vis else 1.0)
    handle = {}
    for scene, values in sorted(table.items()):
        handle[f"scene_{scene}"] = np.arange(len(values), dtype=np.int64)
        handle[f"scene_{scene}_res"] = np.asarray(values, np.float64)
    writer.write_pickle(out_dir / "Real" / "train" / "mug_handle.pkl", handle)


def _versions() -> dict:
    import embreex
    import scipy
    import trimesh

    return {
        "hspose": hspose.__version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "trimesh": trimesh.__version__,
        "embreex": getattr(embreex, "__version__", "unknown"),
    }


_POOL_CACHE: dict = {}


def _pools(seed: int, train: int, test: int, distractors: int) -> dict:
    """Instance pools, built once per process and arguments (meshes are never made per frame)."""
    key = (seed, train, test, distractors)
    if key not in _POOL_CACHE:
        _POOL_CACHE.clear()
        _POOL_CACHE[key] = {
            "train": build_pool("train", train, seed),
            "test": build_pool("test", test, seed),
            "distractor": build_pool("distractor", 0, seed, distractors=distractors),
        }
    return _POOL_CACHE[key]


def _synth_options(options: dict) -> SynthOptions:
    """:class:`SynthOptions` from keyword options (lists allowed for the ranges), checked."""
    known = {f.name for f in dataclasses.fields(SynthOptions)}
    unknown = sorted(set(options) - known)
    if unknown:
        raise ValueError(f"unknown synth option(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    options = dict(options)
    for key in ("distance", "elevation_deg"):
        if key in options:
            options[key] = tuple(float(v) for v in options[key])
    opts = SynthOptions(**options)
    opts.validate()
    return opts


def _check_settings(manifest_path: Path, recorded: dict) -> None:
    """Refuse to resume into a folder written with another seed, camera or options."""
    if not manifest_path.exists():
        return
    try:
        previous = json.loads(manifest_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{manifest_path}: corrupt manifest ({error}); use a fresh --out") from None
    old = {k: previous.get(k) for k in recorded}
    if json.loads(json.dumps(old)) != json.loads(json.dumps(recorded)):
        raise ValueError(f"{manifest_path} was written with other settings ({old}); use a fresh --out")


def _manifest(recorded: dict, intr, opts: SynthOptions, pools: dict, frames: tuple[int, int], status: dict,
              seconds: float, workers: int) -> dict:
    train_frames, test_frames = frames
    fps = opts.frames_per_scene
    return {
        "format": FORMAT,
        **recorded,
        "camera_intrinsics": intr.as_dict(),
        "counts": {
            "train_frames": train_frames,
            "test_frames": test_frames,
            "train_scenes": -(-train_frames // fps),
            "test_scenes": -(-test_frames // fps),
            "train_instances": len(pools["train"]),
            "test_instances": len(pools["test"]),
            "distractor_models": len(pools["distractor"]),
            "frames_written": status["written"],
            "frames_skipped": status["skipped"],
        },
        "versions": _versions(),
        "timing": {
            "seconds": round(seconds, 3),
            "workers": int(workers),
            "frames_per_second": round(status["written"] / seconds, 3) if status["written"] else None,
        },
    }


def generate_dataset(
    out_dir,
    train_frames: int,
    test_frames: int,
    seed: int,
    workers: int = 2,
    intrinsics: str = "real",
    progress: bool = False,
    **options,
) -> dict:
    """Write a synthetic REAL275-format dataset under ``out_dir`` and return its manifest.

    ``intrinsics`` is ``"real"`` (REAL275) or ``"camera"`` (CAMERA25); ``options`` are the fields
    of :class:`SynthOptions`. Re-running with the same arguments resumes: finished frames are
    skipped. ``workers`` <= 1 runs in this process.
    """
    if intrinsics not in INTRINSICS:
        raise ValueError(f"intrinsics must be one of {sorted(INTRINSICS)}, got {intrinsics!r}")
    if train_frames < 0 or test_frames < 0:
        raise ValueError(f"frame counts must be >= 0, got train={train_frames}, test={test_frames}")
    opts = _synth_options(options)
    out_dir = Path(out_dir)
    intr = INTRINSICS[intrinsics].scaled(opts.width, opts.height)
    recorded = {"seed": int(seed), "intrinsics": intrinsics, "options": dataclasses.asdict(opts)}
    manifest_path = out_dir / "manifest.json"
    _check_settings(manifest_path, recorded)
    start = time.perf_counter()
    pools = _pools(int(seed), opts.train_instances, opts.test_instances, opts.distractor_models)
    _write_models(out_dir, pools)
    writer.write_json(out_dir / "intrinsics.json", intr.as_dict())
    tasks = [("train", i) for i in range(train_frames)] + [("test", i) for i in range(test_frames)]
    maker = FrameMaker(out_dir, seed, intr, opts, pools)
    status = {"written": 0, "skipped": 0}
    for result in parallel_map(_work, tasks, workers=workers, progress=progress, desc="synth", unit="frame",
                               initializer=_init_worker, initargs=(maker,), chunksize=4):
        status[result] += 1
    _init_worker(None)  # the in-process run leaves no reference to the pools behind
    if train_frames:
        _write_mug_handle(out_dir, train_frames, opts.frames_per_scene)
    seconds = time.perf_counter() - start
    manifest = _manifest(recorded, intr, opts, pools, (train_frames, test_frames), status, seconds, workers)
    writer.write_json(manifest_path, manifest)
    log.info("synth: %d frames written, %d skipped in %.1f s", status["written"], status["skipped"], seconds)
    return manifest
