"""One evaluation loop for every controller: the DreamerV3 agent, the planner, SB3, random.

Every baseline and the agent are scored by :func:`evaluate_policy` on the same seeds with
the same metrics, so their numbers can be compared in one table. A controller is anything
with the small :class:`Policy` interface (``reset`` at the start of an episode, ``act``
per step); it gets the observation and the env, so privileged controllers (the planner)
and observation-only ones (the agent, SB3) fit the same loop.

Metrics (means over the episodes, with per-episode lists under ``per_episode``):

* ``success_rate``: fraction of episodes that ended with ``info["is_success"]`` true
  (0 for envs that never report it, e.g. most standard Gymnasium tasks).
* ``return``: undiscounted episode return.
* ``steps_to_target``: mean length of the successful episodes (NaN if none succeeded).
* ``collisions``: wall collisions per episode (steps with ``info["collided"]``).
* ``path_efficiency``: how much longer than the shortest way the swarm's path was, over
  the successful episodes (NaN if none, and for envs that are not a simulated
  :class:`~microdreamer.envs.MicroRobotEnv` or a family of them). See
  :func:`path_efficiency` for the exact
  definition: 1 is a shortest path, 2 a path twice as long.
* ``length``: mean episode length (all episodes); ``episodes``: how many were run.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np

from .envs import MicroRobotEnv, simulated

MIN_SHORTEST_PX = 1.0  # below this the start already touches the target: no efficiency


@runtime_checkable
class Policy(Protocol):
    """A controller that :func:`evaluate_policy` can run."""

    def reset(self, env: gym.Env, obs: Any) -> None:
        """Start of an episode (clear recurrent state, read the new target...)."""

    def act(self, obs: Any, env: gym.Env) -> Any:
        """One action for ``obs``; ``env`` is there for privileged controllers only."""


def path_efficiency(path_px: float, shortest_px: float) -> float:
    """Travelled path length over the shortest way to the target, >= 1 (approximately).

    ``path_px``: the length of the polyline through the swarm centre's positions after
    reset and after every env step (px). ``shortest_px``: the geodesic distance from the
    start to the *edge* of the target disk, i.e. the distance-field value at the start
    minus the target radius, because an episode succeeds as soon as the swarm centre is
    within ``target_radius`` of the target.

    The field (:meth:`~microdreamer.layouts.Layout.distance_field`, for the episode's
    initial swarm radius, so it routes through the gaps that swarm fits through) is an
    8-connected grid estimate: it can overstate the true geodesic by up to ~8% on oblique
    stretches, so a near-perfect path can score slightly below 1. The positions are
    sampled once per env step, so wiggles inside one step's frames are not counted. NaN
    where the start is already (almost) at the target (shortest < ``MIN_SHORTEST_PX``).
    """
    if not math.isfinite(shortest_px) or shortest_px < MIN_SHORTEST_PX:
        return math.nan
    return float(path_px / shortest_px)


class _PathTracker:
    """Swarm path length and shortest distance of one episode of a MicroRobotEnv."""

    def __init__(self, env: MicroRobotEnv) -> None:
        self.env = env
        s = env.state
        self.start = np.array([s.x, s.y], dtype=np.float64)
        self.last = self.start.copy()
        self.radius_px = float(env.radius_px)   # the episode's (randomised) initial radius
        self.length_px = 0.0

    def step(self) -> None:
        s = self.env.state
        pos = np.array([s.x, s.y], dtype=np.float64)
        self.length_px += float(np.hypot(*(pos - self.last)))
        self.last = pos

    def shortest_px(self) -> float:
        """Geodesic start -> target-disk distance; falls back to the nominal swarm radius."""
        env = self.env
        layout = env.layout
        h, w = layout.shape
        ix = min(max(int(round(self.start[0])), 0), w - 1)
        iy = min(max(int(round(self.start[1])), 0), h - 1)
        geo = float(layout.distance_field(env.target, self.radius_px)[iy, ix])
        if not math.isfinite(geo):  # a randomised large swarm that cannot pass somewhere
            nominal = env.physics_cfg.radius_um / layout.um_per_px
            geo = float(layout.distance_field(env.target, nominal)[iy, ix])
        return geo - float(env.target_radius_px)


def _frame(obs: Any, env: gym.Env) -> np.ndarray | None:
    """The frame a GIF shows: the processed view where the obs has one, else a render."""
    if isinstance(obs, Mapping) and "image" in obs:
        return np.asarray(obs["image"])
    if getattr(env, "render_mode", None) == "rgb_array":
        frame = env.render()
        return None if frame is None else np.asarray(frame)
    return None


def evaluate_policy(env: gym.Env, policy: Policy, episodes: int = 20, seed: int = 0,
                    on_episode: Callable[[bool], None] | None = None,
                    record_frames: bool = False) -> dict[str, Any]:
    """Run ``policy`` for ``episodes`` on ``env`` (reset with ``seed + ep``); the metrics.

    Works with any Gymnasium env, wrapped or not, with Dict or array observations; the
    path efficiency needs the privileged state of a simulated ``MicroRobotEnv``
    (:func:`~microdreamer.envs.simulated`) and is NaN elsewhere. ``on_episode(success)``
    is called after each episode (a progress bar). ``record_frames`` keeps the first
    episode's frames (the processed view, from reset to the last step) under ``frames``.

    Returns a dict of ``success_rate``, ``return``, ``steps_to_target``, ``collisions``,
    ``path_efficiency``, ``length`` and ``episodes``, plus ``per_episode`` (lists of
    ``success``, ``return``, ``length``, ``collisions``, ``path_px``, ``shortest_px``,
    ``path_efficiency``) and ``frames`` (empty unless recorded).
    """
    if not isinstance(episodes, int | np.integer) or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    for name in ("reset", "act"):
        if not callable(getattr(policy, name, None)):
            raise TypeError(f"policy {type(policy).__name__} has no {name}() method: a policy "
                            "needs reset(env, obs) and act(obs, env) (microdreamer.evaluation"
                            ".Policy)")
    per: dict[str, list] = {k: [] for k in ("success", "return", "length", "collisions",
                                            "path_px", "shortest_px", "path_efficiency")}
    frames: list[np.ndarray] = []
    for ep in range(int(episodes)):
        obs, info = env.reset(seed=int(seed) + ep)
        policy.reset(env, obs)
        sim = simulated(env)  # after reset: a family of chips changes it per episode
        tracker = _PathTracker(sim) if sim is not None else None
        record = record_frames and ep == 0
        if record and (f := _frame(obs, env)) is not None:
            frames.append(f)
        ret, n, col, done = 0.0, 0, 0, False
        while not done:
            obs, r, term, trunc, info = env.step(policy.act(obs, env))
            ret, n = ret + float(r), n + 1
            col += int(bool(info.get("collided", False)))
            done = bool(term or trunc)
            if tracker is not None:
                tracker.step()
            if record and (f := _frame(obs, env)) is not None:
                frames.append(f)
        success = bool(info.get("is_success", False))
        path = tracker.length_px if tracker is not None else math.nan
        shortest = tracker.shortest_px() if tracker is not None else math.nan
        for key, value in (("success", success), ("return", ret), ("length", n),
                           ("collisions", col), ("path_px", path), ("shortest_px", shortest),
                           ("path_efficiency",
                            path_efficiency(path, shortest) if success else math.nan)):
            per[key].append(value)
        if on_episode is not None:
            on_episode(success)
    ok_steps = [n for n, s in zip(per["length"], per["success"], strict=True) if s]
    eff = [e for e in per["path_efficiency"] if math.isfinite(e)]
    return {"success_rate": float(np.mean(per["success"])),
            "return": float(np.mean(per["return"])),
            "steps_to_target": float(np.mean(ok_steps)) if ok_steps else math.nan,
            "collisions": float(np.mean(per["collisions"])),
            "path_efficiency": float(np.mean(eff)) if eff else math.nan,
            "length": float(np.mean(per["length"])),
            "episodes": int(episodes), "per_episode": per, "frames": frames}


#: the keys a success rate goes by: evaluate_policy / train_sb3 histories, the trainer's
SUCCESS_KEYS = ("success_rate", "eval/success_rate")


def steps_to_success(history: Sequence[Mapping[str, Any]], rate: float = 0.9) -> int | None:
    """The first env step whose evaluation reached success ``rate`` (None if none did).

    One reading of a learning curve for every learner, so sample-efficiency figures compare:
    entries are ``{"step": ..., "success_rate" | "eval/success_rate": ...}`` (a
    :func:`~microdreamer.baselines.sb3.train_sb3` history, the trainer's eval history);
    entries without a success rate are skipped, and the order of the entries does not matter.
    """
    reached = []
    for entry in history:
        key = next((k for k in SUCCESS_KEYS if k in entry), None)
        if key is None:
            continue
        value = float(entry[key])
        if math.isfinite(value) and value >= rate:
            reached.append(int(entry["step"]))
    return min(reached) if reached else None


class AgentPolicy:
    """The DreamerV3 agent as a :class:`Policy`: carries its recurrent latent state.

    ``greedy`` (default) takes the mode of the actor, as evaluation should; the env's
    observations must be the Dict the agent was built for.
    """

    def __init__(self, agent: Any, greedy: bool = True) -> None:
        if not callable(getattr(agent, "policy", None)):
            raise TypeError(f"AgentPolicy needs a microdreamer Agent (with .policy), got "
                            f"{type(agent).__name__}")
        self.agent, self.greedy = agent, bool(greedy)
        self._state: Any = None
        self._first = True

    def reset(self, env: gym.Env, obs: Any) -> None:
        """Drop the latent state: the next step starts a new episode."""
        self._state, self._first = None, True

    def act(self, obs: Any, env: gym.Env) -> Any:
        """One batched agent step on a batch of one."""
        if not isinstance(obs, Mapping):
            raise TypeError(f"AgentPolicy needs Dict observations (the agent's input), got "
                            f"{type(obs).__name__}")
        batch = {k: np.asarray(v)[None] for k, v in obs.items()}
        action, self._state = self.agent.policy(batch, self._state, np.array([self._first]),
                                                greedy=self.greedy)
        self._first = False
        return action[0]
