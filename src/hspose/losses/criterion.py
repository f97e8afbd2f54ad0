"""The HS-Pose training criterion: every official ``PoseNet_only`` term, named and weighted.

>>> criterion = HSPoseCriterion()
>>> terms = criterion(output, batch)      # {"axis_y_l1": tensor(…), …}, each already weighted
>>> loss = sum(terms.values())

A term whose weight is 0 is not computed and not returned. Terms live in a registry
(:data:`TERMS`): each is a function of named inputs (:class:`TermInputs`) registered with its
official name, so a new term is a :class:`LossWeights` field plus one registered function.
:data:`OFFICIAL_LOSS_NAMES` maps the official term names (``Rot1`` … ``Prop_sym_rt``) to ours; the
default weights are the official ones (``config/config.py``), so with
``official_plane_offset=True`` ``terms[OFFICIAL_LOSS_NAMES[name]]`` equals the official value.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields

from torch import Tensor

from hspose.losses import box_voting, pose, symmetry
from hspose.losses._common import face_valid_mask, rotational_y
from hspose.losses.geometry import geometric_point_loss
from hspose.structures import PoseOutput, PoseSample

__all__ = ["LossWeights", "HSPoseCriterion", "OFFICIAL_LOSS_NAMES", "TERM_NAMES", "TERMS", "Term", "TermInputs"]


class cached_property:  # noqa: N801  (the functools name, same use)
    """``functools.cached_property`` without its lock: before Python 3.12 that one takes an RLock
    on every first read, which ``torch.compile`` cannot trace (a graph break in the criterion)."""

    def __init__(self, function):
        self.function = function
        self.name = function.__name__
        self.__doc__ = function.__doc__

    def __set_name__(self, owner, name):
        self.name = name

    def __get__(self, instance, owner=None):
        if instance is None:
            return self
        value = instance.__dict__[self.name] = self.function(instance)
        return value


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


class TermInputs:
    """What the terms read: the prediction, the target and the intermediates several terms share
    (computed on first use, once per call). A term reads named fields, never positions."""

    def __init__(self, output: PoseOutput, target: PoseSample, official_plane_offset: bool):
        self.output = output
        self.target = target
        self.official_plane_offset = official_plane_offset

    @cached_property
    def valid_x(self) -> Tensor:
        """(B,) the x axis is defined (no y-rotational symmetry)."""
        return ~rotational_y(self.target.symmetry)

    @property
    def gt_y(self) -> Tensor:
        return self.target.rotation[..., 1]

    @property
    def gt_x(self) -> Tensor:
        return self.target.rotation[..., 0]

    @cached_property
    def faces(self) -> box_voting.FacePrediction:
        return box_voting.face_prediction(self.output.aux)

    @cached_property
    def face_targets(self) -> box_voting.FaceTargets:
        t = self.target
        return box_voting.face_targets(t.points, t.rotation, t.translation, t.size)

    @cached_property
    def face_pairs(self) -> Tensor:
        """(B, 3) valid face pairs, mugs' x faces excluded."""
        return face_valid_mask(self.target.symmetry, self.target.category)

    @cached_property
    def votes(self) -> box_voting.BoxVotes:
        """All five bbox-voting terms from one plane fit."""
        return box_voting.box_vote_losses(self.faces, self.output, self.target, self.face_pairs,
                                          official_offset_sign=self.official_plane_offset)


@dataclass(frozen=True)
class Term:
    """One loss term: ``value(inputs, weights)`` is already weighted; ``weight(weights)`` > 0 enables it."""

    name: str
    official_name: str
    value: Callable[[TermInputs, LossWeights], Tensor]
    needs_aux: bool = False
    weight: Callable[[LossWeights], float] | None = None

    def weight_of(self, weights: LossWeights) -> float:
        return float(self.weight(weights) if self.weight is not None else getattr(weights, self.name))


# The registry, in the order terms are returned. A new term: a LossWeights field and one entry here.
TERMS: dict[str, Term] = {}


def _register(name: str, official_name: str, needs_aux: bool = False,
              weight: Callable[[LossWeights], float] | None = None):
    def add(fn: Callable[[TermInputs, LossWeights], Tensor]):
        TERMS[name] = Term(name, official_name, fn, needs_aux, weight)
        return fn
    return add


@_register("axis_y_l1", "Rot1")
def _axis_y_l1(x: TermInputs, w: LossWeights) -> Tensor:
    return w.axis_y_l1 * pose.axis_l1_loss(x.output.axis_y, x.gt_y)


@_register("axis_y_cosine", "Rot1_cos")
def _axis_y_cosine(x: TermInputs, w: LossWeights) -> Tensor:
    return w.axis_y_cosine * pose.axis_cosine_loss(x.output.axis_y, x.gt_y)


@_register("axis_x_l1", "Rot2")
def _axis_x_l1(x: TermInputs, w: LossWeights) -> Tensor:
    return w.axis_x_l1 * pose.axis_l1_loss(x.output.axis_x, x.gt_x, x.valid_x)


@_register("axis_x_cosine", "Rot2_cos")
def _axis_x_cosine(x: TermInputs, w: LossWeights) -> Tensor:
    return w.axis_x_cosine * pose.axis_cosine_loss(x.output.axis_x, x.gt_x, x.valid_x)


@_register("axis_orthogonality", "Rot_r_a")
def _axis_orthogonality(x: TermInputs, w: LossWeights) -> Tensor:
    return w.axis_orthogonality * pose.axis_orthogonality_loss(x.output.axis_y, x.output.axis_x, x.valid_x)


@_register("translation", "Tran")
def _translation(x: TermInputs, w: LossWeights) -> Tensor:
    return w.translation * pose.translation_loss(x.output.translation, x.target.translation)


@_register("size_residual", "Size")
def _size_residual(x: TermInputs, w: LossWeights) -> Tensor:
    return w.size_residual * pose.size_residual_loss(x.output.size_residual, x.target.size - x.target.mean_size)


@_register("axis_confidence", "R_con")
def _axis_confidence(x: TermInputs, w: LossWeights) -> Tensor:
    o = x.output
    return w.axis_confidence * pose.axis_confidence_loss(o.axis_y, o.axis_x, x.gt_y, x.gt_x, o.conf_y, o.conf_x,
                                                         x.valid_x)


@_register("face_point", "recon_per_p", needs_aux=True, weight=lambda w: max(w.face_normal, w.face_distance))
def _face_point(x: TermInputs, w: LossWeights) -> Tensor:
    value = 0.0
    if w.face_normal > 0:
        # The normal term keeps the mugs' x faces (official: only the other face terms drop them).
        normal_pairs = face_valid_mask(x.target.symmetry, x.target.category, exclude_mug_x=False)
        value = value + w.face_normal * box_voting.face_normal_loss(x.faces.normal, x.face_targets, normal_pairs)
    if w.face_distance > 0:
        value = value + w.face_distance * box_voting.face_distance_loss(x.faces.distance, x.face_targets,
                                                                         x.face_pairs)
    return value


@_register("face_confidence", "recon_p_f", needs_aux=True)
def _face_confidence(x: TermInputs, w: LossWeights) -> Tensor:
    f = x.faces
    return w.face_confidence * box_voting.face_confidence_loss(f.confidence, f.normal, f.distance, x.face_targets,
                                                               x.face_pairs)


def _vote_term(name: str, official_name: str, field: str) -> None:
    _register(name, official_name, needs_aux=True)(lambda x, w: getattr(w, name) * getattr(x.votes, field))


_vote_term("box_vote_plane", "recon_point_vote", "plane")
_vote_term("box_vote_rotation", "recon_point_r", "rotation")
_vote_term("box_vote_translation", "recon_point_t", "translation")
_vote_term("box_vote_size", "recon_point_s", "size")
_vote_term("box_vote_self", "recon_point_self", "self_consistency")


@_register("geometric_point", "geo_point")
def _geometric_point(x: TermInputs, w: LossWeights) -> Tensor:
    o, t = x.output, x.target
    return w.geometric_point * geometric_point_loss(t.points, o.axis_y, o.axis_x, o.translation, t.rotation,
                                                    t.translation, x.valid_x)


@_register("point_matching", "Prop_pm")
def _point_matching(x: TermInputs, w: LossWeights) -> Tensor:
    o, t = x.output, x.target
    return w.point_matching * symmetry.point_matching_loss(t.points, o.axis_y, o.axis_x, o.conf_y, o.conf_x,
                                                           o.translation, t.rotation, t.translation, t.symmetry)


@_register("symmetry_reconstruction", "Prop_sym_recon", needs_aux=True)
def _symmetry_reconstruction(x: TermInputs, w: LossWeights) -> Tensor:
    t = x.target
    return w.symmetry_reconstruction * symmetry.symmetry_reconstruction_loss(
        t.points, x.output.aux.recon, t.rotation, t.translation, t.symmetry)


@_register("symmetry_pose", "Prop_sym_rt", needs_aux=True)
def _symmetry_pose(x: TermInputs, w: LossWeights) -> Tensor:
    o, t = x.output, x.target
    return w.symmetry_pose * symmetry.symmetry_pose_loss(t.points, o.aux.recon, o.axis_y, o.axis_x, o.translation,
                                                         t.symmetry)


OFFICIAL_LOSS_NAMES: dict[str, str] = {term.official_name: name for name, term in TERMS.items()}
TERM_NAMES: tuple[str, ...] = tuple(TERMS)


class HSPoseCriterion:
    """``criterion(output, target) -> dict[str, Tensor]`` of already-weighted terms (see module doc)."""

    def __init__(
        self,
        weights: LossWeights = LossWeights(),
        *,  # noqa: B008 (frozen dataclass)
        official_plane_offset: bool = False,
    ) -> None:
        self.weights = weights
        # False (the default, as in training) scores the votes with the plane offset that belongs
        # to the fitted normal; True reproduces the official sign slip (hspose.losses.box_voting),
        # needed only to match the official code's recorded loss values.
        self.official_plane_offset = official_plane_offset

    def active_terms(self) -> tuple[str, ...]:
        return tuple(name for name, term in TERMS.items() if term.weight_of(self.weights) > 0)

    def __call__(self, output: PoseOutput, target: PoseSample) -> dict[str, Tensor]:
        active = self.active_terms()
        _check_batch(output, target, needs_aux=any(TERMS[name].needs_aux for name in active))
        inputs = TermInputs(output, target, self.official_plane_offset)
        return {name: TERMS[name].value(inputs, self.weights) for name in active}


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
