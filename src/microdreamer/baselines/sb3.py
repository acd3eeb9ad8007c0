"""Model-free baselines from Stable-Baselines3 (PPO, SAC, DQN), scored like the agent.

The paper compares DreamerV3 with model-free learners; here they train on the same envs
and are evaluated by :func:`microdreamer.evaluation.evaluate_policy` (greedy, same seeds,
same metrics), so a learning curve of env steps against success rate sits beside the
agent's. SB3 is the optional ``baselines`` extra (``pip install 'microdreamer[baselines]'``)
and is imported only when used.

The microdreamer observation is a Dict of a 64x64x3 ``image`` and the float vectors
``agent_xy`` and ``target_xy``; ``obs_keys`` keeps some of them (vectors only learns
much faster, the image-based run is the paper's setting).
"""

from __future__ import annotations

import copy
import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..evaluation import evaluate_policy

ALGOS = ("ppo", "sac", "dqn")
INSTALL_HINT = "pip install 'microdreamer[baselines]'"
DEFAULT_EVAL_SEED = 10_000  # the agent's evaluations start at this seed too (train.py)


def _import_sb3():
    """stable_baselines3, or an ImportError that says how to install it."""
    try:
        import stable_baselines3
    except ImportError as err:
        raise ImportError(f"the SB3 baselines need Stable-Baselines3, which is not installed "
                          f"({err}); install the extra: {INSTALL_HINT}") from None
    return stable_baselines3


class SB3Run(NamedTuple):
    """What :func:`train_sb3` returns: the trained model and its evaluation history."""

    model: Any
    history: list[dict[str, Any]]


class SB3Policy:
    """A trained SB3 model as a :class:`~microdreamer.evaluation.Policy` (deterministic).

    Dict observations are cut down to the keys the model was trained on, so a model
    trained on a filtered env (``obs_keys``) evaluates on the full env, where the
    privileged metrics (path efficiency) are available.
    """

    def __init__(self, model: Any, deterministic: bool = True) -> None:
        if not callable(getattr(model, "predict", None)):
            raise TypeError(f"SB3Policy needs a Stable-Baselines3 model (with .predict), got "
                            f"{type(model).__name__}")
        self.model, self.deterministic = model, bool(deterministic)
        space = model.observation_space
        self.keys = list(space.spaces) if isinstance(space, spaces.Dict) else None
        self.discrete = isinstance(model.action_space, spaces.Discrete)

    def reset(self, env: gym.Env, obs: Any) -> None:
        """Nothing to reset (the SB3 policies here are feed-forward)."""

    def act(self, obs: Any, env: gym.Env) -> Any:
        """The model's deterministic action for ``obs``."""
        if self.keys is not None:
            if not isinstance(obs, Mapping):
                raise TypeError(f"the model was trained on Dict observations {self.keys}; "
                                f"got a {type(obs).__name__}")
            missing = [k for k in self.keys if k not in obs]
            if missing:
                raise KeyError(f"the observation lacks {missing} that the model was trained "
                               f"on (has {sorted(obs)})")
            obs = {k: obs[k] for k in self.keys}
        action, _ = self.model.predict(obs, deterministic=self.deterministic)
        return int(np.asarray(action).reshape(())) if self.discrete else action


def _make(env_source: str | Callable[..., gym.Env], env_kwargs: dict) -> gym.Env:
    if isinstance(env_source, str):
        import microdreamer  # noqa: F401  (registers the microdreamer/* ids)

        return gym.make(env_source, **env_kwargs)
    if callable(env_source):
        env = env_source(**env_kwargs)
        if not isinstance(env, gym.Env):
            raise TypeError(f"the env factory returned a {type(env).__name__}, not a gym.Env")
        return env
    raise TypeError(f"env must be a Gymnasium id or a callable returning an env, got "
                    f"{env_source!r}")


def _is_microdreamer(env: gym.Env) -> bool:
    return type(env.unwrapped).__module__.startswith("microdreamer.")


def _check_action_space(algo: str, env: gym.Env, name: str) -> None:
    space = env.action_space
    if algo == "dqn" and not isinstance(space, spaces.Discrete):
        raise ValueError(f"DQN needs a Discrete action space; {name} has {space}: use PPO or "
                         "SAC, or a discrete action type"
                         + (" (env_kwargs={'action_type': 'discrete'} or 'levels')"
                            if _is_microdreamer(env) else ""))
    if algo == "sac" and not isinstance(space, spaces.Box):
        hint = (" pass env_kwargs={'action_type': 'continuous'} for a Box [-1, 1]^(2 n_pzt)"
                if _is_microdreamer(env) else " use PPO or DQN there")
        raise ValueError(f"SAC needs a continuous (Box) action space; {name} has {space}:"
                         + hint)


def _filter_keys(env: gym.Env, obs_keys: Sequence[str] | None, name: str) -> gym.Env:
    if obs_keys is None:
        return env
    space = env.observation_space
    if isinstance(obs_keys, str):
        obs_keys = [obs_keys]
    if not isinstance(space, spaces.Dict):
        raise ValueError(f"obs_keys={list(obs_keys)} needs Dict observations; {name} has "
                         f"{space}: leave obs_keys out")
    unknown = [k for k in obs_keys if k not in space.spaces]
    if unknown or not obs_keys:
        raise ValueError(f"obs_keys {list(obs_keys)}: unknown or none {unknown}; {name} has "
                         f"{list(space.spaces)} (e.g. obs_keys=['agent_xy', 'target_xy'] "
                         "for the vectors only)")
    return gym.wrappers.FilterObservation(env, list(obs_keys))


def default_policy(space: spaces.Space) -> str:
    """The SB3 policy class name that fits an observation space."""
    if isinstance(space, spaces.Dict):
        return "MultiInputPolicy"
    if (isinstance(space, spaces.Box) and space.dtype == np.uint8 and len(space.shape) == 3
            and min(space.shape[0], space.shape[-1]) in (1, 3, 4)):
        return "CnnPolicy"
    return "MlpPolicy"


def train_sb3(env: str | Callable[..., gym.Env], algo: str = "ppo",
              total_steps: int = 50_000, seed: int = 0, env_kwargs: dict | None = None,
              obs_keys: Sequence[str] | None = None, eval_every: int | None = None,
              eval_episodes: int = 10, eval_seed: int = DEFAULT_EVAL_SEED,
              on_eval: Callable[[dict[str, Any]], None] | None = None,
              policy: str | None = None, algo_kwargs: dict | None = None,
              device: str = "auto", verbose: int = 0) -> SB3Run:
    """Train an SB3 ``algo`` for ``total_steps`` env steps; evaluate greedily on the way.

    Args:
        env: a Gymnasium id (made with ``env_kwargs``) or a factory ``f(**env_kwargs)``.
        algo: ``ppo`` (any action space), ``sac`` (Box actions) or ``dqn`` (Discrete).
        obs_keys: Dict keys the model sees (e.g. ``["agent_xy", "target_xy"]``); all if None.
        eval_every: evaluate every so many env steps (and always once at the end) with
            :func:`~microdreamer.evaluation.evaluate_policy` on a separate env:
            ``eval_episodes`` episodes seeded from ``eval_seed`` + the env step, as the
            trainer seeds the agent's evaluations, so both are scored on the same episodes.
        on_eval: called with each history entry (progress, logging).
        policy: SB3 policy name; default ``MultiInputPolicy`` for Dict observations,
            ``CnnPolicy`` for images, else ``MlpPolicy``.
        algo_kwargs: passed to the algorithm's constructor (``n_steps``, ``learning_rate``...).
            Off-policy ``buffer_size`` defaults to ``min(1e6, total_steps)``: images would
            otherwise reserve a replay of 1e6 frames.

    Returns:
        ``SB3Run(model, history)``; each history entry holds ``step`` (env steps so far),
        ``wall_s`` and the metrics of ``evaluate_policy`` (without per-episode lists).
    """
    algo_name = str(algo).lower()
    if algo_name not in ALGOS:
        raise ValueError(f"algo '{algo}' unknown; choose one of {', '.join(ALGOS)}")
    if not isinstance(total_steps, int | np.integer) or total_steps < 1:
        raise ValueError(f"total_steps must be a positive integer, got {total_steps!r}")
    if eval_every is not None and (not isinstance(eval_every, int | np.integer)
                                   or eval_every < 1):
        raise ValueError(f"eval_every must be a positive integer or None, got {eval_every!r}")
    if not isinstance(eval_episodes, int | np.integer) or eval_episodes < 1:
        raise ValueError(f"eval_episodes must be a positive integer, got {eval_episodes!r}")
    sb3 = _import_sb3()
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.logger import HumanOutputFormat, Logger

    env_kwargs = dict(env_kwargs or {})
    name = env if isinstance(env, str) else getattr(env, "__name__", "the env")
    train_env = _make(env, env_kwargs)
    eval_env = None
    ok = False
    try:
        _check_action_space(algo_name, train_env, name)
        train_env = _filter_keys(train_env, obs_keys, name)
        kwargs = copy.deepcopy(dict(algo_kwargs or {}))  # SB3 writes into policy_kwargs
        if algo_name in ("sac", "dqn"):
            kwargs.setdefault("buffer_size", int(min(1_000_000, total_steps)))
        cls = {"ppo": sb3.PPO, "sac": sb3.SAC, "dqn": sb3.DQN}[algo_name]
        model = cls(policy or default_policy(train_env.observation_space), train_env,
                    seed=seed, device=device, verbose=verbose, **kwargs)
        # a logger of our own: SB3's default one makes an empty /tmp/SB3-<date> folder per run
        model.set_logger(Logger(None, [HumanOutputFormat(sys.stdout)] if verbose else []))
        eval_env = _make(env, env_kwargs)
        history: list[dict[str, Any]] = []
        started = time.time()

        def run_eval() -> None:
            steps = int(model.num_timesteps)
            if history and history[-1]["step"] == steps:
                return
            # seeded as the trainer seeds the agent's (eval_seed + env step): at the same
            # step every learner is scored on the same episodes
            r = evaluate_policy(eval_env, SB3Policy(model), episodes=int(eval_episodes),
                                seed=eval_seed + steps)
            entry = {"step": steps, "wall_s": time.time() - started,
                     **{k: v for k, v in r.items() if k not in ("per_episode", "frames")}}
            history.append(entry)
            if on_eval is not None:
                on_eval(entry)

        class EvalCallback(BaseCallback):
            def __init__(self) -> None:
                super().__init__()
                self.next_eval = eval_every if eval_every else math.inf

            def _on_step(self) -> bool:
                if self.num_timesteps >= self.next_eval:
                    run_eval()
                    while self.next_eval <= self.num_timesteps:
                        self.next_eval += eval_every
                return True

        model.learn(total_timesteps=int(total_steps), callback=EvalCallback())
        run_eval()
        ok = True
    finally:
        if eval_env is not None:
            eval_env.close()
        if not ok:  # else the model keeps its env, to learn on with model.learn
            train_env.close()
    return SB3Run(model, history)
