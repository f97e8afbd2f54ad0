"""Neighborhoods: one search per resolution, prefixes for narrower consumers, injection with shape checks."""

import pytest
import torch

import hspose.model.neighborhoods as neighborhoods
from hspose import HSPose
from hspose.model.neighborhoods import Neighborhoods
from hspose.ops.knn import knn_indices, nearest_index


def test_position_search_runs_once_per_level_and_serves_prefixes(monkeypatch):
    calls = []
    monkeypatch.setattr(neighborhoods, "knn_indices", lambda x, k: calls.append(k) or knn_indices(x, k))
    points = torch.randn(2, 40, 3)
    hood = Neighborhoods(2, (40, 10, 2), position_widths=(8, 0, 0))
    four = hood.position(0, points, 4, "pool1")
    eight = hood.position(0, points, 8, "conv0_orl")
    assert calls == [8]  # one search, as wide as the widest consumer
    assert torch.equal(eight, knn_indices(points, 8)) and torch.equal(four, eight[..., :4])
    hood.position(1, points[:, :10], 3)
    assert calls == [8, 3]  # a level with no declared width searches as wide as asked


def test_injected_indices_take_precedence_and_are_checked(monkeypatch):
    monkeypatch.setattr(neighborhoods, "knn_indices", lambda *a: pytest.fail("searched despite injection"))
    points = torch.randn(1, 12, 3)
    given = {"conv0_rfp": torch.randint(0, 12, (1, 12, 3), dtype=torch.int32), "pool1_keep": torch.arange(3),
             "conv1_rff": torch.zeros(1, 12, 2, dtype=torch.long), "upsample_nn1": torch.zeros(1, 12)}
    hood = Neighborhoods(1, (12, 3, 1), (3, 0, 0), given)
    idx = hood.position(0, points, 3, "conv0_rfp", "level0_xyz")
    assert idx.dtype == torch.long and torch.equal(idx, given["conv0_rfp"].long())
    assert torch.equal(hood.features("conv1_rff", torch.randn(1, 12, 5), 2), given["conv1_rff"])
    assert torch.equal(hood.keep("pool1_keep", 3, lambda: pytest.fail("sampled despite injection")), torch.arange(3))
    assert hood.nearest("upsample_nn1", points, points[:, :3]).dtype == torch.long
    with pytest.raises(ValueError, match=r"'conv0_rfp' have shape \(1, 12, 3\), expected \(1, 12, 4\)"):
        hood.position(0, points, 4, "conv0_rfp")


def test_searches_without_injection_match_the_ops():
    g = torch.Generator().manual_seed(0)
    points, features = torch.randn(2, 30, 3, generator=g), torch.randn(2, 30, 7, generator=g)
    hood = Neighborhoods(2, (30, 7, 1), (5, 0, 0))
    assert torch.equal(hood.features("conv1_rff", features, 5), knn_indices(features, 5))
    assert torch.equal(hood.nearest("upsample_nn1", points, points[:, :7]), nearest_index(points, points[:, :7]))
    assert torch.equal(hood.keep("pool1_keep", 7, lambda: torch.arange(7)), torch.arange(7))


def test_encoder_runs_nine_distinct_searches(monkeypatch):
    calls = []
    original = neighborhoods.knn_indices
    monkeypatch.setattr(neighborhoods, "knn_indices", lambda x, k: calls.append((x.shape[1], k)) or original(x, k))
    model = HSPose().eval()  # D0: RF-F on every layer but conv0
    with torch.no_grad():
        model.encoder(torch.randn(1, 1028, 3) * 0.05, torch.Generator().manual_seed(0))
    # position: one per level; features: conv1 (1028), conv2, conv3 (257), conv4 (64); plus 2 nearest
    assert sorted(calls) == sorted([(1028, 10), (257, 10), (64, 8), (1028, 10), (257, 10), (257, 10), (64, 8)])
