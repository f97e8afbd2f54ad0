"""Loading the official parity cases shipped in ``tests/data_files/parity``.

The repacked files store integer arrays as int16 and drop kNN tags the official code computes
twice with identical results; :func:`load_case` restores both so callers see the original arrays.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

PARITY_DIR = Path(__file__).parent / "data_files" / "parity"
CONFIGS = ("gpv_k10", "hspose_k10", "hspose_k20")
CASES = ("box_b4", "mixed_b6")
PRESET_OF_CONFIG = {"gpv_k10": "A0", "hspose_k10": "D0", "hspose_k20": "E0"}

_DUPLICATE_TAGS = {"conv0_orl": "conv0_rfp", "conv1_orl": "conv0_rfp", "conv3_orl": "conv2_orl"}


def load_case(config: str, case: str) -> dict[str, np.ndarray]:
    raw = np.load(PARITY_DIR / f"{config}__{case}.npz")
    data = {k: (raw[k].astype(np.int64) if raw[k].dtype == np.int16 else raw[k]) for k in raw.files}
    if config.startswith("hspose"):
        for tag, source in _DUPLICATE_TAGS.items():
            data[f"knn__{tag}"] = data[f"knn__{source}"]
    return data


def recorded_neighbors(data: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """The ``neighbors`` mapping of HSPose.forward, built from a case's recorded indices."""
    out = {k[len("knn__"):]: torch.from_numpy(v) for k, v in data.items() if k.startswith("knn__")}
    for key in ("pool1_keep", "pool2_keep", "upsample_nn1", "upsample_nn2"):
        out[key] = torch.from_numpy(data[key])
    return out


def all_cases():
    return [(c, k) for c in CONFIGS for k in CASES]
