"""The forward and backward that a GPU runs read nothing on the host: the training step (train-mode
forward, every loss term, backward) and the inference forward, on CPU under the accelerator rules
with the native kernels off, inside ``forbid_host_syncs``. The same guard fails the step as soon
as a sync is put back (the last two tests)."""

import pytest
import torch
from pytorch_path import gpu_path, inference, tiny_model, training_batch, training_step

from hspose.ops import accelerator
from hspose.ops import sparse_max as sparse_max_module
from hspose.ops.audit import HostSyncError, forbid_host_syncs


@pytest.mark.parametrize("preset", ["A0", "C1", "D0"])
def test_training_step_and_inference_have_no_host_sync(preset):
    model, batch = tiny_model(preset), training_batch()
    with gpu_path():
        expected = training_step(model, batch)
        with forbid_host_syncs():
            loss = training_step(model, batch)
            output = inference(model, batch.points[:1], batch.category[:1])
    assert torch.equal(loss, expected)  # the guard changes nothing it lets through
    assert all(p.grad is not None for p in model.parameters() if p.requires_grad)
    assert output.rotation.shape == (1, 3, 3)


def test_injected_neighbours_are_checked_on_the_device_without_a_sync():
    model, batch = tiny_model("A0"), training_batch()
    points, category = batch.points[:1], batch.category[:1]
    keep = {"pool1_keep": torch.arange(64), "pool2_keep": torch.arange(16)}
    with gpu_path(), forbid_host_syncs():
        out = model.eval()(points, category, neighbors=keep)
    assert torch.isfinite(out.rotation).all()
    with gpu_path(), pytest.raises(RuntimeError, match=r"pool1_keep.*\[0, 256\)"):
        model(points, category, neighbors={**keep, "pool1_keep": torch.arange(64) + 200})


def test_a_host_check_put_back_in_the_forward_fails_the_guard(monkeypatch):
    model, batch = tiny_model("D0"), training_batch()
    # The CPU rules: input and index checks read values on the host.
    monkeypatch.setattr(accelerator, "device_checks", lambda tensor: False)
    with gpu_path(), pytest.raises(HostSyncError), forbid_host_syncs():
        training_step(model, batch)


def test_a_sync_put_back_in_the_backward_fails_the_guard(monkeypatch):
    model, batch = tiny_model("D0"), training_batch()
    original = sparse_max_module._GatherMax.backward

    def backward(ctx, grad_out):
        int(grad_out.abs().argmax())  # a host read, as a debugging line would add
        return original(ctx, grad_out)

    monkeypatch.setattr(sparse_max_module._GatherMax, "backward", staticmethod(backward))
    with gpu_path():
        training_step(model, batch)  # runs outside the guard
        with pytest.raises(HostSyncError, match="_local_scalar_dense|__int__"), forbid_host_syncs():
            training_step(model, batch)
