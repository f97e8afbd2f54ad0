"""Ranger as HS-Pose trains with it: RAdam + gradient centralisation + Lookahead.

The official code uses the "Ranger 2020" file (``tools/torch_utils/solver/ranger2020.py``):

* gradient centralisation (GC) on every parameter with more than one dimension: the gradient's
  mean over all dimensions but the first (one mean per output channel) is subtracted, *before*
  the moment updates;
* RAdam with betas (0.95, 0.999) and eps 1e-5. While the variance rectifier is off
  (ρ_t ≤ 5, the first 5 steps at β₂ = 0.999) the step is plain bias-corrected momentum SGD,
  ``lr·m_t/(1 − β₁ᵗ)`` (Ranger 2020's behaviour, ``degenerated_to_sgd=True``); afterwards
  ``lr·r_t·m_t/(1 − β₁ᵗ)·√(1 − β₂ᵗ)/(√v_t + eps)``. That is exactly ``torch.optim.RAdam``,
  so :class:`Ranger` subclasses it and keeps PyTorch's maintained kernels (``foreach`` included);
* Lookahead with k = 6, α = 0.5: every k steps of a parameter the slow weights move α of the way
  to the fast ones and the fast weights are reset to them. The slow weights start as the
  parameter's value before its first update and live in the optimiser state (``slow_buffer``),
  so ``state_dict()`` / ``load_state_dict()`` resume bit-exactly.

Weight decay: HS-Pose uses 0. A non-zero value is applied as AdamW-style decoupled decay, which
is *not* what Ranger 2020 did (it added ``wd·p`` into the update before the step-size scaling).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import torch
from torch import Tensor

__all__ = ["Ranger", "build_optimizer", "centralize_gradient", "parameter_groups"]


def centralize_gradient(grad: Tensor) -> Tensor:
    """Subtract the mean over all dimensions but the first (GC); tensors with dim ≤ 1 are returned as is."""
    if grad.dim() <= 1:
        return grad
    return grad - grad.mean(dim=tuple(range(1, grad.dim())), keepdim=True)


class Ranger(torch.optim.RAdam):
    """RAdam + gradient centralisation + Lookahead (see the module doc); an ordinary ``Optimizer``.

    Args:
        params: parameters or parameter groups. lr, betas, eps, weight_decay: as RAdam (official
        defaults lr 1e-4, (0.95, 0.999), 1e-5, 0). lookahead_steps (k) ≥ 1 and lookahead_alpha
        (α) in (0, 1]: Lookahead. gradient_centralization: GC on parameters with dim > 1.
        foreach: PyTorch's multi-tensor kernels (much faster on CPU than the per-tensor loop).
    Per-group keys ``lookahead_steps``, ``lookahead_alpha`` and ``gradient_centralization`` may
    override these per parameter group.
    """

    def __init__(
        self,
        params: Iterable[Tensor] | Iterable[dict[str, Any]],
        lr: float = 1e-4,
        betas: tuple[float, float] = (0.95, 0.999),
        eps: float = 1e-5,
        weight_decay: float = 0.0,
        lookahead_steps: int = 6,
        lookahead_alpha: float = 0.5,
        gradient_centralization: bool = True,
        foreach: bool | None = None,
    ) -> None:
        if int(lookahead_steps) != lookahead_steps or lookahead_steps < 1:
            raise ValueError(f"lookahead_steps must be a positive integer, got {lookahead_steps!r}")
        if not 0.0 < lookahead_alpha <= 1.0:
            raise ValueError(f"lookahead_alpha must be in (0, 1], got {lookahead_alpha!r}")
        # set before RAdam's __init__, which calls add_param_group for the initial groups
        self._ranger_defaults = {
            "lookahead_steps": int(lookahead_steps),
            "lookahead_alpha": float(lookahead_alpha),
            "gradient_centralization": bool(gradient_centralization),
        }
        super().__init__(
            params,
            lr=lr,
            betas=betas,
            eps=eps,
            weight_decay=weight_decay,
            decoupled_weight_decay=True,
            foreach=foreach,
        )

    def add_param_group(self, param_group: dict[str, Any]) -> None:
        for key, value in self._ranger_defaults.items():
            param_group.setdefault(key, value)
        super().add_param_group(param_group)

    @torch.no_grad()
    def step(self, closure=None):  # type: ignore[override]
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        fresh: list[tuple[Tensor, Tensor]] = []
        original_grads: list[tuple[Tensor, Tensor]] = []
        for group in self.param_groups:
            for p in group["params"]:
                if p.grad is None:
                    continue
                if "slow_buffer" not in self.state[p]:
                    # RAdam initialises a state only when it is empty: add the slow weights after its step
                    fresh.append((p, p.detach().clone(memory_format=torch.preserve_format)))
                if group["gradient_centralization"] and p.grad.dim() > 1:
                    original_grads.append((p, p.grad))
                    p.grad = centralize_gradient(p.grad)
        try:
            super().step()
        finally:
            for p, grad in original_grads:  # leave .grad as the caller computed it
                p.grad = grad
        for p, slow in fresh:
            self.state[p]["slow_buffer"] = slow
        for group in self.param_groups:
            k, alpha = group["lookahead_steps"], group["lookahead_alpha"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                state = self.state[p]
                # RAdam keeps ``step`` on the CPU (capturable=False): reading it does not sync a GPU
                if int(state["step"]) % k == 0:
                    slow = state["slow_buffer"]
                    slow.add_(p - slow, alpha=alpha)
                    p.copy_(slow)
        return loss


def parameter_groups(model: torch.nn.Module, excluded_prefixes) -> list:
    """The model's parameters, with those whose names start with one of ``excluded_prefixes`` in a
    group of their own without gradient centralisation; every prefix must name a parameter."""
    params = list(model.named_parameters())
    if not excluded_prefixes:
        return [p for _, p in params]
    unknown = [prefix for prefix in excluded_prefixes if not any(name.startswith(prefix) for name, _ in params)]
    if unknown:
        raise ValueError(f"optim.gradient_centralization_exclude: no parameter is named {unknown[0]!r}…")
    excluded = [p for name, p in params if name.startswith(tuple(excluded_prefixes))]
    ids = {id(p) for p in excluded}
    return [{"params": [p for _, p in params if id(p) not in ids]},
            {"params": excluded, "gradient_centralization": False}]


def build_optimizer(
    params: Iterable[Tensor] | Iterable[dict[str, Any]], lr: float = 1e-4, **kwargs: Any
) -> Ranger:
    """The official optimiser: ``Ranger(params, lr)`` with betas (0.95, 0.999), eps 1e-5, wd 0,
    Lookahead k = 6, α = 0.5 and GC on; ``kwargs`` override any of them (see :class:`Ranger`)."""
    kwargs.setdefault("foreach", True)
    return Ranger(params, lr=lr, **kwargs)
