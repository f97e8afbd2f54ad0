"""Gather-max ops with a winners-only backward, against the plain autograd expressions.

Every test runs twice: through the fused C kernels (``native``) and through the chunked PyTorch
path that CUDA, bfloat16, export and compiler-less machines use (``torch``).
"""

import pytest
import torch
import torch.nn.functional as F

from hspose.ops import native
from hspose.ops.graph import neighbor_directions, upsample_nearest
from hspose.ops.knn import knn_gather, knn_indices
from hspose.ops.sparse_max import gather_max, kernel_response_max


@pytest.fixture(autouse=True, params=["native", "torch"])
def path(request, monkeypatch):
    if request.param == "torch":
        monkeypatch.setattr(native, "supports", lambda *tensors: False)
    elif not native.available():
        pytest.skip("no C compiler: the native kernels are not built")
    return request.param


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


def _reference_response_loops(directions, kernel, idx, support):
    """The definition, one output element at a time: (max over j, first maximal j)."""
    b, n, k, _ = directions.shape
    sc = kernel.shape[1]
    value = torch.empty(b, n, sc, dtype=directions.dtype)
    first = torch.empty(b, n, sc, dtype=torch.long)
    for bi in range(b):
        for i in range(n):
            for c in range(sc):
                best, arg = None, None
                for j in range(k):
                    v = float(directions[bi, i, j] @ kernel[:, c])
                    if support is not None:
                        v = max(v, 0.0) * float(support[bi, idx[bi, i, j], c])
                    if best is None or v > best:
                        best, arg = v, j
                value[bi, i, c] = best if support is not None else max(best, 0.0)
                first[bi, i, c] = arg
    return value, first


@pytest.mark.parametrize("with_support", [True, False])
def test_kernel_response_equals_the_loop_definition(with_support):
    directions, kernel, idx, support = setup(b=2, n=9, k=4, sc=5, seed=4, with_support=with_support)
    value, first = _reference_response_loops(directions, kernel.detach(), idx,
                                             None if support is None else support.detach())
    torch.testing.assert_close(kernel_response_max(directions, kernel, idx, support), value, rtol=0, atol=1e-15)
    # The gradient of one output element reaches only its first maximal neighbour's support row.
    if support is not None:
        out = kernel_response_max(directions, kernel, idx, support)
        (g,) = torch.autograd.grad(out[1, 3, 2], support)
        row = idx[1, 3, first[1, 3, 2]]
        nonzero = g.nonzero().tolist()
        assert all(r == [1, int(row), 2] for r in nonzero)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_float32_and_float64_agree_with_the_plain_expression(dtype):
    g = torch.Generator().manual_seed(5)
    idx = knn_indices(torch.randn(2, 200, 3, generator=g), 10)
    directions = neighbor_directions(torch.randn(2, 200, 3, generator=g, dtype=dtype), idx)
    kernel = F.normalize(torch.randn(3, 300, generator=g, dtype=dtype), dim=0).requires_grad_()  # > one column block
    wide = torch.randn(2, 200, 340, generator=g, dtype=dtype).requires_grad_()
    support = wide[..., 40:]  # a column slice, as the layer's support block of its product
    ours = kernel_response_max(directions, kernel, idx, support)
    ref = plain_response(directions, kernel, idx, support)
    eps = torch.finfo(dtype).eps
    torch.testing.assert_close(ours, ref, rtol=4 * eps, atol=4 * eps)
    grad = torch.randn_like(ref)
    tol = 1e-4 if dtype == torch.float32 else 1e-10  # float32: the kernel gradient sums 4,000 products
    ours_grad = torch.autograd.grad(ours, (kernel, wide), grad)
    for a, b in zip(ours_grad, torch.autograd.grad(ref, (kernel, wide), grad)):
        torch.testing.assert_close(a, b, rtol=tol, atol=tol)


def test_results_do_not_depend_on_the_thread_count():
    g = torch.Generator().manual_seed(6)
    idx = knn_indices(torch.randn(4, 256, 3, generator=g), 10)
    directions = neighbor_directions(torch.randn(4, 256, 3, generator=g), idx)
    kernel = F.normalize(torch.randn(3, 128, generator=g), dim=0).requires_grad_()
    support = torch.randn(4, 256, 128, generator=g).requires_grad_()
    before = torch.get_num_threads()
    results = []
    try:
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            out = kernel_response_max(directions, kernel, idx, support)
            pooled = gather_max(support, idx)
            grads = torch.autograd.grad(out.square().sum() + pooled.square().sum(), (kernel, support))
            results.append((out, pooled, *grads))
    finally:
        torch.set_num_threads(before)
    for other in results[1:]:
        assert all(torch.equal(a, b) for a, b in zip(results[0], other))


def test_nan_propagates_like_amax():
    directions, kernel, idx, support = setup(with_support=True)
    support = support.detach().clone()
    support[0, idx[0, 3, 1]] = float("nan")
    out = kernel_response_max(directions, kernel.detach(), idx, support)
    ref = plain_response(directions, kernel.detach(), idx, support)
    assert torch.equal(out.isnan(), ref.isnan()) and out[0, 3].isnan().any()
    features = torch.randn(2, 23, 4, dtype=torch.float64)
    features[1, idx[1, 5, 2], 1] = float("nan")
    assert gather_max(features, idx)[1, 5, 1].isnan()


def test_out_of_range_neighbours_are_an_index_error():
    directions, kernel, idx, support = setup()
    bad = idx.clone()
    bad[0, 0, 0] = 23
    with pytest.raises(IndexError, match=r"\[0, 23\)"):
        kernel_response_max(directions, kernel, bad, support)
    with pytest.raises(IndexError, match=r"\[0, 23\)"):
        gather_max(support.detach(), bad)


def test_add_upsampled_equals_the_indexed_sum_in_value_and_gradient():
    from hspose.ops.graph import add_upsampled_

    g = torch.Generator().manual_seed(7)
    coarse = torch.randn(3, 6, 5, generator=g, dtype=torch.float64, requires_grad=True)
    fine = torch.randn(3, 20, 5, generator=g, dtype=torch.float64, requires_grad=True)
    nearest = torch.randint(0, 6, (3, 20), generator=g)
    ref = fine * 2 + coarse[torch.arange(3).unsqueeze(1), nearest]
    ours = add_upsampled_(fine * 2, coarse, nearest)  # fine * 2: a fresh tensor, as SplitLinear's product
    assert torch.equal(ours, ref)
    grad = torch.randn_like(ref)
    for a, b in zip(torch.autograd.grad(ours, (coarse, fine), grad), torch.autograd.grad(ref, (coarse, fine), grad)):
        assert torch.equal(a, b)
    assert torch.autograd.gradcheck(lambda c, f: add_upsampled_(f * 1.0, c, nearest), (coarse, fine))
    with pytest.raises(IndexError, match=r"upsampling indices must lie in \[0, 6\)"):
        add_upsampled_(fine.detach().clone(), coarse.detach(), nearest + 1)


@pytest.mark.parametrize("terms", [0, 1, 2, 3])
@pytest.mark.parametrize("per_object_dim", [None, 1, 2])
@pytest.mark.parametrize("relu", [False, True])
def test_add_parts_equals_the_separate_sums(terms, per_object_dim, relu):
    from hspose.ops.graph import add_parts_

    g = torch.Generator().manual_seed(8)
    out = torch.randn(2, 13, 6, generator=g)
    upsampled = [(torch.randn(2, m, 6, generator=g), torch.randint(0, m, (2, 13), generator=g))
                 for m in (5, 3, 4)[:terms]]
    per_object = None if per_object_dim is None else torch.randn(*((2, 6) if per_object_dim == 2 else (6,)),
                                                                  generator=g)
    ref = out.clone()
    for features, nearest in upsampled:
        ref = ref + features[torch.arange(2).unsqueeze(1), nearest]
    if per_object is not None:
        ref = ref + (per_object.unsqueeze(1) if per_object_dim == 2 else per_object)
    ref = ref.relu() if relu else ref
    with torch.no_grad():
        ours = add_parts_(out.clone(), upsampled, per_object, relu)
    assert torch.equal(ours, ref)  # the same additions in the same order


def test_add_parts_with_gradients_matches_autograd_of_the_sums():
    from hspose.ops.graph import add_parts_

    g = torch.Generator().manual_seed(9)
    coarse = torch.randn(2, 4, 3, generator=g, dtype=torch.float64, requires_grad=True)
    per_object = torch.randn(2, 3, generator=g, dtype=torch.float64, requires_grad=True)
    fine = torch.randn(2, 7, 3, generator=g, dtype=torch.float64, requires_grad=True)
    nearest = torch.randint(0, 4, (2, 7), generator=g)
    ours = add_parts_(fine * 1.0, [(coarse, nearest)], per_object, relu=True)
    ref = (fine + coarse[torch.arange(2).unsqueeze(1), nearest] + per_object.unsqueeze(1)).relu()
    assert torch.equal(ours, ref)
    grad = torch.randn_like(ref)
    inputs = (fine, coarse, per_object)
    for a, b in zip(torch.autograd.grad(ours, inputs, grad), torch.autograd.grad(ref, inputs, grad)):
        assert torch.equal(a, b)
