"""GPU checks; they skip themselves on machines without CUDA (CI has none)."""

import pytest
import torch

from hspose import HSPose, HSPoseConfig

pytestmark = [pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")]


def test_forward_on_gpu_matches_cpu():
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    model = HSPose(HSPoseConfig.preset("A0")).eval()
    points = torch.randn(4, 1028, 3) * 0.1 + torch.tensor([0.0, 0.0, 0.8])
    category = torch.tensor([0, 2, 4, 5])
    with torch.inference_mode():
        cpu = model(points, category, generator=torch.Generator().manual_seed(0))
        gpu = model.cuda()(points.cuda(), category.cuda(), generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(gpu.rotation.cpu(), cpu.rotation, atol=1e-4, rtol=0)
    torch.testing.assert_close(gpu.translation.cpu(), cpu.translation, atol=1e-4, rtol=0)


def test_training_step_on_gpu_with_bf16(tmp_path):
    from hspose.losses.criterion import HSPoseCriterion
    from hspose.structures import PoseSample

    model = HSPose(HSPoseConfig.preset("D0")).cuda().train()
    b = 4
    points = (torch.randn(b, 1028, 3) * 0.05 + torch.tensor([0.0, 0.0, 0.8])).cuda()
    eye = torch.eye(3).expand(b, 3, 3).contiguous().cuda()
    target = PoseSample(points, torch.tensor([0, 1, 2, 5]).cuda(), eye, points.mean(1), torch.full((b, 3), 0.1).cuda(),
                        torch.full((b, 3), 0.1).cuda(), torch.zeros(b, 4).cuda(), torch.zeros(b, 0, 3).cuda())
    with torch.autocast("cuda", dtype=torch.bfloat16):
        output = model(points, target.category, generator=torch.Generator().manual_seed(0))
    loss = torch.stack(list(HSPoseCriterion()(output, target).values())).sum()
    loss.backward()
    assert torch.isfinite(loss)
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())
