"""The training step's gradients equal those of a plain autograd computation of the same loss.

The fast paths (winners-only backward of the graph-conv and neighbourhood max, index_add backward
of the upsampling, SplitLinear's per-resolution products) are replaced by the textbook
expressions (gather everything, max, concatenate at full resolution, nn.Linear), and every
parameter's gradient of the full criterion is compared in float64.
"""

import pytest
import torch
import torch.nn.functional as F

import hspose.layers.graph_conv as graph_conv
import hspose.ops.graph as graph
from hspose import HSPose, HSPoseConfig
from hspose.layers.split_linear import SplitLinear, Upsampled
from hspose.losses.criterion import HSPoseCriterion
from hspose.ops.knn import knn_gather
from hspose.structures import PoseSample


def plain_response(directions, kernel, idx, support=None):
    theta = torch.relu(directions @ kernel)
    if support is not None:
        theta = theta * knn_gather(support, idx)
    return theta.max(dim=2).values


def plain_split_linear(self, parts):
    if isinstance(parts, torch.Tensor):
        return F.linear(parts, self.weight, self.bias)
    n = next(p.index.shape[1] if isinstance(p, Upsampled) else p.shape[1] for p in parts
             if isinstance(p, Upsampled) or p.dim() == 3)
    full = []
    for p in parts:
        if isinstance(p, Upsampled):
            full.append(p.features[torch.arange(p.features.shape[0]).unsqueeze(1), p.index])
        elif p.dim() == 2:
            full.append(p.unsqueeze(1).expand(-1, n, -1))
        else:
            full.append(p)
    return F.linear(torch.cat(full, dim=-1), self.weight, self.bias)


def sample(batch, n, seed=0):
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(batch, 3, 3, generator=g, dtype=torch.float64))
    rotation = q * torch.linalg.det(q).sign().view(-1, 1, 1)
    size = torch.rand(batch, 3, generator=g, dtype=torch.float64) * 0.2 + 0.05
    translation = torch.tensor([0.0, 0.0, 0.8], dtype=torch.float64) + 0.05 * torch.randn(batch, 3, generator=g,
                                                                                          dtype=torch.float64)
    local = (torch.rand(batch, n, 3, generator=g, dtype=torch.float64) - 0.5) * size.unsqueeze(1)
    points = local @ rotation.transpose(1, 2) + translation.unsqueeze(1)
    category = torch.tensor([0, 1, 2, 5])[:batch]
    symmetry = torch.zeros(batch, 4, dtype=torch.float64)
    symmetry[category <= 1, 0] = 1.0
    return PoseSample(points, category, rotation, translation, size, size.clone(), symmetry, local[:, :64].clone())


def loss_and_grads(model, target):
    model.zero_grad(set_to_none=True)
    torch.manual_seed(0)  # the same dropout masks
    out = model(target.points, target.category, generator=torch.Generator().manual_seed(0))
    loss = sum(HSPoseCriterion()(out, target).values())
    loss.backward()
    return loss.detach(), {n: p.grad.clone() for n, p in model.named_parameters()}


@pytest.mark.parametrize("preset", ["A0", "D0"])
def test_every_parameter_gradient_matches_plain_computation(preset, monkeypatch):
    torch.manual_seed(0)
    config = HSPoseConfig.preset(preset, encoder_channels=(16, 16, 32, 32, 32), head_hidden=(32, 16, 16))
    model = HSPose(config).double().train()
    target = sample(4, 256)
    state = {k: v.clone() for k, v in model.state_dict().items()}
    loss, grads = loss_and_grads(model, target)

    model.load_state_dict(state)
    monkeypatch.setattr(graph_conv, "kernel_response_max", plain_response)
    monkeypatch.setattr(graph, "gather_max", lambda f, i: knn_gather(f, i).max(dim=2).values)
    monkeypatch.setattr(graph, "_GatherRows", None)  # any use of the fast upsampling would now fail
    monkeypatch.setattr(SplitLinear, "forward", plain_split_linear)
    ref_loss, ref_grads = loss_and_grads(model, target)

    torch.testing.assert_close(loss, ref_loss, rtol=1e-12, atol=0)
    assert grads.keys() == ref_grads.keys()
    for name, grad in grads.items():
        # relative to the largest entry; biases right before a BatchNorm have an analytically zero
        # gradient, i.e. float64 rounding noise (~1e-14) on both sides
        scale = float(ref_grads[name].abs().max())
        torch.testing.assert_close(grad, ref_grads[name], rtol=0, atol=1e-12 + 1e-9 * scale,
                                   msg=lambda m, n=name: f"{n}: {m}")
