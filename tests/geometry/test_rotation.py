import math

import torch

from hspose.geometry.rotation import (
    axis_angle_to_matrix,
    orthogonalize_axes,
    rotation_angle_deg,
    rotation_from_axes,
)


def random_rotation(n, dtype=torch.float64):
    q, _ = torch.linalg.qr(torch.randn(n, 3, 3, dtype=dtype))
    return q * torch.linalg.det(q).sign().view(-1, 1, 1)


def test_known_rotation_round_trip():
    r = random_rotation(5)
    assert torch.allclose(rotation_from_axes(r[..., 1], r[..., 0]), r, atol=1e-12)
    y, x = orthogonalize_axes(r[..., 1], r[..., 0], torch.rand(5), torch.rand(5) + 0.1)
    assert torch.allclose(y, r[..., 1], atol=1e-6) and torch.allclose(x, r[..., 0], atol=1e-6)


def test_output_is_a_rotation_and_y_only_mode_keeps_y():
    y = torch.nn.functional.normalize(torch.randn(8, 3, dtype=torch.float64), dim=-1)
    x = torch.nn.functional.normalize(torch.randn(8, 3, dtype=torch.float64), dim=-1)
    new_y, new_x = orthogonalize_axes(y, x, torch.rand(8, dtype=torch.float64), torch.zeros(8, dtype=torch.float64))
    assert torch.allclose(new_y, y, atol=1e-12)
    assert (new_y * new_x).sum(-1).abs().max() < 1e-5
    r = rotation_from_axes(new_y, new_x)
    eye = torch.eye(3, dtype=torch.float64).expand(8, 3, 3)
    assert torch.allclose(r.transpose(1, 2) @ r, eye, atol=1e-10)
    assert torch.allclose(torch.linalg.det(r), torch.ones(8, dtype=torch.float64))


def test_equal_confidences_split_the_correction_symmetrically():
    # y and x 100° apart in the xy plane: each moves by 5° towards the other
    y = torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64)
    angle = math.radians(100)
    x = torch.tensor([[math.sin(angle), math.cos(angle), 0.0]], dtype=torch.float64)
    c = torch.ones(1, dtype=torch.float64)
    new_y, new_x = orthogonalize_axes(y, x, c, c)
    moved_y = torch.rad2deg(torch.acos((new_y * y).sum()))
    moved_x = torch.rad2deg(torch.acos((new_x * x).sum()))
    assert abs(moved_y.item() - 5.0) < 1e-3 and abs(moved_x.item() - 5.0) < 1e-3


def test_rodrigues_matches_hand_value_and_angle_is_clamped():
    r = axis_angle_to_matrix(torch.tensor([0.0, 0.0, 1.0]), torch.tensor(math.pi / 2))
    assert torch.allclose(r, torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]), atol=1e-6)
    q = random_rotation(3)
    assert rotation_angle_deg(q, q).abs().max() < 1e-5
    # a trace pushed just past 3 by rounding must give 0°, not NaN
    assert rotation_angle_deg(q, q * (1 + 1e-9)).isfinite().all()


def test_assembly_gradcheck():
    y = torch.randn(2, 3, dtype=torch.float64, requires_grad=True)
    x = torch.randn(2, 3, dtype=torch.float64, requires_grad=True)
    cy = torch.rand(2, dtype=torch.float64) + 0.1
    cx = torch.rand(2, dtype=torch.float64) + 0.1

    def f(a, b):
        ny, nx = orthogonalize_axes(torch.nn.functional.normalize(a, dim=-1),
                                    torch.nn.functional.normalize(b, dim=-1), cy, cx)
        return rotation_from_axes(ny, nx)

    assert torch.autograd.gradcheck(f, (y, x))
