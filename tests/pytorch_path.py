"""The computation a GPU runs, reproduced on CPU: the PyTorch operator path (native kernels off)
under the accelerator rules (device-side checks, float32 ranking), for the tests of host syncs,
operator counts and ``torch.compile``."""

from __future__ import annotations

import contextlib

import torch
from box_clouds import box_batch

from hspose import HSPose, HSPoseConfig
from hspose.losses.criterion import HSPoseCriterion
from hspose.ops import accelerator, native
from hspose.structures import PoseSample

TINY = dict(encoder_channels=(16, 16, 32, 32, 32), head_hidden=(32, 16, 16))


@contextlib.contextmanager
def gpu_path():
    """The PyTorch operator path with the accelerator rules, on CPU tensors."""
    with native.disabled(), accelerator.emulated():
        yield


def tiny_model(preset: str = "D0", **overrides) -> HSPose:
    torch.manual_seed(0)
    return HSPose(HSPoseConfig.preset(preset, **{**TINY, **overrides}))


def training_batch(batch: int = 2, num_points: int = 256, seed: int = 0) -> PoseSample:
    """Box-shaped clouds with exact labels; a bottle (y-symmetric) among the categories."""
    return box_batch(batch, num_points, seed, model_points=64)


def training_step(model: HSPose, batch: PoseSample, criterion: HSPoseCriterion | None = None) -> torch.Tensor:
    """Train-mode forward with the training heads, every loss term summed, backward; the loss."""
    criterion = criterion or HSPoseCriterion()
    model.train()
    model.zero_grad(set_to_none=True)
    torch.manual_seed(0)  # the same dropout masks in every call
    output = model(batch.points, batch.category, generator=torch.Generator().manual_seed(0))
    loss = torch.stack(list(criterion(output, batch).values())).sum()
    loss.backward()
    return loss.detach()


def inference(model: HSPose, points: torch.Tensor, category: torch.Tensor):
    model.eval()
    with torch.inference_mode():
        return model(points, category, generator=torch.Generator().manual_seed(0))
