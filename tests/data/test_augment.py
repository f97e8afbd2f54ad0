import numpy as np
import torch

from hspose.categories import symmetry_flags
from hspose.data.augment import Augmenter, deform_box_cage, euler_zyx, perturb_pose, scale_box, stretch_points
from hspose.structures import PoseSample


def make_batch(b=6, n=256, seed=0):
    g = torch.Generator().manual_seed(seed)
    size = torch.rand((b, 3), generator=g) * 0.2 + 0.05
    octant = torch.rand((b, 64, 3), generator=g) * 0.5 * size[:, None, :]
    signs = torch.tensor([[(i >> 2) & 1, (i >> 1) & 1, i & 1] for i in range(8)], dtype=torch.float32) * 2 - 1
    # Mirror-symmetric in x, y and z (like a bowl or a mug body), so every box stays centred.
    model = (octant[:, None] * signs[None, :, None]).reshape(b, 512, 3)
    model = model[:, torch.randperm(512, generator=g)]
    # Observed points: a subset of the model surface samples (so the box must contain them).
    local = model[:, :n]
    angles = (torch.rand((b, 3), generator=g) - 0.5) * 3
    R = euler_zyx(angles)
    t = torch.rand((b, 3), generator=g) * 0.2 + torch.tensor([0, 0, 0.7])
    points = local @ R.transpose(1, 2) + t[:, None]
    category = torch.tensor([0, 1, 2, 3, 4, 5])[:b]
    sym = torch.from_numpy(np.stack([symmetry_flags(int(c)) for c in category]))
    size = model.amax(1) - model.amin(1)
    return PoseSample(points, category, R, t, size, size.clone(), sym, model)


def local(sample):
    return (sample.points - sample.translation[:, None]) @ sample.rotation


def test_perturb_pose_keeps_object_frame_coordinates():
    s = make_batch()
    g = torch.Generator().manual_seed(1)
    Rm = euler_zyx((torch.rand((6, 3), generator=g) - 0.5) * 0.5)
    out = perturb_pose(s, Rm, torch.rand((6, 3), generator=g) * 0.1, torch.ones(6, dtype=torch.bool))
    assert torch.allclose(local(out), local(s), atol=1e-5)
    assert torch.allclose(
        out.rotation @ out.rotation.transpose(1, 2), torch.eye(3).expand(6, 3, 3), atol=1e-5
    )


def test_scaled_box_contains_points_and_symmetric_xz_equal():
    s = make_batch()
    factors = torch.tensor([[0.8, 1.1, 1.2]]).repeat(6, 1)
    out = scale_box(s, factors, torch.ones(6, dtype=torch.bool))
    ratio = out.size / s.size
    sym = s.symmetry[:, 0] > 0.5
    assert torch.allclose(ratio[sym, 0], ratio[sym, 2]) and torch.allclose(ratio[sym, 0], torch.tensor(1.0))
    assert torch.allclose(ratio[~sym], factors[~sym])
    assert (local(out).abs() <= out.size[:, None] / 2 + 1e-6).all()
    assert torch.allclose(out.model_points.amax(1) - out.model_points.amin(1), out.size, atol=1e-6)


def test_box_cage_size_from_deformed_metric_points():
    s = make_batch()
    up, down = torch.full((6,), 1.2), torch.full((6,), 0.8)
    apply = torch.tensor([False, True, False, False, False, True])
    out = deform_box_cage(s, up, down, apply)
    assert torch.allclose(out.size, out.model_points.amax(1) - out.model_points.amin(1), atol=1e-6)
    assert (local(out).abs() <= out.size[:, None] / 2 + 1e-5).all()  # deformed box contains the points
    assert torch.allclose(out.points[~apply], s.points[~apply]) and torch.equal(
        out.size[~apply], s.size[~apply]
    )
    assert torch.allclose(out.size[apply, 1], s.size[apply, 1])  # y unchanged
    # x/z factor is linear in y: at the top 1.2, bottom 0.8.
    y = local(s)[1, :, 1]
    expected = (y + s.size[1, 1] / 2) / s.size[1, 1] * 0.4 + 0.8
    assert torch.allclose(local(out)[1, :, 0], local(s)[1, :, 0] * expected, atol=1e-6)


def test_stretch_is_outward_and_keeps_labels():
    s = make_batch()
    noise = torch.rand(s.points.shape, generator=torch.Generator().manual_seed(2)) * 0.2
    out = stretch_points(s, noise, torch.ones(6, dtype=torch.bool))
    before, after = s.points - s.translation[:, None], out.points - out.translation[:, None]
    assert (after.abs() >= before.abs() - 1e-7).all() and (after.abs() <= 1.2 * before.abs() + 1e-7).all()
    assert torch.equal(out.size, s.size) and torch.equal(out.rotation, s.rotation)


def test_augmenter_seeded_and_consistent():
    s = make_batch()
    aug = Augmenter(p_box=1.0, p_pose=1.0, p_cage=1.0, p_stretch=0.0)
    a = aug(s, torch.Generator().manual_seed(3))
    b = aug(s, torch.Generator().manual_seed(3))
    c = aug(s, torch.Generator().manual_seed(4))
    assert all(torch.equal(x, y) for x, y in zip(a, b)) and not torch.equal(a.points, c.points)
    # All steps applied: points still inside the new box, model extent = size.
    assert (local(a).abs() <= a.size[:, None] / 2 + 1e-5).all()
    assert torch.allclose(a.model_points.amax(1) - a.model_points.amin(1), a.size, atol=1e-5)
    none = Augmenter(0, 0, 0, 0)(s, torch.Generator().manual_seed(3))
    assert all(torch.allclose(x.float(), y.float()) for x, y in zip(none, s))


def test_box_cage_without_model_points_is_a_clear_error():
    import pytest
    import torch

    from hspose.data.augment import deform_box_cage
    from hspose.structures import PoseSample

    b = 2
    sample = PoseSample(torch.randn(b, 16, 3), torch.tensor([1, 5]), torch.eye(3).expand(b, 3, 3),
                        torch.zeros(b, 3), torch.full((b, 3), 0.1), torch.full((b, 3), 0.1), torch.zeros(b, 4),
                        torch.zeros(b, 0, 3))
    ones = torch.ones(b)
    assert deform_box_cage(sample, ones, ones, torch.zeros(b, dtype=torch.bool)) is sample
    with pytest.raises(ValueError, match="model points"):
        deform_box_cage(sample, ones, ones, torch.ones(b, dtype=torch.bool))
