"""Baseline controllers: the geodesic planner, random and all-off references, and
model-free RL (Stable-Baselines3, the optional ``baselines`` extra, imported lazily).

Every one is a :class:`microdreamer.evaluation.Policy`, scored with
:func:`microdreamer.evaluation.evaluate_policy` like the DreamerV3 agent.
"""

from typing import Any

from .planner import GeodesicPlanner, run_planner
from .simple import OffPolicy, PlannerPolicy, RandomPolicy, reference_scores

_LAZY = {"SB3Policy", "SB3Run", "train_sb3"}

__all__ = ["GeodesicPlanner", "OffPolicy", "PlannerPolicy", "RandomPolicy", "SB3Policy",
           "SB3Run", "reference_scores", "run_planner", "train_sb3"]


def __getattr__(name: str) -> Any:
    if name in _LAZY:  # microdreamer.baselines.sb3 (SB3 itself loads only when training)
        from . import sb3

        return getattr(sb3, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
