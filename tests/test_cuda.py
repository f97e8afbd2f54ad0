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
    from hspose.structures import AuxOutput, PoseOutput, PoseSample

    model = HSPose(HSPoseConfig.preset("D0")).cuda().train()
    b = 4
    points = (torch.randn(b, 1028, 3) * 0.05 + torch.tensor([0.0, 0.0, 0.8])).cuda()
    eye = torch.eye(3).expand(b, 3, 3).contiguous().cuda()
    target = PoseSample(points, torch.tensor([0, 1, 2, 5]).cuda(), eye, points.mean(1), torch.full((b, 3), 0.1).cuda(),
                        torch.full((b, 3), 0.1).cuda(), torch.zeros(b, 4).cuda(), torch.zeros(b, 0, 3).cuda())
    with torch.autocast("cuda", dtype=torch.bfloat16):
        output = model(points, target.category, generator=torch.Generator().manual_seed(0))
    # the losses in float32, as mixed-precision training computes them
    output = PoseOutput(*(t.float() for t in output[:-1]), aux=AuxOutput(*(t.float() for t in output.aux)))
    loss = torch.stack(list(HSPoseCriterion()(output, target).values())).sum()
    loss.backward()
    assert torch.isfinite(loss)
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())


def test_training_kernels_on_gpu_match_cpu():
    from hspose.ops.graph import neighbor_directions, upsample_nearest
    from hspose.ops.knn import knn_indices
    from hspose.ops.sparse_max import gather_max, kernel_response_max

    g = torch.Generator().manual_seed(0)
    idx = knn_indices(torch.randn(2, 200, 8, generator=g, dtype=torch.float64), 10)
    directions = neighbor_directions(torch.randn(2, 200, 3, generator=g, dtype=torch.float64), idx)
    kernel = torch.nn.functional.normalize(torch.randn(3, 21, generator=g, dtype=torch.float64), dim=0)
    support = torch.randn(2, 200, 21, generator=g, dtype=torch.float64)
    nearest = torch.randint(0, 50, (2, 200), generator=g)
    results = []
    for device in ("cpu", "cuda"):
        k, s = kernel.to(device).requires_grad_(), support.to(device).requires_grad_()
        out = (kernel_response_max(directions.to(device), k, idx.to(device), s).sum()
               + gather_max(s, idx.to(device)).square().sum() + upsample_nearest(s[:, :50], nearest.to(device)).sum())
        results.append([t.cpu() for t in (out, *torch.autograd.grad(out, (k, s)))])
    for a, b in zip(*results):
        torch.testing.assert_close(b, a, rtol=1e-10, atol=1e-10)


def test_training_gradients_on_gpu_match_cpu():
    from hspose.losses.criterion import HSPoseCriterion
    from hspose.structures import PoseSample

    torch.manual_seed(0)
    config = HSPoseConfig.preset("D0", encoder_channels=(16, 16, 32, 32, 32), head_hidden=(32, 16, 16),
                                 head_dropout=0.0)
    model = HSPose(config).double().train()
    b = 4
    g = torch.Generator().manual_seed(1)
    points = torch.randn(b, 256, 3, generator=g, dtype=torch.float64) * 0.05 + torch.tensor([0.0, 0.0, 0.8],
                                                                                          dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64).expand(b, 3, 3).contiguous()
    size = torch.full((b, 3), 0.1, dtype=torch.float64)
    target = PoseSample(points, torch.tensor([0, 1, 2, 5]), eye, points.mean(1), size, size.clone(),
                        torch.zeros(b, 4, dtype=torch.float64), torch.zeros(b, 0, 3, dtype=torch.float64))
    grads = []
    for device in ("cpu", "cuda"):
        model.to(device).zero_grad()
        t = PoseSample(*(x.to(device) for x in target))
        out = model(t.points, t.category, generator=torch.Generator().manual_seed(0))
        sum(HSPoseCriterion()(out, t).values()).backward()
        grads.append({n: p.grad.cpu() for n, p in model.named_parameters()})
    for name, grad in grads[0].items():
        scale = float(grad.abs().max())
        torch.testing.assert_close(grads[1][name], grad, rtol=0, atol=1e-12 + 1e-8 * scale, msg=name)


def test_float32_ranking_on_gpu_matches_the_cpu_rules_of_the_gpu_path():
    from hspose.ops import accelerator, native
    from hspose.ops.knn import knn_indices, nearest_index

    torch.backends.cuda.matmul.allow_tf32 = False
    g = torch.Generator().manual_seed(0)
    points = torch.randn(4, 1028, 3, generator=g) * 0.05
    features = torch.relu(torch.randn(4, 1028, 64, generator=g))
    with native.disabled():
        with accelerator.emulated():
            expected = [knn_indices(points, 10), knn_indices(features, 10), nearest_index(points, points[:, ::4])]
        float64 = [knn_indices(points, 10), knn_indices(features, 10), nearest_index(points, points[:, ::4])]
    gpu = [knn_indices(points.cuda(), 10), knn_indices(features.cuda(), 10),
           nearest_index(points.cuda(), points[:, ::4].contiguous().cuda())]
    for ours, emulated, reference in zip(gpu, expected, float64):
        assert torch.equal(ours.cpu(), emulated)
        assert torch.equal(ours.cpu(), reference)  # untied clouds: no near-ties to differ at


def test_inference_is_captured_as_a_cuda_graph_without_host_syncs():
    model = HSPose(HSPoseConfig.preset("D0")).cuda().eval()
    points = (torch.randn(2, 1028, 3) * 0.05 + torch.tensor([0.0, 0.0, 0.8])).cuda()
    category = torch.tensor([0, 5]).cuda()
    keep = {"pool1_keep": torch.randperm(1028)[:257].cuda(), "pool2_keep": torch.randperm(257)[:64].cuda()}
    with torch.no_grad():
        eager = model(points, category, neighbors=keep).rotation
        stream = torch.cuda.Stream()
        stream.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(stream):
            model(points, category, neighbors=keep)
        torch.cuda.current_stream().wait_stream(stream)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            captured = model(points, category, neighbors=keep).rotation
        graph.replay()
    torch.testing.assert_close(captured, eager, rtol=0, atol=1e-5)
