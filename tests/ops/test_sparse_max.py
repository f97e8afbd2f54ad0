"""Gather-max ops with a winners-only backward, against the plain autograd expressions."""

import pytest
import torch
import torch.nn.functional as F

from hspose.ops.graph import neighbor_directions, upsample_nearest
from hspose.ops.knn import knn_gather, knn_indices
from hspose.ops.sparse_max import gather_max, kernel_response_max


def plain_response(directions, kernel, idx, support):
    theta = torch.relu(directions @ kernel)
    if support is not None:
        theta = theta * knn_gather(support, idx)
    return theta.max(dim=2).values  # first maximal neighbour, as the official max(dim)[0]


def setup(b=2, n=23, k=5, sc=6, seed=0, with_support=True):
    g = torch.Generator().manual_seed(seed)
    points = torch.randn(b, n, 3, generator=g, dtype=torch.float64)
    idx = knn_indices(torch.randn(b, n, 4, generator=g, dtype=torch.float64), k)
    directions = neighbor_directions(points, idx)
    kernel = F.normalize(torch.randn(3, sc, generator=g, dtype=torch.float64), dim=0).requires_grad_()
    support = torch.randn(b, n, sc, generator=g, dtype=torch.float64).requires_grad_() if with_support else None
    return directions, kernel, idx, support


@pytest.mark.parametrize("with_support", [True, False])
def test_kernel_response_matches_plain_expression_and_gradient(with_support):
    directions, kernel, idx, support = setup(with_support=with_support)
    inputs = (kernel,) if support is None else (kernel, support)
    ours = kernel_response_max(directions, kernel, idx, support)
    ref = plain_response(directions, kernel, idx, support)
    torch.testing.assert_close(ours, ref, rtol=0, atol=1e-15)
    grad = torch.randn_like(ref)
    for a, b in zip(torch.autograd.grad(ours, inputs, grad), torch.autograd.grad(ref, inputs, grad)):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_kernel_response_gradcheck_and_chunking(monkeypatch):
    directions, kernel, idx, support = setup(n=12, k=3, sc=4)
    assert torch.autograd.gradcheck(lambda kk, s: kernel_response_max(directions, kk, idx, s), (kernel, support))
    whole = kernel_response_max(directions, kernel, idx, support)
    monkeypatch.setattr("hspose.ops.sparse_max.CHUNK_FLOATS", 7)  # several rows per chunk, ragged tail
    torch.testing.assert_close(kernel_response_max(directions, kernel, idx, support), whole, rtol=0, atol=0)


def test_ties_send_the_gradient_to_the_first_maximal_neighbour():
    # two neighbours with the same direction and the same support row: an exact tie
    directions = torch.tensor([[[[1.0, 0, 0], [1.0, 0, 0]]]], dtype=torch.float64)
    kernel = torch.tensor([[1.0], [0.0], [0.0]], dtype=torch.float64, requires_grad=True)
    support = torch.tensor([[[2.0], [2.0], [2.0]]], dtype=torch.float64, requires_grad=True)
    directions = directions.expand(1, 3, 2, 3)
    idx = torch.tensor([[[1, 2], [2, 0], [0, 1]]])
    out = kernel_response_max(directions, kernel, idx, support)
    (g_support,) = torch.autograd.grad(out.sum(), support)
    # point 0's winner is neighbour 1 (first listed), point 1's is 2, point 2's is 0
    assert g_support.flatten().tolist() == [1.0, 1.0, 1.0]
    (g_ref,) = torch.autograd.grad(plain_response(directions, kernel, idx, support).sum(), support)
    assert torch.equal(g_support, g_ref)


def test_kernel_response_refuses_direction_gradients():
    directions, kernel, idx, support = setup()
    with pytest.raises(ValueError, match="neighbour directions"):
        kernel_response_max(directions.requires_grad_(), kernel, idx, support)


def test_backward_is_bitwise_reproducible_with_two_threads():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        g = torch.Generator().manual_seed(1)
        idx = knn_indices(torch.randn(3, 300, 3, generator=g), 10)
        directions = neighbor_directions(torch.randn(3, 300, 3, generator=g), idx)
        kernel = F.normalize(torch.randn(3, 64, generator=g), dim=0).requires_grad_()
        support = torch.randn(3, 300, 64, generator=g).requires_grad_()
        features = torch.randn(3, 300, 64, generator=g).requires_grad_()
        grads = []
        for _ in range(2):
            out = kernel_response_max(directions, kernel, idx, support).sum() + gather_max(features, idx).sum()
            grads.append(torch.autograd.grad(out, (kernel, support, features)))
        assert all(torch.equal(a, b) for a, b in zip(*grads))
    finally:
        torch.set_num_threads(before)


def test_gather_max_matches_plain_max_and_gradcheck():
    g = torch.Generator().manual_seed(2)
    features = torch.randn(2, 15, 4, generator=g, dtype=torch.float64, requires_grad=True)
    idx = knn_indices(torch.randn(2, 15, 3, generator=g, dtype=torch.float64), 4)
    ours, ref = gather_max(features, idx), knn_gather(features, idx).max(dim=2).values
    assert torch.equal(ours, ref)
    grad = torch.randn_like(ref)
    assert torch.equal(torch.autograd.grad(ours, features, grad)[0], torch.autograd.grad(ref, features, grad)[0])
    assert torch.autograd.gradcheck(lambda f: gather_max(f, idx), (features,))


def test_upsample_gradient_equals_plain_indexing():
    g = torch.Generator().manual_seed(3)
    coarse = torch.randn(2, 5, 3, generator=g, dtype=torch.float64, requires_grad=True)
    nearest = torch.randint(0, 5, (2, 17), generator=g)
    ours = upsample_nearest(coarse, nearest)
    ref = coarse[torch.arange(2).unsqueeze(1), nearest]
    assert torch.equal(ours, ref)
    grad = torch.randn_like(ref)
    assert torch.equal(torch.autograd.grad(ours, coarse, grad)[0], torch.autograd.grad(ref, coarse, grad)[0])
    assert torch.autograd.gradcheck(lambda c: upsample_nearest(c, nearest), (coarse,))
