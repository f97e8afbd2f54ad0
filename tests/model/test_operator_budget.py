"""Top-level ATen operators of the GPU path stay within a committed budget, which is below the
official code's count (tests/data_files/operator_budget.json, where the counts and how they were
measured are recorded). A change that adds operators to the training step or the inference
forward fails here; one that removes some should lower the budget.

Each count is ``hspose.ops.audit.count_operators`` of one call after a warm-up, on CPU under the
accelerator rules with the native kernels off (the code a GPU runs). With the default chunk budget
no loop runs more than once at these sizes, so the count does not depend on the batch or the
channel widths: a small model stands in for D0 at full width (the JSON records both).
"""

import json
from pathlib import Path

import pytest
import torch
from pytorch_path import gpu_path, tiny_model, training_batch, training_step

from hspose.ops.audit import count_operators

BUDGET = json.loads((Path(__file__).parents[1] / "data_files" / "operator_budget.json").read_text())


def _count(call):
    with gpu_path():
        call()
        return count_operators(call)[0]


def _inference(model, batch):
    def forward():
        with torch.inference_mode():
            model(batch.points, batch.category, generator=torch.Generator().manual_seed(0))
    return forward


@pytest.fixture(scope="module")
def counts():
    model = tiny_model("D0")
    small, larger = training_batch(2, 256), training_batch(3, 256, seed=1)
    train = [_count(lambda b=b: training_step(model, b)) for b in (small, larger)]
    model.eval()
    infer = [_count(_inference(model, b)) for b in (training_batch(1, 256), larger)]
    return {"training_step": train, "inference_forward": infer}


@pytest.mark.parametrize("what", ["training_step", "inference_forward"])
def test_operator_count_within_the_committed_budget(counts, what):
    budget = BUDGET["budget"][what]
    assert budget <= BUDGET["official"][what]["count"], "the budget must stay at or below the official count"
    assert counts[what][0] <= budget, (f"{what}: {counts[what][0]} top-level operators, budget {budget}; "
                                       "a new operator per call costs a launch on a GPU")


@pytest.mark.parametrize("what", ["training_step", "inference_forward"])
def test_operator_count_does_not_grow_with_the_batch(counts, what):
    assert counts[what][0] == counts[what][1]
