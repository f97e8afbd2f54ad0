"""The training step and the inference forward of the GPU path compile whole: ``torch.compile``
with ``fullgraph=True`` (any graph break is an error) and the inductor backend, on CPU under the
accelerator rules with the native kernels off, giving the eager results.

Compiling the whole network takes minutes on two cores (inductor generates and builds C++ for
every fused kernel; tracing the training step with its criterion and backward is the longest), so
these run when ``HSPOSE_COMPILE_TESTS=1`` is set, and on a GPU in ``benchmarks/gpu_check.sh``
(``benchmarks/gpu_modes.py``, compiled mode).
"""

import os

import pytest
import torch
from pytorch_path import gpu_path, tiny_model, training_batch

from hspose.losses.criterion import HSPoseCriterion

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(os.environ.get("HSPOSE_COMPILE_TESTS") != "1",
                                 reason="compiling the network takes minutes: set HSPOSE_COMPILE_TESTS=1")]

# Fixed keep-sets: a compiled (or CUDA-graph captured) forward takes them as inputs, as a traced
# graph takes every random draw.
KEEP = {"pool1_keep": torch.randperm(128, generator=torch.Generator().manual_seed(0))[:32],
        "pool2_keep": torch.randperm(32, generator=torch.Generator().manual_seed(1))[:8]}


def test_inference_forward_compiles_without_graph_breaks():
    torch._dynamo.reset()
    model, batch = tiny_model("D0").eval(), training_batch(2, 128)

    def forward(points, category):
        out = model(points, category, neighbors=KEEP)
        return out.rotation, out.translation, out.size

    compiled = torch.compile(forward, fullgraph=True, backend="inductor")
    with gpu_path(), torch.no_grad():
        expected = forward(batch.points, batch.category)
        got = compiled(batch.points, batch.category)
    for a, b in zip(got, expected):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


def test_training_step_compiles_without_graph_breaks():
    torch._dynamo.reset()
    model, batch = tiny_model("D0", head_dropout=0.0).train(), training_batch(2, 128)
    criterion = HSPoseCriterion()

    def loss_of(sample):
        output = model(sample.points, sample.category, neighbors=KEEP)
        return torch.stack(list(criterion(output, sample).values())).sum()

    compiled = torch.compile(loss_of, fullgraph=True, backend="inductor")
    grads = []
    with gpu_path():
        for fn in (loss_of, compiled):
            model.zero_grad(set_to_none=True)
            loss = fn(batch)
            loss.backward()  # the backward graph, compiled by AOTAutograd with the forward
            grads.append((loss.detach(), [p.grad.clone() for p in model.parameters()]))
    (eager_loss, eager_grads), (loss, compiled_grads) = grads
    torch.testing.assert_close(loss, eager_loss, rtol=1e-4, atol=1e-5)
    for a, b in zip(compiled_grads, eager_grads):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-4)
