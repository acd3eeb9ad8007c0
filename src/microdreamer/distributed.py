"""Scale-out on Ray: env actors anywhere on a cluster, one learner, the usual run folder.

``mode=ray`` (:func:`run_ray`, called by :func:`microdreamer.train.train`)
---------------------------------------------------------------------------
* **Env actors.** ``ray_actors`` Ray actors (one CPU each, spread over the cluster's
  nodes), each stepping its own ``num_envs`` envs (so ``ray_actors * num_envs`` envs in
  all) with a CPU copy of the policy. Each runs the very :class:`~microdreamer.train.Collector`
  of the other modes, so its records (obs, action, reward, is_first, is_terminal) and
  episode statistics are exactly theirs; it returns them in chunks of ``chunk_steps``
  vector steps when the learner asks for one.
* **The learner** is the driver process (on the GPU when ``device`` says so). It writes
  every chunk to the run's replay, one replay env slot per actor env (slot
  ``actor * num_envs + i``), so each env's steps form one contiguous stream as in the
  other modes; and it owns the run folder (config, metrics, checkpoints, evals, GIFs,
  summary) exactly as sync and parallel do. Weights go to the actors every
  ``sync_every`` updates: the learner ``ray.put``\\ s a CPU copy of the nets' state dict
  once and hands the reference to each actor with its next chunk request.
* **The ratio** is the parallel mode's (:class:`~microdreamer.parallel.AdaptiveRatio`):
  the learner trains while the achieved ratio is at most the controller's target (in
  ``[min_ratio, max_ratio]``, moved by eval success) and otherwise waits for chunks;
  after prefill it stops handing out chunk requests (the actors wait) while the
  achieved ratio is below ``min_ratio``. When all ``total_steps`` are in, it trains up
  to ``min_ratio`` before finishing, so a finished run's ratio lies in
  ``[min_ratio, max_ratio + B*T / (env_steps - prefill)]`` (one update's worth above).
  During prefill the actors act randomly, as in the other modes.
* **Resume** works as in the other modes: the Trainer reloads the checkpoint and the
  replay, the new session's actors open fresh streams (so does every mode after a
  resume) and start new episodes.
* **Faults.** An actor that dies (its node lost) is replaced, up to ``max_restarts``
  times in all; its env slot's stream goes on with a new episode, and the chunk in
  flight is lost (at most ``chunk_steps`` steps of that actor: the learner writes a
  chunk on arrival). An exception inside an actor (its env failed) stops the run.

``ray_address`` None starts a local Ray (``ray.init(num_cpus=ray_actors)``, shut down at
the end); otherwise the run connects to that cluster (``auto``, ``HOST:6379`` or
``ray://HOST:10001``). Every node needs microdreamer and its dependencies installed,
and the env's files (a mask, a physics YAML) at the same paths; actors start in the
driver's working folder where that folder exists on their node. When Ray is already
initialised in this process (a test, a notebook, a :func:`sweep` task) that connection
is used and left open.

``sweep``
---------
:func:`sweep` runs several training configs as Ray tasks, each a normal
:func:`~microdreamer.train.train` in its own run folder (``summary.json`` written there
as ``microdreamer train`` does), and returns their summaries; ``microdreamer sweep``
is its command line.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import json
import logging
import math
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .agent import Agent, AgentConfig
from .parallel import AdaptiveRatio
from .replay import ReplayError
from .train import (
    Collector,
    ConfigError,
    RandomActions,
    TrainConfig,
    Trainer,
    check_config,
    make_env,
)

RAY_MISSING = "mode=ray needs Ray: pip install 'microdreamer[ray]'"
ACTOR_START_TIMEOUT_S = 600.0  # importing torch on a busy node takes a while


def ray_available() -> bool:
    """Whether Ray can be imported here (without importing it)."""
    try:
        return importlib.util.find_spec("ray") is not None
    except ValueError:  # a half-imported module without a spec
        return False


def check_ray(cfg: TrainConfig) -> None:
    """ConfigError unless ``cfg`` can run here: ``mode=ray`` needs Ray installed."""
    if cfg.mode == "ray" and not ray_available():
        raise ConfigError(RAY_MISSING)


@contextlib.contextmanager
def connected(address: str | None = None, num_cpus: int | None = None) -> Iterator[Any]:
    """The ``ray`` module, connected: the existing connection of this process, else a
    local Ray (``num_cpus`` logical CPUs) when ``address`` is None, else that cluster.
    A connection made here is closed on exit."""
    import ray

    if ray.is_initialized():
        yield ray
        return
    quiet = {"logging_level": logging.WARNING, "log_to_driver": True}
    if address:
        ray.init(address=address, **quiet)
    else:
        ray.init(num_cpus=num_cpus, include_dashboard=False, **quiet)
    try:
        yield ray
    finally:
        ray.shutdown()


def _enter(cwd: str | None) -> None:
    """Work in the driver's folder where it exists on this node (relative paths in a
    config then mean the same files)."""
    if cwd and Path(cwd).is_dir():
        os.chdir(cwd)


# ---------------------------------------------------------------------------- env actors
class _Recorder:
    """Stands in for the Trainer a :class:`Collector` writes to: keeps the records."""

    _zero_actions = Trainer._zero_actions

    def __init__(self, cfg: TrainConfig, act_space: Any, env_steps: int) -> None:
        self.cfg, self.act_space = cfg, act_space
        self.env_steps, self.episodes = env_steps, 0
        self.env_seconds, self.env_steps_timed = 0.0, 0
        self.replay = self
        self.records: list[dict[str, np.ndarray]] = []

    def add_batch(self, steps: dict[str, Any]) -> None:
        self.records.append({k: np.array(v) for k, v in steps.items()})


class _ActingAgent(Agent):
    """An agent that only acts: no optimisers (building them imports torch's compiler
    stack, seconds per actor start on a busy node, for nothing an actor uses)."""

    def _make_optimizers(self) -> None:
        self.opts = {}


class EnvActor:
    """One Ray env actor: ``num_envs`` envs, a CPU copy of the policy, chunked collection.

    ``first_slot`` is its first replay env slot; its envs are seeded ``seed + env_steps +
    slot`` (as the sync mode seeds env ``i`` with ``seed + env_steps + i``).
    """

    def __init__(self, cfg: dict[str, Any], agent_cfg: dict[str, Any], first_slot: int,
                 env_steps: int, cwd: str | None = None) -> None:
        _enter(cwd)
        torch.set_num_threads(1)
        cfg = TrainConfig(**{**cfg, "seed": cfg["seed"] + first_slot})
        # The learner's agent settings, acting on this node's CPU (no autocast, no compile).
        agent_cfg = AgentConfig(**{**agent_cfg, "amp": None, "compile": False})
        probe = make_env(cfg)
        obs_space, self.act_space = probe.observation_space, probe.action_space
        probe.close()
        self.act_space.seed(cfg.seed + env_steps)
        self.agent = _ActingAgent(obs_space, self.act_space, agent_cfg, device="cpu")
        self.recorder = _Recorder(cfg, self.act_space, env_steps)
        self.collector = Collector(self.recorder, self._act)
        self.random_left = 0
        self.random_actions = RandomActions(self.act_space, cfg.prefill_hold)
        self._seen = 0

    def ready(self) -> dict[str, Any]:
        """Where it runs: node address and process id."""
        import ray

        return {"node": ray.util.get_node_ip_address(), "pid": os.getpid()}

    def _act(self, obs: dict[str, np.ndarray], state: Any, is_first: np.ndarray):
        if self.random_left > 0:
            self.random_left -= 1
            return self.random_actions(is_first), state
        return self.agent.policy(obs, state, is_first)

    def collect(self, steps: int, random_steps: int,
                weights: dict[str, torch.Tensor] | None = None) -> dict[str, Any]:
        """Take ``steps`` vector steps (the first ``random_steps`` with random actions,
        the rest with the policy, updated to ``weights`` first when given); return the
        records stacked ``(steps, num_envs, ...)`` and the episodes that ended."""
        if weights is not None:
            self.agent.nets.load_state_dict(weights)
        self.random_left = random_steps
        rec, col = self.recorder, self.collector
        episodes0, seconds0 = rec.episodes, rec.env_seconds
        for _ in range(steps):
            col.step()
        records, rec.records = rec.records, []
        new = slice(self._seen, len(col.returns))
        self._seen = len(col.returns)
        return {"steps": {k: np.stack([r[k] for r in records]) for k in records[0]},
                "returns": col.returns[new], "successes": col.successes[new],
                "episodes": rec.episodes - episodes0, "env_seconds": rec.env_seconds - seconds0}

    def close(self) -> None:
        """Close its envs."""
        self.collector.close()


class _Episodes:
    """The learner's view of training episodes (for ``Trainer.log_progress``)."""

    episode_stats = Collector.episode_stats

    def __init__(self) -> None:
        self.returns: list[float] = []
        self.successes: list[bool] = []

    def close(self) -> None:
        pass


def _policy_weights(agent: Agent) -> dict[str, torch.Tensor]:
    return {k: v.detach().to("cpu", copy=True) for k, v in agent.nets.state_dict().items()}


class _Fleet:
    """The env actors of a run: start, replace when lost, stop."""

    def __init__(self, ray: Any, trainer: Trainer) -> None:
        self.ray, self.trainer = ray, trainer
        cfg = trainer.cfg
        self.remote = ray.remote(num_cpus=1, max_restarts=0)(EnvActor)
        self.cfg = dataclasses.asdict(cfg)
        self.agent_cfg = trainer.agent_cfg.to_dict()
        self.actors: list[Any] = [None] * cfg.ray_actors
        self.nodes: list[str | None] = [None] * cfg.ray_actors
        self.cwd = os.getcwd()
        for a in range(cfg.ray_actors):
            self.actors[a] = self._start(a)

    def _start(self, a: int) -> Any:
        slot = a * self.trainer.cfg.num_envs
        return self.remote.options(scheduling_strategy="SPREAD").remote(
            self.cfg, self.agent_cfg, slot, self.trainer.env_steps, self.cwd)

    def wait_ready(self, which: Any, timeout_s: float) -> None:
        """Wait until actors ``which`` are built; RuntimeError (why) when they are not."""
        ray = self.ray
        refs = {self.actors[a].ready.remote(): a for a in which}
        done, _ = ray.wait(list(refs), num_returns=len(refs), timeout=timeout_s)
        if len(done) < len(refs):
            total = ray.cluster_resources().get("CPU", 0)
            free = ray.available_resources().get("CPU", 0)
            raise RuntimeError(f"{len(done)} of {len(refs)} Ray env actors started within "
                               f"{timeout_s:.0f} s: each takes 1 CPU and the cluster has "
                               f"{total:g} ({free:g} free); lower ray_actors or add nodes")
        for ref in done:
            try:
                self.nodes[refs[ref]] = ray.get(ref)["node"]
            except ray.exceptions.RayError as err:
                raise RuntimeError(f"a Ray env actor failed to start ({_first_line(err)}); "
                                   "every node needs microdreamer installed and the env's "
                                   "files at the same paths") from err

    def replace(self, a: int, timeout_s: float) -> None:
        """Start a new actor for env slot group ``a`` (its old one was lost)."""
        with contextlib.suppress(Exception):
            self.ray.kill(self.actors[a])
        self.actors[a] = self._start(a)
        self.wait_ready([a], timeout_s)

    def close(self) -> None:
        """Close the envs (briefly) and end the actors."""
        ray = self.ray
        refs = [x.close.remote() for x in self.actors if x is not None]
        with contextlib.suppress(Exception):
            ray.wait(refs, num_returns=len(refs), timeout=10)
        for x in self.actors:
            if x is not None:
                with contextlib.suppress(Exception):
                    ray.kill(x)


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    lines = [x for x in text.splitlines() if x.strip()]
    return lines[-1][:300] if lines else type(err).__name__


# ---------------------------------------------------------------------------- learner
def run_ray(trainer: Trainer, progress: Any | None = None, sync_every: int = 10,
            chunk_steps: int = 16, poll_s: float = 0.005, max_restarts: int = 3,
            start_timeout_s: float = ACTOR_START_TIMEOUT_S) -> dict[str, Any]:
    """Train with Ray env actors until ``total_steps``; return the summary (module doc)."""
    cfg = trainer.cfg
    with connected(cfg.ray_address, num_cpus=cfg.ray_actors) as ray:
        fleet = _Fleet(ray, trainer)
        try:
            fleet.wait_ready(range(cfg.ray_actors), start_timeout_s)
            return _learn(ray, trainer, fleet, progress, sync_every, chunk_steps, poll_s,
                          max_restarts, start_timeout_s)
        finally:
            fleet.close()


def _learn(ray: Any, trainer: Trainer, fleet: _Fleet, progress: Any | None, sync_every: int,
           chunk_steps: int, poll_s: float, max_restarts: int,
           start_timeout_s: float) -> dict[str, Any]:
    cfg, replay = trainer.cfg, trainer.replay
    n_actors, n_envs = cfg.ray_actors, cfg.num_envs
    controller = AdaptiveRatio(cfg.min_ratio, cfg.max_ratio)
    trainer.collector = episodes = _Episodes()
    weights = ray.put(_policy_weights(trainer.agent))
    version, sent = 0, [-1] * n_actors     # weights version held by each actor
    in_flight: dict[Any, tuple[int, int]] = {}  # chunk ref -> (actor, env steps)
    idle = set(range(n_actors))
    held_since: dict[int, float] = {}      # actors waiting while the ratio is below min
    pending = 0                            # env steps requested, not yet written
    actor_steps = [0] * n_actors
    restarts = 0
    sampleable = False                     # a replay window of batch_length exists
    waits = {"actor_wait_s": 0.0, "learner_pause_s": 0.0}
    metrics: dict[str, float] = {}
    tick = getattr(progress, "tick", None)
    trainer.start_rate_clock()

    def issue(a: int) -> None:
        nonlocal pending
        left = cfg.total_steps - trainer.env_steps - pending
        steps = min(chunk_steps, math.ceil(left / n_envs))
        if steps <= 0:
            return
        start = trainer.env_steps + pending
        # As Trainer.policy_fn: random while the env-step count is within the prefill.
        random_steps = 0 if cfg.init_checkpoint else \
            min(max((cfg.prefill - start) // n_envs, 0), steps)
        ref = fleet.actors[a].collect.remote(steps, random_steps,
                                             weights if sent[a] < version else None)
        sent[a] = version
        in_flight[ref] = (a, steps * n_envs)
        pending += steps * n_envs
        idle.discard(a)
        if a in held_since:
            waits["actor_wait_s"] += time.perf_counter() - held_since.pop(a)

    def receive(ref: Any) -> None:
        nonlocal pending, restarts
        a, n = in_flight.pop(ref)
        pending -= n
        try:
            chunk = ray.get(ref)
        except ray.exceptions.RayActorError as err:  # the actor (or its node) was lost
            if restarts >= max_restarts:
                raise RuntimeError(f"Ray env actor {a} was lost ({_first_line(err)}) and "
                                   f"{restarts} actors were replaced already") from err
            restarts += 1
            print(f"Ray env actor {a} was lost ({_first_line(err)}); starting a new one")
            fleet.replace(a, start_timeout_s)
            sent[a] = -1
            idle.add(a)
            return
        steps = chunk["steps"]
        length = len(steps["is_first"])
        for t in range(length):
            for e in range(n_envs):
                replay.add({k: v[t, e] for k, v in steps.items()}, env_index=a * n_envs + e)
        trainer.env_steps += length * n_envs
        actor_steps[a] += length * n_envs
        trainer.episodes += chunk["episodes"]
        episodes.returns.extend(chunk["returns"])
        episodes.successes.extend(chunk["successes"])
        # The actors step at the same time: wall time per env step is theirs / n_actors.
        trainer.env_seconds += chunk["env_seconds"] / n_actors
        trainer.env_steps_timed += length * n_envs
        idle.add(a)

    def drain(timeout_s: float) -> None:
        if in_flight:
            ray.wait(list(in_flight), num_returns=len(in_flight), timeout=timeout_s)
            for ref in list(in_flight):
                with contextlib.suppress(Exception):
                    receive(ref)

    while True:
        if tick is not None:
            tick(trainer)
        if in_flight:
            done, _ = ray.wait(list(in_flight), num_returns=len(in_flight), timeout=0)
            for ref in done:
                receive(ref)
        if trainer.should_stop():
            drain(60.0)  # keep the steps already taken
            break
        after_prefill = trainer.env_steps >= cfg.prefill
        trainable = after_prefill and replay.holds_window(trainer.batch_length)
        held = trainable and sampleable and trainer.achieved_ratio() < controller.min_ratio
        now = time.perf_counter()
        for a in sorted(idle):
            if held and trainer.env_steps + pending < cfg.total_steps:
                held_since.setdefault(a, now)
            else:
                issue(a)
        trained = False
        if trainable and trainer.achieved_ratio() <= controller.target:
            try:
                metrics = trainer.train_step()
                trained = sampleable = True
            except ReplayError:
                if sampleable:
                    raise
                # No env stream holds batch_length steps yet: collect more first.
            if trained and trainer.updates % sync_every == 0:
                weights = ray.put(_policy_weights(trainer.agent))
                version += 1
        if trainer.env_steps >= cfg.total_steps and not in_flight and not (
                trained and trainer.achieved_ratio() < controller.min_ratio):
            break
        if not trained:
            t = time.perf_counter()
            if in_flight:
                ray.wait(list(in_flight), num_returns=1, timeout=poll_s)
            else:
                time.sleep(poll_s)
            waits["learner_pause_s"] += time.perf_counter() - t
        result = trainer.periodic({**metrics, **waits, "ratio_target": controller.target},
                                  progress)
        if result is not None:
            controller.update(result["eval/success_rate"])
    now = time.perf_counter()
    for since in held_since.values():
        waits["actor_wait_s"] += now - since
    summary = trainer.finish()
    summary.update(waits)
    summary.update({"ratio_target": controller.target, "ray_actors": n_actors,
                    "ray_nodes": sorted({n for n in fleet.nodes if n}),
                    "actor_env_steps": actor_steps, "actor_restarts": restarts})
    return summary


# ---------------------------------------------------------------------------- sweep
class SweepError(RuntimeError):
    """Some runs of a sweep failed; ``summaries`` holds every run's (``error`` in failed)."""

    def __init__(self, message: str, summaries: list[dict[str, Any]]) -> None:
        super().__init__(message)
        self.summaries = summaries


def _sweep_run(cfg: dict[str, Any], cwd: str | None) -> dict[str, Any]:
    """One sweep task: a normal training run; writes its summary.json as the CLI does."""
    from .train import train

    _enter(cwd)
    summary = train(TrainConfig(**cfg))
    brief = {k: v for k, v in summary.items() if k != "history"}
    (Path(cfg["run_dir"]) / "summary.json").write_text(json.dumps(brief, indent=2))
    return summary


def sweep(configs: list[dict], address: str | None = None,
          gpus_per_run: float | None = None) -> list[dict]:
    """Run training ``configs`` (TrainConfig mappings) as Ray tasks; return their summaries.

    Each is a normal :func:`~microdreamer.train.train` in its own ``run_dir``. Every
    config is checked here first (ConfigError, nothing started or created); the run
    folders must differ and not hold a run yet. A task takes ``threads`` CPUs and
    ``gpus_per_run`` GPUs (None: one when the cluster has GPUs and the config's device
    is not ``cpu``; a run given no GPU trains on the CPU). ``address``: as ``ray_address``
    (None: this process's Ray connection, else a local Ray). All runs go to their end;
    if some failed, :class:`SweepError` lists them (its ``summaries`` holds them all).
    """
    if not ray_available():
        raise ConfigError("sweep needs Ray: pip install 'microdreamer[ray]'")
    if not isinstance(configs, list | tuple) or not configs:
        raise ConfigError("sweep needs a non-empty list of train configs (mappings)")
    cfgs = []
    for i, c in enumerate(configs):
        try:
            cfgs.append(TrainConfig.from_dict(dict(c) if isinstance(c, dict) else c))
        except ConfigError as err:
            where = c.get("run_dir", "") if isinstance(c, dict) else ""
            raise ConfigError(f"sweep config {i}{f' ({where})' if where else ''}: {err}"
                              ) from None
    seen: dict[Path, int] = {}
    for i, cfg in enumerate(cfgs):
        cfg.run_dir = str(Path(cfg.run_dir).resolve())
        folder = Path(cfg.run_dir)
        if folder in seen:
            raise ConfigError(f"sweep configs {seen[folder]} and {i} share run_dir={folder}: "
                              "give each run its own folder")
        seen[folder] = i
        if (folder / "config.yaml").exists():
            raise ConfigError(f"run_dir={folder} already holds a run: give the sweep "
                              "another folder")
        # The driver may lack the GPU the cluster has: check all but the device here.
        probe = dataclasses.replace(cfg, device="auto")
        try:
            check_config(probe)
        except ConfigError as err:
            raise ConfigError(f"sweep config {i} ({folder}): {err}") from None
        cfg.env = probe.env
    with connected(address) as ray:
        cluster = ray.cluster_resources()
        task = ray.remote(max_retries=0)(_sweep_run)  # a rerun would find its folder taken
        refs = []
        for cfg in cfgs:
            gpus = gpus_per_run
            if gpus is None:
                gpus = 1.0 if cluster.get("GPU", 0) > 0 and cfg.device != "cpu" else 0.0
            data = dataclasses.asdict(cfg)
            if not gpus and cfg.device == "auto":
                data["device"] = "cpu"  # Ray hides no GPU from a task that asked for none
            cpus = max(min(cfg.threads, cluster.get("CPU", 1)), 1)
            refs.append(task.options(num_cpus=cpus, num_gpus=gpus).remote(data, os.getcwd()))
        summaries: list[dict[str, Any]] = []
        failed: list[str] = []
        for cfg, ref in zip(cfgs, refs, strict=True):
            try:
                summaries.append(ray.get(ref))
            except ray.exceptions.RayError as err:
                summaries.append({"run_dir": cfg.run_dir, "error": _first_line(err)})
                failed.append(f"{cfg.run_dir}: {_first_line(err)}")
    if failed:
        raise SweepError(f"{len(failed)} of {len(cfgs)} sweep runs failed: "
                         + "; ".join(failed), summaries)
    return summaries
