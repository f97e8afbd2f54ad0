"""Hostile pickles and checkpoints: each would create a marker file if anything ran its payload.

``PAYLOADS`` names the ways a pickle runs code (the global a refusal must name, and an object
whose ``__reduce__`` calls it). Every test that feeds one to a reader checks afterwards that the
marker does not exist, so a reader that executed the payload fails even if it raised afterwards.
"""

from __future__ import annotations

import builtins
import io
import os
import pickle
import struct
import subprocess
import sys
from pathlib import Path


class _Reduce:
    """Pickles as ``function(*arguments)``: what unpickling would call."""

    def __init__(self, function, *arguments):
        self.function, self.arguments = function, arguments

    def __reduce__(self):
        return self.function, self.arguments


def _touch_code(marker: Path) -> str:
    return f"open({str(marker)!r}, 'w').close()"


def payloads(marker: Path) -> dict[str, tuple[str, object]]:
    """name → (the global a refusal names, an object that would create ``marker`` when unpickled)."""
    touch = _touch_code(marker)
    return {
        "os.system": (f"{os.system.__module__}.system", _Reduce(os.system, f"touch {marker}")),
        "eval": ("builtins.eval", _Reduce(builtins.eval, touch)),
        "exec": ("builtins.exec", _Reduce(builtins.exec, touch)),
        "subprocess.Popen": ("subprocess.Popen", _Reduce(subprocess.Popen, ["touch", str(marker)])),
        "subprocess.call": ("subprocess.call", _Reduce(subprocess.call, [sys.executable, "-c", touch])),
    }


PAYLOAD_NAMES = ("os.system", "eval", "exec", "subprocess.Popen", "subprocess.call")


def hostile_object(marker: Path, name: str = "os.system"):
    return payloads(marker)[name][1]


def refused_global(marker: Path, name: str) -> str:
    return payloads(marker)[name][0]


def write_hostile_pickle(path: Path, marker: Path, name: str = "os.system", around: dict | None = None,
                         key: str = "extra", protocol: int = pickle.HIGHEST_PROTOCOL) -> Path:
    """A pickle of ``around`` (a plausible dict, default empty) with the payload hidden under ``key``."""
    data = dict(around or {})
    data[key] = hostile_object(marker, name)
    path.write_bytes(pickle.dumps(data, protocol=protocol))
    return path


def write_hostile_checkpoint(path: Path, marker: Path, name: str = "os.system") -> Path:
    """A torch.save file that looks like an hspose checkpoint and carries the payload."""
    import torch

    data = {"format": "hspose-checkpoint", "version": 1, "model_config": {}, "model": {},
            "extra": hostile_object(marker, name)}
    torch.save(data, path)
    return path


class _Python2Pickler(pickle._Pickler):
    """Writes what Python 2 wrote: every string as a byte string (BINSTRING), numpy under ``numpy.core``."""

    dispatch = dict(pickle._Pickler.dispatch)

    def _save_byte_string(self, obj):
        data = obj if isinstance(obj, bytes) else obj.encode("latin1")
        if len(data) < 256:
            self.write(pickle.SHORT_BINSTRING + bytes([len(data)]) + data)
        else:
            self.write(pickle.BINSTRING + struct.pack("<i", len(data)) + data)
        self.memoize(obj)

    dispatch[bytes] = _save_byte_string
    dispatch[str] = _save_byte_string


def python2_pickle(obj) -> bytes:
    buffer = io.BytesIO()
    _Python2Pickler(buffer, protocol=2).dump(obj)
    # GLOBAL opcodes are text lines at protocol 2: the numpy 1 module name Python 2's numpy used
    return buffer.getvalue().replace(b"cnumpy._core.", b"cnumpy.core.")
