import math

import pytest
import torch

from hspose.engine.schedule import build_scheduler, flat_and_anneal_factor

TOTAL = 10_000


def test_factors_at_the_landmarks():
    assert flat_and_anneal_factor(0, TOTAL) == pytest.approx(0.001)
    assert flat_and_anneal_factor(500, TOTAL) == pytest.approx(0.001 * 0.5 + 0.5)
    assert flat_and_anneal_factor(999, TOTAL) == pytest.approx(0.001 * (1 / 1000) + 999 / 1000)
    assert flat_and_anneal_factor(1000, TOTAL) == 1.0  # end of warm-up
    assert flat_and_anneal_factor(7199, TOTAL) == 1.0  # flat until 72 %
    assert flat_and_anneal_factor(7200, TOTAL) == pytest.approx(1.0)  # cosine starts at 1
    halfway = 7200 + (TOTAL - 7200) // 2
    assert flat_and_anneal_factor(halfway, TOTAL) == pytest.approx(0.5)
    assert flat_and_anneal_factor(TOTAL - 1, TOTAL) == pytest.approx(
        0.5 * (1 + math.cos(math.pi * 2799 / 2800))
    )
    assert flat_and_anneal_factor(TOTAL, TOTAL) == 0.0
    assert flat_and_anneal_factor(TOTAL + 5, TOTAL) == 0.0


def test_warmup_rises_and_anneal_never_increases():
    warm = [flat_and_anneal_factor(s, TOTAL) for s in range(0, 1001)]
    assert all(b > a for a, b in zip(warm, warm[1:]))
    tail = [flat_and_anneal_factor(s, TOTAL) for s in range(7200, TOTAL + 1)]
    assert all(b <= a for a, b in zip(tail, tail[1:]))
    assert tail[0] == pytest.approx(1.0) and tail[-1] == 0.0


def test_lambda_lr_steps_per_iteration():
    param = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.SGD([param], lr=1e-4)
    sched = build_scheduler(opt, total_steps=100, warmup_steps=10)
    lrs = []
    for _ in range(101):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    expected = [1e-4 * flat_and_anneal_factor(s, 100, warmup_steps=10) for s in range(101)]
    assert lrs == pytest.approx(expected, rel=1e-12, abs=1e-20)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="total_steps"):
        flat_and_anneal_factor(0, 0)
    with pytest.raises(ValueError, match="anneal_start"):
        flat_and_anneal_factor(0, 10, anneal_start=1.5)
    with pytest.raises(ValueError, match="step must be"):
        flat_and_anneal_factor(-1, 10)
