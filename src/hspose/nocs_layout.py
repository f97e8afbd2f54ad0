"""Where every file of a NOCS dataset root lives (docs/design.md §10.1): names and checks, no I/O beyond ``stat``.

The one place that names a file or folder of the layout: the readers (``data``), the tool that
writes the preprocessed files (``prepare``) and the generator that writes a synthetic tree
(``synth``) all build their paths here, so that a path convention is written once. Level 0, as
``data`` and ``synth`` meet only through the on-disk format.

A frame is named by its source (``"CAMERA"`` or ``"Real"``) and its list entry ``rel`` (e.g.
``train/scene_1/0000``); its files are ``ROOT/<source>/<rel><suffix>``.
"""

from __future__ import annotations

import re
from pathlib import Path

__all__ = [
    "SOURCES",
    "SPLITS",
    "TEST_SPLITS",
    "NOCS_SUBSETS",
    "MODEL_PICKLES",
    "LIST_FILES",
    "CAMERA_DEPTHS",
    "INDEX_CACHE_DIR",
    "PREPARE_STATE_DIR",
    "PREPARE_MANIFEST",
    "PREPARE_VALIDATION",
    "prepare_state_dir",
    "shard_journal_path",
    "shard_models_path",
    "shard_journals",
    "shard_models_files",
    "MUG_META",
    "LABEL",
    "MASK",
    "DEPTH",
    "COORD",
    "META",
    "COLOR",
    "TRUTH",
    "INTRINSICS_FILE",
    "SYNTH_MANIFEST",
    "SEGMENTATION_RESULTS",
    "BENCHMARKS",
    "MESH",
    "CAMERA_MESH",
    "EXTENTS",
    "file_stamp",
    "source_dir",
    "split_dir",
    "scene_frame_rel",
    "frame_prefix",
    "frame_image_path",
    "frame_file",
    "intrinsics_path",
    "gt_pickle_dirs",
    "gt_pickle_names",
    "gt_pickle_path",
    "detection_name",
    "default_detections_dir",
    "model_subset_dir",
    "model_mesh_path",
    "model_extents_path",
    "natural_key",
    "label_path",
    "list_path",
    "list_all_path",
    "model_dir",
    "model_pickle_path",
    "mug_meta_path",
    "mug_handle_path",
    "depth_image_path",
    "check_source",
    "check_root",
    "check_camera_depth",
]

SOURCES = ("CAMERA", "Real")
SPLITS = (("CAMERA", "train"), ("CAMERA", "val"), ("Real", "train"), ("Real", "test"))
TEST_SPLITS = ("val", "test")  # their labels come from the NOCS GT pickles and carry poses and sizes
# (source, split) → NOCS's subset name: the raw meshes lie in obj_models/<subset>/, the GT pickles in
# gts/<subset>/ and (SPD's download) results/nocs_results/<subset>/.
NOCS_SUBSETS = {
    ("CAMERA", "train"): "train",
    ("CAMERA", "val"): "val",
    ("Real", "train"): "real_train",
    ("Real", "test"): "real_test",
}
# (source, split) → model-point pickle and list file, as SPD's preprocessing names them.
MODEL_PICKLES = {
    ("CAMERA", "train"): "camera_train.pkl",
    ("CAMERA", "val"): "camera_val.pkl",
    ("Real", "train"): "real_train.pkl",
    ("Real", "test"): "real_test.pkl",
}
LIST_FILES = {
    ("CAMERA", "train"): "train_list.txt",
    ("CAMERA", "val"): "val_list.txt",
    ("Real", "train"): "train_list.txt",
    ("Real", "test"): "test_list.txt",
}
CAMERA_DEPTHS = ("plain", "composed")
INDEX_CACHE_DIR = ".hspose_index"  # under the dataset root; safe to delete
PREPARE_STATE_DIR = ".hspose_prepare"  # prepare's journals; deleting it makes prepare redo every frame
PREPARE_MANIFEST = "prepare_manifest.json"
PREPARE_VALIDATION = "prepare_validation.json"  # what validating an already-preprocessed tree found
MUG_META = "mug_meta.pkl"  # under obj_models/

# Per-frame file suffixes. TRUTH is the synthetic generator's own label (SPD's schema plus sizes),
# written last: its presence marks a finished frame.
LABEL, MASK, DEPTH, COORD = "_label.pkl", "_mask.png", "_depth.png", "_coord.png"
META, COLOR, TRUTH = "_meta.txt", "_color.png", "_truth.pkl"
INTRINSICS_FILE = "intrinsics.json"  # under the root: a camera other than REAL275 / CAMERA25
SYNTH_MANIFEST = "manifest.json"  # under a synthetic root: the generator's settings and versions
# Detections (DualPoseNet / SPD's segmentation results): ROOT/segmentation_results/<benchmark>/.
SEGMENTATION_RESULTS = "segmentation_results"
BENCHMARKS = {("Real", "test"): "REAL275", ("CAMERA", "val"): "CAMERA25"}
# Raw meshes: Real's obj_models/<subset>/<name>.obj with <name>.txt (metric box extents x y z),
# CAMERA's obj_models/<subset>/<synset>/<name>/model.obj.
MESH, CAMERA_MESH, EXTENTS = ".obj", "model.obj", ".txt"


def natural_key(name: str) -> list:
    """Sort key of file and frame names in natural order: ``scene_2`` before ``scene_10``."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def file_stamp(path: Path) -> list[int]:
    """[size, mtime_ns]: how the index cache and prepare's journal tell a changed file (one ``stat``)."""
    stat = Path(path).stat()
    return [stat.st_size, stat.st_mtime_ns]


def prepare_state_dir(root: Path) -> Path:
    """``ROOT/.hspose_prepare``: one journal (and one model record) per shard of ``prepare``."""
    return Path(root) / PREPARE_STATE_DIR


def shard_journal_path(root: Path, shard: tuple[int, int]) -> Path:
    return prepare_state_dir(root) / f"shard-{shard[0]}-of-{shard[1]}.jsonl"


def shard_models_path(root: Path, shard: tuple[int, int]) -> Path:
    return prepare_state_dir(root) / f"models-{shard[0]}-of-{shard[1]}.json"


def shard_journals(root: Path) -> list[Path]:
    """Every shard's journal under ``prepare_state_dir``, sorted."""
    return sorted(prepare_state_dir(root).glob("shard-*-of-*.jsonl"))


def shard_models_files(root: Path) -> list[Path]:
    return sorted(prepare_state_dir(root).glob("models-*-of-*.json"))


def source_dir(root: Path, source: str) -> Path:
    """``ROOT/<source>``: ``CAMERA`` or ``Real``."""
    return Path(root) / source


def split_dir(root: Path, source: str, split: str) -> Path:
    """``ROOT/<source>/<split>``: the split's scene folders."""
    return Path(root) / source / split


def scene_frame_rel(split: str, scene: int, frame: int) -> str:
    """The list entry of a Real-style frame: ``<split>/scene_<scene>/<frame:04d>``."""
    return f"{split}/scene_{scene}/{frame:04d}"


def frame_prefix(root: Path, source: str, rel: str) -> Path:
    """``ROOT/<source>/<rel>``: a frame's files are this path plus a suffix (:func:`frame_file`)."""
    return Path(root) / source / rel


def frame_image_path(source: str, rel: str) -> str:
    """The frame's name in the GT and result pickles (``image_path``): ``<source>/<rel>``."""
    return f"{source}/{rel}"


def frame_file(root: Path, source: str, rel: str, suffix: str) -> Path:
    """``ROOT/<source>/<rel><suffix>``."""
    return Path(root) / source / f"{rel}{suffix}"


def intrinsics_path(root: Path) -> Path:
    return Path(root) / INTRINSICS_FILE


def gt_pickle_dirs(root: Path, source: str, split: str) -> list[Path]:
    """The folders that may hold a test split's NOCS GT pickles, in the order they are read: SPD's
    ``results/nocs_results/<subset>`` (inside the root or beside it), then NOCS's ``gts/<subset>``."""
    root, subset = Path(root), NOCS_SUBSETS[(source, split)]
    return [base / "results" / "nocs_results" / subset for base in (root, root.parent)] + [root / "gts" / subset]


def gt_pickle_names(source: str, split: str, rel: str) -> list[str]:
    """A test frame's GT pickle names: SPD's ``results_<split>_<scene>_<frame>.pkl``, then NOCS's
    ``results_<subset>_…`` (the same name for CAMERA val)."""
    scene, frame = rel.split("/")[-2:]
    names = (split, NOCS_SUBSETS[(source, split)])
    return list(dict.fromkeys(f"results_{name}_{scene}_{frame}.pkl" for name in names))


def gt_pickle_path(root: Path, source: str, split: str, rel: str) -> Path:
    """Where a GT pickle of the NOCS download lies: ``ROOT/gts/<subset>/results_<subset>_<scene>_<frame>.pkl``."""
    return Path(root) / "gts" / NOCS_SUBSETS[(source, split)] / gt_pickle_names(source, split, rel)[-1]


def detection_name(split: str, rel: str) -> str:
    """A frame's detection pickle: ``results_<split>_<scene>_<frame>.pkl``."""
    scene, frame = rel.split("/")[-2:]
    return f"results_{split}_{scene}_{frame}.pkl"


def default_detections_dir(root: Path, source: str, split: str) -> Path:
    """``ROOT/segmentation_results/<benchmark>``: REAL275 for Real test, CAMERA25 for CAMERA val."""
    return Path(root) / SEGMENTATION_RESULTS / BENCHMARKS[(source, split)]


def label_path(root: Path, source: str, rel: str) -> Path:
    return frame_file(root, source, rel, LABEL)


def list_path(root: Path, source: str, split: str) -> Path:
    return Path(root) / source / LIST_FILES[(source, split)]


def list_all_path(root: Path, source: str, split: str) -> Path:
    """Every frame ``prepare`` found, before filtering (the list file holds the kept ones)."""
    return Path(root) / source / f"{split}_list_all.txt"


def model_dir(root: Path) -> Path:
    """``obj_models/``: the raw meshes (under NOCS's subset folders) and the model pickles."""
    return Path(root) / "obj_models"


def model_subset_dir(root: Path, source: str, split: str) -> Path:
    """``obj_models/<subset>``: the raw meshes of a split."""
    return model_dir(root) / NOCS_SUBSETS[(source, split)]


def model_mesh_path(root: Path, source: str, split: str, name: str) -> Path:
    """A Real mesh ``obj_models/<subset>/<name>.obj``."""
    return model_subset_dir(root, source, split) / f"{name}{MESH}"


def model_extents_path(root: Path, source: str, split: str, name: str) -> Path:
    """A Real mesh's metric box extents ``obj_models/<subset>/<name>.txt``."""
    return model_subset_dir(root, source, split) / f"{name}{EXTENTS}"


def model_pickle_path(root: Path, source: str, split: str) -> Path:
    return model_dir(root) / MODEL_PICKLES[(source, split)]


def mug_meta_path(root: Path) -> Path:
    return model_dir(root) / MUG_META


def mug_handle_path(root: Path) -> Path:
    """GPV-Pose's hand-labelled mug handle visibility of Real train."""
    return split_dir(root, "Real", "train") / "mug_handle.pkl"


def check_camera_depth(camera_depth: str) -> str:
    if camera_depth not in CAMERA_DEPTHS:
        raise ValueError(f"camera_depth must be one of {CAMERA_DEPTHS}, got {camera_depth!r}")
    return camera_depth


def depth_image_path(root: Path, source: str, rel: str, camera_depth: str = "plain") -> Path:
    """The depth PNG of frame ``rel`` (e.g. ``train/00000/0000``).

    ``camera_depth="composed"`` reads CAMERA frames from the 2021 composed depth (synthetic objects
    over the real background, unpacked as ``ROOT/camera_full_depths/<split>/<folder>/<frame>_composed.png``)
    instead of the foreground-only ``_depth.png``; HS-Pose itself uses the plain one (it back-projects
    inside masks only), the composed one gives spilled detection masks background depth as in Real.
    """
    root = Path(root)
    if check_camera_depth(camera_depth) == "composed" and source == "CAMERA":
        path = root / "camera_full_depths" / f"{rel}_composed.png"
        if not path.is_file():
            raise FileNotFoundError(f"composed CAMERA depth not found: {path} (unpack camera_composed_depth.zip "
                                    f"as {root / 'camera_full_depths'}, or use camera_depth='plain')")
        return path
    return frame_file(root, source, rel, DEPTH)


def check_source(source: str, split: str) -> None:
    if (source, split) not in MODEL_PICKLES:
        raise ValueError(
            f"unknown source/split {source}/{split}; known: "
            + ", ".join(f"{a}/{b}" for a, b in MODEL_PICKLES)
        )


def check_root(root: Path, source: str) -> None:
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"dataset root not found: {root}")
    if not source_dir(root, source).is_dir():
        raise FileNotFoundError(
            f"{root} does not look like a NOCS root: no {source}/ folder "
            f"(expected {source}/, obj_models/; run 'hspose prepare --root {root}')"
        )
