"""Synchronous training loop with a fixed training ratio, evaluation and resume.

Training ratio, exactly:

* ``train_ratio`` (this code, as in DreamerV3's ``run.train_ratio``) is the number of
  **replayed steps** the world model trains on per **environment step**. One update trains
  on a batch of ``B x T`` replayed steps, so updates per env step = ``train_ratio / (B T)``.
* The paper's ratio, "steps trained in imagination per environment step", counts imagined
  steps instead: every replayed step starts an imagined rollout of ``H`` steps (horizon 15),
  so imagined steps per env step = ``train_ratio * H``.

Example: batch 16 x 32 and ``train_ratio=64`` give one update every 8 env steps and
960 imagined steps per env step.

Env steps count every step recorded in the replay, one per vector-env step and env,
including the first observation of each episode (a reset is a camera frame on the bench);
so after a resume the count is exactly the replay's, and nothing stepped is lost.
"""

from __future__ import annotations

import contextlib
import dataclasses
import difflib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from .agent import Agent, AgentConfig
from .agent.presets import ALIASES, PRESETS
from .agent.runtime import ThreadGovernor
from .replay import Replay
from .runs import CheckpointError, RunDir, plot_curves, write_gif

WARMUP_UPDATES = 3  # updates per process left out of the timing (see Trainer)
ACTION_KEYS = ("action", "reward", "is_first", "is_terminal")
EVAL_SEED = 10_000  # the evaluation at env step S resets episode e with EVAL_SEED + S + e


@dataclass
class TrainConfig:
    """Everything a run needs; written to ``runs/<name>/config.yaml``."""

    env: str = "microdreamer/Maze-v0"
    env_kwargs: dict = field(default_factory=dict)
    preset: str = "tiny"
    agent: dict = field(default_factory=dict)     # AgentConfig overrides
    num_envs: int = 4
    total_steps: int = 50_000
    train_ratio: float = 64.0                       # replayed steps per env step
    prefill: int = 2_000                            # random-policy env steps before training
    prefill_hold: float = 1.0                       # mean steps each prefill action is held
    batch_size: int | None = None                   # None: the preset's
    batch_length: int | None = None
    replay_capacity: int = 500_000
    replay_recency: float = 0.0
    eval_every: int = 5_000
    eval_episodes: int = 10
    log_every: int = 1_000
    checkpoint_every: int = 5_000
    target_success: float | None = None             # stop once eval success reaches it
    max_minutes: float | None = None                # stop after this much wall time
    seed: int = 0
    device: str = "auto"
    threads: int = 2
    adapt_threads: bool = True                      # one thread while the cores are shared
    run_dir: str = "runs/default"
    seed_replay: str | None = None                  # pre-fill from another run's replay
    init_checkpoint: str | None = None              # fine-tune from another run's weights
    mode: str = "sync"                              # "sync", "parallel" or "ray" (distributed.py)
    min_ratio: float = 16.0                         # parallel mode: adaptive ratio bounds
    max_ratio: float = 256.0
    env_delay_s: float = 0.0                        # simulate a camera-rate env (sleep/step)
    ray_actors: int = 2                             # ray mode: env actors (num_envs each)
    ray_address: str | None = None                  # ray mode: cluster; None = a local Ray

    def __post_init__(self) -> None:
        # Every value is checked (and numbers given as text, "1e5", converted) when the
        # config is made, so a bad one fails before a run folder exists: check_config()
        # does the checks that need the env, the agent preset or files.
        for name, (kind, low, example) in _FIELD_RULES.items():
            setattr(self, name, _checked(name, getattr(self, name), kind, low, example))
        if self.mode not in TRAIN_MODES:
            raise ConfigError(f"mode={self.mode!r} unknown: use mode=sync, mode=parallel or "
                              "mode=ray")
        if self.ray_address is not None and not self.ray_address.strip():
            raise ConfigError("ray_address is empty: null starts a local Ray; else auto, "
                              "HOST:6379 or ray://HOST:10001")
        if self.min_ratio > self.max_ratio:
            raise ConfigError(f"min_ratio={self.min_ratio:g} is above max_ratio="
                              f"{self.max_ratio:g}: the parallel mode's ratio stays between "
                              "them; lower min_ratio or raise max_ratio")
        if self.target_success is not None and not 0 <= self.target_success <= 1:
            raise ConfigError(f"target_success={self.target_success:g} is not a success rate "
                              "in [0, 1]: e.g. target_success=0.9, or null for no early stop")
        if not self.env:
            raise ConfigError("env is empty: name an environment id, e.g. env=Maze-v0 "
                              "(microdreamer list-envs)")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """Build from a mapping; unknown keys and bad values raise a one-line ConfigError."""
        if not isinstance(data, dict):
            raise ConfigError(f"a train config is a mapping of TrainConfig fields, got "
                              f"{type(data).__name__}")
        known = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(data) - set(known), key=str)
        if unknown:
            near = {k: m[0] for k in unknown
                    if (m := difflib.get_close_matches(str(k), known, n=1))}
            hint = ", ".join(near.values() if len(unknown) == 1 else
                             (f"{m} for {k}" for k, m in near.items()))
            raise ConfigError(f"unknown train config key(s) {unknown}"
                              + (f": did you mean {hint}?" if near else
                                 f"; known: {', '.join(sorted(known))}"))
        return cls(**data)


TRAIN_MODES = ("sync", "parallel", "ray")


class ConfigError(ValueError):
    """A train config that cannot work; the message (one line) names the key and the fix."""


# field: (type, lowest value or None, an example of a good value)
_FIELD_RULES: dict[str, tuple[str, float | None, str]] = {
    "env": ("str", None, "env=Maze-v0"),
    "env_kwargs": ("dict", None, "env_kwargs.max_steps=200"),
    "preset": ("str", None, "preset=tiny"),
    "agent": ("dict", None, "agent.lr=1e-3"),
    "num_envs": ("int", 1, "num_envs=4"),
    "total_steps": ("int", 1, "total_steps=50000"),
    "train_ratio": ("pos_float", 0, "train_ratio=64"),
    "prefill": ("int", 0, "prefill=2000"),
    "prefill_hold": ("float", 1, "prefill_hold=16"),
    "batch_size": ("int?", 1, "batch_size=16"),
    "batch_length": ("int?", 2, "batch_length=32"),
    "replay_capacity": ("int", 1, "replay_capacity=500000"),
    "replay_recency": ("float", 0, "replay_recency=0.0"),
    "eval_every": ("int", 1, "eval_every=5000"),
    "eval_episodes": ("int", 1, "eval_episodes=10"),
    "log_every": ("int", 1, "log_every=1000"),
    "checkpoint_every": ("int", 1, "checkpoint_every=5000"),
    "target_success": ("float?", 0, "target_success=0.9"),
    "max_minutes": ("pos_float?", 0, "max_minutes=30"),
    "seed": ("int", 0, "seed=0"),
    "device": ("str", None, "device=auto"),
    "threads": ("int", 1, "threads=2"),
    "adapt_threads": ("bool", None, "adapt_threads=false"),
    "run_dir": ("str", None, "run_dir=runs/maze"),
    "seed_replay": ("str?", None, "seed_replay=runs/other/replay"),
    "init_checkpoint": ("str?", None, "init_checkpoint=runs/sim/checkpoints/best.pt"),
    "mode": ("str", None, "mode=sync"),
    "min_ratio": ("pos_float", 0, "min_ratio=16"),
    "max_ratio": ("pos_float", 0, "max_ratio=256"),
    "env_delay_s": ("float", 0, "env_delay_s=0.05"),
    "ray_actors": ("int", 1, "ray_actors=4"),
    "ray_address": ("str?", None, "ray_address=auto"),
}


#: the AgentConfig field types that `_checked` converts (YAML reads 4e-5 as text)
_AGENT_KINDS = {"int": "int", "float": "float", "float | None": "float?", "bool": "bool",
                "str": "str", "str | None": "str?"}


def _checked(name: str, value: Any, kind: str, low: float | None, example: str) -> Any:
    """``value`` of field ``name`` as its type, or a ConfigError naming the field and the fix."""
    optional = kind.endswith("?")
    kind = kind.rstrip("?")
    if value is None and optional:
        return None
    shown = repr(value) if isinstance(value, str) else str(value)
    if kind == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{name}={shown} is not true or false (e.g. {example})")
        return value
    if kind in ("str", "dict"):
        want = str if kind == "str" else dict
        if isinstance(value, Path) and kind == "str":
            value = str(value)
        if not isinstance(value, want):
            what = "a text value" if kind == "str" else "a mapping"
            raise ConfigError(f"{name}={shown} is not {what} (e.g. {example})")
        return value
    number = value
    if isinstance(value, str):  # YAML reads 1e5 as text; so does a typo
        try:
            number = float(value.replace("_", ""))
        except ValueError:
            number = None
    if isinstance(number, bool) or not isinstance(number, int | float | np.integer | np.floating):
        what = "an integer" if kind == "int" else "a number"
        raise ConfigError(f"{name}={shown} is not {what}: e.g. {example}"
                          + (" (or null)" if optional else ""))
    if not math.isfinite(number):
        raise ConfigError(f"{name}={shown} is not finite: e.g. {example}")
    if kind == "int":
        if number != int(number):
            raise ConfigError(f"{name}={shown} is not a whole number: e.g. {example}")
        number = int(number)
    else:
        number = float(number)
    if low is not None and (number <= low if kind == "pos_float" else number < low):
        bound = f"> {low:g}" if kind == "pos_float" else f">= {low:g}"
        raise ConfigError(f"{name}={shown} must be {bound}: e.g. {example}")
    return number


def resolve_env_id(name: str) -> str:
    """The registered Gymnasium id that ``name`` means, or a ConfigError listing ids.

    Any registered id is taken as given (``CartPole-v1``, ``microdreamer/Maze-v0``); an id
    without a namespace that is registered under ``microdreamer/`` gets it (``Maze-v0``);
    ``module:Id`` is left to ``gymnasium.make`` (it imports the module first).
    """
    from .registration import register_envs

    register_envs()
    if not isinstance(name, str) or not name:
        raise ConfigError(f"env={name!r} is not an environment id: e.g. env=Maze-v0")
    if name in gym.registry or ":" in name:
        return name
    ours = f"microdreamer/{name}"
    if "/" not in name and ours in gym.registry:
        return ours
    short = sorted(k.split("/", 1)[1] for k in gym.registry if k.startswith("microdreamer/"))
    near = difflib.get_close_matches(name, list(gym.registry) + short, n=3, cutoff=0.6)
    hint = f" (did you mean {', '.join(near)}?)" if near else ""
    raise ConfigError(f"env '{name}' is not a registered environment id{hint}: microdreamer's "
                      f"are {', '.join(short)} (microdreamer list-envs); any registered "
                      "Gymnasium id works too (CartPole-v1)")


#: ``agent.wm_head_start``'s value for "the updates the training ratio owes the prefill"
HEAD_START_OF_PREFILL = "prefill"


def agent_config(cfg: TrainConfig) -> AgentConfig:
    """The run's AgentConfig: the preset with ``cfg.agent``'s overrides.

    ``agent.wm_head_start: prefill`` becomes the updates the training ratio owes the
    prefill's env steps, ``prefill * train_ratio / (batch_size * batch_length)``: the world
    model gets the training its first data is due before the policy acts (1,000 updates for
    the default run; a smoke run's short prefill gets a few).
    """
    agent = dict(cfg.agent)
    if agent.get("wm_head_start") == HEAD_START_OF_PREFILL:
        agent.pop("wm_head_start")
        base = AgentConfig.from_preset(cfg.preset, **agent)
        batch = (cfg.batch_size or base.batch_size) * (cfg.batch_length or base.batch_length)
        agent["wm_head_start"] = round(cfg.prefill * cfg.train_ratio / batch)
    return AgentConfig.from_preset(cfg.preset, **agent)


def check_config(cfg: TrainConfig, resume: bool = False) -> AgentConfig:
    """The checks of a run config that need more than its values; creates nothing.

    The env id is registered and the env builds from ``env_kwargs`` (a missing or empty
    FromMask mask fails here) with spaces the agent takes; the agent preset and
    overrides build an AgentConfig whose encoder/decoder keys exist; the device exists;
    ``init_checkpoint`` is a loadable checkpoint and ``seed_replay`` a folder. Raises
    ConfigError (one line) and returns the AgentConfig. The real bench (Bench-v0) is not
    opened here (``microdreamer bench check`` checks it).
    """
    from .agent.world_model import _route

    cfg.env = resolve_env_id(cfg.env)
    if cfg.mode == "ray":
        from .distributed import check_ray

        check_ray(cfg)
    if ALIASES.get(cfg.preset, cfg.preset) not in PRESETS:
        near = difflib.get_close_matches(cfg.preset, [*PRESETS, *ALIASES], n=1)
        hint = f" (did you mean preset={near[0]}?)" if near else ""
        raise ConfigError(f"preset={cfg.preset!r} is not an agent size{hint}: use one of "
                          f"{', '.join(sorted(PRESETS) + sorted(ALIASES))} (YAML presets "
                          "such as quick are --config)")
    names = [f.name for f in dataclasses.fields(AgentConfig)]
    for key in cfg.agent:
        if key not in names:
            near = difflib.get_close_matches(str(key), names, n=1)
            hint = f" (did you mean agent.{near[0]}?)" if near else ""
            raise ConfigError(f"agent.{key} is not an agent setting{hint}: the AgentConfig "
                              "fields are in microdreamer/agent/presets.py")
    defaults = AgentConfig()
    for field_ in dataclasses.fields(AgentConfig):
        kind = _AGENT_KINDS.get(str(field_.type))
        if kind and field_.name in cfg.agent:
            default = getattr(defaults, field_.name)
            # an optional number's example is a number, "(or null)" follows it
            shown = ("1e-4" if kind == "float?" else "null") if default is None else default
            example = f"agent.{field_.name}={shown}"
            if field_.name == "wm_head_start":
                if cfg.agent[field_.name] == HEAD_START_OF_PREFILL:
                    continue
                example += f" or {HEAD_START_OF_PREFILL} (the updates the ratio owes it)"
            cfg.agent[field_.name] = _checked(f"agent.{field_.name}", cfg.agent[field_.name],
                                              kind, None, example)
    try:
        agent_cfg = agent_config(cfg)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"agent settings {cfg.agent}: {err}") from None
    if cfg.device != "auto":
        try:
            device = torch.device(cfg.device)
        except RuntimeError:
            raise ConfigError(f"device={cfg.device!r} unknown: use device=auto, cpu or cuda"
                              ) from None
        if device.type == "cuda" and not torch.cuda.is_available():
            raise ConfigError(f"device={cfg.device} but torch finds no CUDA GPU: use "
                              "device=auto or device=cpu")
    if cfg.init_checkpoint:
        from .runs import load_checkpoint

        try:
            load_checkpoint(cfg.init_checkpoint, required=["agent"])
        except CheckpointError as err:
            raise ConfigError(f"init_checkpoint: {err}") from None
    if cfg.seed_replay and not Path(cfg.seed_replay).is_dir():
        raise ConfigError(f"seed_replay={cfg.seed_replay}: no such replay folder (a run's "
                          "replay/, e.g. runs/sim/replay)")
    if cfg.env == "microdreamer/Bench-v0":
        return agent_cfg
    try:
        env = make_env(cfg)
    except Exception as err:  # whatever the env raises, it is this config's env that failed
        raise ConfigError(describe_env_failure(cfg, err)) from None
    try:
        obs_space, act_space = env.observation_space, env.action_space
    finally:
        env.close()
    if not (isinstance(act_space, gym.spaces.Discrete)
            or (isinstance(act_space, gym.spaces.Box) and len(act_space.shape) == 1)):
        raise ConfigError(f"env {cfg.env}: its action space {act_space} is neither Discrete "
                          "nor a 1-d Box, which the agent needs")
    for keys, what in ((agent_cfg.encoder_keys, "encoder"), (agent_cfg.decoder_keys, "decoder")):
        try:
            _route(obs_space, keys, what)
        except ValueError as err:
            raise ConfigError(f"agent.{what}_keys: {err} of {cfg.env}") from None
    return agent_cfg


def describe_env_failure(cfg: TrainConfig, err: Exception) -> str:
    """One line on why ``make_env(cfg)`` failed, naming the env_kwargs key when it is one."""
    import inspect
    import re

    msg = str(err).splitlines()[0] if str(err) else type(err).__name__
    if not isinstance(err, ValueError | gym.error.Error):
        msg = f"{type(err).__name__}: {msg}"
    bad = re.search(r"unexpected keyword argument '(\w+)'", msg)
    if bad and bad.group(1) in cfg.env_kwargs:
        options: list[str] = []
        with contextlib.suppress(Exception):
            load = gym.envs.registration.load_env_creator
            entry = gym.spec(cfg.env).entry_point
            params = list(inspect.signature(load(entry) if isinstance(entry, str)
                                            else entry).parameters)
            if "kwargs" in params and cfg.env.startswith("microdreamer/"):
                params += list(inspect.signature(load("microdreamer.envs:MicroRobotEnv"))
                               .parameters)
            options = [p for p in params if p not in ("self", "kwargs", "render_mode")]
        near = difflib.get_close_matches(bad.group(1), options, n=1)
        hint = f" (did you mean env_kwargs.{near[0]}?)" if near else ""
        return (f"env_kwargs.{bad.group(1)} is not an option of {cfg.env}{hint}"
                + (f"; its options: {', '.join(options)}" if options else ""))
    kwargs = f" with env_kwargs {cfg.env_kwargs}" if cfg.env_kwargs else ""
    return f"env {cfg.env}{kwargs} cannot be made: {msg}"


def resolve_device(name: str) -> torch.device:
    """``auto`` picks CUDA when present, else CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


class SlowEnv(gym.Wrapper):
    """Sleeps ``delay_s`` per step: a stand-in for a camera-rate bench (10-30 steps/s)."""

    def __init__(self, env: gym.Env, delay_s: float) -> None:
        super().__init__(env)
        self.delay_s = delay_s

    def step(self, action):
        time.sleep(self.delay_s)
        return self.env.step(action)


class DictObservation(gym.ObservationWrapper):
    """A standard Gymnasium task's plain observation as the Dict the agent reads: an
    ``HxWx3`` uint8 ``Box`` becomes ``image``; any other ``Box`` is flattened into the float
    vector ``vector`` (its bounds kept, so the vector scaling sees them); a ``Discrete``
    becomes a one-hot ``vector``. Other spaces raise ``ValueError``."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        space = env.observation_space
        if isinstance(space, gym.spaces.Box) and space.dtype == np.uint8 \
                and len(space.shape) == 3 and space.shape[-1] == 3:
            self.key, self._convert = "image", np.asarray
            inner: gym.spaces.Space = space
        elif isinstance(space, gym.spaces.Box):
            self.key = "vector"
            low = np.asarray(space.low, np.float64).reshape(-1)
            high = np.asarray(space.high, np.float64).reshape(-1)
            inner = gym.spaces.Box(low.astype(np.float32), high.astype(np.float32),
                                   dtype=np.float32)
            self._convert = lambda o: np.asarray(o, np.float32).reshape(-1)
        elif isinstance(space, gym.spaces.Discrete):
            self.key = "vector"
            inner = gym.spaces.Box(0.0, 1.0, (int(space.n),), np.float32)
            eye = np.eye(int(space.n), dtype=np.float32)
            self._convert = lambda o: eye[int(o) - int(space.start)]
        else:
            raise ValueError(f"its observation space {space} is neither a Dict, a Box nor a "
                             "Discrete, which the agent reads")
        self.observation_space = gym.spaces.Dict({self.key: inner})

    def observation(self, observation):
        return {self.key: self._convert(observation)}


def make_env(cfg: TrainConfig) -> gym.Env:
    """One environment of the run (slowed down when ``env_delay_s`` is set; a plain
    observation wrapped into a Dict, see :class:`DictObservation`)."""
    import microdreamer  # noqa: F401  (registers the ids)

    env = gym.make(cfg.env, **cfg.env_kwargs)
    if not isinstance(env.observation_space, gym.spaces.Dict):
        env = DictObservation(env)
    if cfg.env_delay_s > 0:
        env = SlowEnv(env, cfg.env_delay_s)
    return env


def make_vector_env(cfg: TrainConfig) -> gym.vector.VectorEnv:
    """``num_envs`` copies in a Gymnasium SyncVectorEnv (next-step autoreset).

    The copies differ by seed: ``venv.reset(seed=s)`` seeds copy i with ``s + i``.
    """
    return gym.vector.SyncVectorEnv([lambda: make_env(cfg) for _ in range(cfg.num_envs)],
                                    autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP)


def evaluate(agent: Agent, cfg: TrainConfig, episodes: int, seed: int,
             gif_path: Path | None = None,
             on_episode: Callable[[bool], None] | None = None) -> dict[str, float]:
    """Greedy episodes on a fresh env: success rate, return, steps to target, collisions.

    The agent's side of :func:`microdreamer.evaluation.evaluate_policy` (the loop every
    baseline is scored with too). ``on_episode(success)`` is called after each episode
    (a progress bar); ``gif_path`` gets the first episode as a GIF."""
    from .evaluation import AgentPolicy, evaluate_policy

    env = make_env(cfg)
    try:
        r = evaluate_policy(env, AgentPolicy(agent, greedy=True), episodes=episodes, seed=seed,
                            on_episode=on_episode, record_frames=gif_path is not None)
    finally:
        env.close()
    if gif_path is not None and r["frames"]:
        write_gif([f.repeat(4, 0).repeat(4, 1) for f in r["frames"]], gif_path, fps=8)
    return {"eval/success_rate": r["success_rate"], "eval/return": r["return"],
            "eval/steps_to_target": r["steps_to_target"], "eval/collisions": r["collisions"],
            "eval/path_efficiency": r["path_efficiency"], "eval/episodes": episodes}


class Trainer:
    """Owns a run: env, agent, replay, run folder, counters; ``run()`` trains to the end."""

    def __init__(self, cfg: TrainConfig, resume: bool = False) -> None:
        self.cfg = cfg
        torch.set_num_threads(max(1, cfg.threads))
        torch.manual_seed(cfg.seed)
        self.device = resolve_device(cfg.device)
        probe = make_env(cfg)
        self.obs_space, self.act_space = probe.observation_space, probe.action_space
        probe.close()
        self.act_space.seed(cfg.seed)  # the prefill's random actions: the same run twice
        self.agent_cfg = agent_config(cfg)
        self.batch_size = cfg.batch_size or self.agent_cfg.batch_size
        self.batch_length = cfg.batch_length or self.agent_cfg.batch_length
        self.agent = Agent(self.obs_space, self.act_space, self.agent_cfg, device=self.device)
        # The run folder is made only once the env and the agent are built (a bad config
        # leaves no folder behind; microdreamer.cli checks the whole config before).
        self.run = RunDir(cfg.run_dir)
        self.replay = Replay(self.run.replay_dir, capacity=cfg.replay_capacity,
                             batch_length=self.batch_length, recency=cfg.replay_recency,
                             seed=cfg.seed)
        self.ckpts = self.run.checkpoints(keep_last=3, mode="max")
        self.env_steps = 0
        self.updates = 0
        # of them, the world model's head start (agent.wm_head_start): trained on the
        # prefill before the policy acts, outside the training ratio
        self.head_start_updates = 0
        self.episodes = 0
        # Measured costs of this process's work (for the progress bar's ETA). The first
        # updates of a process are not timed: they carry one-time warm-up (kernel
        # compilation, allocator growth) and made the first ETA ~10x too long.
        self.env_seconds, self.env_steps_timed = 0.0, 0
        self.update_seconds, self.updates_timed = 0.0, 0
        self._warmup_updates = WARMUP_UPDATES
        # On CPU, drop to one thread while another process shares the cores (see
        # ThreadGovernor: two spinning OpenMP threads then run an update ~10x slower).
        self.governor = (ThreadGovernor(cfg.threads)
                         if cfg.adapt_threads and self.device.type == "cpu" else None)
        self.best_success = -1.0
        self.history: list[dict[str, float]] = []
        self.started = time.time()
        self._last_eval = -1  # index of the last eval_every period evaluated
        self._last_ckpt = 0   # index of the last checkpoint_every period saved
        if resume:
            self._resume()
            # what the run continues with (a new total_steps=...) is what a later --resume
            # or a reader of the folder must see, not the first session's config
            self._write_config()
        else:
            if len(self.replay):
                raise FileExistsError(f"{self.run.replay_dir} already holds a replay: resume "
                                      f"with `microdreamer train --resume {self.run.path}` or "
                                      "choose another run name")
            self._write_config()
            if cfg.seed_replay:
                n = self.replay.seed_from(cfg.seed_replay)
                print(f"seeded the replay with {n} steps from {cfg.seed_replay}")
            if cfg.init_checkpoint:
                self._load_weights(Path(cfg.init_checkpoint))
        self.run.record_machine(env_step=self.env_steps, device=str(self.device),
                                threads=cfg.threads)
        self.logger = self.run.logger()

    def _write_config(self) -> None:
        self.run.write_config({"train": dataclasses.asdict(self.cfg),
                               "agent": self.agent_cfg.to_dict()})

    # ------------------------------------------------------------------ state
    def checkpoint_state(self) -> dict[str, Any]:
        """Everything needed to continue: agent (with optimiser), counters."""
        return {"agent": self.agent.state_dict(), "env_steps": self.env_steps,
                "updates": self.updates, "head_start_updates": self.head_start_updates,
                "episodes": self.episodes, "replay_added": self.replay.num_steps_added,
                "best_success": self.best_success}

    def save(self, score: float | None = None) -> Path:
        """Write a checkpoint (atomic; keeps the last 3 and the best by eval success)."""
        return self.ckpts.save(self.checkpoint_state(), step=self.env_steps, score=score)

    def _load_weights(self, path: Path) -> None:
        from .runs import load_checkpoint

        state = load_checkpoint(path, required=["agent"])
        try:
            self.agent.load_state_dict(state["agent"])
        except (ValueError, RuntimeError, KeyError) as err:
            raise CheckpointError(f"{path}: does not fit this agent ({err}); same preset, "
                                  "observation and action spaces are needed") from None

    def _resume(self) -> None:
        latest = self.ckpts.latest()
        if latest is not None:
            self._load_weights(latest)
            from .runs import load_checkpoint

            state = load_checkpoint(latest)
            self.updates = int(state["updates"])
            self.head_start_updates = int(state.get("head_start_updates", 0))
            self.episodes = int(state["episodes"])
            self.best_success = float(state["best_success"])
        # Every stepped record is in the replay, checkpointed or not.
        self.env_steps = self.replay.num_steps_added
        self.act_space.seed(self.cfg.seed + self.env_steps)  # a resumed prefill goes on afresh
        print(f"resumed {self.run.path}: {self.env_steps} env steps, {self.updates} updates, "
              f"replay {len(self.replay)} steps, checkpoint {latest}")

    # ------------------------------------------------------------------ training
    def train_step(self) -> dict[str, float]:
        """One gradient update on a replay batch; stops the run on non-finite losses."""
        head_start = self.head_start_left() > 0
        t0 = time.perf_counter()
        batch = self.replay.sample(self.batch_size, self.batch_length)
        try:
            metrics = self.agent.train(batch)
        except RuntimeError as err:
            if "finite" in str(err):
                raise RuntimeError(f"{err}\nTraining stopped; the last good checkpoint is "
                                   f"{self.ckpts.latest()}") from None
            raise
        self.updates += 1
        if head_start:  # cheaper (no imagination): not timed, so the ETA keeps full updates
            self.head_start_updates += 1
        elif self._warmup_updates:
            self._warmup_updates -= 1
        else:
            seconds = time.perf_counter() - t0
            self.update_seconds += seconds
            self.updates_timed += 1
            if self.governor is not None:
                self.governor.observe(seconds)
        return metrics

    def updates_due(self, new_env_steps: int) -> float:
        """Updates owed for ``new_env_steps`` at the configured ratio."""
        return new_env_steps * self.cfg.train_ratio / (self.batch_size * self.batch_length)

    def head_start_left(self) -> int:
        """World-model-only updates still to run before the actor and critic train
        (``agent.wm_head_start``; none for an ``init_checkpoint`` agent past them)."""
        return max(self.agent_cfg.wm_head_start - self.agent.step, 0)

    @property
    def ratio_updates(self) -> int:
        """Updates the training ratio counts: all but the world model's head start, which
        the loops run before the policy acts."""
        return self.updates - self.head_start_updates

    def updates_left(self) -> float:
        """Updates still to run: those the ratio owes until ``total_steps``, and the head
        start's."""
        planned = self.updates_due(max(self.cfg.total_steps - self.cfg.prefill, 0))
        return max(planned - self.ratio_updates, 0.0) + self.head_start_left()

    def maybe_evaluate(self, force: bool = False) -> dict[str, float] | None:
        """Evaluate (and checkpoint) every ``eval_every`` env steps."""
        cfg = self.cfg
        due = self.env_steps // cfg.eval_every > self._last_eval
        if not (due or force) or self.env_steps < cfg.prefill:
            return None
        self._last_eval = self.env_steps // cfg.eval_every
        gif = self.run.gifs_dir / f"eval_{self.env_steps:08d}.gif"
        result = evaluate(self.agent, cfg, cfg.eval_episodes, seed=EVAL_SEED + self.env_steps,
                          gif_path=gif)
        result["updates"] = self.updates
        result["train_ratio_achieved"] = self.achieved_ratio()
        result["wall_s"] = time.time() - self.started
        self.logger.log(self.env_steps, result)
        self.history.append({"step": self.env_steps, **result})
        success = result["eval/success_rate"]
        self.best_success = max(self.best_success, success)
        self.save(score=success)
        plot_curves(self.run.metrics_path, self.run.plots_dir / "curves.png")
        return result

    def maybe_checkpoint(self) -> None:
        """Save a checkpoint once per ``checkpoint_every`` env steps."""
        period = self.env_steps // self.cfg.checkpoint_every
        if period > self._last_ckpt:
            self._last_ckpt = period
            self.save()

    def achieved_ratio(self) -> float:
        """Replayed steps trained per env step since training began (after prefill), of
        the ``ratio_updates``."""
        trained = self.ratio_updates * self.batch_size * self.batch_length
        return trained / max(self.env_steps - self.cfg.prefill, 1)

    def reached_target(self) -> bool:
        """True once an evaluation reached ``target_success``."""
        t = self.cfg.target_success
        return t is not None and bool(self.history) and \
            self.history[-1]["eval/success_rate"] >= t

    def out_of_time(self) -> bool:
        """True once this run (this process, from the trainer's start) has used
        ``max_minutes`` of wall time: the budget a bench session or a shared machine
        allows. The final evaluation and checkpoint still run after it."""
        limit = self.cfg.max_minutes
        return limit is not None and time.time() - self.started >= 60.0 * limit

    def should_stop(self) -> bool:
        """The loops' stop rule besides ``total_steps``: the target reached or time out."""
        return self.reached_target() or self.out_of_time()

    def policy_fn(self, agent: Agent) -> Any:
        """The acting function of the collector: random during prefill, then ``agent``."""

        random_actions = RandomActions(self.act_space, self.cfg.prefill_hold)

        def act(obs: dict[str, np.ndarray], state: Any, is_first: np.ndarray):
            if self.env_steps <= self.cfg.prefill and not self.cfg.init_checkpoint:
                return random_actions(is_first), state
            return agent.policy(obs, state, is_first)

        return act

    def log_progress(self, metrics: dict[str, float], rate: float,
                     progress: Any | None) -> None:
        """Log training metrics, episode statistics and rates every ``log_every`` steps.

        ``progress`` is a callable ``(trainer, record, rate)`` or an object with that as its
        ``log`` method (and ``tick(trainer)``, called often: see
        :class:`microdreamer.progress.TrainProgress`)."""
        record = {f"train/{k}": v for k, v in metrics.items()}
        record.update(self.collector.episode_stats())
        record.update({"updates": self.updates, "steps_per_s": rate,
                       "train_ratio_achieved": self.achieved_ratio(),
                       "episodes": self.episodes})
        if self.updates_timed:
            record["s_per_update"] = self.update_seconds / self.updates_timed
        if self.governor is not None:
            record["threads"] = self.governor.threads
        self.logger.log(self.env_steps, record)
        if progress is not None:
            getattr(progress, "log", progress)(self, record, rate)

    def start_rate_clock(self) -> None:
        """Start the env-step rate of the log lines (and their every-``log_every`` count) here."""
        self._rate_from = (time.time(), self.env_steps)
        self._last_log = self.env_steps

    def periodic(self, metrics: dict[str, float], progress: Any | None = None,
                 eval_lock: Any | None = None) -> dict[str, float] | None:
        """The training loops' periodic work, in order: a checkpoint when due, an evaluation
        when due (holding ``eval_lock`` if given), the log line every ``log_every`` env steps
        (with ``metrics``, the last update's, and the evaluation just made); returns the
        evaluation's result."""
        self.maybe_checkpoint()
        with eval_lock if eval_lock is not None else contextlib.nullcontext():
            result = self.maybe_evaluate()
        if self.env_steps - self._last_log >= self.cfg.log_every:
            self._last_log = self.env_steps
            t0, steps0 = self._rate_from
            rate = (self.env_steps - steps0) / max(time.time() - t0, 1e-9)
            self.log_progress(metrics, rate, progress)
        return result

    def finish(self) -> dict[str, Any]:
        """Final evaluation (unless one just ran), checkpoint, summary."""
        if not self.history or self.history[-1]["step"] != self.env_steps:
            self.maybe_evaluate(force=True)
        final = self.history[-1] if self.history else None
        self.save(score=final["eval/success_rate"] if final else None)
        self.replay.flush()
        return self.summary()

    def run_head_start(self, progress: Any | None = None) -> dict[str, float] | None:
        """The world model's head start, all at once on the replay (the prefill) before the
        policy acts: the actor then starts on a model that knows where the robot is, instead
        of committing to one action in the position-blind model of the first few hundred
        updates (README, "Learning"). Returns the last update's metrics (None if no head
        start is left). The parallel and Ray loops get the same from their ratio control:
        the head start is not in the achieved ratio, so the actors wait meanwhile."""
        left = self.head_start_left()
        if not left:
            return None
        print(f"world-model head start: {left} updates on {len(self.replay)} replayed steps "
              "before the policy acts")
        tick = getattr(progress, "tick", None)
        metrics = None
        for _ in range(left):
            metrics = self.train_step()
            if tick is not None:
                tick(self)
        return metrics

    def run_loop(self, progress: Any | None = None) -> dict[str, Any]:
        """The synchronous loop: step all envs, add to replay, train at the fixed ratio."""
        cfg = self.cfg
        self.collector = Collector(self, self.policy_fn(self.agent))
        owed = 0.0
        metrics: dict[str, float] = {}
        self.start_rate_clock()
        tick = getattr(progress, "tick", None)
        while self.env_steps < cfg.total_steps and not self.should_stop():
            n = self.collector.step()
            if tick is not None:
                tick(self)
            if self.env_steps >= cfg.prefill and self.replay.holds_window(self.batch_length):
                metrics = self.run_head_start(progress) or metrics
                owed += self.updates_due(n)
                while owed >= 1.0:
                    metrics = self.train_step()
                    owed -= 1.0
            self.periodic(metrics, progress)
        self.collector.close()
        return self.finish()

    def _zero_actions(self, n: int) -> np.ndarray:
        if isinstance(self.act_space, gym.spaces.Discrete):
            return np.zeros(n, np.int64)
        return np.zeros((n, *self.act_space.shape), np.float32)

    def summary(self) -> dict[str, Any]:
        """Steps, updates, achieved ratio, the eval history and steps to 90% success."""
        steps_to_90 = next((h["step"] for h in self.history
                            if h["eval/success_rate"] >= 0.9), None)
        out = {"run_dir": str(self.run.path), "env_steps": self.env_steps,
               "updates": self.updates, "episodes": self.episodes,
               "train_ratio_achieved": self.achieved_ratio(), "steps_to_90": steps_to_90,
               "final_success": self.history[-1]["eval/success_rate"] if self.history else None,
               "best_success": self.best_success, "history": self.history,
               # the final evaluation can run past max_minutes: a run that took every
               # step stopped by steps, whatever the clock says after it
               "stopped": "target" if self.reached_target() else
               "steps" if self.env_steps >= self.cfg.total_steps else "time"}
        return out

    def close(self) -> None:
        """Flush and release the replay and the logger."""
        self.replay.close()
        self.logger.close()


class RandomActions:
    """The prefill's random policy: uniform actions of ``act_space`` (seeded by the caller),
    each held for a number of steps drawn geometric with mean ``hold`` and redrawn when an
    episode starts; ``hold=1`` is a fresh action every step (the reference's prefill).

    Held actions are temporally extended exploration (Dabney et al., "Temporally-Extended
    epsilon-Greedy Exploration", ICLR 2021): a swarm under i.i.d. pushes random-walks near
    its start (on Vascular-v0 the 4,000 prefill steps lie 0.05 of the map from their mean,
    never at the target), while pushes held ~16 steps carry it 3x as far, so the world
    model sees more of the chip before the policy acts. Measured on six tasks it did not
    learn them faster than fresh actions (README, "Learning"): an option, not the default.
    """

    def __init__(self, act_space: gym.Space, hold: float = 1.0) -> None:
        if not hold >= 1:
            raise ValueError(f"prefill_hold={hold!r} must be >= 1 (1: a fresh action every "
                             "step)")
        self.act_space, self.hold = act_space, float(hold)
        self.actions: np.ndarray | None = None
        self.left = np.zeros(0, np.int64)
        self.rng: np.random.Generator | None = None

    def __call__(self, is_first: np.ndarray) -> np.ndarray:
        n = len(is_first)
        if self.hold == 1:
            return np.stack([self.act_space.sample() for _ in range(n)])
        if self.actions is None or len(self.actions) != n:
            # the durations' own stream, seeded from the action space's (hold=1 leaves
            # that untouched, so the reference prefill draws exactly as before)
            self.rng = np.random.default_rng(int(self.act_space.np_random.integers(2**32)))
            self.actions = np.stack([self.act_space.sample() for _ in range(n)])
            self.left = self.rng.geometric(1 / self.hold, size=n)
        for i in range(n):
            if self.left[i] <= 0 or is_first[i]:
                self.actions[i] = self.act_space.sample()
                self.left[i] = self.rng.geometric(1 / self.hold)
        self.left -= 1
        return self.actions.copy()


class Collector:
    """Steps the vector env with an acting function and records every step in the replay.

    The acting function ``act(obs, state, is_first) -> (actions, state)`` is the agent's
    policy (or random during prefill). One collector per thread.
    """

    def __init__(self, trainer: Trainer, act: Any) -> None:
        cfg = trainer.cfg
        self.trainer, self.act = trainer, act
        self.venv = make_vector_env(cfg)
        n = self.n = cfg.num_envs
        self.obs, _ = self.venv.reset(seed=cfg.seed + trainer.env_steps)
        self.is_first = np.ones(n, bool)
        self.is_terminal = np.zeros(n, bool)
        self.done = np.zeros(n, bool)
        self.reward = np.zeros(n, np.float32)
        self.last_action = trainer._zero_actions(n)
        self.state = None
        self.ep_return = np.zeros(n)
        self.returns: list[float] = []
        self.successes: list[bool] = []

    def step(self) -> int:
        """Record the current obs of every env, act, step; return the env steps added."""
        t, n = self.trainer, self.n
        start = time.perf_counter()
        t.replay.add_batch({**self.obs, "action": self.last_action, "reward": self.reward,
                            "is_first": self.is_first, "is_terminal": self.is_terminal})
        t.env_steps += n
        action, self.state = self.act(self.obs, self.state, self.is_first)
        prev_done = self.done
        self.obs, reward, term, trunc, info = self.venv.step(action)
        self.reward = reward.astype(np.float32)
        # Envs that were done were reset by this step (next-step autoreset): their
        # observation opens an episode and the action given to them was ignored.
        self.is_first = prev_done
        self.is_terminal = term & ~self.is_first
        self.done = (term | trunc) & ~self.is_first
        self.last_action = np.where(_expand(self.is_first, action), t._zero_actions(n), action)
        self.ep_return += np.where(self.is_first, 0.0, self.reward)
        success = info.get("is_success", np.zeros(n, bool))
        for i in np.flatnonzero(self.done):
            t.episodes += 1
            self.returns.append(float(self.ep_return[i]))
            self.successes.append(bool(success[i]))
        self.ep_return[self.is_first | self.done] = 0.0
        t.env_seconds += time.perf_counter() - start
        t.env_steps_timed += n
        return n

    def episode_stats(self, window: int = 20) -> dict[str, float]:
        """Mean return and success of the last ``window`` training episodes."""
        if not self.returns:
            return {}
        return {"train/return": float(np.mean(self.returns[-window:])),
                "train/success_rate": float(np.mean(self.successes[-window:]))}

    def close(self) -> None:
        """Close the vector env."""
        self.venv.close()


def _expand(mask: np.ndarray, like: np.ndarray) -> np.ndarray:
    return mask.reshape(mask.shape + (1,) * (like.ndim - 1))


def train(cfg: TrainConfig, resume: bool = False, progress: Any | None = None) -> dict[str, Any]:
    """Train (synchronously, with the parallel actor/learner or with Ray env actors) and
    return the summary."""
    if cfg.mode == "ray":
        from .distributed import check_ray

        check_ray(cfg)  # before the run folder is made
    trainer = Trainer(cfg, resume=resume)
    try:
        if cfg.mode == "parallel":
            from .parallel import run_parallel

            return run_parallel(trainer, progress=progress)
        if cfg.mode == "ray":
            from .distributed import run_ray

            return run_ray(trainer, progress=progress)
        if cfg.mode != "sync":
            raise ValueError(f"train mode '{cfg.mode}' unknown; use {', '.join(TRAIN_MODES)}")
        return trainer.run_loop(progress=progress)
    finally:
        trainer.close()
