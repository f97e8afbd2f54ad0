"""The hspose checkpoint file format, and nothing else.

A checkpoint is a ``torch.save`` dict::

    {"format": "hspose-checkpoint", "version": 1,
     "model_config": HSPoseConfig.to_dict(), "model": state_dict,
     # training checkpoints add: "step", "optimizer", "scheduler", "rng", "config", "git_revision", "seed", ...}

Writes are atomic (temporary file in the same folder, fsync, rename), so a crash or a kill
never leaves a truncated checkpoint behind; :func:`hspose.fileio.remove_orphan_temps` clears the temporary
files of writes that a SIGKILL interrupted. Since version 2 every checkpoint carries
``"checksum"``, a BLAKE2b digest of all its tensors (names, dtypes, shapes and bytes), checked
on load: flipped bytes inside a weight are an error, not a silently different model. Official
HS-Pose / GPV-Pose ``.pth`` files are recognised by their ``posenet_state_dict`` and converted on
load.

Reading never runs code: files are opened with ``torch.load(weights_only=True)``, whose
unpickler builds tensors and plain containers only. The one other kind of value a checkpoint
legitimately holds, numpy arrays, dtypes and scalars (the numpy RNG state of checkpoints written
before it was stored as a tensor, numbers in official files), is allowed explicitly
(:data:`NUMPY_GLOBALS`); writing converts numpy values to tensors and Python numbers
(:func:`to_plain`). A file that needs anything else is refused with
:class:`~hspose.safe_pickle.UnsafePickleError`; ``hspose convert-checkpoint --trust OLD NEW``
rewrites a file the user trusts into the plain form.
"""

from __future__ import annotations

import hashlib
import logging
import os
import pickle
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hspose import safe_pickle
from hspose.fileio import atomic_write
from hspose.model.convert import TRAINING_ONLY_PREFIXES, convert_official_state_dict
from hspose.model.hspose import HSPose, HSPoseConfig
from hspose.safe_pickle import UnsafePickleError

__all__ = ["FORMAT", "save_checkpoint", "load_checkpoint", "load_model", "is_official_checkpoint",
           "official_to_checkpoint", "tensor_checksum", "read_checkpoint_file", "to_plain", "trusted_to_plain",
           "NUMPY_GLOBALS"]

FORMAT = "hspose-checkpoint"
VERSION = 2  # 2: "checksum"
# the temporary names of hspose.fileio.atomic_write: ".<name>.<random>.tmp"
log = logging.getLogger(__name__)


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> Path:
    """Atomically write ``payload`` (which must hold ``model_config`` and ``model``)."""
    path = Path(path)
    for key in ("model_config", "model"):
        if key not in payload:
            raise ValueError(f"checkpoint payload lacks {key!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    data = to_plain({"format": FORMAT, "version": VERSION, **payload})
    data["checksum"] = tensor_checksum(data)
    atomic_write(path, lambda handle: torch.save(data, handle))
    return path


def _tensors(value, name: str):
    """(name, tensor) of every tensor inside nested dicts / lists / tuples, in a fixed order."""
    if isinstance(value, torch.Tensor):
        yield name, value
    elif isinstance(value, dict):
        for key, item in value.items():
            if key != "checksum":
                yield from _tensors(item, f"{name}/{key}")
    elif isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            yield from _tensors(item, f"{name}/{i}")


def tensor_checksum(data: dict) -> str:
    """BLAKE2b hex digest over every tensor of ``data``: its name, dtype, shape and bytes."""
    digest = hashlib.blake2b(digest_size=16)
    for name, tensor in _tensors(data, ""):
        t = tensor.detach().cpu().contiguous().reshape(-1)
        digest.update(f"{name}:{tensor.dtype}:{tuple(tensor.shape)};".encode())
        digest.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return digest.hexdigest()


def to_plain(value):
    """``value`` with every numpy array turned into a tensor (uint32 widened to int64, which
    torch does not fully support) and every numpy scalar into a Python number, inside nested
    dicts, lists and tuples: what ``torch.load(weights_only=True)`` reads without an allow-list."""
    if isinstance(value, np.ndarray):
        array = value.astype(np.int64) if value.dtype == np.uint32 else value
        return torch.from_numpy(np.array(array, copy=True))
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return type(value)((key, to_plain(item)) for key, item in value.items())
    if isinstance(value, (list, tuple)) and not hasattr(value, "_fields"):
        return type(value)(to_plain(item) for item in value)
    return value


_PLAIN_LEAVES = (torch.Tensor, str, int, float, bool, bytes, type(None), torch.dtype, torch.device, torch.Size)


def trusted_to_plain(value, where: str = ""):
    """:func:`to_plain`, and any other leaf (a file read with ``--trust`` may hold anything) as its
    ``str``, with a warning naming its key: what ``convert-checkpoint --trust`` writes."""
    value = to_plain(value)
    if isinstance(value, dict):
        return type(value)((key, trusted_to_plain(item, f"{where}/{key}")) for key, item in value.items())
    if isinstance(value, (list, tuple)) and not hasattr(value, "_fields"):
        return type(value)(trusted_to_plain(item, f"{where}/{i}") for i, item in enumerate(value))
    if isinstance(value, _PLAIN_LEAVES):
        return value
    log.warning("checkpoint entry %s: a %s.%s, stored as its text %r", where or "/", type(value).__module__,
                type(value).__qualname__, str(value))
    return str(value)


def _numpy_globals() -> list:
    """The numpy globals an older checkpoint names, each mapped to the checked constructor of
    :mod:`hspose.safe_pickle` (never numpy's own: ``dtype.__setstate__`` trusts the file)."""
    return [(value, name) for name, value in safe_pickle.numpy_globals().items()]


NUMPY_GLOBALS = _numpy_globals()
# the deferred numpy values: torch calls __setstate__ only on instances of allowed types
_SPEC_TYPES = [(spec, f"hspose.safe_pickle.{spec.__name__}") for spec in (safe_pickle.ArraySpec, safe_pickle.DTypeSpec)]
_GLOBAL_IN_MESSAGE = re.compile(r"GLOBAL ([\w.]+)|global ([\w.]+)|reduce for ([\w.]+)")


def _refused_globals(path: Path, error: Exception) -> list[str]:
    """The globals ``path`` names beyond the allow-list (read without running the file)."""
    allowed = {name for _, name in NUMPY_GLOBALS}
    try:
        found = [g for g in torch.serialization.get_unsafe_globals_in_checkpoint(path) if g not in allowed]
    except Exception:  # not a zip checkpoint: fall back to the name in torch's message
        found = []
    if not found:
        found = [next(g for g in m.groups() if g) for m in _GLOBAL_IN_MESSAGE.finditer(str(error))][:1]
    return [".".join(safe_pickle.python3_name(*g.rsplit(".", 1))) if "." in g else g for g in found]


def read_checkpoint_file(path: str | os.PathLike, trust: bool = False) -> dict:
    """The dict ``torch.save`` wrote to ``path``, read with ``weights_only=True`` (no code runs).

    ``trust=True`` reads with the full unpickler, which runs whatever the file names: only for
    ``hspose convert-checkpoint --trust`` on a file the user vouches for.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        if trust:
            log.warning("reading %s with the full unpickler (--trust): it may run code", path)
            data = torch.load(path, map_location="cpu", weights_only=False)
        else:
            with torch.serialization.safe_globals(NUMPY_GLOBALS + _SPEC_TYPES):
                data = safe_pickle.materialize(torch.load(path, map_location="cpu", weights_only=True))
    except UnsafePickleError as error:  # a numpy value in the file failed its check
        reason = getattr(error, "reason", "")
        raise UnsafePickleError(str(path), error.global_name, reason) from None
    except pickle.UnpicklingError as error:
        refused = _refused_globals(path, error)
        if refused:
            raise UnsafePickleError(
                str(path), ", ".join(refused),
                hint=f"a checkpoint is read only if it holds tensors, numbers, strings, containers and numpy "
                     f"arrays; if you trust this file, rewrite it once with "
                     f"'hspose convert-checkpoint --trust {path} NEW.pt'") from None
        raise ValueError(f"cannot read checkpoint {path}: {str(error).splitlines()[0]}") from None
    except Exception as error:  # truncated zip, pickle garbage, wrong file type
        raise ValueError(f"cannot read checkpoint {path}: {error}") from error
    if not isinstance(data, dict):
        raise ValueError(f"checkpoint {path} holds a {type(data).__name__}, not a dict")
    return data


_read = read_checkpoint_file  # the earlier private name


def is_official_checkpoint(data: dict) -> bool:
    return "posenet_state_dict" in data or any(str(k).startswith("posenet.") for k in data)


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Read an hspose checkpoint (validated), or an official one converted to our format."""
    path = Path(path)
    data = _read(path)
    if is_official_checkpoint(data):
        return official_to_checkpoint(data)
    if data.get("format") != FORMAT:
        raise ValueError(f"{path} is neither an hspose checkpoint nor an official HS-Pose/GPV-Pose one")
    if data.get("version", 0) > VERSION:
        raise ValueError(f"{path} has checkpoint version {data['version']}; this hspose reads up to {VERSION}")
    for key in ("model_config", "model"):
        if key not in data:
            raise ValueError(f"checkpoint {path} lacks {key!r}")
    if data.get("version", 1) >= 2:
        if "checksum" not in data:
            raise ValueError(f"checkpoint {path} lacks its checksum (version {data['version']}); it is damaged")
        if tensor_checksum(data) != data["checksum"]:
            raise ValueError(f"checkpoint {path} is damaged: its tensors do not match the stored checksum")
    return data


def official_to_checkpoint(data: dict, preset: str | None = None) -> dict:
    """Wrap an official checkpoint / posenet_state_dict as an hspose checkpoint dict.

    The neighbour count is not stored in official files: the default preset is E0 (the released
    HS-Pose configuration, 20 neighbours) for HS-Pose weights and A0 for GPV-Pose weights.
    """
    state = convert_official_state_dict(data)
    has_ste = any(".ste." in k for k in state)
    if preset is None:
        preset = "E0" if has_ste else "A0"
    config = HSPoseConfig.preset(preset)
    if has_ste != config.ste:
        raise ValueError(f"preset {preset} {'has' if config.ste else 'lacks'} STE but the official weights "
                         f"{'have' if has_ste else 'lack'} it")
    extra = {k: data[k] for k in ("seed", "epoch") if k in data}
    return {"format": FORMAT, "version": VERSION, "model_config": config.to_dict(), "model": state,
            "source": "official", **extra}


def load_model(path_or_data: str | os.PathLike | dict, device: str | torch.device = "cpu") -> HSPose:
    """Build the model a checkpoint describes and load its weights (in eval mode)."""
    data = load_checkpoint(path_or_data) if not isinstance(path_or_data, dict) else path_or_data
    model = HSPose(HSPoseConfig.from_dict(data["model_config"]))
    missing, unexpected = model.load_state_dict(data["model"], strict=False)
    bad_missing = [k for k in missing if not k.startswith(TRAINING_ONLY_PREFIXES)]
    if bad_missing or unexpected:
        raise ValueError(f"checkpoint does not fit the model: missing {bad_missing}, unexpected {unexpected}")
    if missing:
        log.info("checkpoint has no training-only heads (%d tensors); they stay freshly initialised", len(missing))
    return model.to(device).eval()
