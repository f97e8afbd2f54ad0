"""Deterministic synthetic weights in the official HS-Pose / GPV-Pose state-dict format.

The weight recipe the recorded parity vectors were made with (tests/data_files/README.md): one CPU
generator, keys visited in the official order, one draw per key, the distribution chosen from the
key's role. The checksums in
``official_keys.json`` prove the draws match the ones the parity vectors were made with.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections import OrderedDict
from functools import lru_cache

import torch

from parity_data import PARITY_DIR

# GPV-Pose's 3D-GC layers sum over the supports, so their weights are drawn with fan_in = C_in·S.
_SUMS_OVER_SUPPORTS = {"hspose_k10": False, "hspose_k20": False, "gpv_k10": True}


@lru_cache(maxsize=1)
def official_keys() -> dict:
    return json.loads((PARITY_DIR / "official_keys.json").read_text())


def key_records(config: str) -> list[dict]:
    return official_keys()["configs"][config]["keys"]


def make_official_state_dict(config: str, seed: int) -> OrderedDict:
    records = key_records(config)
    names = {r["name"] for r in records}
    shapes = {r["name"]: tuple(r["shape"]) for r in records}
    g = torch.Generator().manual_seed(int(seed))
    out: OrderedDict = OrderedDict()
    for record in records:
        name, shape = record["name"], tuple(record["shape"])
        prefix, leaf = name.rsplit(".", 1)
        if leaf == "num_batches_tracked":
            out[name] = torch.zeros(shape, dtype=torch.int64)
            continue
        is_batch_norm = f"{prefix}.running_mean" in names
        if leaf == "running_mean":
            t = torch.randn(shape, generator=g) * 0.1
        elif leaf == "running_var" or (is_batch_norm and leaf == "weight"):
            t = torch.rand(shape, generator=g) + 0.5
        elif is_batch_norm and leaf == "bias":
            t = torch.rand(shape, generator=g) * 0.2 - 0.1
        elif leaf == "directions":
            t = torch.rand(shape, generator=g) * 2.0 - 1.0
        elif leaf == "weights":
            fan_in = shape[0]
            if _SUMS_OVER_SUPPORTS[config]:
                out_channels = shape[1] - shapes[f"{prefix}.directions"][1]
                fan_in *= shapes[f"{prefix}.directions"][1] // out_channels
            t = torch.randn(shape, generator=g) * (1.0 / math.sqrt(fan_in))
        elif len(shape) == 1:
            t = torch.rand(shape, generator=g) * 0.2 - 0.1
        else:
            t = torch.randn(shape, generator=g) * (1.0 / math.sqrt(math.prod(shape[1:])))
        out[name] = t.contiguous()
    return out


def state_dict_checksum(state_dict) -> str:
    """sha256 over each key's bytes, then its tensor's raw little-endian bytes, in key order (the
    recipe of ``state_dict_checksums`` in ``official_keys.json``). The bytes come through numpy:
    ``bytes(tensor.untyped_storage())`` gives the same bytes one Python int at a time, minutes
    for a 10M-parameter state dict."""
    h = hashlib.sha256()
    for key, value in state_dict.items():
        h.update(key.encode())
        h.update(value.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()
