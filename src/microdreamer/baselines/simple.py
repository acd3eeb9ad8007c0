"""Reference controllers for :func:`microdreamer.evaluation.evaluate_policy`.

* :class:`RandomPolicy`: uniform samples of the action space, the floor any learner must
  beat (and what the replay is prefilled with).
* :class:`OffPolicy`: every PZT off, so the swarm only drifts (flow, Brownian motion):
  shows how often a target is reached without steering at all.
* :class:`PlannerPolicy`: the geodesic planner (privileged state), the ceiling before
  the agent trains.
"""

from __future__ import annotations

import copy
from typing import Any

import gymnasium as gym
import numpy as np

from ..actions import ActionMap


class RandomPolicy:
    """Uniform random actions, reproducible with ``seed``.

    The policy samples its own seeded copy of the env's action space (seeded at the first
    reset), so it never disturbs the env's RNG and two policies with one seed, run on the
    same episodes, take the same actions.
    """

    def __init__(self, seed: int | None = 0) -> None:
        self.seed = seed
        self._space: gym.Space | None = None
        self._source: gym.Space | None = None

    def reset(self, env: gym.Env, obs: Any) -> None:
        """Seed a private copy of the action space the first time (or for a new space)."""
        if self._space is None or self._source is not env.action_space:
            self._source = env.action_space
            self._space = copy.deepcopy(env.action_space)
            self._space.seed(self.seed)

    def act(self, obs: Any, env: gym.Env) -> Any:
        """A uniform sample of the action space."""
        if self._space is None:
            self.reset(env, obs)
        return self._space.sample()


def off_action(actions: ActionMap) -> int | np.ndarray:
    """The action of ``actions`` that switches every PZT off (Vpp 0 on each channel).

    ``discrete`` and ``levels``: action 0. ``continuous``: amplitude -1 on every PZT
    (which maps to 0 Vpp) at the discrete drive's frequency.
    """
    if actions.action_type == "continuous":
        a = -np.ones((actions.n_pzt, 2), np.float32)
        lo, hi = actions.freq_range_hz
        a[:, 0] = np.clip(2 * (actions.drive_freq_hz - lo) / (hi - lo) - 1, -1, 1)
        action: int | np.ndarray = a.reshape(-1)
    else:
        action = int(np.flatnonzero((actions.table[:, :, 1] == 0).all(axis=1))[0])
    if np.any(actions.to_drive(action)[:, 1] != 0):  # the mapping changed under us
        raise RuntimeError(f"no all-off action found for action type {actions.action_type}")
    return action


class OffPolicy:
    """Every PZT off at every step (microdreamer envs, simulated or bench, only).

    What "off" is depends on the action type (see :func:`off_action`); a standard
    Gymnasium env has no PZTs, and gets a TypeError that says so.
    """

    def __init__(self) -> None:
        self._action: int | np.ndarray | None = None

    @staticmethod
    def applies(env: gym.Env) -> bool:
        """Whether ``env``'s actions drive PZTs (so that "all off" means something)."""
        return isinstance(getattr(env.unwrapped, "actions", None), ActionMap)

    @staticmethod
    def action_for(env: gym.Env) -> int | np.ndarray:
        """The all-off action of ``env``; TypeError for envs without PZT actions."""
        if not OffPolicy.applies(env):
            raise TypeError(f"OffPolicy needs a microdreamer env (its actions drive PZTs: "
                            f"MicroRobotEnv or the bench env); {type(env.unwrapped).__name__} "
                            "has no 'all PZTs off' action: use RandomPolicy or a zero "
                            "action of your own there")
        return off_action(env.unwrapped.actions)

    def reset(self, env: gym.Env, obs: Any) -> None:
        """Find the env's off action."""
        self._action = self.action_for(env)

    def act(self, obs: Any, env: gym.Env) -> int | np.ndarray:
        """The off action."""
        if self._action is None:
            self.reset(env, obs)
        return copy.copy(self._action)


class PlannerPolicy:
    """The :class:`~microdreamer.baselines.planner.GeodesicPlanner` as a policy.

    It reads the privileged state of the simulated env (:func:`~microdreamer.envs.simulated`),
    never the observation, so it runs only on a ``MicroRobotEnv`` (or a family of them).
    """

    def __init__(self, planner: Any = None) -> None:
        from .planner import GeodesicPlanner

        self.planner = planner if planner is not None else GeodesicPlanner()

    def reset(self, env: gym.Env, obs: Any) -> None:
        """Check the env is a simulated one (the planner needs its layout and physics)."""
        from ..envs import simulated

        if simulated(env) is None:
            raise TypeError(f"PlannerPolicy needs a simulated microdreamer env "
                            f"(MicroRobotEnv or a LayoutFamilyEnv: its layout and physics); "
                            f"got {type(env.unwrapped).__name__}")

    def act(self, obs: Any, env: gym.Env) -> int | np.ndarray:
        """The planner's action for the env's current state."""
        from ..envs import simulated

        return self.planner.act(simulated(env))


def reference_scores(env: gym.Env, episodes: int = 20, seed: int = 0
                     ) -> dict[str, dict[str, float]]:
    """What a learner on ``env`` is judged against, on the same episodes (reset with
    ``seed + ep``, as :func:`~microdreamer.evaluation.evaluate_policy` does): random
    actions (the floor), every PZT off (microdreamer envs only: a policy that learned to
    stay still scores this) and the geodesic planner (simulated envs only: the ceiling).

    Returns, per controller that applies, its ``success_rate``, mean ``return`` and
    ``collisions`` per episode (NaN values, a standard env's collisions, are left out).
    """
    from ..envs import simulated
    from ..evaluation import evaluate_policy

    controllers: dict[str, Any] = {"random": RandomPolicy(seed=seed)}
    if OffPolicy.applies(env):
        controllers["off"] = OffPolicy()
    if simulated(env) is not None:
        controllers["planner"] = PlannerPolicy()
    scores = {}
    for name, policy in controllers.items():
        r = evaluate_policy(env, policy, episodes=episodes, seed=seed)
        scores[name] = {k: round(float(r[k]), 3) for k in ("success_rate", "return", "collisions")
                        if np.isfinite(r[k])}
    return scores
