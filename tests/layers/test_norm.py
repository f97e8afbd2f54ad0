"""The evaluation-time BatchNorm fold: the same map as Linear → BatchNorm → ReLU, with gradients."""

import pytest
import torch
from torch import nn

from hspose.layers.norm import batch_norm_relu, linear_batch_norm_relu
from hspose.layers.split_linear import SplitLinear, Upsampled


def _norm(channels, g):
    norm = nn.BatchNorm1d(channels).double()
    with torch.no_grad():
        norm.running_mean.copy_(torch.randn(channels, generator=g, dtype=torch.float64))
        norm.running_var.copy_(torch.rand(channels, generator=g, dtype=torch.float64) + 0.1)
        norm.weight.copy_(torch.randn(channels, generator=g, dtype=torch.float64))
        norm.bias.copy_(torch.randn(channels, generator=g, dtype=torch.float64))
    return norm


@pytest.mark.parametrize("relu", [True, False])
def test_folded_linear_equals_linear_then_batch_norm_in_evaluation(relu):
    g = torch.Generator().manual_seed(0)
    linear, norm = nn.Linear(5, 7).double(), _norm(7, g)
    x = torch.randn(3, 11, 5, generator=g, dtype=torch.float64)
    for module in (linear, norm):
        module.eval()
    ours = linear_batch_norm_relu(linear, norm, x, relu)
    ref = batch_norm_relu(norm, linear(x), relu)
    torch.testing.assert_close(ours, ref, rtol=1e-12, atol=1e-12)
    params = [linear.weight, linear.bias, norm.weight, norm.bias]
    grad = torch.randn_like(ref)
    for a, b in zip(torch.autograd.grad(ours, params, grad), torch.autograd.grad(ref, params, grad)):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


def test_folded_split_linear_with_coarse_and_object_parts():
    g = torch.Generator().manual_seed(1)
    split, norm = SplitLinear((4, 3, 2), 6).double().eval(), _norm(6, g).eval()
    fine = torch.randn(2, 9, 4, generator=g, dtype=torch.float64)
    coarse = Upsampled(torch.randn(2, 3, 3, generator=g, dtype=torch.float64), torch.randint(0, 3, (2, 9), generator=g))
    per_object = torch.randn(2, 2, generator=g, dtype=torch.float64)
    ours = linear_batch_norm_relu(split, norm, [fine, coarse, per_object])
    ref = batch_norm_relu(norm, split([fine, coarse, per_object]))
    torch.testing.assert_close(ours, ref, rtol=1e-12, atol=1e-12)


def test_training_mode_is_the_plain_composition():
    g = torch.Generator().manual_seed(2)
    linear, norm = nn.Linear(5, 7).double(), _norm(7, g)
    x = torch.randn(4, 6, 5, generator=g, dtype=torch.float64)
    ref_norm = _norm(7, torch.Generator().manual_seed(2))
    ours = linear_batch_norm_relu(linear, norm, x)
    ref = batch_norm_relu(ref_norm, linear(x))
    assert torch.equal(ours, ref)
    assert torch.equal(norm.running_mean, ref_norm.running_mean)  # batch statistics were used and tracked


def test_the_kept_fold_follows_every_change_of_the_layers():
    g = torch.Generator().manual_seed(3)
    linear, norm = nn.Linear(5, 7).double().eval(), _norm(7, g).eval()
    x = torch.randn(2, 6, 5, generator=g, dtype=torch.float64)

    def check():
        with torch.no_grad():
            ours = linear_batch_norm_relu(linear, norm, x)
            ref = batch_norm_relu(norm, linear(x))
        torch.testing.assert_close(ours, ref, rtol=1e-12, atol=1e-12)

    check()
    first = norm._folded_cache[1][0]
    check()
    assert norm._folded_cache[1][0] is first  # reused while nothing changed
    with torch.no_grad():
        linear.weight.mul_(2.0)  # an optimiser step, in place
    check()
    with torch.no_grad():
        norm.running_var.add_(1.0)
    check()
    norm.load_state_dict(_norm(7, torch.Generator().manual_seed(4)).state_dict())
    check()
    linear.weight = nn.Parameter(torch.randn(7, 5, generator=g, dtype=torch.float64))  # a new tensor
    check()
    with torch.inference_mode():
        ours = linear_batch_norm_relu(linear, norm, x)
    torch.testing.assert_close(ours, batch_norm_relu(norm, linear(x)).detach(), rtol=1e-12, atol=1e-12)
    # With gradients nothing is kept: the fold is part of the graph.
    weight = nn.Parameter(linear.weight.detach().clone())
    linear.weight = weight
    linear_batch_norm_relu(linear, norm, x).sum().backward()
    assert weight.grad is not None
