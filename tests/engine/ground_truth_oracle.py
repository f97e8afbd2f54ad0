"""A ground-truth oracle model for the evaluation tests (a uniquely named helper module)."""

import types

import numpy as np
import torch
from torch import nn

# A cloud counts as lying in a ground-truth box when this share of its points is inside the box
# grown by 5 % (sensor noise and mask edges put a few points outside, the outlier study 30 %).
INSIDE_SHARE, GROWTH = 0.5, 1.05


class GroundTruthOracle(nn.Module):
    """Answers each cloud with the (optionally perturbed) pose of the ground-truth object of its
    category that holds most of its points in the frame being evaluated; a cloud in no such box
    (a spurious detection) gets a box at (5, 5, 10) m. That overlaps nothing, even by the legacy
    NOCS IoU, which is positive for many disjoint boxes but 0 when a corner's coordinate range
    misses the other's (every coordinate here is above 4.9 m, the scenes' below 2 m)."""

    def __init__(self, frames, perturb=None):
        super().__init__()
        self.anchor = nn.Parameter(torch.zeros(1))  # evaluate_model reads the device from it
        self.config = types.SimpleNamespace(pool_rate=4)
        # evaluate_model runs one forward per frame, in order (every frame here has a detection),
        # so the n-th call is frame n modulo their count (a job evaluates the split several times).
        self.calls = 0
        self.truth = []
        for frame in frames:
            scale = np.cbrt(np.linalg.det(frame.gt_RTs[:, :3, :3]))
            self.truth.append([(int(category), frame.gt_RTs[k, :3, :3] / scale[k], frame.gt_RTs[k, :3, 3],
                                frame.gt_scales[k] * scale[k]) for k, category in enumerate(frame.gt_class_ids - 1)])
        self.perturb = perturb
        self.answers = {"matched": 0, "spurious": 0}

    def forward(self, points, category, generator=None, neighbors=None, **_):
        truth = self.truth[self.calls % len(self.truth)]
        self.calls += 1
        rotations, translations, sizes = [], [], []
        for cloud, c in zip(points.double().numpy(), category.tolist()):
            shares = [(np.abs((cloud - t) @ r / (s / 2)) <= GROWTH).all(axis=1).mean() if k == c else 0.0
                      for k, r, t, s in truth] + [0.0]
            best = int(np.argmax(shares))
            if shares[best] >= INSIDE_SHARE:
                assert sorted(shares)[-2] < INSIDE_SHARE, "a cloud lies in two ground-truth boxes"
                _, r, t, s = truth[best]
                if self.perturb is not None:
                    r, t, s = self.perturb(r, t, s, c)
                self.answers["matched"] += 1
            else:
                r, t, s = np.eye(3), np.array([5.0, 5.0, 10.0]), np.full(3, 0.1)
                self.answers["spurious"] += 1
            rotations.append(r)
            translations.append(t)
            sizes.append(s)
        as_tensor = lambda a: torch.as_tensor(np.array(a), dtype=torch.float32)  # noqa: E731
        return types.SimpleNamespace(rotation=as_tensor(rotations), translation=as_tensor(translations),
                                     size=as_tensor(sizes))
