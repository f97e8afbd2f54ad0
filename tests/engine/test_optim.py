import copy
import io
import math

import pytest
import torch

from hspose.engine.optim import Ranger, build_optimizer, centralize_gradient


def _model(seed=0, dtype=torch.float64):
    torch.manual_seed(seed)
    return torch.nn.Sequential(torch.nn.Conv1d(3, 5, 1), torch.nn.ReLU(), torch.nn.Conv1d(5, 2, 1)).to(dtype)


def _loss(model, step):
    g = torch.Generator().manual_seed(1000 + step)
    x = torch.randn(4, 3, 7, generator=g, dtype=next(model.parameters()).dtype)
    return (model(x) - 0.3).square().mean()


def _run(model, optimizer, steps, start=0):
    for s in range(start, start + steps):
        optimizer.zero_grad()
        _loss(model, s).backward()
        optimizer.step()


def test_centralized_gradient_has_zero_mean_over_trailing_dims():
    g = torch.randn(6, 4, 3, 2, dtype=torch.float64)
    c = centralize_gradient(g)
    torch.testing.assert_close(c.mean(dim=(1, 2, 3)), torch.zeros(6, dtype=torch.float64), atol=1e-15, rtol=0)
    torch.testing.assert_close(c - g, (c - g)[:, :1, :1, :1].expand_as(g))  # one shift per output channel
    bias = torch.randn(6)
    assert centralize_gradient(bias) is bias


@pytest.mark.parametrize("gc", [False, True])
def test_lookahead_k1_alpha1_reproduces_inner_radam(gc):
    model_a, model_b = _model(), _model()
    ranger = Ranger(
        model_a.parameters(), lr=1e-2, lookahead_steps=1, lookahead_alpha=1.0, gradient_centralization=gc
    )
    radam = torch.optim.RAdam(
        model_b.parameters(), lr=1e-2, betas=(0.95, 0.999), eps=1e-5, decoupled_weight_decay=True
    )
    for s in range(12):
        for model, opt in ((model_a, ranger), (model_b, radam)):
            opt.zero_grad()
            _loss(model, s).backward()
            if opt is radam and gc:
                for p in model.parameters():
                    p.grad = centralize_gradient(p.grad)
            opt.step()
    for pa, pb in zip(model_a.parameters(), model_b.parameters()):
        torch.testing.assert_close(pa, pb, rtol=1e-13, atol=1e-15)


def test_step_leaves_the_callers_gradients_alone():
    model = _model()
    opt = Ranger(model.parameters(), lr=1e-2)
    _loss(model, 0).backward()
    before = [p.grad.clone() for p in model.parameters()]
    opt.step()
    for p, g in zip(model.parameters(), before):
        assert torch.equal(p.grad, g)


def _reference_ranger(params, grads_per_step, lr, betas=(0.95, 0.999), eps=1e-5, k=6, alpha=0.5):
    """Slow per-element Ranger 2020 (GC, RAdam with SGD fallback, Lookahead) written out in float64."""
    beta1, beta2 = betas
    rho_inf = 2.0 / (1.0 - beta2) - 1.0
    params = [p.clone() for p in params]
    slow = [p.clone() for p in params]
    m = [torch.zeros_like(p) for p in params]
    v = [torch.zeros_like(p) for p in params]
    for t, grads in enumerate(grads_per_step, start=1):
        for i, (p, g) in enumerate(zip(params, grads)):
            if g.dim() > 1:
                g = g - g.reshape(g.shape[0], -1).mean(1).reshape(-1, *([1] * (g.dim() - 1)))
            m[i] = beta1 * m[i] + (1 - beta1) * g
            v[i] = beta2 * v[i] + (1 - beta2) * g * g
            rho_t = rho_inf - 2.0 * t * beta2**t / (1.0 - beta2**t)
            if rho_t > 5.0:
                rect = math.sqrt(
                    (rho_t - 4) * (rho_t - 2) * rho_inf / ((rho_inf - 4) * (rho_inf - 2) * rho_t)
                )
                step_size = rect * math.sqrt(1 - beta2**t) / (1 - beta1**t)
                p = p - lr * step_size * m[i] / (v[i].sqrt() + eps)
            else:
                p = p - lr * m[i] / (1 - beta1**t)  # un-rectified: momentum SGD
            if t % k == 0:
                slow[i] = slow[i] + alpha * (p - slow[i])
                p = slow[i].clone()
            params[i] = p
    return params


def test_short_run_matches_hand_written_reference():
    model = _model(seed=3)
    start = [p.detach().clone() for p in model.parameters()]
    opt = Ranger(model.parameters(), lr=5e-3)
    grads = []
    for s in range(14):  # un-rectified steps 1-5, rectified after; Lookahead syncs at 6 and 12
        opt.zero_grad()
        _loss(model, s).backward()
        grads.append([p.grad.clone() for p in model.parameters()])
        opt.step()
    expected = _reference_ranger(start, grads, lr=5e-3)
    for p, e in zip(model.parameters(), expected):
        torch.testing.assert_close(p.detach(), e, rtol=1e-12, atol=1e-14)
    assert any(not torch.allclose(p, s) for p, s in zip(model.parameters(), start))


def test_state_dict_resume_is_bit_exact():
    model = _model(dtype=torch.float32)
    opt = build_optimizer(model.parameters(), lr=1e-3)
    _run(model, opt, 9)  # mid Lookahead cycle
    buffer = io.BytesIO()
    torch.save({"model": model.state_dict(), "optim": opt.state_dict()}, buffer)
    _run(model, opt, 10, start=9)

    buffer.seek(0)
    saved = torch.load(buffer)
    resumed = _model(seed=99, dtype=torch.float32)
    resumed.load_state_dict(saved["model"])
    opt2 = build_optimizer(resumed.parameters(), lr=1e-3)
    opt2.load_state_dict(saved["optim"])
    assert all("slow_buffer" in s for s in saved["optim"]["state"].values())
    _run(resumed, opt2, 10, start=9)
    for a, b in zip(model.parameters(), resumed.parameters()):
        assert torch.equal(a, b)


def test_build_optimizer_uses_the_official_settings():
    model = _model()
    opt = build_optimizer(model.parameters())
    group = opt.param_groups[0]
    assert isinstance(opt, torch.optim.Optimizer)
    assert group["lr"] == 1e-4 and group["betas"] == (0.95, 0.999) and group["eps"] == 1e-5
    assert group["weight_decay"] == 0 and group["lookahead_steps"] == 6 and group["lookahead_alpha"] == 0.5
    assert group["gradient_centralization"] is True
    clone = copy.deepcopy(opt.state_dict())
    assert clone["param_groups"][0]["lookahead_steps"] == 6


def test_bad_settings_raise():
    params = _model().parameters()
    with pytest.raises(ValueError, match="lookahead_steps"):
        Ranger(params, lookahead_steps=0)
    with pytest.raises(ValueError, match="lookahead_alpha"):
        Ranger(_model().parameters(), lookahead_alpha=0.0)
