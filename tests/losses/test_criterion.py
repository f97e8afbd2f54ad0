import math

import pytest
import torch
from synthetic_batch import HIDDEN_HANDLE_MUG, make_sample, perfect_output, rotation_about_y

from hspose.losses import TERM_NAMES, HSPoseCriterion, LossWeights
from hspose.losses.symmetry import point_matching_loss, symmetry_pose_loss
from hspose.structures import AuxOutput, PoseOutput, PoseSample

ALL_CATEGORIES = [0, 1, 2, 3, 4, 5, HIDDEN_HANDLE_MUG]


def _noisy_output(target: PoseSample, seed: int = 0, scale: float = 0.1) -> PoseOutput:
    g = torch.Generator().manual_seed(seed)
    perfect = perfect_output(target)

    def jitter(x):
        return x + scale * torch.randn(x.shape, generator=g, dtype=x.dtype)

    axis_y = torch.nn.functional.normalize(jitter(perfect.axis_y), dim=-1)
    axis_x = torch.nn.functional.normalize(jitter(perfect.axis_x), dim=-1)
    conf = lambda: torch.rand(target.points.shape[0], generator=g, dtype=target.points.dtype)  # noqa: E731
    normal = torch.nn.functional.normalize(jitter(perfect.aux.face_normal), dim=-1)
    aux = AuxOutput(
        jitter(perfect.aux.recon),
        normal,
        jitter(perfect.aux.face_distance),
        torch.rand(perfect.aux.face_confidence.shape, generator=g, dtype=target.points.dtype),
    )
    residual = jitter(perfect.size_residual)
    return PoseOutput(
        axis_y,
        axis_x,
        conf(),
        conf(),
        jitter(perfect.translation),
        residual,
        residual + target.mean_size,
        perfect.rotation,
        aux,
    )


def test_every_term_is_zero_at_ground_truth():
    target = make_sample(ALL_CATEGORIES, num_points=80, seed=1)
    terms = HSPoseCriterion(official_plane_offset=False)(perfect_output(target), target)
    assert list(terms) == list(TERM_NAMES)
    for name, value in terms.items():
        assert abs(float(value)) < 1e-8, name


def test_official_criterion_is_zero_at_ground_truth_except_the_offset_sign_terms():
    target = make_sample(ALL_CATEGORIES, num_points=80, seed=1)
    terms = HSPoseCriterion(official_plane_offset=True)(perfect_output(target), target)
    for name, value in terms.items():
        if name not in ("box_vote_translation", "box_vote_size"):  # see hspose.losses.box_voting
            assert abs(float(value)) < 1e-8, name


@pytest.mark.parametrize("category", [0, 1, 3, HIDDEN_HANDLE_MUG])
def test_y_symmetric_loss_ignores_rotation_about_y(category):
    target = make_sample([category] * 3, num_points=64, seed=5)
    output = _noisy_output(target, seed=6)
    criterion = HSPoseCriterion(official_plane_offset=True)
    base = criterion(output, target)
    for angle in (0.7, 2.0, math.pi):
        turned = target._replace(rotation=target.rotation @ rotation_about_y(angle))
        after = criterion(output, turned)
        for name in TERM_NAMES:
            if name == "point_matching":  # uses the GT x axis by design, see the next test
                continue
            torch.testing.assert_close(after[name], base[name], rtol=1e-10, atol=1e-12, msg=name)


def test_point_matching_of_symmetric_samples_follows_the_gt_about_y():
    """With ŷ = y the assembled rotation is the GT one however the GT is turned about y: zero loss,
    and a predicted x axis is ignored."""
    target = make_sample([0, 1, 3], num_points=32, seed=7)
    output = _noisy_output(target, seed=8)
    for angle in (0.0, 1.1):
        rotation = target.rotation @ rotation_about_y(angle)
        value = point_matching_loss(
            target.points,
            rotation[..., 1],
            output.axis_x,
            output.conf_y,
            output.conf_x,
            target.translation,
            rotation,
            target.translation,
            target.symmetry,
        )
        assert float(value) < 1e-6


def test_zero_weight_terms_are_not_computed():
    target = make_sample([0, 2, 4], num_points=32, seed=2)
    output = _noisy_output(target)._replace(aux=None)
    aux_free = LossWeights(
        face_normal=0,
        face_distance=0,
        face_confidence=0,
        box_vote_plane=0,
        box_vote_rotation=0,
        box_vote_translation=0,
        box_vote_size=0,
        box_vote_self=0,
        symmetry_reconstruction=0,
        symmetry_pose=0,
    )
    terms = HSPoseCriterion(aux_free)(output, target)  # aux is None: would fail if any aux term ran
    assert set(terms) == {
        "axis_y_l1",
        "axis_y_cosine",
        "axis_x_l1",
        "axis_x_cosine",
        "axis_orthogonality",
        "translation",
        "size_residual",
        "axis_confidence",
        "geometric_point",
        "point_matching",
    }
    with pytest.raises(ValueError, match="output.aux is None"):
        HSPoseCriterion()(output, target)


def test_weights_scale_terms_and_face_point_combines_two_weights():
    target = make_sample([2, 5], num_points=32, seed=3)
    output = _noisy_output(target)
    unit = HSPoseCriterion(LossWeights(**{n: 1.0 for n in LossWeights.__dataclass_fields__}))(output, target)
    official = HSPoseCriterion()(output, target)
    torch.testing.assert_close(official["axis_orthogonality"], 4 * unit["axis_orthogonality"])
    torch.testing.assert_close(official["point_matching"], 2 * unit["point_matching"])
    normal_only = HSPoseCriterion(LossWeights(face_distance=0))(output, target)["face_point"]
    distance_only = HSPoseCriterion(LossWeights(face_normal=0))(output, target)["face_point"]
    torch.testing.assert_close(normal_only + distance_only, official["face_point"])


def test_bad_inputs_raise():
    target = make_sample([2, 5], num_points=16, seed=3)
    output = _noisy_output(target)
    with pytest.raises(ValueError, match="must be a non-negative number"):
        LossWeights(translation=-1.0)
    with pytest.raises(ValueError, match="output.translation must have shape"):
        HSPoseCriterion()(output._replace(translation=output.translation[:1]), target)
    with pytest.raises(ValueError, match="target.points must be batched"):
        HSPoseCriterion()(output, target._replace(points=target.points[0]))


def test_batch_of_three_crosses_per_sample():
    """B = 3 made the official cross product run along the batch; ours is per sample."""
    target = make_sample([4, 5, 4], num_points=32, seed=9)
    output = _noisy_output(target, seed=10)
    args = (
        target.points,
        output.aux.recon,
        output.axis_y,
        output.axis_x,
        output.translation,
        target.symmetry,
    )
    together = symmetry_pose_loss(*args)
    alone = torch.stack([symmetry_pose_loss(*(a[b : b + 1] for a in args)) for b in range(3)]).mean()
    torch.testing.assert_close(together, alone)


def test_degenerate_inputs_give_finite_gradients():
    target = make_sample([0, 2, 5, 4], num_points=24, seed=11)
    output = _noisy_output(target, seed=12)
    leaves = {}

    def leaf(name, value):
        leaves[name] = value.detach().clone().requires_grad_(True)
        return leaves[name]

    axis_y = target.rotation[..., 1].clone()
    axis_x = axis_y.clone()  # parallel axes: no plane, no cross product
    axis_x[1] = target.rotation[1, :, 0]  # one sample exactly at the GT
    points = target.points.clone()
    points[2] = points[2, :1]  # all points of a sample identical
    face_conf = output.aux.face_confidence.clone()
    face_conf[0] = 0.0  # no vote weight at all
    face_normal = output.aux.face_normal.clone()
    face_normal[3] = face_normal[3, :1]  # all votes of a sample on one line
    target = target._replace(points=points)
    output = PoseOutput(
        leaf("axis_y", axis_y),
        leaf("axis_x", axis_x),
        leaf("conf_y", torch.ones(4).double()),
        leaf("conf_x", torch.zeros(4).double()),
        leaf("translation", target.translation),
        leaf("size_residual", output.size_residual),
        leaf("size", output.size),
        output.rotation,
        AuxOutput(
            leaf("recon", points),
            leaf("face_normal", face_normal),
            leaf("face_distance", torch.zeros_like(output.aux.face_distance)),
            leaf("face_confidence", face_conf),
        ),
    )
    for official_offset in (True, False):
        terms = HSPoseCriterion(official_plane_offset=official_offset)(output, target)
        total = sum(terms.values())
        assert torch.isfinite(total)
        grads = torch.autograd.grad(total, list(leaves.values()), allow_unused=True)
        for name, grad in zip(leaves, grads):
            assert grad is None or torch.isfinite(grad).all(), name


def test_criterion_default_plane_offset_is_the_training_default():
    from hspose.config import LossConfig

    assert HSPoseCriterion().official_plane_offset is LossConfig().official_plane_offset is False


def test_term_registry_names_weights_and_official_names():
    from hspose.losses.criterion import OFFICIAL_LOSS_NAMES, TERMS

    assert tuple(TERMS) == TERM_NAMES and len(set(OFFICIAL_LOSS_NAMES)) == len(TERMS) == 19
    weight_fields = set(LossWeights.__dataclass_fields__)
    for name, term in TERMS.items():
        assert term.name == name and OFFICIAL_LOSS_NAMES[term.official_name] == name
        assert name in weight_fields or term.weight is not None, name
    # a zero weight removes exactly that term
    assert "box_vote_size" not in HSPoseCriterion(LossWeights(box_vote_size=0)).active_terms()
    assert len(HSPoseCriterion(LossWeights(box_vote_size=0)).active_terms()) == 18
