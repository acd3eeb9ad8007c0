"""Training-system behaviour: ratio accounting, resume after kill -9, adaptive bounds."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import microdreamer  # noqa: F401 - registers the environments
from microdreamer.cli import CONFIGS, load_config
from microdreamer.parallel import AdaptiveRatio
from microdreamer.replay import Replay
from microdreamer.runs import load_checkpoint
from microdreamer.train import (
    ConfigError,
    RandomActions,
    TrainConfig,
    Trainer,
    agent_config,
    check_config,
    train,
)

# A micro agent: the loop logic under test does not depend on the model's size.
MICRO = dict(deter=32, hidden=32, stoch=4, classes=4, blocks=1, units=32, cnn_depth=4,
             mlp_layers=1)
ENV_KW = {"layout_kwargs": {"cells": 2}, "max_steps": 30}


def micro_cfg(tmp_path: Path, **kw) -> TrainConfig:
    base = dict(env_kwargs=ENV_KW, agent=MICRO, num_envs=2, total_steps=240, prefill=80,
                batch_size=2, batch_length=8, train_ratio=4.0, eval_every=10_000,
                eval_episodes=1, log_every=40, checkpoint_every=80, threads=1,
                run_dir=str(tmp_path / "run"))
    base.update(kw)
    return TrainConfig(**base)


def test_sync_ratio_matches_config(tmp_path):
    cfg = micro_cfg(tmp_path)
    summary = train(cfg)
    trained_steps = summary["updates"] * cfg.batch_size * cfg.batch_length
    # Updates start after prefill: ratio over the post-prefill steps is the configured one.
    assert trained_steps / (cfg.total_steps - cfg.prefill) == pytest.approx(cfg.train_ratio,
                                                                            abs=0.3)
    run = Path(cfg.run_dir)
    assert (run / "config.yaml").is_file() and (run / "metrics.jsonl").is_file()
    assert list((run / "checkpoints").glob("ckpt-*.pt"))
    assert list((run / "gifs").glob("*.gif")) and (run / "plots" / "curves.png").is_file()
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert any("eval/success_rate" in r for r in lines)
    assert any("train_ratio_achieved" in r for r in lines)


def test_the_log_line_shows_the_evaluation_made_at_its_step(tmp_path):
    cfg = micro_cfg(tmp_path, eval_every=40, log_every=40)
    shown = []  # (the log line's env step, the step of the evaluation it reports)

    def progress(trainer, record, rate):
        shown.append((trainer.env_steps, trainer.history[-1]["step"] if trainer.history
                      else None))

    train(cfg, progress=progress)
    after_prefill = [(step, evaluated) for step, evaluated in shown if step >= cfg.prefill]
    assert [step for step, _ in after_prefill] == list(range(cfg.prefill, cfg.total_steps + 1, 40))
    assert all(evaluated == step for step, evaluated in after_prefill), shown


def test_the_same_seed_trains_the_same_run_on_one_thread(tmp_path):
    batches, losses = [], []
    for name in ("a", "b"):
        cfg = micro_cfg(tmp_path, total_steps=160, prefill=80, run_dir=str(tmp_path / name))
        train(cfg)
        with Replay(Path(cfg.run_dir) / "replay", seed=0) as replay:
            batches.append(replay.sample(4, 30))
        lines = (Path(cfg.run_dir) / "metrics.jsonl").read_text().splitlines()
        losses.append([json.loads(x).get("train/loss/total") for x in lines])
    # the random prefill's actions too (they come from the seeded action space)
    assert np.array_equal(batches[0]["action"], batches[1]["action"])
    assert np.array_equal(batches[0]["agent_xy"], batches[1]["agent_xy"])
    assert any(losses[0]) and losses[0] == losses[1]


def test_held_prefill_actions_last_their_mean_and_end_with_the_episode():
    space = gym.spaces.Discrete(8)
    space.seed(3)
    held = RandomActions(space, hold=16)
    starts = np.zeros(4, bool)
    actions = np.stack([held(starts) for _ in range(4000)])  # (steps, envs)
    changes = (np.diff(actions, axis=0) != 0).sum()
    # a fresh draw repeats the old action 1 in 8 times: runs of ~16 / (7/8) ~ 18 steps
    assert 14 < 4 * 3999 / max(changes, 1) < 24
    assert set(np.unique(actions)) == set(range(8))  # uniform over the actions
    # an episode's first step draws afresh (a new action in 7 of 8 envs on average)
    before = held(starts)
    after = held(np.ones(4, bool))
    assert np.array_equal(after, held.actions) and (after != before).sum() >= 1
    # hold=1: a fresh action every step, drawn exactly as the reference prefill draws them
    a, b = gym.spaces.Discrete(8), gym.spaces.Discrete(8)
    a.seed(5)
    b.seed(5)
    fresh = RandomActions(a, hold=1)
    assert all(np.array_equal(fresh(starts), np.stack([b.sample() for _ in range(4)]))
               for _ in range(50))
    with pytest.raises(ValueError, match="prefill_hold=0.5 must be >= 1"):
        RandomActions(space, hold=0.5)


def test_training_waits_for_a_whole_window_in_one_env(tmp_path):
    # 8 envs reach a 4-step prefill together: 32 steps in the replay, 4 per env, no 8-step
    # window to sample (this used to stop the run with a ReplayError traceback)
    summary = train(micro_cfg(tmp_path, num_envs=8, prefill=4, total_steps=120))
    assert summary["env_steps"] == 120 and summary["updates"] > 0


def test_replay_records_episode_boundaries(tmp_path):
    cfg = micro_cfg(tmp_path, total_steps=120, train_ratio=0.5)
    train(cfg)
    with Replay(Path(cfg.run_dir) / "replay") as replay:
        batch = replay.sample(4, 30)
    first, term = batch["is_first"], batch["is_terminal"]
    # The step after a terminal one opens an episode; no action is stored with is_first.
    after_term = np.roll(term, 1, axis=1)[:, 1:]
    assert np.all(first[:, 1:][after_term])
    assert np.all(batch["action"][first] == 0) and np.all(batch["reward"][first] == 0)


CRASH_SCRIPT = """
import sys
from microdreamer.train import TrainConfig, train
cfg = TrainConfig(**{cfg!r})
train(cfg)
"""


def test_resume_after_kill(tmp_path):
    cfg = micro_cfg(tmp_path, total_steps=100_000, train_ratio=1.0)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-c", CRASH_SCRIPT.format(cfg=cfg.__dict__)],
                            env=env)
    ckpts = Path(cfg.run_dir) / "checkpoints"
    deadline = time.time() + 120
    while time.time() < deadline and len(list(ckpts.glob("ckpt-*.pt"))) < 2:
        time.sleep(0.2)
    time.sleep(0.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert list(ckpts.glob("ckpt-*.pt")), "the run wrote no checkpoint before the kill"
    with Replay(Path(cfg.run_dir) / "replay") as replay:
        stepped = replay.num_steps_added
    cfg2 = micro_cfg(tmp_path, total_steps=stepped + 40, train_ratio=1.0)
    trainer = Trainer(cfg2, resume=True)
    try:
        assert trainer.env_steps == stepped and len(trainer.replay) == stepped
        assert trainer.updates > 0
        summary = trainer.run_loop()
        assert summary["env_steps"] >= stepped + 40
    finally:
        trainer.close()


def test_fresh_run_refuses_existing_replay(tmp_path):
    cfg = micro_cfg(tmp_path, total_steps=90)
    train(cfg)
    with pytest.raises(FileExistsError, match="resume"):
        Trainer(cfg)


def test_adaptive_ratio_rule():
    ctl = AdaptiveRatio(10, 100)
    assert ctl.update(0.0) == 100
    assert ctl.update(0.5) == pytest.approx(55)
    assert ctl.update(0.2) == 100  # success fell: train hard
    assert ctl.update(1.0) == pytest.approx(10)
    with pytest.raises(ValueError):
        AdaptiveRatio(0, 10)


@pytest.mark.parametrize("delay", [0.0, 0.03])
def test_parallel_ratio_stays_in_bounds(tmp_path, delay):
    cfg = micro_cfg(tmp_path, mode="parallel", total_steps=200, prefill=60, min_ratio=2.0,
                    max_ratio=6.0, env_delay_s=delay)
    summary = train(cfg)
    trained = summary["updates"] * cfg.batch_size * cfg.batch_length
    ratio = trained / (summary["env_steps"] - cfg.prefill)
    # The actor waits below min_ratio; the learner pauses above the target (<= max_ratio).
    assert cfg.min_ratio * 0.7 <= ratio <= cfg.max_ratio * 1.2, summary


@pytest.mark.parametrize("mode", ["sync", "parallel"])
def test_the_world_model_head_start_runs_on_the_prefill_outside_the_ratio(tmp_path, mode):
    head_start = 20
    cfg = micro_cfg(tmp_path, mode=mode, agent={**MICRO, "wm_head_start": head_start},
                    min_ratio=2.0, max_ratio=6.0)
    seen = []  # (env steps, head-start updates so far), at every tick of the loop

    class Watch:
        def tick(self, trainer):
            seen.append((trainer.env_steps, trainer.head_start_updates))

        def log(self, trainer, record, rate):
            pass

    summary = train(cfg, progress=Watch())
    state = load_checkpoint(sorted((Path(cfg.run_dir) / "checkpoints").glob("ckpt-*.pt"))[-1])
    assert state["head_start_updates"] == head_start
    # the policy does not act while the head start runs: no env step past the prefill
    # (but the one step in flight when it began)
    during = [steps for steps, done in seen if done < head_start and done > 0]
    assert during and max(during) <= cfg.prefill + cfg.num_envs, seen
    # and the ratio counts the updates after it only
    trained = (summary["updates"] - head_start) * cfg.batch_size * cfg.batch_length
    assert summary["train_ratio_achieved"] == pytest.approx(
        trained / (summary["env_steps"] - cfg.prefill))
    if mode == "sync":
        assert summary["train_ratio_achieved"] == pytest.approx(cfg.train_ratio, abs=0.3)


def test_a_head_start_of_prefill_is_the_updates_the_ratio_owes_the_prefill(tmp_path):
    cfg = micro_cfg(tmp_path, agent={**MICRO, "wm_head_start": "prefill"}, prefill=80,
                    train_ratio=4.0, batch_size=2, batch_length=8)
    assert agent_config(cfg).wm_head_start == 20  # 80 steps * 4 / (2 * 8)
    assert check_config(cfg).wm_head_start == 20
    # the default run: 4,000 prefill steps at ratio 64 on 16 x 16 batches
    default = TrainConfig(**load_config("default", {}))
    assert agent_config(default).wm_head_start == 1000


@pytest.mark.parametrize("name", sorted(p.stem for p in CONFIGS.glob("*.yaml")))
def test_every_shipped_config_builds_its_run_and_agent_config(name):
    # a typo in a preset (an unknown field or agent setting) fails here, not an hour into
    # a benchmark; the environment id must be registered too
    cfg = TrainConfig(**load_config(name, {}))
    agent_config(cfg)
    assert cfg.env in gym.registry


def test_thread_governor_drops_to_one_thread_while_cores_are_shared():
    """Slow updates at full threads (another process holds a core) switch to one thread;
    the periodic probe returns to full threads once they are faster again."""
    import torch

    from microdreamer.agent.runtime import ThreadGovernor

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        gov = ThreadGovernor(2, probe_every=6, first_probe=100)
        for s in (0.5, 0.55, 0.6, 1.6, 0.5):  # one hiccup is not sharing
            gov.observe(s)
        assert gov.threads == 2
        gov.observe(5.0)
        gov.observe(5.5)  # two slow updates in a row: shared cores
        assert gov.threads == 1 and torch.get_num_threads() == 1
        for _ in range(6):
            gov.observe(0.9)
        assert gov.threads == 2  # the probe
        gov.observe(5.0)  # still shared: back to one thread
        assert gov.threads == 1
        for _ in range(6):
            gov.observe(0.9)
        gov.observe(0.5)  # the cores are free again: full threads stay
        assert gov.threads == 2 and torch.get_num_threads() == 2
        for s in (0.55, 0.5, 0.6, 0.5, 0.5, 0.5):
            gov.observe(s)
        assert gov.threads == 1  # the probe of one thread ...
        gov.observe(0.9)  # ... is slower: back to full threads
        assert gov.threads == 2 and gov.switches == 6
        for _ in range(6):
            gov.observe(0.5)
        assert gov.threads == 1  # the next probe ...
        gov.observe(0.48)  # ... within noise of full threads: not kept
        assert gov.threads == 2 and gov.switches == 8
    finally:
        torch.set_num_threads(before)


def test_thread_governor_finds_shared_cores_at_the_start():
    """A run that starts beside a busy process (every full-thread update slow) moves to one
    thread at its first probe."""
    import torch

    from microdreamer.agent.runtime import ThreadGovernor

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        gov = ThreadGovernor(2, first_probe=3)
        for _ in range(3):
            gov.observe(5.0)
        assert gov.threads == 1
        gov.observe(0.9)  # the probe wins
        for _ in range(10):
            gov.observe(0.9)
        assert gov.threads == 1 and torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_thread_governor_with_one_thread_does_nothing():
    from microdreamer.agent.runtime import ThreadGovernor

    gov = ThreadGovernor(1)
    for s in (0.5, 5.0, 5.0, 5.0):
        gov.observe(s)
    assert gov.threads == 1 and gov.switches == 0


def test_adapt_threads_must_be_a_bool():
    from microdreamer.train import ConfigError, TrainConfig

    assert TrainConfig(adapt_threads=False).adapt_threads is False
    with pytest.raises(ConfigError, match="adapt_threads='yes' is not true or false"):
        TrainConfig(adapt_threads="yes")


@pytest.mark.parametrize("mode", ["sync", "parallel"])
def test_max_minutes_stops_the_run_and_says_so(tmp_path, mode):
    # 200,000 steps would take minutes; 0.05 min (3 s) ends it after the prefill's first
    # updates, with the final evaluation and checkpoint as after a full run.
    cfg = micro_cfg(tmp_path, mode=mode, total_steps=200_000, max_minutes=0.05)
    started = time.time()
    summary = train(cfg)
    assert summary["stopped"] == "time" and summary["env_steps"] < cfg.total_steps
    assert time.time() - started < 60
    assert summary["history"] and list((Path(cfg.run_dir) / "checkpoints").glob("*.pt"))
    assert train(micro_cfg(tmp_path / "full"))["stopped"] == "steps"


@pytest.mark.parametrize("bad", [0, -1, "soon"])
def test_max_minutes_must_be_positive(bad):
    with pytest.raises(ConfigError, match="max_minutes"):
        TrainConfig(max_minutes=bad)
    assert TrainConfig(max_minutes="30").max_minutes == 30.0
