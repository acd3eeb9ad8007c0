"""Parallel actor and learner with an adaptive training ratio (the paper's parallel script).

The actor thread steps the environments with a recent copy of the policy and writes every
step to the replay; the learner (the calling thread) trains the world model and behaviour
continuously on replay batches. Torch releases the GIL inside its kernels and the bench
(or a camera-rate env) mostly waits, so the two overlap.

Adaptive ratio. The achieved ratio ``r`` (replayed steps trained per env step, as in
:mod:`microdreamer.train`) is measured continuously and logged. It is kept within
``[min_ratio, max_ratio]``:

* the actor waits while ``r < min_ratio`` (the learner has fallen behind);
* the learner pauses while ``r > target``, where the target moves with performance:
  ``target = min_ratio + (max_ratio - min_ratio) * (1 - s)``, with ``s`` the latest eval
  success rate, and ``target = max_ratio`` when success fell since the previous eval.
  So it trains hard while the agent fails or regresses, and lets the bench run (more real
  data per update) as the agent succeeds.

The actor's policy copy is refreshed every ``sync_every`` updates (weights copied under a
lock, no deep copy of the model object).
"""

from __future__ import annotations

import threading
import time
from typing import Any

import torch

from .agent import Agent


class AdaptiveRatio:
    """The target training ratio between bounds, moved by eval success (see module doc)."""

    def __init__(self, min_ratio: float, max_ratio: float) -> None:
        if not 0 < min_ratio <= max_ratio:
            raise ValueError(f"need 0 < min_ratio <= max_ratio, got {min_ratio}, {max_ratio}")
        self.min_ratio, self.max_ratio = float(min_ratio), float(max_ratio)
        self.target = self.max_ratio
        self._last_success: float | None = None

    def update(self, success: float) -> float:
        """New target after an evaluation with success rate ``success``."""
        falling = self._last_success is not None and success < self._last_success
        span = self.max_ratio - self.min_ratio
        self.target = self.max_ratio if falling else self.min_ratio + span * (1 - success)
        self._last_success = success
        return self.target


def run_parallel(trainer: Any, progress: Any | None = None, sync_every: int = 10,
                 poll_s: float = 0.002) -> dict[str, Any]:
    """Run the actor thread and the learner loop until ``total_steps``; return the summary."""
    from .train import Collector

    cfg = trainer.cfg
    controller = AdaptiveRatio(cfg.min_ratio, cfg.max_ratio)
    acting = Agent(trainer.obs_space, trainer.act_space, trainer.agent_cfg,
                   device=trainer.device)
    weights_lock = threading.Lock()

    def publish() -> None:
        with weights_lock, torch.no_grad():
            for dst, src in zip(acting.nets.parameters(), trainer.agent.nets.parameters(),
                                strict=True):
                dst.copy_(src)
            for dst, src in zip(acting.nets.buffers(), trainer.agent.nets.buffers(),
                                strict=True):
                dst.copy_(src)

    base_act = trainer.policy_fn(acting)

    def act(obs, state, is_first):
        with weights_lock:
            return base_act(obs, state, is_first)

    publish()
    trainer.collector = collector = Collector(trainer, act)
    stop = threading.Event()
    errors: list[BaseException] = []
    waits = {"actor_wait_s": 0.0, "learner_pause_s": 0.0}

    def actor_loop() -> None:
        try:
            while not stop.is_set() and trainer.env_steps < cfg.total_steps:
                # Wait while the learner is behind the minimum ratio (after prefill).
                while (trainer.env_steps >= cfg.prefill and not stop.is_set()
                       and trainer.achieved_ratio() < controller.min_ratio):
                    time.sleep(poll_s)
                    waits["actor_wait_s"] += poll_s
                collector.step()
        except BaseException as err:  # surface actor failures in the learner thread
            errors.append(err)
        finally:
            stop.set()

    thread = threading.Thread(target=actor_loop, name="microdreamer-actor", daemon=True)
    trainer.start_rate_clock()
    metrics: dict[str, float] = {}
    tick = getattr(progress, "tick", None)
    thread.start()
    try:
        while not stop.is_set() or trainer.env_steps < cfg.prefill and thread.is_alive():
            if trainer.should_stop():
                break
            if tick is not None:
                tick(trainer)
            ready = trainer.env_steps >= cfg.prefill and \
                trainer.replay.holds_window(trainer.batch_length)
            if not ready or trainer.achieved_ratio() > controller.target:
                time.sleep(poll_s)
                waits["learner_pause_s"] += poll_s
            else:
                metrics = trainer.train_step()
                if trainer.updates % sync_every == 0:
                    publish()
            result = trainer.periodic({**metrics, **waits, "ratio_target": controller.target},
                                      progress, eval_lock=weights_lock)
            if result is not None:
                controller.update(result["eval/success_rate"])
    finally:
        stop.set()
        thread.join()
        collector.close()
    if errors:
        raise errors[0]
    summary = trainer.finish()
    summary.update(waits)
    summary["ratio_target"] = controller.target
    return summary
