"""Official HS-Pose / GPV-Pose checkpoints → hspose module names (the one place for old names).

Handles the official ``posenet_state_dict`` (keys ``posenet.…``), a whole official checkpoint
dict holding one, DistributedDataParallel ``module.`` prefixes, the older ``resconv`` name of
``STE_layer`` in the released HS-Pose weights, and dicts with or without the training-only heads.
Conv1d weights (out, in, 1) become Linear weights (out, in); the 3D-GC parameters keep the
official layouts.
"""

from __future__ import annotations

import re
from collections import OrderedDict
from collections.abc import Mapping

import torch
from torch import Tensor

__all__ = ["convert_official_state_dict", "official_config_name", "TRAINING_ONLY_PREFIXES"]

# Our prefixes of the branches the official HS-Pose builds only in training.
TRAINING_ONLY_PREFIXES = ("point_mlp.", "recon_head.", "box_face_head.")

_SEQUENTIAL = {
    # official Sequential index → (our module, linear/norm, position)
    "conv1d_block": ("point_mlp", {0: ("linears", 0), 1: ("norms", 0), 3: ("linears", 1), 4: ("norms", 1),
                                   6: ("linears", 2), 7: ("norms", 2)}),
    "recon_head": ("recon_head", {0: ("mlp.linears", 0), 1: ("mlp.norms", 0), 3: ("out", None)}),
    "face_head": ("box_face_head", {0: ("mlp.linears", 0), 1: ("mlp.norms", 0), 3: ("mlp.linears", 1),
                                    4: ("mlp.norms", 1), 6: ("mlp.linears", 2), 7: ("mlp.norms", 2),
                                    9: ("out", None)}),
}
_HEADS = {"rot_green": "rot_y_head", "rot_red": "rot_x_head", "ts": "ts_head"}
_LAYER_PARTS = {"weights": "graph_conv.weights", "bias": "graph_conv.bias", "directions": "graph_conv.directions",
                "STE_layer.weight": "ste.weight", "resconv.weight": "ste.weight",
                "conv2.weight": "context.linear.weight"}


def _our_name(key: str) -> str | None:
    parts = key.split(".")
    if parts[0] in _HEADS:
        return ".".join([_HEADS[parts[0]], *parts[1:]])
    if parts[0] != "face_recon":
        return None
    rest = parts[1:]
    m = re.fullmatch(r"conv_(\d)", rest[0])
    if m:
        part = _LAYER_PARTS.get(".".join(rest[1:]))
        return f"encoder.conv{m.group(1)}.{part}" if part else None
    if re.fullmatch(r"bn\d", rest[0]):
        return ".".join(["encoder", *rest])
    if rest[0] in _SEQUENTIAL and len(rest) >= 3 and rest[1].isdigit():
        module, table = _SEQUENTIAL[rest[0]]
        where = table.get(int(rest[1]))
        if where is None:
            return None
        name, position = where
        prefix = f"{module}.{name}" if position is None else f"{module}.{name}.{position}"
        return ".".join([prefix, *rest[2:]])
    return None


def official_config_name(state_dict: Mapping[str, Tensor]) -> str:
    """``"hspose"`` if the dict has HS-layer parameters (STE / ORL), else ``"gpv"``."""
    return "hspose" if any("STE_layer" in k or "resconv" in k for k in state_dict) else "gpv"


def _unwrap(state_dict: Mapping) -> Mapping[str, Tensor]:
    if "posenet_state_dict" in state_dict:
        state_dict = state_dict["posenet_state_dict"]
    if not isinstance(state_dict, Mapping) or not all(isinstance(v, Tensor) for v in state_dict.values()):
        raise ValueError("expected a state dict of tensors (or an official checkpoint with 'posenet_state_dict')")
    return state_dict


def convert_official_state_dict(state_dict: Mapping) -> OrderedDict:
    """Map an official ``posenet_state_dict`` onto hspose names (see the module docstring).

    Raises:
        ValueError: listing every key that has no counterpart, and every tensor whose shape does
            not fit the architecture the keys describe (HS-Pose, or GPV-Pose without STE/ORL).
    """
    from hspose.model.hspose import HSPose, HSPoseConfig  # local: convert is imported by the model package

    state_dict = _unwrap(state_dict)
    stripped = OrderedDict()
    for key, value in state_dict.items():
        name = key
        for prefix in ("module.", "posenet."):
            if name.startswith(prefix):
                name = name[len(prefix):]
        stripped[name] = value

    config = HSPoseConfig.preset("D0" if official_config_name(stripped) == "hspose" else "A0")
    with torch.device("meta"):
        expected = {k: tuple(v.shape) for k, v in HSPose(config).state_dict().items()}

    converted, unknown, mismatched = OrderedDict(), [], []
    for key, value in stripped.items():
        name = _our_name(key)
        if name is None or name not in expected:
            unknown.append(key)
            continue
        if value.dim() == 3 and value.shape[-1] == 1 and len(expected[name]) == 2:
            value = value[..., 0]
        if tuple(value.shape) != expected[name]:
            mismatched.append(f"{key} {tuple(value.shape)} → {name} expects {expected[name]}")
            continue
        if name in converted:
            raise ValueError(f"two official keys map to {name!r} (both resconv and STE_layer present?)")
        converted[name] = value
    problems = []
    if unknown:
        problems.append(f"unknown keys: {', '.join(unknown)}")
    if mismatched:
        problems.append(f"wrong shapes: {'; '.join(mismatched)}")
    missing = [k for k in expected if k not in converted and not k.startswith(TRAINING_ONLY_PREFIXES)]
    if missing:
        problems.append(f"missing keys: {', '.join(missing)}")
    if problems:
        raise ValueError("cannot convert official state dict — " + " | ".join(problems))
    return converted
