"""The host-sync guard catches every way of reading a tensor on the host, and only those; the
operator counter counts top-level operators."""

import pytest
import torch

from hspose.ops.audit import HostSyncError, count_operators, forbid_host_syncs


class _SyncInBackward(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x):
        return x * 2

    @staticmethod
    def backward(ctx, grad):
        if grad.sum() > 0:  # a Python branch on a tensor: a sync
            grad = grad * 1
        return grad * 2


x = torch.linspace(-1, 1, 7)
SYNCS = {
    "item": lambda: x.sum().item(),
    "int": lambda: int(x[0]),
    "float": lambda: float(x.sum()),
    "if": lambda: 1 if (x > 0).any() else 0,
    "nonzero": lambda: x.nonzero(),
    "where with one argument": lambda: torch.where(x > 0),
    "boolean mask": lambda: x[x > 0],
    "boolean mask assignment": lambda: x.clone().__setitem__(x > 0, 0.0),
    "masked_select": lambda: x.masked_select(x > 0),
    "unique": lambda: torch.unique(x),
    "tolist": lambda: x.tolist(),
    "numpy": lambda: x.numpy(),
    "equal": lambda: torch.equal(x, x),
    "repeat_interleave": lambda: torch.repeat_interleave(torch.tensor([1, 2])),
    "range(tensor)": lambda: range(torch.tensor(3)),
    "backward": lambda: _SyncInBackward.apply(x.clone().requires_grad_()).sum().backward(),
}


@pytest.mark.parametrize("name", list(SYNCS))
def test_guard_raises_on_each_host_read(name):
    SYNCS[name]()  # fine outside the guard
    with pytest.raises(HostSyncError, match="host"), forbid_host_syncs():
        SYNCS[name]()


def test_guard_lets_device_side_work_through():
    y = x.clone().requires_grad_()
    with forbid_host_syncs():
        torch._assert_async((y > -2).all(), "in range")
        z = torch.where(y > 0, y, 0.0).masked_fill(y < -0.5, 1.0)
        z = z + y[torch.tensor([0, 2])].sum() + torch.repeat_interleave(y, 2, output_size=14).sum()
        (z.sum() + y.topk(3).values.sum()).backward()
    assert y.grad is not None


def test_operator_count_is_top_level_and_deterministic():
    a, b = torch.randn(4, 5), torch.randn(5, 3)
    count, names = count_operators(lambda: torch.relu(a @ b).sum())
    # matmul dispatches mm inside it; only the outer operators count.
    assert names["aten::matmul"] == 1 and "aten::mm" not in names
    assert count == sum(names.values()) == count_operators(lambda: torch.relu(a @ b).sum())[0]
    assert count_operators(lambda: [torch.relu(a) for _ in range(5)])[0] == 5
