import pytest
import torch

from hspose.ops.knn import knn_gather, knn_indices, nearest_index, squared_distances


def brute_force_knn(points, k):
    b, n, _ = points.shape
    out = torch.empty(b, n, k, dtype=torch.long)
    for bi in range(b):
        for i in range(n):
            d = [((points[bi, i] - points[bi, j]) ** 2).sum().item() if j != i else float("inf") for j in range(n)]
            out[bi, i] = torch.tensor(sorted(range(n), key=lambda j: d[j])[:k])
    return out


@pytest.mark.parametrize("dim", [3, 16])
def test_knn_matches_brute_force(dim):
    points = torch.randn(2, 40, dim, dtype=torch.float64)
    assert torch.equal(knn_indices(points, 5), brute_force_knn(points, 5))


def test_knn_chunking_does_not_change_result():
    points = torch.randn(7, 50, 3)
    assert torch.equal(knn_indices(points, 6, chunk_size=2), knn_indices(points, 6, chunk_size=100))


def test_self_excluded_even_with_duplicates():
    points = torch.randn(1, 20, 3)
    points[0, 5] = points[0, 3]  # exact duplicate: it is a neighbour at distance 0, never self
    idx = knn_indices(points, 4)
    rows = torch.arange(20).view(1, 20, 1)
    assert not (idx == rows).any()
    assert idx[0, 3, 0] == 5 and idx[0, 5, 0] == 3


def test_permutation_equivariance():
    points = torch.randn(1, 30, 3, dtype=torch.float64)
    perm = torch.randperm(30)
    idx = knn_indices(points, 4)
    idx_perm = knn_indices(points[:, perm], 4)
    inverse = torch.argsort(perm)
    # neighbour j of permuted point i is perm[idx_perm]; mapping back must give the original sets
    mapped = perm[idx_perm][0][inverse]
    assert torch.equal(mapped.sort(-1).values, idx[0].sort(-1).values)


def test_knn_bad_input():
    with pytest.raises(ValueError, match="k < N"):
        knn_indices(torch.randn(1, 5, 3), 5)
    with pytest.raises(ValueError, match=r"\(B, N, D\)"):
        knn_indices(torch.randn(5, 3), 2)


def test_gather_and_nearest():
    features = torch.arange(24.0).view(2, 4, 3)
    idx = torch.tensor([[[1, 2]], [[3, 0]]])
    out = knn_gather(features, idx)
    assert out.shape == (2, 1, 2, 3)
    assert torch.equal(out[1, 0, 0], features[1, 3]) and torch.equal(out[0, 0, 1], features[0, 2])
    target = torch.tensor([[[0.0, 0, 0], [1.0, 1, 1]]])
    source = torch.tensor([[[0.9, 1, 1], [0.1, 0, 0], [5.0, 5, 5]]])
    assert nearest_index(target, source).tolist() == [[1, 0]]


def test_gather_gradient():
    features = torch.randn(1, 6, 2, dtype=torch.float64, requires_grad=True)
    idx = torch.randint(0, 6, (1, 6, 3))
    assert torch.autograd.gradcheck(lambda f: knn_gather(f, idx), (features,))


def test_squared_distances_reference():
    x = torch.randn(2, 9, 4, dtype=torch.float64)
    torch.testing.assert_close(squared_distances(x), torch.cdist(x, x) ** 2)


def test_exact_ties_go_to_the_lower_index():
    # a tiled cloud: every point appears three times; each point's neighbours at distance 0 are its
    # copies, and among equal distances the lower index comes first, whatever the runtime's top-k does
    base = torch.randn(1, 10, 3)
    points = torch.cat([base, base, base], dim=1)
    idx = knn_indices(points, 2)
    for i in range(30):
        copies = sorted(j for j in (i % 10, i % 10 + 10, i % 10 + 20) if j != i)
        assert idx[0, i].tolist() == copies


def _previous_ranking(x, y=None):
    # The ranking before the fused baddbmm: expansion, then the index tie-break added last.
    x = x.double()
    y = x if y is None else y.double()
    distance = -2.0 * torch.matmul(x, y.transpose(1, 2)) + (x * x).sum(-1, keepdim=True) + (y * y).sum(-1).unsqueeze(1)
    scale = (x * x).sum(-1).amax(-1) + (y * y).sum(-1).amax(-1)
    step = (scale * 1e-13 + 1e-300).view(-1, 1, 1)
    return distance + torch.arange(distance.shape[-1], dtype=distance.dtype) * step


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fused_ranking_gives_the_same_indices_on_tied_millimetre_clouds(seed):
    # Depth quantised to whole millimetres, tiled to 1028 points: full of exact distance ties.
    g = torch.Generator().manual_seed(seed)
    grid = torch.randint(-40, 41, (2, 300, 3), generator=g).float() / 1000.0
    points = torch.cat([grid, grid, grid, grid[:, :128]], dim=1)
    points = points - points.double().mean(1, keepdim=True).float()
    features = torch.relu(points @ torch.randn(3, 16, generator=g)).round(decimals=2)  # tied features
    for x in (points, features):
        eye = torch.eye(x.shape[1], dtype=torch.bool)
        expected = _previous_ranking(x).masked_fill(eye, float("inf")).topk(20, largest=False).indices
        assert torch.equal(knn_indices(x, 20), expected)
    coarse = points[:, ::4]
    assert torch.equal(nearest_index(points, coarse), _previous_ranking(points, coarse).argmin(-1))


# --- float32 ranking (accelerators): a float32 pass, then the exact ranking of its best candidates ---

def _both_rankings(x, k, y=None):
    """(float64 ranking, accelerator ranking) of the PyTorch path, indices (B, N, k)."""
    from hspose.ops import accelerator, native

    with native.disabled():
        search = (lambda: knn_indices(x, k)) if y is None else (lambda: nearest_index(x, y).unsqueeze(-1))
        reference = search()
        with accelerator.emulated():
            ours = search()
    return reference, ours


def _assert_equal_up_to_float32_near_ties(x, reference, ours, y=None):
    """Wherever the indices differ, the two picks are tied in exact distance to within the float32
    pass's rounding bound: rank by rank, |d(ours) − d(reference)| ≤ 2 (D + 2) ε32 (|x_i|² + max |y|²)."""
    y = x if y is None else y
    x64, y64 = x.double(), y.double()
    batch = torch.arange(x.shape[0]).view(-1, 1, 1)

    def exact(idx):
        return ((y64[batch, idx] - x64.unsqueeze(2)) ** 2).sum(-1).sort(-1).values

    scale = (x64 * x64).sum(-1) + (y64 * y64).sum(-1).amax(-1, keepdim=True)
    bound = 2 * (x.shape[-1] + 2) * torch.finfo(torch.float32).eps * scale
    gap = (exact(ours) - exact(reference)).abs().amax(-1)
    assert (gap <= bound).all(), f"largest gap {float((gap / bound).max()):.3g} of the bound"
    assert not (ours == torch.arange(x.shape[1]).view(1, -1, 1)).any() if x is y else True


@pytest.mark.parametrize("dim,k", [(3, 10), (3, 20), (64, 10), (128, 8)])
def test_float32_ranking_equals_the_float64_ranking_on_untied_clouds(dim, k):
    g = torch.Generator().manual_seed(dim + k)
    x = torch.randn(3, 400, dim, generator=g) * 0.05
    reference, ours = _both_rankings(torch.relu(x) if dim > 3 else x, k)
    assert torch.equal(ours, reference)
    coarse = x[:, ::4, :3].contiguous()
    reference, ours = _both_rankings(x[..., :3].contiguous(), 1, coarse)
    assert torch.equal(ours, reference)


@pytest.mark.parametrize("seed", [0, 1])
def test_float32_ranking_on_tied_millimetre_clouds_differs_only_at_near_ties(seed):
    # The clouds of test_fused_ranking_…: quantised depth, tiled, and features rounded to 0.01.
    g = torch.Generator().manual_seed(seed)
    grid = torch.randint(-40, 41, (2, 300, 3), generator=g).float() / 1000.0
    points = torch.cat([grid, grid, grid, grid[:, :128]], dim=1)
    points = points - points.double().mean(1, keepdim=True).float()
    features = torch.relu(points @ torch.randn(3, 16, generator=g)).round(decimals=2)
    rows_equal = []
    for x in (points, features):
        reference, ours = _both_rankings(x, 20)
        _assert_equal_up_to_float32_near_ties(x, reference, ours)
        rows_equal.append((ours == reference).all(-1).float().mean())
    coarse = points[:, ::4]
    reference, ours = _both_rankings(points, 1, coarse)
    _assert_equal_up_to_float32_near_ties(points, reference, ours, coarse)
    # Positions (ties only among exact duplicates, ordered by index in both passes) agree row for row;
    # features rounded to 0.01 tie in groups larger than the re-ranked margin at a few rows.
    assert rows_equal[0] == 1 and rows_equal[1] > 0.95


def test_float32_ranking_on_the_recorded_clouds_and_their_features():
    """Every search of a D0 forward on the recorded parity clouds (positions and the features RF-F
    searches), ranked both ways."""
    from hspose import HSPose, HSPoseConfig
    from hspose.model import neighborhoods

    from parity_data import load_case

    searched = []

    def recording(points, k, chunk_size=None):
        searched.append((points.clone(), k))
        return knn_indices(points, k, chunk_size)

    torch.manual_seed(0)
    model = HSPose(HSPoseConfig.preset("D0")).eval()
    total = equal = rows = rows_equal = 0
    for case in ("mixed_b6",):  # every category; box_b4 adds nothing the tied clouds above lack
        data = load_case("hspose_k10", case)
        searched.clear()
        with pytest.MonkeyPatch.context() as patch, torch.no_grad():
            patch.setattr(neighborhoods, "knn_indices", recording)
            model(torch.from_numpy(data["points"]), torch.from_numpy(data["category"]),
                  generator=torch.Generator().manual_seed(0))
        assert len(searched) == 7  # 3 position levels, 4 feature-space receptive fields
        for x, k in searched:
            reference, ours = _both_rankings(x, k)
            _assert_equal_up_to_float32_near_ties(x, reference, ours)
            total += reference.numel()
            equal += int((ours == reference).sum())
            rows += reference.shape[0] * reference.shape[1]
            rows_equal += int((ours == reference).all(-1).sum())
    print(f"recorded clouds: {equal}/{total} neighbour entries, {rows_equal}/{rows} rows equal")
    assert equal / total > 0.999
