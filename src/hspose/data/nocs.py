"""Readers for every NOCS file (raw downloads and the SPD-style preprocessed files).

Every reader fails with ``FileNotFoundError`` (missing) or ``ValueError`` (truncated, corrupt,
wrong keys or shapes) and names the file. Class ids stay 1-based here, as in the files; convert
with ``hspose.categories.from_nocs_class_id``.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hspose import safe_pickle
from hspose.data.camera import load_depth, read_png
from hspose.fileio import atomic_write, atomic_write_text
from hspose.nocs_label import LABEL_KEYS, TruthRow, label_dict

__all__ = [
    "MetaEntry",
    "BACKGROUND_ID",
    "LABEL_KEYS",
    "TruthRow",
    "read_color",
    "read_depth",
    "read_mask",
    "read_coord",
    "read_coord_raw",
    "coord_values",
    "read_meta",
    "read_pickle",
    "read_label",
    "write_label",
    "read_model_points",
    "read_mug_meta",
    "read_gt_pickle",
    "read_detections",
    "read_list",
    "write_list",
    "read_mug_handle",
    "mug_handle_lookup",
    "write_pickle",
]

BACKGROUND_ID = 255  # mask value of background pixels


@dataclass(frozen=True)
class MetaEntry:
    """One line of ``_meta.txt``. ``model_name`` is the Real ``*_norm`` name or the CAMERA hash."""

    instance_id: int
    class_id: int  # 1-based NOCS class, 0 = background / distractor
    model_name: str
    synset: str | None = None


def read_color(path) -> np.ndarray:
    """(H, W, 3) uint8 RGB (a 4th channel, present in some frames, is cut)."""
    image = read_png(path, "color PNG")
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    if image.ndim != 3 or image.shape[2] < 3:
        raise ValueError(f"{path}: color image has shape {image.shape}, expected (H, W, 3)")
    return np.ascontiguousarray(image[:, :, :3])


def read_depth(path) -> np.ndarray:
    """(H, W) uint16 millimetres; both the REAL275 and the CAMERA encodings."""
    return load_depth(path)


def read_mask(path) -> np.ndarray:
    """(H, W) uint8 instance ids (255 = background).

    OpenCV's channel 2 (R) holds the ids, which is channel 0 in Pillow's RGB order.
    """
    image = read_png(path, "mask PNG")
    if image.ndim == 3:
        image = image[:, :, 0]
    if image.ndim != 2:
        raise ValueError(f"{path}: mask has shape {image.shape}")
    return np.ascontiguousarray(image.astype(np.uint8, copy=False))


def read_coord_raw(path) -> np.ndarray:
    """(H, W, 3) uint8 NOCS map as stored (RGB); :func:`coord_values` converts selected pixels."""
    image = read_png(path, "coord PNG")
    if image.ndim != 3 or image.shape[2] < 3 or image.dtype != np.uint8:
        raise ValueError(
            f"{path}: coord map has shape {image.shape} / dtype {image.dtype}, expected (H, W, 3) uint8"
        )
    return image[:, :, :3]


def coord_values(raw: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 stored NOCS values → float32 in [0, 1]³ with z flipped (z ← 1 − z)."""
    coord = raw.astype(np.float32) / 255.0
    coord[..., 2] = 1.0 - coord[..., 2]
    return coord


def read_coord(path) -> np.ndarray:
    """(H, W, 3) float32 NOCS map in [0, 1]³ with z flipped (z ← 1 − z); centred NOCS = value − 0.5."""
    return coord_values(read_coord_raw(path))


def read_meta(path) -> list[MetaEntry]:
    """``_meta.txt``: ``inst_id class_id model_name`` (Real) or ``inst_id class_id synset hash`` (CAMERA)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"meta file not found: {path}")
    entries = []
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise ValueError(f"{path}: meta file is not text") from None
    for number, line in enumerate(text.splitlines(), 1):
        fields = line.split()
        if not fields:
            continue
        try:
            instance_id, class_id = int(fields[0]), int(fields[1])
        except (ValueError, IndexError):
            raise ValueError(f"{path}:{number}: expected 'inst_id class_id name', got {line!r}") from None
        if len(fields) == 3:
            entries.append(MetaEntry(instance_id, class_id, fields[2]))
        elif len(fields) == 4:
            entries.append(MetaEntry(instance_id, class_id, fields[3], fields[2]))
        else:
            raise ValueError(f"{path}:{number}: expected 3 or 4 fields, got {len(fields)}")
    return entries


def read_pickle(path, what: str = "pickle", required: tuple[str, ...] = (), mapping: bool = False):
    """Unpickle through :mod:`hspose.safe_pickle` (Python 2 pickles too); names the file when it is
    missing, truncated or corrupt, and raises :class:`~hspose.safe_pickle.UnsafePickleError` (a
    ValueError naming the file and the global) when it names anything but plain data.

    ``mapping`` (implied by ``required`` keys): the content must be a dict."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    try:
        with open(path, "rb") as f:
            # latin1 lets Python-2 pickles of numpy arrays (the NOCS downloads) load on Python 3.
            data = safe_pickle.load(f, source=path, encoding="latin1")
    except safe_pickle.UnsafePickleError:
        raise
    except EOFError:
        raise ValueError(f"{path}: truncated {what} (unexpected end of file)") from None
    except (
        pickle.UnpicklingError,
        ValueError,
        TypeError,
        AttributeError,
        ImportError,
        IndexError,
        KeyError,
        UnicodeDecodeError,
    ) as error:
        raise ValueError(f"{path}: corrupt {what} ({type(error).__name__}: {error})") from None
    if (required or mapping) and not isinstance(data, dict):
        raise ValueError(f"{path}: {what} must hold a dict, got {type(data).__name__}")
    if required:
        missing = [k for k in required if k not in data]
        if missing:
            raise ValueError(f"{path}: {what} lacks key(s) {', '.join(missing)}")
    return data


def write_pickle(path, data) -> None:
    """Write atomically (temporary file + rename) so an interrupted run never leaves a truncated file."""
    atomic_write(path, lambda handle: pickle.dump(data, handle, protocol=pickle.HIGHEST_PROTOCOL), fsync=False)


def write_label(path, rows: list[TruthRow], test_split: bool) -> None:
    """Write ``<frame>_label.pkl`` (:func:`hspose.nocs_label.label_dict`) atomically."""
    write_pickle(path, label_dict(rows, test_split))


def read_label(path) -> dict:
    """``<frame>_label.pkl`` (:mod:`hspose.nocs_label`): the SPD keys, shapes checked, arrays converted
    to numpy."""
    data = read_pickle(path, "label pickle", LABEL_KEYS)
    n = len(data["class_ids"])
    out = dict(data)
    out["class_ids"] = np.asarray(data["class_ids"], dtype=np.int64).reshape(-1)
    out["instance_ids"] = np.asarray(data["instance_ids"], dtype=np.int64).reshape(-1)
    out["model_list"] = [str(m) for m in data["model_list"]]
    shapes = {"bboxes": (n, 4), "scales": (n,), "rotations": (n, 3, 3), "translations": (n, 3)}
    for key, shape in shapes.items():
        try:
            out[key] = np.asarray(data[key], dtype=np.float32 if key != "bboxes" else np.int64).reshape(shape)
        except ValueError:
            raise ValueError(
                f"{path}: label key {key!r} has shape {np.shape(data[key])}, expected {shape}"
            ) from None
    if len(out["instance_ids"]) != n or len(out["model_list"]) != n:
        raise ValueError(f"{path}: label lists have different lengths")
    if n and (out["class_ids"].min() < 1 or out["class_ids"].max() > 6):
        raise ValueError(f"{path}: class_ids must be 1..6, got {out['class_ids'].tolist()}")
    return out


def read_model_points(path) -> dict[str, np.ndarray]:
    """``obj_models/*.pkl``: model name → (M, 3) NOCS-unit points."""
    data = read_pickle(path, "model-point pickle", mapping=True)
    out = {}
    for name, points in data.items():
        points = np.asarray(points)
        if points.ndim != 2 or points.shape[1] != 3 or not np.isfinite(points).all():
            raise ValueError(f"{path}: model {name!r} must be finite (M, 3) points, got {points.shape}")
        out[str(name)] = points
    return out


def read_mug_meta(path) -> dict[str, tuple[np.ndarray, float]]:
    """``mug_meta.pkl``: mug name → (shift (3,), scale)."""
    data = read_pickle(path, "mug meta pickle", mapping=True)
    out = {}
    for name, value in data.items():
        try:
            shift, scale = value
            out[str(name)] = (np.asarray(shift, dtype=np.float64).reshape(3), float(scale))
        except (TypeError, ValueError):
            raise ValueError(f"{path}: mug {name!r} must map to [shift (3,), scale]") from None
    return out


def _check_rts(path, rts, key="gt_RTs") -> np.ndarray:
    rts = np.asarray(rts, dtype=np.float64)
    if rts.size == 0:
        return rts.reshape(0, 4, 4)
    if rts.ndim != 3 or rts.shape[1:] != (4, 4):
        raise ValueError(f"{path}: {key} must be (N, 4, 4), got {rts.shape}")
    return rts


def read_gt_pickle(path) -> dict:
    """NOCS ``gts/*`` or ``nocs_results/*`` pickle; ``gt_RTs`` (N, 4, 4) sRT required, the rest optional."""
    data = read_pickle(path, "NOCS ground-truth pickle", ("gt_RTs",))
    out = dict(data)
    out.update(_gt_fields(path, data))
    return out


def read_detections(path) -> dict:
    """DualPoseNet segmentation-results pickle.

    Returns ``pred_class_ids`` (K,) int64 1-based, ``pred_bboxes`` (K, 4) int64 y1x1y2x2,
    ``pred_scores`` (K,) float32, ``pred_masks`` (K, H, W) bool (transposed from the file's
    (H, W, K)), and the GT fields when present (``gt_class_ids``, ``gt_RTs``, ``gt_scales``,
    ``gt_handle_visibility``, ``gt_bboxes``).
    """
    data = read_pickle(
        path, "detection pickle", ("pred_class_ids", "pred_bboxes", "pred_scores", "pred_masks")
    )
    class_ids = np.asarray(data["pred_class_ids"], dtype=np.int64).reshape(-1)
    k = len(class_ids)
    masks = np.asarray(data["pred_masks"])
    if k == 0:
        masks = masks.reshape(*masks.shape[:2], 0) if masks.ndim >= 2 else np.zeros((0, 0, 0))
    if masks.ndim != 3 or masks.shape[2] != k:
        raise ValueError(f"{path}: pred_masks must be (H, W, {k}), got {masks.shape}")
    try:
        bboxes = np.asarray(data["pred_bboxes"], dtype=np.int64).reshape(k, 4)
        scores = np.asarray(data["pred_scores"], dtype=np.float32).reshape(k)
    except ValueError:
        raise ValueError(f"{path}: pred_bboxes/pred_scores do not match {k} detections") from None
    if k and (class_ids.min() < 1 or class_ids.max() > 6):
        raise ValueError(f"{path}: pred_class_ids must be 1..6, got {class_ids.tolist()}")
    out = {
        "pred_class_ids": class_ids,
        "pred_bboxes": bboxes,
        "pred_scores": scores,
        "pred_masks": np.ascontiguousarray(np.moveaxis(masks != 0, 2, 0)),
    }
    if "gt_RTs" in data:
        out.update(_gt_fields(path, data))
    return out


def _gt_fields(path, data: dict) -> dict:
    """The GT fields of an already loaded NOCS-style dict (shared by the two GT readers)."""
    out = {"gt_RTs": _check_rts(path, data["gt_RTs"])}
    n = len(out["gt_RTs"])
    for key, dtype, shape in (
        ("gt_class_ids", np.int64, (n,)),
        ("gt_bboxes", np.int64, (n, 4)),
        ("gt_scales", np.float64, (n, 3)),
        ("gt_handle_visibility", np.int64, (n,)),
    ):
        if key in data:
            try:
                out[key] = np.asarray(data[key], dtype=dtype).reshape(shape)
            except ValueError:
                raise ValueError(f"{path}: {key} has shape {np.shape(data[key])}, expected {shape}") from None
    return out


def read_list(path) -> list[str]:
    """A list file: one frame prefix per line, relative to ``CAMERA/`` or ``Real/``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"list file not found: {path}")
    try:
        return [line.strip() for line in path.read_text().splitlines() if line.strip()]
    except UnicodeDecodeError:
        raise ValueError(f"{path}: list file is not text") from None


def write_list(path, lines) -> None:
    """A list file, written atomically (no fsync: a re-run of ``prepare`` rewrites it)."""
    atomic_write_text(path, "".join(f"{line}\n" for line in lines), fsync=False)


def read_mug_handle(path) -> dict[str, np.ndarray]:
    """GPV-Pose's hand-labelled ``Real/train/mug_handle.pkl``: ``scene_k_res`` → (frames,) 0/1."""
    data = read_pickle(path, "mug handle pickle", mapping=True)
    out = {}
    for key, value in data.items():
        if str(key).endswith("_res"):
            out[str(key)] = np.asarray(value).reshape(-1)
    if not out:
        raise ValueError(f"{path}: no 'scene_k_res' entries")
    return out


def mug_handle_lookup(table: dict[str, np.ndarray], scene: str, frame: str) -> int | None:
    """Hand label of one Real-train frame, or None when the table has no entry for it."""
    values = table.get(f"{scene}_res")
    try:
        index = int(frame)
    except ValueError:
        return None
    if values is None or not 0 <= index < len(values):
        return None
    return int(values[index])
