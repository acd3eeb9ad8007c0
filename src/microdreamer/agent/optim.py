"""LaProp with adaptive gradient clipping and linear warm-up (the current DreamerV3 optimiser)."""

from __future__ import annotations

from collections.abc import Iterable

import torch


class LaProp(torch.optim.Optimizer):
    """LaProp (Ziyin et al. 2020): RMS-normalise the gradient, *then* apply momentum.

    Per step, for each parameter tensor ``p`` with gradient ``g``:

    1. adaptive gradient clipping: ``g *= min(1, agc * max(pmin, |p|) / |g|)``,
    2. ``nu = b2 nu + (1 - b2) g^2``; ``u = g / (sqrt(nu / (1 - b2^t)) + eps)``,
    3. ``mu = b1 mu + (1 - b1) u``; ``p -= lr_t mu / (1 - b1^t)``,

    with ``lr_t = lr * min(1, t / warmup)``. All maths uses ``torch._foreach_*`` kernels, so
    the cost does not grow with the number of tensors.
    """

    def __init__(self, params: Iterable[torch.nn.Parameter], lr: float = 4e-5,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-20,
                 agc: float = 0.3, pmin: float = 1e-3, warmup: int = 1000) -> None:
        defaults = dict(lr=lr, betas=betas, eps=eps, agc=agc, pmin=pmin, warmup=warmup)
        super().__init__(params, defaults)

    @torch.no_grad()
    def step(self, closure=None):  # noqa: D102 - torch API
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            params = [p for p in group["params"] if p.grad is not None]
            if not params:
                continue
            grads = [p.grad for p in params]
            b1, b2 = group["betas"]
            if group["agc"] > 0:
                gnorm = torch._foreach_norm(grads)
                pnorm = torch._foreach_norm(params)
                torch._foreach_clamp_min_(pnorm, group["pmin"])
                torch._foreach_mul_(pnorm, group["agc"])
                torch._foreach_clamp_min_(gnorm, 1e-6)
                torch._foreach_div_(pnorm, gnorm)
                torch._foreach_clamp_max_(pnorm, 1.0)
                torch._foreach_mul_(grads, pnorm)
            mus, nus = [], []
            for p in params:
                st = self.state[p]
                if not st:
                    st["step"] = torch.zeros((), dtype=torch.float32)
                    st["mu"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                    st["nu"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                st["step"] += 1
                mus.append(st["mu"])
                nus.append(st["nu"])
            t = float(self.state[params[0]]["step"])
            torch._foreach_mul_(nus, b2)
            torch._foreach_addcmul_(nus, grads, grads, 1 - b2)
            denom = torch._foreach_sqrt(nus)
            torch._foreach_div_(denom, (1 - b2**t) ** 0.5)
            torch._foreach_add_(denom, group["eps"])
            upd = torch._foreach_div(grads, denom)
            torch._foreach_mul_(mus, b1)
            torch._foreach_add_(mus, upd, alpha=1 - b1)
            warm = min(1.0, t / group["warmup"]) if group["warmup"] > 0 else 1.0
            lr = group["lr"] * warm / (1 - b1**t)
            torch._foreach_add_(params, mus, alpha=-lr)
        return loss
