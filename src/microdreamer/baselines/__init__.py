"""Baseline controllers: the geodesic planner and model-free RL (Stable-Baselines3)."""

from .planner import GeodesicPlanner, run_planner

__all__ = ["GeodesicPlanner", "run_planner"]
