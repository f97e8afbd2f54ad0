"""Where every file of a NOCS dataset root lives (docs/design.md §10.1): names and checks, no I/O beyond ``stat``.

Shared by the readers (the datasets, the index) and by ``prepare``, so that a path convention is
written once. A frame is named by its source (``"CAMERA"`` or ``"Real"``) and its list entry
``rel`` (e.g. ``train/scene_1/0000``); its files are ``ROOT/<source>/<rel><suffix>``.
"""

from __future__ import annotations

import re
from pathlib import Path

__all__ = [
    "SPLITS",
    "TEST_SPLITS",
    "NOCS_SUBSETS",
    "MODEL_PICKLES",
    "LIST_FILES",
    "CAMERA_DEPTHS",
    "INDEX_CACHE_DIR",
    "PREPARE_STATE_DIR",
    "PREPARE_MANIFEST",
    "MUG_META",
    "LABEL",
    "MASK",
    "DEPTH",
    "COORD",
    "META",
    "COLOR",
    "file_stamp",
    "frame_file",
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
MUG_META = "mug_meta.pkl"  # under obj_models/

# Per-frame file suffixes.
LABEL, MASK, DEPTH, COORD = "_label.pkl", "_mask.png", "_depth.png", "_coord.png"
META, COLOR = "_meta.txt", "_color.png"


def natural_key(name: str) -> list:
    """Sort key of file and frame names in natural order: ``scene_2`` before ``scene_10``."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def file_stamp(path: Path) -> list[int]:
    """[size, mtime_ns]: how the index cache and prepare's journal tell a changed file (one ``stat``)."""
    stat = Path(path).stat()
    return [stat.st_size, stat.st_mtime_ns]


def frame_file(root: Path, source: str, rel: str, suffix: str) -> Path:
    """``ROOT/<source>/<rel><suffix>``."""
    return Path(root) / source / f"{rel}{suffix}"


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


def model_pickle_path(root: Path, source: str, split: str) -> Path:
    return model_dir(root) / MODEL_PICKLES[(source, split)]


def mug_meta_path(root: Path) -> Path:
    return model_dir(root) / MUG_META


def mug_handle_path(root: Path) -> Path:
    """GPV-Pose's hand-labelled mug handle visibility of Real train."""
    return Path(root) / "Real" / "train" / "mug_handle.pkl"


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
    if not (root / source).is_dir():
        raise FileNotFoundError(
            f"{root} does not look like a NOCS root: no {source}/ folder "
            f"(expected {source}/, obj_models/; run 'hspose prepare --root {root}')"
        )
