"""Actor, critic, lambda-returns and the percentile return normaliser."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .nets import MLP, sample_onehot, twohot_bins, twohot_mean, unimix_logits
from .onehot import OneHot
from .presets import AgentConfig


def lambda_return(reward: torch.Tensor, live: torch.Tensor, boot: torch.Tensor, lam: float,
                  last: torch.Tensor | None = None) -> torch.Tensor:
    """TD(lambda) returns along axis 1, as in the reference code.

    All inputs are (N, T+1), index t meaning "state t": ``reward[:, t]`` came with state t,
    ``live[:, t]`` = discount * (1 - terminal_t), ``boot`` the bootstrap values and ``last``
    marks the last state of an episode segment (lambda is zeroed there). Returns (N, T):
    ``R_t = r_{t+1} + live_{t+1} ((1 - lam_{t+1}) v_{t+1} + lam_{t+1} R_{t+1})``, ``R_T = v_T``.
    """
    lam_t = torch.full_like(live[:, 1:], lam)
    if last is not None:
        lam_t = lam_t * (1.0 - last[:, 1:].to(live.dtype))
    live_t = live[:, 1:]
    interm = reward[:, 1:] + (1.0 - lam_t) * live_t * boot[:, 1:]
    rets = [boot[:, -1]]
    for t in reversed(range(live_t.shape[1])):
        rets.append(interm[:, t] + live_t[:, t] * lam_t[:, t] * rets[-1])
    return torch.stack(rets[::-1][:-1], 1)


class PercentileNorm(nn.Module):
    """EMA of the 5th/95th return percentiles; scale = max(floor, hi - lo).

    The EMA is debiased (divided by 1 - decay^n) so the first updates are not pulled to 0.
    """

    def __init__(self, decay: float = 0.99, limit: float = 1.0,
                 perc: tuple[float, float] = (5.0, 95.0)) -> None:
        super().__init__()
        self.decay, self.limit = decay, limit
        self.register_buffer("q", torch.tensor([perc[0] / 100, perc[1] / 100]))
        self.register_buffer("lo", torch.zeros(()))
        self.register_buffer("hi", torch.zeros(()))
        self.register_buffer("corr", torch.zeros(()))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        """Fold the percentiles of ``x`` into the EMA."""
        lo, hi = torch.quantile(x.detach().float().flatten(), self.q)
        d = self.decay
        self.lo.mul_(d).add_((1 - d) * lo)
        self.hi.mul_(d).add_((1 - d) * hi)
        self.corr.mul_(d).add_(1 - d)

    def stats(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(offset, scale) from the current EMA."""
        corr = torch.clamp(self.corr, min=1e-8)
        lo, hi = self.lo / corr, self.hi / corr
        return lo, torch.clamp(hi - lo, min=self.limit)


class Actor(nn.Module):
    """Policy head: unimix categorical (discrete) or bounded normal (continuous)."""

    def __init__(self, feat: int, act_dim: int, discrete: bool, cfg: AgentConfig) -> None:
        super().__init__()
        self.discrete, self.act_dim, self.cfg = discrete, act_dim, cfg
        out = act_dim if discrete else 2 * act_dim
        # the reference's policy outscale: the first policy is near uniform (std near its
        # top for continuous actions); at 1.0 the discrete actor started at 1.9 of 2.2 nats,
        # with a random preference per state, and fell to the unimix floor sooner
        self.net = MLP(feat, cfg.units, cfg.mlp_layers, out=out, norm=cfg.norm,
                       outscale=0.01)

    def dist(self, feat: torch.Tensor, onehot: OneHot | None = None
             ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Discrete: (log-probs, None); continuous: (mean, std). ``onehot``: see
        :class:`~.nets.MLP`."""
        x = self.net(feat, onehot).float()
        if self.discrete:
            return unimix_logits(x, self.cfg.unimix), None
        mean, std = x.chunk(2, -1)
        lo, hi = self.cfg.actor_minstd, self.cfg.actor_maxstd
        return torch.tanh(mean), (hi - lo) * torch.sigmoid(std + 2.0) + lo

    def sample(self, params: tuple[torch.Tensor, torch.Tensor | None], greedy: bool = False
               ) -> torch.Tensor:
        """Model-space action: one-hot (discrete) or in [-1, 1] (continuous).

        Continuous samples are reparameterised (differentiable for backprop_dynamics).
        """
        a, b = params
        if self.discrete:
            if greedy:
                return F.one_hot(a.argmax(-1), self.act_dim).float()
            return sample_onehot(a.exp(), straight_through=False)
        if greedy:
            return a
        return (a + b * torch.randn_like(a)).clamp(-1.0, 1.0)

    def logp_entropy(self, params: tuple[torch.Tensor, torch.Tensor | None],
                     action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Log-probability of ``action`` and the entropy, both (...)."""
        a, b = params
        if self.discrete:
            return (a * action).sum(-1), -(a.exp() * a).sum(-1)
        var = b.square()
        logp = -0.5 * ((action - a).square() / var + torch.log(2 * math.pi * var))
        ent = 0.5 * torch.log(2 * math.pi * math.e * var)
        return logp.sum(-1), ent.sum(-1)


class Critic(nn.Module):
    """Value head: symexp two-hot over 255 bins, zero-initialised output."""

    def __init__(self, feat: int, cfg: AgentConfig) -> None:
        super().__init__()
        self.net = MLP(feat, cfg.units, cfg.mlp_layers, out=cfg.bins, norm=cfg.norm,
                       outscale=0.0)
        self.register_buffer("bins", twohot_bins(cfg.bins), persistent=False)

    def forward(self, feat: torch.Tensor, onehot: OneHot | None = None) -> torch.Tensor:
        """Logits (..., bins). ``onehot``: see :class:`~.nets.MLP`."""
        return self.net(feat, onehot)

    def mean(self, logits: torch.Tensor) -> torch.Tensor:
        """Expected value from logits."""
        return twohot_mean(logits, self.bins)
