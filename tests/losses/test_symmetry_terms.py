import torch
from synthetic_batch import HIDDEN_HANDLE_MUG, make_sample, reflected_cloud

from hspose.losses.symmetry import point_matching_loss, symmetry_kinds, symmetry_reconstruction_loss


def test_symmetry_kinds_follow_the_category_table():
    target = make_sample([0, 1, 2, 3, 4, 5, HIDDEN_HANDLE_MUG], num_points=4)
    y_rotation, xy_reflection, identity = symmetry_kinds(target.symmetry)
    assert y_rotation.tolist() == [True, True, False, True, False, False, False]
    assert xy_reflection.tolist() == [False, False, False, False, True, True, False]
    assert identity.tolist() == [False, False, True, False, False, False, False]


def test_reconstruction_matches_a_per_sample_reference():
    target = make_sample([0, 2, 4, HIDDEN_HANDLE_MUG], num_points=20, seed=1)
    recon = torch.randn(target.points.shape, dtype=torch.float64)
    expected = reflected_cloud(target)
    included = torch.tensor([1.0, 1.0, 1.0, 0.0], dtype=torch.float64).view(-1, 1, 1)
    reference = (expected - recon * included).abs().mean()
    got = symmetry_reconstruction_loss(
        target.points, recon, target.rotation, target.translation, target.symmetry
    )
    torch.testing.assert_close(got, reference)


def test_reflected_targets_are_symmetric_copies_of_the_box():
    """A half-turn about y (bottle) and a mirror through xy (laptop) map the box surface onto itself."""
    target = make_sample([0, 4], num_points=200, seed=2)
    copy = reflected_cloud(target)
    canonical = (copy - target.translation.unsqueeze(1)) @ target.rotation
    on_surface = (canonical.abs() - target.size.unsqueeze(1) / 2).abs().min(-1).values < 1e-9
    inside = (canonical.abs() <= target.size.unsqueeze(1) / 2 + 1e-9).all(-1)
    assert (on_surface & inside).all()


def test_point_matching_uses_detached_confidences():
    target = make_sample([2, 4], num_points=16, seed=3)
    conf_y = torch.full((2,), 0.7, dtype=torch.float64, requires_grad=True)
    conf_x = torch.full((2,), 0.4, dtype=torch.float64, requires_grad=True)
    axis_y = (target.rotation[..., 1] + 0.1).requires_grad_(True)
    value = point_matching_loss(
        target.points,
        axis_y,
        target.rotation[..., 0],
        conf_y,
        conf_x,
        target.translation,
        target.rotation,
        target.translation,
        target.symmetry,
    )
    value.backward()
    assert conf_y.grad is None and conf_x.grad is None
    assert torch.isfinite(axis_y.grad).all() and axis_y.grad.abs().sum() > 0
