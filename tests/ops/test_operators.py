"""The native kernels as registered operators: ``torch.library.opcheck`` on each (schema, fake
implementation, autograd registration, AOT dispatch with dynamic shapes), and the ops of
hspose.ops reaching them through one dispatch point."""

import pytest
import torch
import torch.nn.functional as F

from hspose.ops import native, paths
from hspose.ops.graph import add_parts_, add_upsampled_, neighbor_directions, neighborhood_max
from hspose.ops.knn import knn_indices, nearest_index
from hspose.ops.native import operators
from hspose.ops.sparse_max import flat_rows, gather_max, kernel_response_max

pytestmark = pytest.mark.skipif(not native.available(), reason="no C compiler: the native kernels are not built")

OPS = torch.ops.hspose


def _response_inputs(dtype=torch.float64, with_support=True, grad=True, seed=0):
    g = torch.Generator().manual_seed(seed)
    b, n, k, sc = 2, 11, 4, 5
    points = torch.randn(b, n, 3, generator=g, dtype=dtype)
    idx = knn_indices(points, k)
    directions = neighbor_directions(points, idx).reshape(b * n, k, 3).contiguous()
    kernel = F.normalize(torch.randn(3, sc, generator=g, dtype=dtype), dim=0).requires_grad_(grad)
    wide = torch.randn(b * n, sc + 2, generator=g, dtype=dtype).requires_grad_(grad)
    support = wide[:, 2:] if with_support else None  # a column slice (rows strided), as a layer's product
    return directions, kernel, flat_rows(idx, n), support


@pytest.mark.parametrize("with_support", [True, False])
@pytest.mark.parametrize("keep_winner", [True, False])
def test_opcheck_kernel_response_max(with_support, keep_winner):
    directions, kernel, flat, support = _response_inputs(with_support=with_support, grad=keep_winner)
    torch.library.opcheck(OPS.kernel_response_max, (directions, kernel, flat, support, keep_winner))


@pytest.mark.parametrize("want_kernel, want_support", [(True, True), (True, False), (False, True)])
def test_opcheck_kernel_response_max_backward(want_kernel, want_support):
    directions, kernel, flat, support = _response_inputs(grad=False)
    out, winner = OPS.kernel_response_max(directions, kernel, flat, support, True)
    grad_out = torch.randn_like(out)
    torch.library.opcheck(OPS.kernel_response_max_backward,
                          (directions, kernel, flat, winner, support, grad_out, want_kernel, want_support))


@pytest.mark.parametrize("keep_winner", [True, False])
def test_opcheck_gather_max_and_its_backward(keep_winner):
    g = torch.Generator().manual_seed(1)
    features = torch.randn(2 * 9, 6, generator=g, dtype=torch.float64).requires_grad_(keep_winner)
    flat = flat_rows(knn_indices(torch.randn(2, 9, 3, generator=g), 3), 9)
    torch.library.opcheck(OPS.gather_max, (features, flat, keep_winner))
    out, winner = OPS.gather_max(features.detach(), flat, True)
    torch.library.opcheck(OPS.gather_max_backward, (flat, winner, torch.randn_like(out), features.shape[0]))


def test_opcheck_in_place_sums():
    g = torch.Generator().manual_seed(2)
    out = torch.randn(12, 4, generator=g)
    first, second = torch.randn(5, 4, generator=g), torch.randn(3, 4, generator=g)
    first_index, second_index = torch.randint(0, 5, (12,), generator=g), torch.randint(0, 3, (12,), generator=g)
    torch.library.opcheck(OPS.add_gathered, (out, first, first_index))
    for per_object in (None, torch.randn(4, generator=g), torch.randn(2, 4, generator=g)):
        torch.library.opcheck(OPS.add_rows, (out, first, first_index, second, second_index, per_object, 6, True))
    torch.library.opcheck(OPS.add_rows, (out, first, first_index, None, None, None, 12, False))


@pytest.mark.parametrize("exclude_self", [True, False])
def test_opcheck_neighbour_selection(exclude_self):
    g = torch.Generator().manual_seed(3)
    x, y = torch.randn(2, 10, 3, generator=g, dtype=torch.float64), torch.randn(2, 10, 3, generator=g,
                                                                                   dtype=torch.float64)
    row_norm = (x * x).sum(-1)
    col_term = (y * y).sum(-1)
    torch.library.opcheck(OPS.knn_select, (torch.bmm(x, y.transpose(1, 2)), row_norm, col_term, 4, exclude_self))
    torch.library.opcheck(OPS.knn_select_points, (x, y.transpose(1, 2).contiguous(), row_norm, col_term, 4,
                                                  exclude_self))


def test_fake_implementations_give_the_real_shapes_and_dtypes():
    from torch._subclasses.fake_tensor import FakeTensorMode

    directions, kernel, flat, support = _response_inputs(dtype=torch.float32, grad=False)
    real = OPS.kernel_response_max(directions, kernel, flat, support, True)
    with FakeTensorMode() as mode:
        fake = OPS.kernel_response_max(*(mode.from_tensor(t) for t in (directions, kernel, flat, support)), True)
    assert [(t.shape, t.dtype) for t in fake] == [(t.shape, t.dtype) for t in real]


def test_the_registered_backward_is_the_native_winners_only_backward():
    directions, kernel, flat, support = _response_inputs()
    out, _ = OPS.kernel_response_max(directions, kernel, flat, support, True)
    grad = torch.randn_like(out)
    ours = torch.autograd.grad(out, (kernel, support), grad)
    theta = torch.relu(directions @ kernel) * support[flat]
    ref = torch.autograd.grad(theta.max(dim=1).values, (kernel, support), grad)
    for a, b in zip(ours, ref):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    assert torch.autograd.gradcheck(lambda kk, s: OPS.kernel_response_max(directions, kk, flat, s, True)[0],
                                    (kernel, support))


def _hspose_operators(fn) -> list[str]:
    with torch.profiler.profile() as profile:
        fn()
    return sorted({event.name for event in profile.events() if event.name.startswith("hspose::")})


def test_the_ops_run_the_registered_operators_on_cpu_and_not_when_switched_off():
    directions, kernel, flat, support = _response_inputs(dtype=torch.float32)
    b, n = 2, 11
    idx = (flat.view(b, n, -1) - torch.arange(0, b * n, n).view(b, 1, 1))

    def forward():
        points = torch.randn(b, n, 3)
        out = kernel_response_max(directions.view(b, n, -1, 3), kernel, idx, support.reshape(b, n, -1))
        pooled = gather_max(out, idx)
        nearest = nearest_index(points, points[:, :4])
        with torch.no_grad():
            add_parts_(torch.zeros(b, n, 5), [(pooled[:, :4].detach(), nearest)], None, relu=True)
        add_upsampled_(out * 1.0, pooled[:, :4], nearest).sum().backward()
        neighborhood_max(out.detach(), idx)

    names = _hspose_operators(forward)
    assert names == ["hspose::add_gathered", "hspose::add_rows", "hspose::gather_max", "hspose::gather_max_backward",
                     "hspose::kernel_response_max", "hspose::kernel_response_max_backward",
                     "hspose::knn_select_points"]
    with native.disabled():
        assert _hspose_operators(forward) == []
        assert paths.choose(kernel) == paths.REFERENCE
    assert paths.choose(kernel) == paths.NATIVE and paths.choose(kernel.double()) == paths.NATIVE
    assert paths.choose(kernel.bfloat16()) == paths.REFERENCE
    assert paths.choose(kernel, native_kernel=False) == paths.REFERENCE


def test_operators_refuse_mixed_dtypes_instead_of_reading_them_as_another_type():
    directions, kernel, flat, support = _response_inputs(dtype=torch.float32, grad=False)
    with pytest.raises(ValueError, match="one dtype"):
        operators.kernel_response_max(directions, kernel.double(), flat, support, False)


def test_the_native_switch_is_a_compile_time_constant_without_importing_dynamo_at_import():
    # the marker set by hand is the one torch's decorator sets (a torch upgrade that changes it fails here)
    import torch._dynamo

    marked = torch.compiler.assume_constant_result(lambda: True)
    assert marked._dynamo_marked_constant is True and native._enabled._dynamo_marked_constant is True
    code = "import sys, torch, hspose.inference; print('torch._dynamo' in sys.modules)"
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
