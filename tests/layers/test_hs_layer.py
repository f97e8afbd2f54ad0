import pytest
import torch

from hspose.layers.hs_layer import GlobalContext, HSLayer, HSSurfaceLayer, global_context
from hspose.ops.graph import neighborhood_max
from hspose.ops.knn import knn_indices


def cloud(b=2, n=60):
    return torch.randn(b, n, 3, dtype=torch.float64)


def test_surface_layer_invariance_depends_on_ste():
    points = cloud()
    moved = 3.0 * points + 0.5
    for ste, invariant in ((False, True), (True, False)):
        layer = HSSurfaceLayer(8, ste=ste, context="orl").double()
        a = layer(points, knn_indices(points, 5), knn_indices(points, 5))
        b = layer(moved, knn_indices(moved, 5), knn_indices(moved, 5))
        assert torch.allclose(a, b) == invariant, f"ste={ste}"


def test_hs_layer_ignores_translation_of_points_for_fixed_features():
    layer = HSLayer(4, 6).double()
    points, features = cloud(), torch.randn(2, 60, 4, dtype=torch.float64)
    rf, ctx = knn_indices(features, 5), knn_indices(points, 5)
    shifted = points + torch.tensor([1.0, 2.0, -3.0], dtype=torch.float64)
    torch.testing.assert_close(layer(points, features, rf, ctx), layer(shifted, features, rf, ctx))


@pytest.mark.parametrize("context", [None, "orl", "avg", "max"])
def test_hs_layer_permutation_equivariant(context):
    layer = HSLayer(4, 6, context=context).double()
    points, features = cloud(1, 40), torch.randn(1, 40, 4, dtype=torch.float64)
    perm = torch.randperm(40)

    def run(p, f):
        return layer(p, f, knn_indices(f, 4), knn_indices(p, 4))

    torch.testing.assert_close(run(points[:, perm], features[:, perm]), run(points, features)[:, perm])


def test_context_matches_definition():
    features = torch.randn(2, 30, 5, dtype=torch.float64)
    idx = knn_indices(torch.randn(2, 30, 3), 4)
    orl = global_context(features, "orl", idx)
    manual = torch.stack([torch.stack([features[b, idx[b, i]].max(0).values for i in range(30)]).mean(0)
                          for b in range(2)]).unsqueeze(1)
    torch.testing.assert_close(orl, manual)
    module = GlobalContext(5, "orl").double()
    expected = features + torch.cat([features, neighborhood_max(features, idx).mean(1, keepdim=True)
                                     .expand(-1, 30, -1)], -1) @ module.linear.weight.T
    torch.testing.assert_close(module(features, idx), expected)
    torch.testing.assert_close(global_context(features, "max"), features.amax(1, keepdim=True))


def test_hs_layer_gradcheck():
    layer = HSLayer(3, 2, num_supports=2).double()
    points = torch.randn(1, 8, 3, dtype=torch.float64, requires_grad=True)
    features = torch.randn(1, 8, 3, dtype=torch.float64, requires_grad=True)
    rf, ctx = knn_indices(features.detach(), 2), knn_indices(points.detach(), 2)
    assert torch.autograd.gradcheck(lambda p, f: layer(p, f, rf, ctx), (points, features))


def test_bad_context():
    with pytest.raises(ValueError, match="context"):
        HSLayer(2, 2, context="median")
    with pytest.raises(ValueError, match="position neighbours"):
        global_context(torch.randn(1, 4, 2), "orl")


@pytest.mark.parametrize("relu", [True, False])
def test_channel_last_batch_norm_matches_the_official_transposed_one(relu):
    from hspose.layers.norm import batch_norm_relu

    x = torch.randn(3, 20, 6, dtype=torch.float64, requires_grad=True)
    ours, official = torch.nn.BatchNorm1d(6).double(), torch.nn.BatchNorm1d(6).double()
    y = batch_norm_relu(ours, x, relu)
    reference = official(x.transpose(1, 2)).transpose(1, 2)
    reference = reference.relu() if relu else reference
    torch.testing.assert_close(y, reference)
    torch.testing.assert_close(ours.running_mean, official.running_mean)
    torch.testing.assert_close(ours.running_var, official.running_var)
    weights = torch.randn_like(y)
    (grad,) = torch.autograd.grad((y * weights).sum(), x)
    (grad_reference,) = torch.autograd.grad((reference * weights).sum(), x)
    torch.testing.assert_close(grad, grad_reference)
