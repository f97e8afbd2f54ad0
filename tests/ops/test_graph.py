import math

import torch

from hspose.ops.graph import (
    cloud_centroid,
    graph_max_pool,
    neighbor_directions,
    neighborhood_max,
    random_subsample,
    upsample_nearest,
)
from hspose.ops.knn import knn_indices


def test_neighborhood_max_matches_loop():
    features = torch.randn(2, 10, 4)
    idx = knn_indices(torch.randn(2, 10, 3), 3)
    expected = torch.empty(2, 10, 4)
    for b in range(2):
        for i in range(10):
            expected[b, i] = torch.stack([features[b, j] for j in idx[b, i]]).max(0).values
    assert torch.equal(neighborhood_max(features, idx), expected)


def test_neighbor_directions_unit_and_zero_for_duplicates():
    points = torch.randn(1, 8, 3, dtype=torch.float64)
    points[0, 1] = points[0, 0]
    idx = knn_indices(points, 3)
    d = neighbor_directions(points, idx)
    norms = d.norm(dim=-1)
    assert torch.allclose(norms[0, 0, 0], torch.zeros((), dtype=torch.float64))  # duplicate → zero vector
    assert torch.allclose(norms[0, 2:], torch.ones_like(norms[0, 2:]))


def test_neighbor_directions_gradcheck():
    points = torch.randn(1, 8, 3, dtype=torch.float64, requires_grad=True)
    idx = knn_indices(points.detach(), 3)
    assert torch.autograd.gradcheck(lambda p: neighbor_directions(p, idx), (points,))


def test_graph_max_pool_subset_and_max():
    points = torch.randn(2, 40, 3)
    features = torch.randn(2, 40, 5)
    idx = knn_indices(points, 4)
    keep = random_subsample(40, 4, torch.Generator().manual_seed(3))
    assert keep.shape == (10,) and len(set(keep.tolist())) == 10
    pooled_points, pooled = graph_max_pool(points, features, idx, keep)
    assert torch.equal(pooled_points, points[:, keep])
    assert torch.equal(pooled, neighborhood_max(features, idx)[:, keep])
    # the same generator seed gives the same keep-set
    assert torch.equal(keep, random_subsample(40, 4, torch.Generator().manual_seed(3)))


def test_random_subsample_matches_official_keep_rule():
    g1, g2 = torch.Generator().manual_seed(7001), torch.Generator().manual_seed(7001)
    assert torch.equal(random_subsample(1028, 4, g1), torch.randperm(1028, generator=g2)[:257])


def test_upsample_nearest():
    coarse = torch.arange(6.0).view(1, 3, 2)
    assert torch.equal(upsample_nearest(coarse, torch.tensor([[2, 0, 2, 1]])),
                       torch.tensor([[[4.0, 5], [0, 1], [4, 5], [2, 3]]]))


def test_cloud_centroid_matches_exact_sum():
    points = (torch.randn(3, 1028, 3) * 0.05 + torch.tensor([0.1, -0.2, 0.7])).float()
    got = cloud_centroid(points)
    assert got.shape == (3, 1, 3) and got.dtype == torch.float32
    for b in range(3):
        for axis in range(3):
            # math.fsum is the exactly rounded sum: the reference for "rounded once".
            exact = math.fsum(points[b, :, axis].tolist()) / points.shape[1]
            assert got[b, 0, axis].item() == torch.tensor(exact, dtype=torch.float32).item()


def test_cloud_centroid_is_independent_of_point_order():
    # Why it exists: a float32 mean depends on the summation order, this one does not, so two
    # runtimes (or a permuted cloud) get the same centred cloud bit for bit.
    g = torch.Generator().manual_seed(0)
    points = (torch.randn(4, 1028, 3, generator=g) * 0.05 + 0.7).float()
    for _ in range(5):
        perm = torch.randperm(1028, generator=g)
        assert torch.equal(cloud_centroid(points[:, perm]), cloud_centroid(points))
    # translation equivariance up to the final rounding
    shift = torch.tensor([0.25, -0.5, 0.125])
    assert torch.allclose(cloud_centroid(points + shift), cloud_centroid(points) + shift, atol=1e-7, rtol=0)


def test_cloud_centroid_gradcheck():
    points = torch.randn(2, 9, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(cloud_centroid, (points,))
