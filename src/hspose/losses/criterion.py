"""The HS-Pose training criterion: every official ``PoseNet_only`` term, named and weighted.

>>> criterion = HSPoseCriterion()
>>> terms = criterion(output, batch)      # {"axis_y_l1": tensor(…), …}, each already weighted
>>> loss = sum(terms.values())

A term whose weight is 0 is not computed and not returned. :data:`OFFICIAL_LOSS_NAMES` maps the
official term names (``Rot1`` … ``Prop_sym_rt``) to ours; the default weights are the official
ones (``config/config.py``), so ``terms[OFFICIAL_LOSS_NAMES[name]]`` equals the official value.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from torch import Tensor

from hspose.losses import box_voting, pose, symmetry
from hspose.losses._common import face_valid_mask, rotational_y
from hspose.losses.geometry import geometric_point_loss
from hspose.structures import PoseOutput, PoseSample

__all__ = ["LossWeights", "HSPoseCriterion", "OFFICIAL_LOSS_NAMES", "TERM_NAMES"]

OFFICIAL_LOSS_NAMES: dict[str, str] = {
    "Rot1": "axis_y_l1",
    "Rot1_cos": "axis_y_cosine",
    "Rot2": "axis_x_l1",
    "Rot2_cos": "axis_x_cosine",
    "Rot_r_a": "axis_orthogonality",
    "Tran": "translation",
    "Size": "size_residual",
    "R_con": "axis_confidence",
    "recon_per_p": "face_point",
    "recon_p_f": "face_confidence",
    "recon_point_vote": "box_vote_plane",
    "recon_point_r": "box_vote_rotation",
    "recon_point_t": "box_vote_translation",
    "recon_point_s": "box_vote_size",
    "recon_point_self": "box_vote_self",
    "geo_point": "geometric_point",
    "Prop_pm": "point_matching",
    "Prop_sym_recon": "symmetry_reconstruction",
    "Prop_sym_rt": "symmetry_pose",
}
TERM_NAMES: tuple[str, ...] = tuple(OFFICIAL_LOSS_NAMES.values())


@dataclass(frozen=True)
class LossWeights:
    """One weight per term; the defaults are the official HS-Pose weights. 0 disables a term.

    ``face_point`` (official ``recon_per_p``) is ``face_normal·normal + face_distance·distance``;
    it is skipped only when both weights are 0.
    """

    axis_y_l1: float = 8.0  # rot_1_w
    axis_y_cosine: float = 8.0  # rot_1_w
    axis_x_l1: float = 8.0  # rot_2_w
    axis_x_cosine: float = 8.0  # rot_2_w
    axis_orthogonality: float = 4.0  # rot_regular
    translation: float = 8.0  # tran_w
    size_residual: float = 8.0  # size_w
    axis_confidence: float = 1.0  # r_con_w
    face_normal: float = 3.0  # recon_n_w
    face_distance: float = 3.0  # recon_d_w
    face_confidence: float = 1.0  # recon_f_w
    box_vote_plane: float = 1.0  # recon_v_w
    box_vote_rotation: float = 1.0  # recon_bb_r_w
    box_vote_translation: float = 1.0  # recon_bb_t_w
    box_vote_size: float = 1.0  # recon_bb_s_w
    box_vote_self: float = 1.0  # recon_bb_self_w
    geometric_point: float = 1.0  # geo_p_w
    point_matching: float = 2.0  # prop_pm_w
    symmetry_reconstruction: float = 1.0  # prop_sym_w
    symmetry_pose: float = 1.0  # prop_sym_w

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or value < 0 or value != value:
                raise ValueError(f"LossWeights.{f.name} must be a non-negative number, got {value!r}")


_AUX_TERMS = (
    "face_point",
    "face_confidence",
    "box_vote_plane",
    "box_vote_rotation",
    "box_vote_translation",
    "box_vote_size",
    "box_vote_self",
    "symmetry_reconstruction",
    "symmetry_pose",
)
_VOTE_TERMS = {
    "box_vote_plane": "plane",
    "box_vote_rotation": "rotation",
    "box_vote_translation": "translation",
    "box_vote_size": "size",
    "box_vote_self": "self_consistency",
}


class HSPoseCriterion:
    """``criterion(output, target) -> dict[str, Tensor]`` of already-weighted terms (see module doc)."""

    def __init__(
        self,
        weights: LossWeights = LossWeights(),
        *,  # noqa: B008 (frozen dataclass)
        official_plane_offset: bool = True,
    ) -> None:
        self.weights = weights
        # True reproduces the official voting distance (see hspose.losses.box_voting); False fixes it.
        self.official_plane_offset = official_plane_offset

    def _weight(self, name: str) -> float:
        if name == "face_point":
            return max(self.weights.face_normal, self.weights.face_distance)
        return float(getattr(self.weights, name))

    def active_terms(self) -> tuple[str, ...]:
        return tuple(name for name in TERM_NAMES if self._weight(name) > 0)

    def __call__(self, output: PoseOutput, target: PoseSample) -> dict[str, Tensor]:
        w = self.weights
        active = set(self.active_terms())
        _check_batch(output, target, needs_aux=bool(active & set(_AUX_TERMS)))
        sym = target.symmetry
        valid_x = ~rotational_y(sym)
        gt_y, gt_x = target.rotation[..., 1], target.rotation[..., 0]
        terms: dict[str, Tensor] = {}

        if "axis_y_l1" in active:
            terms["axis_y_l1"] = w.axis_y_l1 * pose.axis_l1_loss(output.axis_y, gt_y)
        if "axis_y_cosine" in active:
            terms["axis_y_cosine"] = w.axis_y_cosine * pose.axis_cosine_loss(output.axis_y, gt_y)
        if "axis_x_l1" in active:
            terms["axis_x_l1"] = w.axis_x_l1 * pose.axis_l1_loss(output.axis_x, gt_x, valid_x)
        if "axis_x_cosine" in active:
            terms["axis_x_cosine"] = w.axis_x_cosine * pose.axis_cosine_loss(output.axis_x, gt_x, valid_x)
        if "axis_orthogonality" in active:
            terms["axis_orthogonality"] = w.axis_orthogonality * pose.axis_orthogonality_loss(
                output.axis_y, output.axis_x, valid_x
            )
        if "translation" in active:
            terms["translation"] = w.translation * pose.translation_loss(
                output.translation, target.translation
            )
        if "size_residual" in active:
            terms["size_residual"] = w.size_residual * pose.size_residual_loss(
                output.size_residual, target.size - target.mean_size
            )
        if "axis_confidence" in active:
            terms["axis_confidence"] = w.axis_confidence * pose.axis_confidence_loss(
                output.axis_y, output.axis_x, gt_y, gt_x, output.conf_y, output.conf_x, valid_x
            )

        if active & {"face_point", "face_confidence"} or active & set(_VOTE_TERMS):
            aux = output.aux
            normal = box_voting.to_xyz_order(aux.face_normal)
            distance = box_voting.to_xyz_order(aux.face_distance)
            confidence = box_voting.to_xyz_order(aux.face_confidence)
            pairs = face_valid_mask(sym, target.category)
            faces = box_voting.face_targets(target.points, target.rotation, target.translation, target.size)
            if "face_point" in active:
                value = 0.0
                if w.face_normal > 0:
                    normal_pairs = face_valid_mask(sym, target.category, exclude_mug_x=False)
                    value = value + w.face_normal * box_voting.face_normal_loss(normal, faces, normal_pairs)
                if w.face_distance > 0:
                    value = value + w.face_distance * box_voting.face_distance_loss(distance, faces, pairs)
                terms["face_point"] = value
            if "face_confidence" in active:
                terms["face_confidence"] = w.face_confidence * box_voting.face_confidence_loss(
                    confidence, normal, distance, faces, pairs
                )
            if active & set(_VOTE_TERMS):
                votes = box_voting.box_vote_losses(
                    target.points,
                    normal,
                    distance,
                    confidence,
                    output.axis_y,
                    output.axis_x,
                    output.conf_y,
                    output.conf_x,
                    output.translation,
                    output.size,
                    target.rotation,
                    target.translation,
                    target.size,
                    pairs,
                    official_offset_sign=self.official_plane_offset,
                )
                for name, field in _VOTE_TERMS.items():
                    if name in active:
                        terms[name] = getattr(w, name) * getattr(votes, field)

        if "geometric_point" in active:
            terms["geometric_point"] = w.geometric_point * geometric_point_loss(
                target.points,
                output.axis_y,
                output.axis_x,
                output.translation,
                target.rotation,
                target.translation,
                valid_x,
            )
        if "point_matching" in active:
            terms["point_matching"] = w.point_matching * symmetry.point_matching_loss(
                target.points,
                output.axis_y,
                output.axis_x,
                output.conf_y,
                output.conf_x,
                output.translation,
                target.rotation,
                target.translation,
                sym,
            )
        if "symmetry_reconstruction" in active:
            terms["symmetry_reconstruction"] = (
                w.symmetry_reconstruction
                * symmetry.symmetry_reconstruction_loss(
                    target.points, output.aux.recon, target.rotation, target.translation, sym
                )
            )
        if "symmetry_pose" in active:
            terms["symmetry_pose"] = w.symmetry_pose * symmetry.symmetry_pose_loss(
                target.points, output.aux.recon, output.axis_y, output.axis_x, output.translation, sym
            )
        return {name: terms[name] for name in TERM_NAMES if name in terms}


def _check_batch(output: PoseOutput, target: PoseSample, needs_aux: bool) -> None:
    if target.points.dim() != 3 or target.points.shape[-1] != 3:
        raise ValueError(f"target.points must be batched (B, N, 3), got {tuple(target.points.shape)}")
    batch = target.points.shape[0]
    for name in ("axis_y", "axis_x", "translation", "size_residual", "size"):
        shape = tuple(getattr(output, name).shape)
        if shape != (batch, 3):
            raise ValueError(f"output.{name} must have shape ({batch}, 3), got {shape}")
    if tuple(target.symmetry.shape) != (batch, 4):
        raise ValueError(f"target.symmetry must have shape ({batch}, 4), got {tuple(target.symmetry.shape)}")
    if needs_aux:
        if output.aux is None:
            raise ValueError(
                "output.aux is None but box-face / symmetry-reconstruction terms are enabled; "
                "run the model with its training heads or set those LossWeights to 0"
            )
        n = target.points.shape[1]
        if tuple(output.aux.face_normal.shape) != (batch, n, 6, 3):
            raise ValueError(
                f"output.aux.face_normal must have shape ({batch}, {n}, 6, 3), "
                f"got {tuple(output.aux.face_normal.shape)}"
            )
