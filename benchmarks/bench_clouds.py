"""The clouds the speed benchmarks time on, as batched ``PoseSample`` s (labels included, for training).

- ``recorded``: the ten clouds of the official parity cases (``tests/data_files/parity``, the
  ``hspose_k10`` box and mixed cases: every category, with their ground-truth poses), cycled to
  the batch size; every repeat past the first ten gets 1 mm Gaussian jitter, so that no two clouds
  of a batch are bit-identical. Their model points (which the parity files do not hold) are drawn
  uniformly in each ground-truth box.
- ``depth``: clouds cropped from synthetic RGB-D frames by ``hspose.data.PoseDataset`` (masks with
  the loader's noise, back-projection, 1,028 sampled points), rendered by ``hspose synth`` with its
  sensor model: millimetre depth with disparity quantisation, axial noise, holes and edge artefacts.
  Needs ``--data ROOT``, a prepared synthetic root (``hspose synth`` then ``hspose prepare``).
- ``synthetic``: box-shaped clouds, uniform inside each box, with exact labels (the training
  benchmark's former inputs).
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from hspose.structures import PoseSample

__all__ = ["CLOUDS", "cloud_batch", "box_batch"]

CLOUDS = ("recorded", "depth", "synthetic")
_PARITY_CASES = ("box_b4", "mixed_b6")


def _tests_on_path() -> None:
    """The recorded cases and the box clouds are shared with the tests: import them from ``tests/``."""
    tests = str(Path(__file__).resolve().parents[1] / "tests")
    if tests not in sys.path:
        sys.path.insert(0, tests)


def box_batch(batch: int, num_points: int = 1028, seed: int = 0) -> PoseSample:
    """Box-shaped clouds with exact labels, every category and a symmetric class among them
    (``tests/box_clouds.py``, with 1,024 model points)."""
    _tests_on_path()
    from box_clouds import box_batch as boxes

    return boxes(batch, num_points, seed, model_points=1024)


def _recorded(batch: int, seed: int) -> PoseSample:
    _tests_on_path()
    from parity_data import load_case

    cases = [load_case("hspose_k10", name) for name in _PARITY_CASES]

    def stacked(key: str) -> torch.Tensor:
        return torch.cat([torch.from_numpy(case[key]) for case in cases])

    points, category = stacked("points").float(), stacked("category").long()
    rotation, translation = stacked("gt_R").float(), stacked("gt_t").float()
    size, mean_size, symmetry = stacked("gt_size").float(), stacked("mean_shape").float(), stacked("sym").float()
    g = torch.Generator().manual_seed(seed)
    pick = torch.arange(batch) % points.shape[0]
    points = points[pick].clone()
    repeat = torch.arange(batch) >= len(category)
    points[repeat] += 0.001 * torch.randn(int(repeat.sum()), *points.shape[1:], generator=g)
    size = size[pick]
    model_points = (torch.rand(batch, 1024, 3, generator=g) - 0.5) * size.unsqueeze(1)
    return PoseSample(points, category[pick], rotation[pick], translation[pick], size, mean_size[pick],
                      symmetry[pick], model_points)


def _depth(batch: int, root, seed: int) -> PoseSample:
    from hspose.data.datasets import PoseDataset

    if root is None:
        raise SystemExit("--clouds depth needs --data ROOT: a prepared synthetic root "
                         "(hspose synth --out ROOT ..., then hspose prepare --root ROOT)")
    dataset = PoseDataset(root, "Real", "train", seed=seed)
    samples = [dataset[i % len(dataset)] for i in range(batch)]
    return PoseSample(*(torch.stack(parts) for parts in zip(*samples)))


def cloud_batch(kind: str, batch: int, root=None, seed: int = 0) -> PoseSample:
    """``batch`` clouds of the given kind (see the module docstring), on the CPU."""
    if kind == "recorded":
        return _recorded(batch, seed)
    if kind == "depth":
        return _depth(batch, root, seed)
    if kind == "synthetic":
        return box_batch(batch, seed=seed)
    raise ValueError(f"unknown clouds {kind!r}; known: {', '.join(CLOUDS)}")
