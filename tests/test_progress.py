"""The live progress bar's ETA and text (microdreamer.progress)."""

from __future__ import annotations

import io
from types import SimpleNamespace

import pytest
from rich.console import Console

from microdreamer.progress import EpisodeProgress, StepProgress, TrainProgress


def _trainer(env_steps=0, updates=0, mode="sync", history=()):
    cfg = SimpleNamespace(total_steps=10_000, prefill=1_000, mode=mode)
    t = SimpleNamespace(cfg=cfg, env_steps=env_steps, updates=updates, history=list(history),
                        env_seconds=0.0, env_steps_timed=0, update_seconds=0.0,
                        updates_timed=0, episodes=0)
    # ratio 128 at a 16x64 batch: 0.125 updates per env step after the prefill
    t.updates_left = lambda: max((cfg.total_steps - cfg.prefill) * 0.125 - t.updates, 0.0)
    t.achieved_ratio = lambda: 128.0 * t.updates / max(t.env_steps - cfg.prefill, 1) * 8
    return t


def test_eta_counts_the_updates_left_at_their_measured_cost():
    t = _trainer(env_steps=1_000)
    t.env_seconds, t.env_steps_timed = 10.0, 1_000          # 10 ms per env step
    p = TrainProgress(Console(file=io.StringIO()))
    # Prefill done, no update timed yet: no guess from the prefill's speed.
    assert p.eta_s(t) is None
    t.env_steps, t.updates = 2_000, 125
    t.env_seconds, t.env_steps_timed = 20.0, 2_000
    t.update_seconds, t.updates_timed = 125.0, 125           # 1 s per update
    # 8,000 env steps at 10 ms + (9,000 * 0.125 - 125) = 1,000 updates at 1 s.
    assert p.eta_s(t) == pytest.approx(80.0 + 1_000.0)
    t.cfg.mode = "parallel"                                   # actor and learner overlap
    assert p.eta_s(t) == pytest.approx(1_000.0)


def test_bar_text_and_log_line():
    out = io.StringIO()
    console = Console(file=out, force_terminal=False, width=200)
    t = _trainer(env_steps=500)
    with TrainProgress(console, refresh_s=0.0) as p:
        assert "prefill 500/1000" in p.describe(t)
        t.env_steps, t.updates = 3_000, 250
        t.env_seconds, t.env_steps_timed = 30.0, 3_000
        t.update_seconds, t.updates_timed = 250.0, 250
        t.history.append({"eval/success_rate": 0.75})
        text = p.describe(t)
        assert "updates 250" in text and "eval 0.75" in text and "ETA" in text
        p.log(t, {"train/success_rate": 0.5, "train/return": 1.0}, 100.0)
    line = [ln for ln in out.getvalue().splitlines() if ln.startswith("step")][0]
    assert "step     3000/10000" in line and "updates    250" in line
    assert "ETA 15.8 min" in line  # 7,000 steps at 10 ms + 875 updates at 1 s


def test_episode_progress_counts_successes():
    out = io.StringIO()
    with EpisodeProgress(4, console=Console(file=out, force_terminal=True, width=120)) as p:
        for ok in (True, False, True, True):
            p.episode_done(ok)
        assert p.completed == 4
    assert "success 0.75" in out.getvalue()


def test_step_progress_shows_each_step():
    out = io.StringIO()
    with StepProgress(3, "fit", console=Console(file=out, force_terminal=True, width=120)) as p:
        for name in ("resonance", "drive", "noise round 0"):
            p.advance(f"{name}: drive 0.90")
        assert p.completed == 3
    assert "noise round 0: drive 0.90" in out.getvalue() and "3/3" in out.getvalue()
