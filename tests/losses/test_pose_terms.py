import math

import torch

from hspose.losses import pose
from hspose.losses.geometry import geometric_point_loss


def test_hand_computed_x_axis_terms_and_confidence():
    """Two samples, GT axes y = (0,1,0), x = (1,0,0); sample 0 is y-symmetric (its x is ignored).

    Predictions: ŷ = (0,1,0) for both, x̂₁ = (0.6, 0.8, 0), conf_y = 0.5, conf_x₁ = 0.25.
    * axis_l1 over valid samples: (|0.6−1| + |0.8| + 0)/3 = 0.4
    * axis_cosine: 2·(1 − 0.6) = 0.8
    * orthogonality: |ŷ·x̂₁| = 0.8
    * confidence: y part mean_b |exp(0) − 0.5| = 0.5; x part |exp(−13.7·(0.4² + 0.8²)) − 0.25| / B
      = (0.25 − exp(−10.96)) / 2, summed: 0.625 − exp(−10.96)/2.
    The x-axis prediction of sample 0 is garbage on purpose: it must not matter.
    """
    gt_y = torch.tensor([[0.0, 1.0, 0.0]] * 2)
    gt_x = torch.tensor([[1.0, 0.0, 0.0]] * 2)
    pred_y = gt_y.clone()
    pred_x = torch.tensor([[-3.0, 7.0, 2.0], [0.6, 0.8, 0.0]])
    valid = torch.tensor([False, True])
    conf_y = torch.tensor([0.5, 0.5])
    conf_x = torch.tensor([0.9, 0.25])
    assert math.isclose(pose.axis_l1_loss(pred_x, gt_x, valid).item(), 0.4, rel_tol=1e-6)
    assert math.isclose(pose.axis_cosine_loss(pred_x, gt_x, valid).item(), 0.8, rel_tol=1e-6)
    assert math.isclose(pose.axis_orthogonality_loss(pred_y, pred_x, valid).item(), 0.8, rel_tol=1e-6)
    expected = 0.625 - math.exp(-10.96) / 2
    got = pose.axis_confidence_loss(pred_y, pred_x, gt_y, gt_x, conf_y, conf_x, valid).item()
    assert math.isclose(got, expected, rel_tol=1e-6)


def test_masked_terms_are_zero_without_valid_samples():
    pred = torch.randn(3, 3)
    gt = torch.randn(3, 3)
    none = torch.zeros(3, dtype=torch.bool)
    assert pose.axis_l1_loss(pred, gt, none).item() == 0.0
    assert pose.axis_cosine_loss(pred, gt, none).item() == 0.0
    assert pose.axis_orthogonality_loss(pred, gt, none).item() == 0.0


def test_masked_mean_counts_only_valid_samples():
    pred, gt = torch.randn(4, 3), torch.randn(4, 3)
    valid = torch.tensor([True, False, True, False])
    expected = (pred[valid] - gt[valid]).abs().mean()
    torch.testing.assert_close(pose.axis_l1_loss(pred, gt, valid), expected)


def test_translation_and_size_are_plain_l1():
    a, b = torch.randn(5, 3), torch.randn(5, 3)
    torch.testing.assert_close(pose.translation_loss(a, b), (a - b).abs().mean())
    torch.testing.assert_close(pose.size_residual_loss(a, b), (a - b).abs().mean())


def test_geometric_point_matches_slow_loop():
    g = torch.Generator().manual_seed(3)
    points = torch.randn(3, 10, 3, generator=g, dtype=torch.float64)
    axis_y, axis_x, t_hat = (torch.randn(3, 3, generator=g, dtype=torch.float64) for _ in range(3))
    rot = torch.linalg.qr(torch.randn(3, 3, 3, generator=g, dtype=torch.float64))[0]
    t = torch.randn(3, 3, generator=g, dtype=torch.float64)
    valid = torch.tensor([True, False, True])
    res_y, res_x = 0.0, 0.0
    for b in range(3):
        for n in range(10):
            local = rot[b].T @ (points[b, n] - t[b])
            res_y += abs(float((points[b, n] - t_hat[b]) @ axis_y[b] - local[1])) / 30
            if valid[b]:
                res_x += abs(float((points[b, n] - t_hat[b]) @ axis_x[b] - local[0])) / 20
    got = geometric_point_loss(points, axis_y, axis_x, t_hat, rot, t, valid)
    assert math.isclose(got.item(), res_y + res_x, rel_tol=1e-12)
