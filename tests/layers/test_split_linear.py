"""SplitLinear equals nn.Linear on the concatenation of its parts, in value and gradient."""

import pytest
import torch

from hspose.layers.split_linear import SplitLinear, Upsampled


def make_parts(seed=0):
    g = torch.Generator().manual_seed(seed)
    b, n, m1, m2 = 2, 11, 4, 3
    fine_a = torch.randn(b, n, 3, generator=g, dtype=torch.float64)
    coarse_a = torch.randn(b, m1, 2, generator=g, dtype=torch.float64)
    coarse_b = torch.randn(b, m1, 4, generator=g, dtype=torch.float64)
    coarse_c = torch.randn(b, m2, 5, generator=g, dtype=torch.float64)
    per_object = torch.randn(b, 6, generator=g, dtype=torch.float64)
    fine_b = torch.randn(b, n, 3, generator=g, dtype=torch.float64)
    up1 = torch.randint(0, m1, (b, n), generator=g)
    up2 = torch.randint(0, m2, (b, n), generator=g)
    tensors = [fine_a, coarse_a, coarse_b, coarse_c, per_object, fine_b]
    for t in tensors:
        t.requires_grad_()
    parts = [fine_a, Upsampled(coarse_a, up1), Upsampled(coarse_b, up1), Upsampled(coarse_c, up2), per_object, fine_b]
    return tensors, parts, (up1, up2)


def concatenated(tensors, indices):
    fine_a, coarse_a, coarse_b, coarse_c, per_object, fine_b = tensors
    up1, up2 = indices
    batch = torch.arange(fine_a.shape[0]).unsqueeze(1)
    n = fine_a.shape[1]
    return torch.cat([fine_a, coarse_a[batch, up1], coarse_b[batch, up1], coarse_c[batch, up2],
                      per_object.unsqueeze(1).expand(-1, n, -1), fine_b], dim=-1)


@pytest.mark.parametrize("bias", [True, False])
def test_split_linear_equals_linear_on_concatenation(bias):
    tensors, parts, indices = make_parts()
    layer = SplitLinear((3, 2, 4, 5, 6, 3), 7, bias=bias).double()
    reference = torch.nn.Linear(23, 7, bias=bias).double()
    reference.load_state_dict(layer.state_dict())
    ours, ref = layer(parts), reference(concatenated(tensors, indices))
    torch.testing.assert_close(ours, ref, rtol=0, atol=1e-13)
    torch.testing.assert_close(layer(concatenated(tensors, indices)), ref, rtol=0, atol=0)
    grad = torch.randn_like(ref)
    inputs = [*tensors, layer.weight] + ([layer.bias] if bias else [])
    ref_inputs = [*tensors, reference.weight] + ([reference.bias] if bias else [])
    for a, b in zip(torch.autograd.grad(ours, inputs, grad), torch.autograd.grad(ref, ref_inputs, grad)):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)


def test_split_linear_has_linear_state_dict_and_init_bounds():
    layer = SplitLinear((3, 5), 4)
    assert set(layer.state_dict()) == {"weight", "bias"} and layer.weight.shape == (4, 8)
    assert layer.weight.abs().max() <= 1 / 8 ** 0.5


def test_split_linear_bad_parts():
    layer = SplitLinear((3, 2), 4)
    with pytest.raises(ValueError, match="expects 2 parts"):
        layer([torch.randn(1, 5, 3)])
    with pytest.raises(ValueError, match="part 1 has 3 channels"):
        layer([torch.randn(1, 5, 3), torch.randn(1, 5, 3)])
    with pytest.raises(ValueError, match="at least one per-point"):
        layer([torch.randn(1, 3), torch.randn(1, 2)])
    with pytest.raises(ValueError, match="positive"):
        SplitLinear((3, 0), 4)
