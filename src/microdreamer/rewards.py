"""Reward functions of the paper, one pure function each, coefficients named.

Distances ``d`` are normalised (divided by the chip diagonal) unless said otherwise, so
that the coefficients mean the same on every layout. Which distance (Euclidean or
geodesic through the channel) is the environment's choice (``RewardConfig.distance``).

Navigation (paper, "Reward function"): ``alpha`` when the target is reached, ``-beta``
on a collision, otherwise a distance term. The paper prints ``-gamma f(d)`` with
``f(d) = 1 / (d + eps)``; taken literally that punishes approaching the target (the
penalty grows as ``d`` shrinks), while its imaging section says progress towards the
target is rewarded. The forms implemented:

* ``printed``:  ``-gamma / (d + eps)``, literally as printed.
* ``inverse``:  ``inverse_gain / (d + eps) - step_cost``, the approach-rewarding inverse
  form of the lab's released configs (0.001 / (d + 0.1) - 0.01).
* ``linear``:   ``-gamma * d``.
* ``progress``: ``progress_gain * (d_prev - d) - step_cost``, a potential-based shaping
  term (Ng et al. 1999) that pays for progress and leaves the optimal policy unchanged.

Flow (paper, adapted flow reward): ``-mu`` when on the wall and pushing into it,
``-kappa`` when too central in the channel, otherwise ``1 / (d + eps) - lambda``.
"""

from __future__ import annotations

from dataclasses import dataclass

FORMS = ("printed", "inverse", "linear", "progress")


@dataclass
class RewardConfig:
    """Coefficients; defaults are the paper's (alpha=10, beta=2, gamma=0.1)."""

    form: str = "progress"
    alpha: float = 10.0          # target reached
    beta: float = 2.0            # collision penalty (applied as -beta)
    gamma: float = 0.1           # distance weight of the printed and linear forms
    eps: float = 0.1             # f(d) = 1 / (d + eps)
    inverse_gain: float = 0.001  # the lab's released inverse-form coefficient
    progress_gain: float = 10.0  # reward per chip diagonal of progress
    step_cost: float = 0.01      # per-step cost of the inverse and progress forms
    distance: str = "geodesic"   # or "euclidean"
    # Flow environment.
    flow: bool = False
    mu: float = 0.05             # wall-sliding penalty (on the wall, pushing into it)
    kappa: float = 0.05          # centring penalty
    lam: float = 0.02            # step penalty lambda of the flow reward
    flow_gain: float = 0.001     # weight of 1/(d+eps) in the flow reward
    centre_fraction: float = 0.5  # "too central": within this fraction of the half-width

    def __post_init__(self) -> None:
        if self.form not in FORMS:
            raise ValueError(f"reward form '{self.form}' unknown; choose one of {FORMS}")
        if self.distance not in ("geodesic", "euclidean"):
            raise ValueError(f"reward distance '{self.distance}' unknown; use 'geodesic' "
                             "or 'euclidean'")
        if self.eps <= 0:
            raise ValueError(f"reward eps must be > 0, got {self.eps}")


def printed_reward(d: float, reached: bool, collided: bool, alpha: float = 10.0,
                   beta: float = 2.0, gamma: float = 0.1, eps: float = 0.1) -> float:
    """The paper's reward exactly as printed: ``alpha``, ``-beta`` or ``-gamma / (d + eps)``."""
    if reached:
        return alpha
    if collided:
        return -beta
    return -gamma / (d + eps)


def inverse_reward(d: float, reached: bool, collided: bool, alpha: float = 10.0,
                   beta: float = 2.0, inverse_gain: float = 0.001, eps: float = 0.1,
                   step_cost: float = 0.01) -> float:
    """Approach-rewarding inverse form: ``inverse_gain / (d + eps) - step_cost``."""
    if reached:
        return alpha
    if collided:
        return -beta
    return inverse_gain / (d + eps) - step_cost


def linear_reward(d: float, reached: bool, collided: bool, alpha: float = 10.0,
                  beta: float = 2.0, gamma: float = 0.1) -> float:
    """Linear distance penalty: ``-gamma * d``."""
    if reached:
        return alpha
    if collided:
        return -beta
    return -gamma * d


def progress_reward(d: float, d_prev: float, reached: bool, collided: bool,
                    alpha: float = 10.0, beta: float = 2.0, progress_gain: float = 10.0,
                    step_cost: float = 0.01) -> float:
    """Progress (potential difference) form: ``progress_gain * (d_prev - d) - step_cost``."""
    if reached:
        return alpha
    if collided:
        return -beta
    return progress_gain * (d_prev - d) - step_cost


def flow_reward(d: float, on_wall: bool, pushing_into_wall: bool, central: bool,
                mu: float = 0.05, kappa: float = 0.05, lam: float = 0.02,
                flow_gain: float = 0.001, eps: float = 0.1) -> float:
    """The paper's flow reward: ``-mu``, ``-kappa`` or ``flow_gain / (d + eps) - lam``."""
    if on_wall and pushing_into_wall:
        return -mu
    if central:
        return -kappa
    return flow_gain / (d + eps) - lam


def navigation_reward(cfg: RewardConfig, d: float, d_prev: float, reached: bool,
                      collided: bool) -> float:
    """Dispatch to the configured navigation form."""
    if cfg.form == "printed":
        return printed_reward(d, reached, collided, cfg.alpha, cfg.beta, cfg.gamma, cfg.eps)
    if cfg.form == "inverse":
        return inverse_reward(d, reached, collided, cfg.alpha, cfg.beta, cfg.inverse_gain,
                              cfg.eps, cfg.step_cost)
    if cfg.form == "linear":
        return linear_reward(d, reached, collided, cfg.alpha, cfg.beta, cfg.gamma)
    return progress_reward(d, d_prev, reached, collided, cfg.alpha, cfg.beta,
                           cfg.progress_gain, cfg.step_cost)
