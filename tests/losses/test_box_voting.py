import torch
from synthetic_batch import make_sample, perfect_output

from hspose.losses import box_voting
from hspose.losses._common import face_valid_mask


def _dense_reference_plane(votes, weights):
    """Weighted least squares solved by lstsq on √w-scaled rows (obviously correct, slow)."""
    sw = weights.sqrt().unsqueeze(-1)
    design = torch.cat([votes[:, :2], torch.ones_like(votes[:, :1])], dim=-1)
    a, b, c = torch.linalg.lstsq(sw * design, sw * votes[:, 2:]).solution.squeeze(-1)
    return a, b, c


def test_plane_fit_matches_dense_least_squares():
    g = torch.Generator().manual_seed(0)
    votes = torch.randn(2, 40, 6, 3, generator=g, dtype=torch.float64) * 0.1
    votes[..., 2] += 0.8
    weights = torch.rand(2, 40, 6, generator=g, dtype=torch.float64)
    planes = box_voting.fit_face_planes(votes, weights, torch.ones(2, 6, dtype=torch.bool))
    assert planes.fitted.all()
    for b in range(2):
        for f in range(6):
            a, bb, c = _dense_reference_plane(votes[b, :, f], weights[b, :, f])
            direction = torch.stack([a, bb, -torch.ones_like(a)])
            norm_sq = a * a + bb * bb + 1
            torch.testing.assert_close(planes.dn[b, f], c * direction / (norm_sq + 1e-8))
            torch.testing.assert_close(planes.offset[b, f], c / norm_sq.sqrt())
            torch.testing.assert_close(planes.normal[b, f], torch.sign(c) * direction / norm_sq.sqrt())


def test_plane_fit_recovers_an_exact_plane_and_ignores_zero_weight_outliers():
    g = torch.Generator().manual_seed(1)
    xy = torch.rand(1, 50, 1, 2, generator=g, dtype=torch.float64)
    z = 0.3 * xy[..., 0] - 0.2 * xy[..., 1] + 0.9
    votes = torch.cat([xy, z.unsqueeze(-1)], dim=-1)
    weights = torch.ones(1, 50, 1, dtype=torch.float64)
    votes[0, :5, 0, 2] += 10.0  # outliers with no weight
    weights[0, :5] = 0.0
    planes = box_voting.fit_face_planes(votes, weights, torch.ones(1, 1, dtype=torch.bool))
    direction = torch.tensor([0.3, -0.2, -1.0], dtype=torch.float64)
    torch.testing.assert_close(planes.normal[0, 0], direction / direction.norm())
    torch.testing.assert_close(planes.offset[0, 0], 0.9 / direction.norm())


def test_degenerate_and_masked_faces_are_finite_with_finite_gradients():
    votes = torch.randn(1, 20, 4, 3, dtype=torch.float64)
    votes[0, :, 1] = votes[0, :1, 1]  # all votes identical
    votes[0, :, 2, 1] = 2.0 * votes[0, :, 2, 0]  # votes on a line in x-y
    votes.requires_grad_(True)
    weights = torch.rand(1, 20, 4, dtype=torch.float64)
    weights[0, :, 0] = 0.0  # no weight at all
    valid = torch.tensor([[True, True, True, False]])
    planes = box_voting.fit_face_planes(votes, weights, valid)
    assert planes.fitted.tolist() == [[False, False, False, False]]
    total = planes.normal.sum() + planes.dn.sum() + planes.offset.sum()
    assert torch.isfinite(total)
    total.backward()
    assert torch.isfinite(votes.grad).all()


def _ground_truth_votes(target, official_offset_sign):
    output = perfect_output(target)
    pairs = face_valid_mask(target.symmetry, target.category)
    return box_voting.box_vote_losses(box_voting.face_prediction(output.aux), output, target, pairs,
                                      official_offset_sign=official_offset_sign)


def test_face_terms_vanish_at_ground_truth():
    target = make_sample([0, 1, 2, 3, 4, 5], num_points=80, seed=2)
    output = perfect_output(target)
    normal = box_voting.to_xyz_order(output.aux.face_normal)
    distance = box_voting.to_xyz_order(output.aux.face_distance)
    confidence = box_voting.to_xyz_order(output.aux.face_confidence)
    faces = box_voting.face_targets(target.points, target.rotation, target.translation, target.size)
    pairs = face_valid_mask(target.symmetry, target.category)
    assert box_voting.face_normal_loss(normal, faces, pairs).abs() < 1e-12
    assert box_voting.face_distance_loss(distance, faces, pairs).abs() < 1e-12
    assert box_voting.face_confidence_loss(confidence, normal, distance, faces, pairs).abs() < 1e-12
    for name, value in _ground_truth_votes(target, official_offset_sign=False)._asdict().items():
        assert value.abs() < 1e-9, name


def _gt_plane_intercepts(target):
    """z-intercept c of every GT face plane z = a x + b y + c (B, 6), from the GT box directly."""
    faces = box_voting.face_targets(target.points[:, :1], target.rotation, target.translation, target.size)
    half = torch.cat([target.size, target.size], dim=-1) / 2
    through = target.translation.unsqueeze(1) + faces.normal * half.unsqueeze(-1)  # a point on each face
    m = faces.normal
    return (m * through).sum(-1) / m[..., 2]  # m·x = m·q  ⇒  z = (m·q − m_x x − m_y y)/m_z


def test_official_offset_sign_differs_only_for_negative_intercepts():
    """The official voting distance is exact for planes with c ≥ 0 and wrong for c < 0 (module doc)."""
    found = {True: 0, False: 0}
    for seed in range(12):
        target = make_sample([2, 4], num_points=80, seed=seed)  # camera, laptop: every face pair valid
        output = perfect_output(target)
        votes = target.points.unsqueeze(-2) + (
            box_voting.to_xyz_order(output.aux.face_distance).unsqueeze(-1)
            * box_voting.to_xyz_order(output.aux.face_normal)
        )
        fitted = box_voting.fit_face_planes(
            votes, torch.ones(votes.shape[:-1], dtype=votes.dtype), torch.ones(2, 6, dtype=torch.bool)
        ).fitted
        # faces seen edge-on (|c| huge) are not determined as z = ax + by + c and drop out
        negative = bool(((_gt_plane_intercepts(target) < 0) & fitted).any())
        official = _ground_truth_votes(target, official_offset_sign=True)
        fixed = _ground_truth_votes(target, official_offset_sign=False)
        torch.testing.assert_close(official.plane, fixed.plane)
        torch.testing.assert_close(official.rotation, fixed.rotation)
        torch.testing.assert_close(official.self_consistency, fixed.self_consistency)
        differs = bool(official.translation > 1e-9) or bool(official.size > 1e-9)
        assert differs == negative, seed
        found[negative] += 1
    assert found[True] > 0 and found[False] > 0  # both situations were exercised


def test_masked_out_faces_do_not_influence_the_vote_terms():
    """docs/design.md §7.6: a masked-out face's ill-conditioned fit must not poison the batch."""
    target = make_sample([0, 2, 5], num_points=60, seed=4)  # bottle: x, z masked; mug: x masked
    output = perfect_output(target)

    def votes(n, d, c):
        return box_voting.box_vote_losses(box_voting.FacePrediction(n, d, c), output, target,
                                          face_valid_mask(target.symmetry, target.category),
                                          official_offset_sign=True)

    normal = box_voting.to_xyz_order(output.aux.face_normal) + 0.05 * torch.randn(
        3, 60, 6, 3, dtype=torch.float64
    )
    distance = box_voting.to_xyz_order(output.aux.face_distance)
    confidence = torch.rand(3, 60, 6, dtype=torch.float64)
    base = votes(normal, distance, confidence)
    broken_conf = confidence.clone()
    broken_conf[0, :, [0, 2, 3, 5]] = 0.0  # singular fits on every masked face of the bottle
    broken_conf[2, :, [0, 3]] = 0.0  # and on the mug's x faces
    broken_normal = normal.clone()
    broken_normal[0, :, [0, 2, 3, 5]] = 1e6
    after = votes(broken_normal, distance, broken_conf)
    for name in base._fields:
        torch.testing.assert_close(getattr(after, name), getattr(base, name))
