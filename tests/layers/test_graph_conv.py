import math

import pytest
import torch
import torch.nn.functional as F

from hspose.layers.graph_conv import GraphConv3d, SurfaceConv3d
from hspose.ops.knn import knn_indices


def naive_graph_conv(points, features, idx, weights, bias, directions, supports, reduction):
    """The 3D-GC formula with explicit loops over points, neighbours and supports."""
    b, n, k = idx.shape
    c = directions.shape[1] // supports
    kernel = F.normalize(directions, dim=0)
    out = torch.zeros(b, n, c, dtype=points.dtype)
    for bi in range(b):
        transformed = None if features is None else features[bi] @ weights + bias
        for i in range(n):
            per_support = []
            for s in range(supports):
                best = None
                for j in idx[bi, i]:
                    d = points[bi, j] - points[bi, i]
                    d = d / d.norm() if d.norm() > 0 else d
                    theta = torch.relu(d @ kernel[:, s * c:(s + 1) * c])
                    act = theta if features is None else theta * transformed[j, c + s * c: c + (s + 1) * c]
                    best = act if best is None else torch.maximum(best, act)
                per_support.append(best)
            stacked = torch.stack(per_support)
            reduced = stacked.mean(0) if reduction == "mean" else stacked.sum(0)
            out[bi, i] = reduced if features is None else reduced + transformed[i, :c]
    return out


@pytest.mark.parametrize("reduction", ["mean", "sum"])
def test_graph_conv_matches_loops(reduction):
    layer = GraphConv3d(4, 3, num_supports=2, support_reduction=reduction).double()
    points = torch.randn(2, 9, 3, dtype=torch.float64)
    features = torch.randn(2, 9, 4, dtype=torch.float64)
    idx = knn_indices(features, 3)  # feature-space neighbours, directions from xyz
    expected = naive_graph_conv(points, features, idx, layer.weights, layer.bias, layer.directions, 2, reduction)
    torch.testing.assert_close(layer(points, features, idx), expected)


def test_surface_conv_matches_loops_and_hand_case():
    layer = SurfaceConv3d(2, num_supports=1).double()
    points = torch.randn(1, 7, 3, dtype=torch.float64)
    idx = knn_indices(points, 2)
    expected = naive_graph_conv(points, None, idx, None, None, layer.directions, 1, "mean")
    torch.testing.assert_close(layer(points, idx), expected)
    # hand case: one neighbour straight along +x, kernel direction (1, 0, 0) and (0, 1, 0)
    with torch.no_grad():
        layer.directions.copy_(torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]))
    pts = torch.tensor([[[0.0, 0, 0], [2.0, 0, 0]]], dtype=torch.float64)
    out = layer(pts, torch.tensor([[[1], [0]]]))
    assert torch.allclose(out[0, 0], torch.tensor([1.0, 0.0], dtype=torch.float64))


def test_chunked_response_equals_unchunked(monkeypatch):
    import hspose.ops.sparse_max as sparse_max

    layer = GraphConv3d(8, 4)
    points, features = torch.randn(3, 30, 3), torch.randn(3, 30, 8)
    idx = knn_indices(points, 5)
    full = layer(points, features, idx)
    with torch.no_grad():
        full_inference = layer(points, features, idx)
    monkeypatch.setattr(sparse_max, "CHUNK_FLOATS", 200)  # forces many chunks
    torch.testing.assert_close(layer(points, features, idx), full, rtol=0, atol=0)
    with torch.no_grad():
        torch.testing.assert_close(layer(points, features, idx), full_inference, rtol=0, atol=0)


def test_surface_conv_invariant_to_translation_and_scale():
    layer = SurfaceConv3d(16).double()
    points = torch.randn(2, 50, 3, dtype=torch.float64)
    moved = 2.5 * points + torch.tensor([0.3, -1.0, 4.0], dtype=torch.float64)
    torch.testing.assert_close(layer(moved, knn_indices(moved, 6)), layer(points, knn_indices(points, 6)))


def test_graph_conv_permutation_equivariant():
    layer = GraphConv3d(5, 6).double()
    points, features = torch.randn(1, 25, 3, dtype=torch.float64), torch.randn(1, 25, 5, dtype=torch.float64)
    perm = torch.randperm(25)
    out = layer(points, features, knn_indices(points, 4))
    out_perm = layer(points[:, perm], features[:, perm], knn_indices(points[:, perm], 4))
    torch.testing.assert_close(out_perm, out[:, perm])


def test_graph_conv_gradcheck():
    layer = GraphConv3d(3, 2, num_supports=2).double()
    points = torch.randn(1, 6, 3, dtype=torch.float64, requires_grad=True)
    features = torch.randn(1, 6, 3, dtype=torch.float64, requires_grad=True)
    idx = knn_indices(points.detach(), 2)
    assert torch.autograd.gradcheck(lambda p, f: layer(p, f, idx), (points, features))


def test_init_bounds_follow_official():
    layer = GraphConv3d(16, 32, num_supports=7)
    bound = 1 / math.sqrt(32 * 8)
    assert layer.weights.abs().max() <= bound and layer.directions.shape == (3, 7 * 32)


def test_unknown_reduction():
    with pytest.raises(ValueError, match="support_reduction"):
        GraphConv3d(2, 2, support_reduction="median")
