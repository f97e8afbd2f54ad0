"""Synthetic batches with exact labels for the loss tests: box-surface clouds and perfect predictions."""

from __future__ import annotations

import torch
from torch import Tensor

from hspose.categories import mean_size_table, symmetry_flags
from hspose.losses.box_voting import XYZ_FROM_OFFICIAL, face_targets
from hspose.losses.symmetry import symmetry_kinds
from hspose.structures import AuxOutput, PoseOutput, PoseSample

# symmetry overrides: a mug with its handle hidden counts as y-symmetric
HIDDEN_HANDLE_MUG = "mug_hidden"


def random_rotation(batch: int, generator: torch.Generator, dtype=torch.float64) -> Tensor:
    q = torch.randn(batch, 4, generator=generator, dtype=dtype)
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - z * w),
            2 * (x * z + y * w),
            2 * (x * y + z * w),
            1 - 2 * (x * x + z * z),
            2 * (y * z - x * w),
            2 * (x * z - y * w),
            2 * (y * z + x * w),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(batch, 3, 3)


def rotation_about_y(angle: float, dtype=torch.float64) -> Tensor:
    c, s = torch.cos(torch.tensor(angle, dtype=dtype)), torch.sin(torch.tensor(angle, dtype=dtype))
    one, zero = torch.ones((), dtype=dtype), torch.zeros((), dtype=dtype)
    return torch.stack([c, zero, s, zero, one, zero, -s, zero, c]).reshape(3, 3)


def make_sample(categories, num_points: int = 64, seed: int = 0, dtype=torch.float64) -> PoseSample:
    """Points on the visible-or-not surface of a box per sample (uniform over the 6 faces)."""
    g = torch.Generator().manual_seed(seed)
    batch = len(categories)
    ids = [5 if c == HIDDEN_HANDLE_MUG else int(c) for c in categories]
    sym = torch.stack(
        [
            torch.from_numpy(symmetry_flags(i, handle_visible=c != HIDDEN_HANDLE_MUG))
            for i, c in zip(ids, categories)
        ]
    ).to(dtype)
    mean = torch.from_numpy(mean_size_table()[ids]).to(dtype)
    size = 0.05 + 0.3 * torch.rand(batch, 3, generator=g, dtype=dtype)
    rotation = random_rotation(batch, g, dtype)
    translation = torch.stack(
        [
            0.4 * torch.rand(batch, generator=g, dtype=dtype) - 0.2,
            0.4 * torch.rand(batch, generator=g, dtype=dtype) - 0.2,
            0.5 + 0.7 * torch.rand(batch, generator=g, dtype=dtype),
        ],
        dim=-1,
    )
    local = (torch.rand(batch, num_points, 3, generator=g, dtype=dtype) - 0.5) * size.unsqueeze(1)
    axis = torch.randint(0, 3, (batch, num_points), generator=g)
    side = torch.randint(0, 2, (batch, num_points), generator=g).to(dtype) - 0.5
    on_face = side * size.gather(1, axis)
    local = local.scatter(2, axis.unsqueeze(-1), on_face.unsqueeze(-1))
    points = local @ rotation.transpose(-1, -2) + translation.unsqueeze(1)
    return PoseSample(
        points,
        torch.tensor(ids),
        rotation,
        translation,
        size,
        mean,
        sym,
        torch.zeros(batch, 0, 3, dtype=dtype),
    )


def reflected_cloud(target: PoseSample) -> Tensor:
    """The symmetry-reconstruction target built directly from its definition (zeros where excluded)."""
    y_rotation, xy_reflection, identity = symmetry_kinds(target.symmetry)
    canonical = (target.points - target.translation.unsqueeze(1)) @ target.rotation
    rows = []
    for b in range(canonical.shape[0]):
        if y_rotation[b]:
            flip = canonical.new_tensor([-1.0, 1.0, -1.0])
        elif xy_reflection[b]:
            flip = canonical.new_tensor([1.0, 1.0, -1.0])
        elif identity[b]:
            rows.append(target.points[b])
            continue
        else:
            rows.append(torch.zeros_like(target.points[b]))
            continue
        rows.append((canonical[b] * flip) @ target.rotation[b].T + target.translation[b])
    return torch.stack(rows)


def perfect_output(target: PoseSample) -> PoseOutput:
    """Predictions equal to the ground truth, confidences 1 (the value every confidence target takes)."""
    faces = face_targets(target.points, target.rotation, target.translation, target.size)
    official_from_xyz = [XYZ_FROM_OFFICIAL.index(i) for i in range(6)]
    normal = faces.normal.unsqueeze(1).expand(-1, target.points.shape[1], -1, -1)[:, :, official_from_xyz]
    distance = faces.distance[:, :, official_from_xyz]
    batch = target.points.shape[0]
    ones = torch.ones(batch, dtype=target.points.dtype)
    aux = AuxOutput(reflected_cloud(target), normal.clone(), distance.clone(), torch.ones_like(distance))
    return PoseOutput(
        target.rotation[..., 1].clone(),
        target.rotation[..., 0].clone(),
        ones.clone(),
        ones.clone(),
        target.translation.clone(),
        target.size - target.mean_size,
        target.size.clone(),
        target.rotation.clone(),
        aux,
    )
