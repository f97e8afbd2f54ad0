"""Batched, seeded training augmentation on a ``PoseSample`` batch (docs/design.md §3.3), outside the model.

Steps, in order, each with its own per-sample Bernoulli draw: box scaling (p 0.3), rotation /
translation perturbation (p 0.3), box-cage deformation of bowls and mugs (p 0.3), outward point
stretch (p 0.2). All parameters are drawn for every sample from the explicit generator, whether
or not a step applies, so the stream of random numbers does not depend on the data.

Every geometric step keeps the labels consistent with the points: the object-frame coordinates
``Rᵀ(P − t)`` of the points and ``model_points`` transform the same way, and sizes are recomputed
from the transformed model points (the fix of docs/design.md §7.1). Only the point stretch leaves
the labels unchanged, by design (docs/design.md §7.9).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from hspose.categories import MUG_ID, category_id
from hspose.structures import PoseSample

__all__ = [
    "Augmenter",
    "scale_box",
    "perturb_pose",
    "deform_box_cage",
    "stretch_points",
    "euler_zyx",
    "CAGE_CATEGORIES",
]

CAGE_CATEGORIES = (category_id("bowl"), MUG_ID)


def _uniform(shape, low, high, generator, like: Tensor) -> Tensor:
    return torch.rand(shape, generator=generator, dtype=like.dtype, device=like.device) * (high - low) + low


def _object_frame(points: Tensor, rotation: Tensor, translation: Tensor) -> Tensor:
    """(B, N, 3) Rᵀ(P − t) as row vectors: (P − t) R."""
    return (points - translation[:, None, :]) @ rotation


def _camera_frame(local: Tensor, rotation: Tensor, translation: Tensor) -> Tensor:
    return local @ rotation.transpose(1, 2) + translation[:, None, :]


def euler_zyx(angles: Tensor) -> Tensor:
    """(B, 3) angles (x, y, z) radians → (B, 3, 3) Rz·Ry·Rx."""
    cx, cy, cz = torch.cos(angles).unbind(-1)
    sx, sy, sz = torch.sin(angles).unbind(-1)
    one, zero = torch.ones_like(cx), torch.zeros_like(cx)
    rx = torch.stack([one, zero, zero, zero, cx, -sx, zero, sx, cx], -1).view(-1, 3, 3)
    ry = torch.stack([cy, zero, sy, zero, one, zero, -sy, zero, cy], -1).view(-1, 3, 3)
    rz = torch.stack([cz, -sz, zero, sz, cz, zero, zero, zero, one], -1).view(-1, 3, 3)
    return rz @ ry @ rx


def scale_box(sample: PoseSample, factors: Tensor, apply: Tensor) -> PoseSample:
    """Scale the object along its own axes by ``factors`` (B, 3) where ``apply`` (B,) bool.

    For y-rotationally symmetric samples (``symmetry[:, 0] == 1``) x and z use their mean, so the
    object stays round.
    """
    symmetric = sample.symmetry[:, 0] > 0.5
    xz = 0.5 * (factors[:, 0] + factors[:, 2])
    factors = torch.where(symmetric[:, None], torch.stack([xz, factors[:, 1], xz], -1), factors)
    factors = torch.where(apply[:, None], factors, torch.ones_like(factors))
    local = _object_frame(sample.points, sample.rotation, sample.translation) * factors[:, None, :]
    return sample._replace(
        points=_camera_frame(local, sample.rotation, sample.translation),
        size=sample.size * factors,
        model_points=sample.model_points * factors[:, None, :],
    )


def perturb_pose(sample: PoseSample, rotation: Tensor, shift: Tensor, apply: Tensor) -> PoseSample:
    """P' = Rm(P + dt), R' = Rm R, t' = Rm(t + dt) where ``apply``; object-frame coordinates are unchanged."""
    eye = torch.eye(3, dtype=rotation.dtype, device=rotation.device).expand_as(rotation)
    rotation = torch.where(apply[:, None, None], rotation, eye)
    shift = torch.where(apply[:, None], shift, torch.zeros_like(shift))
    points = (sample.points + shift[:, None, :]) @ rotation.transpose(1, 2)
    translation = ((sample.translation + shift)[:, None, :] @ rotation.transpose(1, 2))[:, 0]
    return sample._replace(points=points, rotation=rotation @ sample.rotation, translation=translation)


def _cage_factor(y: Tensor, height: Tensor, up: Tensor, down: Tensor) -> Tensor:
    """x/z factor linear in object-frame y: ``down`` at y = −h/2, ``up`` at y = +h/2."""
    return (y + height[:, None] / 2) / height[:, None] * (up - down)[:, None] + down[:, None]


def deform_box_cage(sample: PoseSample, up: Tensor, down: Tensor, apply: Tensor) -> PoseSample:
    """Box-cage deformation (bowl and mug only, the caller's ``apply`` must say so).

    x and z of the metric object-frame points are scaled by a factor linear in y; the model points
    get the same metric deformation and the new size is their extent (the official code mixed the
    NOCS-unit model with the metric height, docs/design.md §7.1).
    """
    model = sample.model_points
    if model.shape[1] == 0:
        if bool(apply.any()):
            raise ValueError("the box-cage deformation needs model points to size the deformed box; "
                             "the batch has none (set p_cage=0 or provide model_points)")
        return sample
    height = sample.size[:, 1].clamp_min(1e-9)
    local = _object_frame(sample.points, sample.rotation, sample.translation)
    factor = _cage_factor(local[..., 1], height, up, down)
    model_factor = _cage_factor(model[..., 1], height, up, down)
    gate = apply[:, None]
    factor = torch.where(gate, factor, torch.ones_like(factor))
    model_factor = torch.where(gate, model_factor, torch.ones_like(model_factor))
    scale_xz = torch.stack([factor, torch.ones_like(factor), factor], -1)
    model_xz = torch.stack([model_factor, torch.ones_like(model_factor), model_factor], -1)
    new_model = model * model_xz
    new_size = new_model.amax(dim=1) - new_model.amin(dim=1)
    return sample._replace(
        points=_camera_frame(local * scale_xz, sample.rotation, sample.translation),
        model_points=new_model,
        size=torch.where(apply[:, None], new_size, sample.size),
    )


def stretch_points(sample: PoseSample, noise: Tensor, apply: Tensor) -> PoseSample:
    """P' = P + noise ⊙ (P − t), noise (B, N, 3) ≥ 0; labels unchanged (official ``aug_pc``)."""
    noise = torch.where(apply[:, None, None], noise, torch.zeros_like(noise))
    points = sample.points + noise * (sample.points - sample.translation[:, None, :])
    return sample._replace(points=points)


class Augmenter:
    """The official augmentation with its probabilities and ranges as arguments.

    Call with a batched ``PoseSample`` (points (B, N, 3), rotation (B, 3, 3), …) and a
    ``torch.Generator`` on the samples' device.
    """

    def __init__(
        self,
        p_box: float = 0.3,
        p_pose: float = 0.3,
        p_cage: float = 0.3,
        p_stretch: float = 0.2,
        *,
        box_range: tuple[float, float] = (0.8, 1.2),
        max_angle_deg: float = 15.0,
        max_shift: float = 0.05,
        cage_range: tuple[float, float] = (0.8, 1.2),
        max_stretch: float = 0.2,
        cage_categories: tuple[int, ...] = CAGE_CATEGORIES,
    ):
        for name, p in (("p_box", p_box), ("p_pose", p_pose), ("p_cage", p_cage), ("p_stretch", p_stretch)):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {p}")
        self.p_box, self.p_pose, self.p_cage, self.p_stretch = p_box, p_pose, p_cage, p_stretch
        self.box_range, self.cage_range = box_range, cage_range
        self.max_angle = math.radians(max_angle_deg)
        self.max_shift, self.max_stretch = max_shift, max_stretch
        self.cage_categories = tuple(cage_categories)

    @torch.no_grad()
    def __call__(self, sample: PoseSample, generator: torch.Generator) -> PoseSample:
        points = sample.points
        if points.ndim != 3 or points.shape[-1] != 3:
            raise ValueError(f"Augmenter needs a batched sample, points (B, N, 3); got {tuple(points.shape)}")
        b, n = points.shape[:2]
        like = points
        draws = torch.rand((b, 4), generator=generator, dtype=like.dtype, device=like.device)
        box = _uniform((b, 3), *self.box_range, generator, like)
        angles = _uniform((b, 3), -self.max_angle, self.max_angle, generator, like)
        shift = _uniform((b, 3), -self.max_shift, self.max_shift, generator, like)
        up = _uniform((b,), *self.cage_range, generator, like)
        down = _uniform((b,), *self.cage_range, generator, like)
        noise = _uniform((b, n, 3), 0.0, self.max_stretch, generator, like)
        cage_ok = torch.zeros(b, dtype=torch.bool, device=like.device)
        for category in self.cage_categories:
            cage_ok |= sample.category == category
        sample = scale_box(sample, box, draws[:, 0] < self.p_box)
        sample = perturb_pose(sample, euler_zyx(angles), shift, draws[:, 1] < self.p_pose)
        sample = deform_box_cage(sample, up, down, (draws[:, 2] < self.p_cage) & cage_ok)
        return stretch_points(sample, noise, draws[:, 3] < self.p_stretch)
