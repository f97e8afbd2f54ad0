"""Box-face terms: per-point face normals, distances and confidences, and the bbox voting terms
(official ``recon_per_p``, ``recon_p_f``, ``recon_point_{vote,r,t,s,self}``; ``losses/recon_loss.py``).

The face head predicts, for every point and each of the 6 box faces, the face's unit normal, the
point's distance to it and a confidence. The network emits the faces in the official order
``y+, x+, z+, x−, z−, y−``; :func:`to_xyz_order` turns that into ``x+, y+, z+, x−, y−, z−`` so face
``i`` (``i+3``) is the + (−) face of object axis ``i``. Every term is a sum over the valid faces of
a per-face value, divided by 6·B. Validity is per axis pair, see
:func:`hspose.losses._common.face_valid_mask`.

Voting: each point votes for a point on a face, ``q = p + d̂·n̂``. A plane ``z = a·x + b·y + c`` is
fitted to the votes of each face by weighted least squares, weights the (detached) confidences.
The fit uses the normal equations in O(N) (never an N×N diagonal weight matrix), centred on the
weighted mean, which gives the same plane as the official uncentred 3×3 system but is far better
conditioned. Faces that are masked out, or whose votes do not determine a plane (no weight, or
votes along a line in x–y), are replaced by a harmless plane *before* any division and drop out
of every term, so they cannot turn the batch into NaN (the official vectorised code fitted every
face and made all five terms NaN when one masked-out fit failed).

Official plane-offset sign (kept by default for parity). The official fit returns the normal
``dn/‖dn‖ = sign(c)·(a, b, −1)/√(a²+b²+1)`` but the offset ``c/√(a²+b²+1)`` without that sign, so
``|n·T̂ + offset|`` is the distance from T̂ to the plane only when ``c ≥ 0``; for planes with a
negative z-intercept (steep faces off the optical axis) it is the distance to the plane mirrored
through the camera origin, and the translation and size voting terms are not zero at the ground
truth. The recorded official values contain such faces. ``official_offset_sign=False`` uses the
offset that belongs to the normal (``|c|/√(a²+b²+1)`` before the sign flip).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from hspose.geometry.rotation import orthogonalize_axes
from hspose.losses._common import canonical_points
from hspose.structures import AuxOutput, PoseOutput, PoseSample

__all__ = [
    "XYZ_FROM_OFFICIAL",
    "to_xyz_order",
    "FacePrediction",
    "face_prediction",
    "FaceTargets",
    "face_targets",
    "face_normal_loss",
    "face_distance_loss",
    "face_confidence_loss",
    "FacePlanes",
    "fit_face_planes",
    "BoxVotes",
    "box_vote_losses",
]

# Official face order y+, x+, z+, x-, z-, y-  →  x+, y+, z+, x-, y-, z-.
XYZ_FROM_OFFICIAL = (1, 0, 2, 3, 5, 4)
# exp(-303.5 ‖n̂ d̂ − n d‖²): the per-point face-confidence target (≈ 0 beyond ~10 cm of error).
_FACE_CONFIDENCE_SHARPNESS = 303.5
# Plane fits whose x–y vote spread is this anisotropic (λ_min/λ_max ≲ 4e-6) count as undetermined.
_MIN_SPREAD_RATIO = 1e-6
_MIN_TOTAL_WEIGHT = 1e-12


def to_xyz_order(face_tensor: Tensor) -> Tensor:
    """Reorder dim 2 of a (B, N, 6, ...) face tensor from the official order to x+, y+, z+, x−, y−, z−."""
    return face_tensor[:, :, list(XYZ_FROM_OFFICIAL)]


class FacePrediction(NamedTuple):
    """The face head's per-point outputs in xyz face order (x+, y+, z+, x−, y−, z−)."""

    normal: Tensor  # (B, N, 6, 3) unit normals
    distance: Tensor  # (B, N, 6)
    confidence: Tensor  # (B, N, 6) in (0, 1)


def face_prediction(aux: AuxOutput) -> FacePrediction:
    """The model's training-branch outputs (official face order) as a :class:`FacePrediction`."""
    return FacePrediction(to_xyz_order(aux.face_normal), to_xyz_order(aux.face_distance),
                          to_xyz_order(aux.face_confidence))


def _pairs_to_faces(pairs: Tensor) -> Tensor:
    """(B, 3) per-axis values/flags → (B, 6) per-face (+ faces then − faces)."""
    return torch.cat([pairs, pairs], dim=-1)


def _valid_sum(per_face: Tensor, valid: Tensor) -> Tensor:
    return torch.where(valid, per_face, torch.zeros_like(per_face)).sum()


class FaceTargets(NamedTuple):
    normal: Tensor  # (B, 6, 3) outward unit normals of the GT box faces, camera frame
    distance: Tensor  # (B, N, 6) distance of each point to each GT face plane, along its normal


def face_targets(points: Tensor, gt_rotation: Tensor, gt_translation: Tensor, gt_size: Tensor) -> FaceTargets:
    """GT faces, x+, y+, z+, x−, y−, z−: normals ``±R[:, i]``, distances ``s_i/2 ∓ p_c,i``.

    ``p_c = Rᵀ(p − t)``; returns normals (B, 6, 3) and distances (B, N, 6).
    """
    axes = gt_rotation.transpose(-1, -2)  # rows = object axes in the camera frame
    canonical = canonical_points(points, gt_rotation, gt_translation)
    half = gt_size.unsqueeze(-2) / 2.0
    return FaceTargets(
        torch.cat([axes, -axes], dim=-2), torch.cat([half - canonical, half + canonical], dim=-1)
    )


def face_normal_loss(face_normal: Tensor, target: FaceTargets, valid_pairs: Tensor) -> Tensor:
    """Σ_valid faces mean_n (1 − n̂·n) / 6B. face_normal (B,N,6,3) in xyz order; valid_pairs (B,3)."""
    cosine = (face_normal * target.normal.unsqueeze(1)).sum(-1)  # (B, N, 6)
    per_face = (1.0 - cosine).mean(1)
    return _valid_sum(per_face, _pairs_to_faces(valid_pairs)) / (6 * face_normal.shape[0])


def face_distance_loss(face_distance: Tensor, target: FaceTargets, valid_pairs: Tensor) -> Tensor:
    """Σ_valid faces mean_n |d̂ − d| / 6B. face_distance (B,N,6) in xyz order."""
    per_face = (face_distance - target.distance).abs().mean(1)
    return _valid_sum(per_face, _pairs_to_faces(valid_pairs)) / (6 * face_distance.shape[0])


def face_confidence_loss(
    face_confidence: Tensor,
    face_normal: Tensor,
    face_distance: Tensor,
    target: FaceTargets,
    valid_pairs: Tensor,
) -> Tensor:
    """Σ_valid faces mean_n |σ̂ − exp(−303.5‖n̂d̂ − n d‖²)| / 6B.

    The target is built from the non-detached n̂, d̂ (as the official code does), so this term
    also moves the normals and distances.
    """
    offset = face_normal * face_distance.unsqueeze(-1) - target.normal.unsqueeze(
        1
    ) * target.distance.unsqueeze(-1)
    goal = torch.exp(-_FACE_CONFIDENCE_SHARPNESS * offset.square().sum(-1))
    per_face = (goal - face_confidence).abs().mean(1)
    return _valid_sum(per_face, _pairs_to_faces(valid_pairs)) / (6 * face_confidence.shape[0])


class FacePlanes(NamedTuple):
    """Planes ``z = a x + b y + c`` fitted per face; all (B, 6) except ``normal`` and ``dn`` (B, 6, 3)."""

    normal: Tensor  # the official ``normal_n``: sign(c)·(a, b, −1)/√(a²+b²+1)
    dn: Tensor  # c·(a, b, −1)/(a²+b²+1): minus the foot of the perpendicular from the camera origin
    offset: Tensor  # the official ``for_p2plane``: c/√(a²+b²+1)
    plane_offset: Tensor  # |c|/√(a²+b²+1): normal·x + plane_offset = 0 on the plane
    fitted: Tensor  # bool: the face was valid and its votes determined a plane


def fit_face_planes(votes: Tensor, weights: Tensor, valid: Tensor) -> FacePlanes:
    """Weighted least-squares plane per face through the votes.

    Args:
        votes (B, N, F, 3) points voted onto each face; weights (B, N, F) non-negative;
        valid (B, F) bool, the faces to fit (the others get a placeholder plane, ``fitted`` False).
    """
    weights = weights.to(votes.dtype)
    total = weights.sum(1)  # (B, F)
    has_weight = total > _MIN_TOTAL_WEIGHT
    safe_total = torch.where(has_weight, total, torch.ones_like(total))
    mean = (weights.unsqueeze(-1) * votes).sum(1) / safe_total.unsqueeze(-1)  # (B, F, 3)
    centred = votes - mean.unsqueeze(1)
    x, y, z = centred.unbind(-1)
    wx, wy = weights * x, weights * y
    sxx, sxy, syy = (wx * x).sum(1), (wx * y).sum(1), (wy * y).sum(1)  # Aᵀ(w⊙A), centred
    sxz, syz = (wx * z).sum(1), (wy * z).sum(1)
    det = sxx * syy - sxy * sxy
    spread = sxx + syy
    fitted = valid & has_weight & (det.detach() > _MIN_SPREAD_RATIO * spread.detach().square())
    safe_det = torch.where(fitted, det, torch.ones_like(det))
    a = torch.where(fitted, (syy * sxz - sxy * syz) / safe_det, torch.zeros_like(det))
    b = torch.where(fitted, (sxx * syz - sxy * sxz) / safe_det, torch.zeros_like(det))
    c = torch.where(fitted, mean[..., 2] - a * mean[..., 0] - b * mean[..., 1], torch.ones_like(det))
    norm_sq = a * a + b * b + 1.0
    direction = torch.stack([a, b, -torch.ones_like(a)], dim=-1)
    # dn / ‖dn‖ in the official code; that is sign(c)·direction/‖direction‖, defined for c = 0 too.
    sign = torch.where(c < 0, -torch.ones_like(c), torch.ones_like(c))
    normal = (sign / norm_sq.sqrt()).unsqueeze(-1) * direction
    dn = (c / (norm_sq + 1e-8)).unsqueeze(-1) * direction
    offset = c / norm_sq.sqrt()
    return FacePlanes(normal, dn, offset, sign * offset, fitted)


class BoxVotes(NamedTuple):
    """The five unweighted voting terms (each a sum over valid faces divided by 6·B)."""

    plane: Tensor
    rotation: Tensor
    translation: Tensor
    size: Tensor
    self_consistency: Tensor


def box_vote_losses(
    faces: FacePrediction,
    pose: PoseOutput,
    target: PoseSample,
    valid_pairs: Tensor,
    *,
    official_offset_sign: bool,
) -> BoxVotes:
    """Fit the 6 face planes from the votes and score them against the GT and the predicted pose.

    Args:
        faces: the face head's normals (B,N,6,3), distances and confidences (B,N,6), xyz face order.
        pose: the predicted axis_y, axis_x (B,3), conf_y, conf_x (B,) (detached here), translation
            and size (B,3, full extents); other fields are not read.
        target: the observed points (B,N,3) and the GT rotation (B,3,3), translation and size (B,3).
        valid_pairs: (B,3) bool (mugs' x faces excluded). official_offset_sign: see the module doc.
    Terms (n = fitted normal flipped to agree with the GT normal m, c its offset, "up"/"down" the
    + and − face of each axis):
        plane: mean_3 |dn − dn_gt|, ``dn_gt = −m (m·t + s_i/2)``;
        rotation: ``mean_3|n_up − e_i| + mean_3|n_down + e_i|`` with (e_x, e_y) the axes
        orthogonalised by confidence and ``e_z = e_x × e_y``;
        translation: ``| |n_down·T̂ + c_down| − |n_up·T̂ + c_up| |`` (T̂ halfway between the faces);
        size: ``|ŝ_i/2 − dist_up| + |ŝ_i/2 − dist_down|``;
        self_consistency: ``mean_3|n_up + n_down|`` plus ``|n_y·n_x|``, ``|n_y·n_z|`` on both sides.
    """
    points, gt_rotation, gt_translation, gt_size = target.points, target.rotation, target.translation, target.size
    axis_y, axis_x, translation, size = pose.axis_y, pose.axis_x, pose.translation, pose.size
    batch = points.shape[0]
    scale = 1.0 / (6 * batch)
    votes = points.unsqueeze(-2) + faces.distance.unsqueeze(-1) * faces.normal
    valid_faces = _pairs_to_faces(valid_pairs)
    planes = fit_face_planes(votes, faces.confidence.detach(), valid_faces)
    gt_normal = face_targets(points[:, :1], gt_rotation, gt_translation, gt_size).normal  # (B, 6, 3)

    flip = (planes.normal * gt_normal).sum(-1) < 0
    normal = torch.where(flip.unsqueeze(-1), -planes.normal, planes.normal)
    offset = planes.offset if official_offset_sign else planes.plane_offset
    offset = torch.where(flip, -offset, offset)
    faces_ok = planes.fitted
    pairs_ok = faces_ok[:, :3] & faces_ok[:, 3:]

    half_size = _pairs_to_faces(gt_size / 2.0)
    dn_gt = -gt_normal * ((gt_normal * gt_translation.unsqueeze(-2)).sum(-1) + half_size).unsqueeze(-1)
    plane = _valid_sum((planes.dn - dn_gt).abs().mean(-1), faces_ok) * scale

    new_y, new_x = orthogonalize_axes(axis_y, axis_x, pose.conf_y.detach(), pose.conf_x.detach())
    new_z = torch.cross(new_x, new_y, dim=-1)
    frame = torch.stack([new_x, new_y, new_z], dim=-2)  # rows e_x, e_y, e_z
    rotation = _valid_sum((normal - torch.cat([frame, -frame], dim=-2)).abs().mean(-1), faces_ok) * scale

    distance = ((normal * translation.unsqueeze(-2)).sum(-1) + offset).abs()  # (B, 6)
    dist_up, dist_down = distance[:, :3], distance[:, 3:]
    translation_term = _valid_sum((dist_down - dist_up).abs(), pairs_ok) * scale
    size_term = _valid_sum((_pairs_to_faces(size / 2.0) - distance).abs(), faces_ok) * scale

    up, down = normal[:, :3], normal[:, 3:]
    parallel = _valid_sum((up + down).abs().mean(-1), pairs_ok)
    # |n_y · n_i| for i = x, z, on the + side and on the − side.
    not_y = torch.tensor([True, False, True], device=points.device)
    vertical = (
        (torch.cat([up[:, 1:2].expand_as(up), down[:, 1:2].expand_as(down)], dim=-2) * normal).sum(-1).abs()
    )
    vertical_ok = faces_ok & _pairs_to_faces(not_y.expand_as(pairs_ok))
    vertical_ok = vertical_ok & torch.cat(
        [faces_ok[:, 1:2].expand(-1, 3), faces_ok[:, 4:5].expand(-1, 3)], dim=-1
    )
    self_term = (parallel + _valid_sum(vertical, vertical_ok)) * scale
    return BoxVotes(plane, rotation, translation_term, size_term, self_term)
