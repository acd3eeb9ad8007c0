"""``bench sweep``: record a calibration sweep log on the bench (or its twin).

A sweep drives random PZTs while the frequency steps through levels that span the bench's
frequency limits, and writes one CSV row per camera frame in the lab's log format
(:data:`LOG_COLUMNS`, the format ``microdreamer calibrate`` reads), plus the env's chip
mask as a PNG in the same pixels as the logged positions, so a lab calibrates its own
bench with::

    microdreamer bench sweep --config my_bench.yaml --minutes 5 -o sweep.csv --chip-out chip.png
    microdreamer calibrate sweep.csv --chip chip.png -o physics.yaml

* :class:`SweepPolicy`: each action is one PZT 1..n (random order, every PZT equally
  often: a shuffled block of all PZTs at a time), held for one env step (``frame_skip``
  frames) as the env does; the frequency steps through ``freqs_hz`` every ``freq_every``
  actions (0: one level per episode); the Vpp is drawn from ``vpps`` per action.
* :class:`FrameRecorder`: the env's per-frame hook (``BenchEnv.frame_hook``); one row per
  frame in which the robot is tracked. A frame without the robot is left out and the
  next tracked frame starts a new episode (``state`` 0), so the calibration never sees
  the jump across the gap.
* :func:`record_sweep`: runs the env for ``minutes`` (``minutes * 60 * fps`` rows at the
  camera rate) or ``episodes``, with the env's own reset routine between episodes, and
  writes the CSV atomically (a temporary file renamed at the end). After an error the
  rows recorded so far are kept (also renamed into place), the error is raised.

The sweep commands arbitrary (PZT, frequency, Vpp) through the env's continuous action
type (one PZT at a time): build the env with :data:`SWEEP_OVERRIDES`. The outputs go off
at the end of every episode, on any error (the session's SafetyGuard) and when the env is
closed: close it in a ``finally``.

Columns: ``state`` counts rows within an episode from 0; ``elapsed_steps`` is the env step
of the episode (1-based) whose command the frame follows; positions, target, bounding
box and ``blue_area`` are in the chip mask's pixels (the camera's region of interest as
the env's layout sees it); ``piezo``/``vpp``/``frequency`` are the drive applied (after
the limits); ``reward`` is the env's step reward on a step's last row (0 on the others)
and ``cumulative_reward`` its running sum in the episode; ``terminated``/``truncated``
mark the episode's last row; ``time_since_start`` is seconds since the sweep began;
``collision_reset_step`` and the ``*_bound`` columns (unused by the calibration) are
False / 0.
"""

from __future__ import annotations

import csv
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from microdreamer.actions import ActionMap

from .session import BenchError

LOG_COLUMNS = ("elapsed_steps", "state", "agent_location_x", "agent_location_y",
               "target_location_x", "target_location_y", "piezo", "vpp", "frequency",
               "reward", "cumulative_reward", "terminated", "truncated",
               "collision_reset_step", "bbox_width", "bbox_height", "x_bound", "y_bound",
               "width_bound", "height_bound", "blue_area", "time_since_start")
# The env settings a sweep needs: any PZT, frequency and Vpp within the limits.
SWEEP_OVERRIDES = {"env.action_type": "continuous"}
DEFAULT_FREQ_LEVELS = 4       # levels over the limits' range (the calibration's 4 bands)
DEFAULT_FREQ_EVERY = 8        # actions per frequency level (one block of the 8 PZTs)
FALLBACK_FPS = 33.0           # frames per second when camera.fps is not set (as the env)
EMPTY_EPISODES_LIMIT = 3      # env episodes in a row without a tracked frame: stop


def frequency_levels(freq_range_hz: Sequence[float], n: int = DEFAULT_FREQ_LEVELS
                     ) -> list[float]:
    """``n`` levels evenly spanning ``freq_range_hz`` (Hz, rounded to 1 kHz, inside it)."""
    lo, hi = (float(v) for v in freq_range_hz)
    if n < 1:
        raise ValueError(f"frequency levels: need at least 1, got {n}")
    if n == 1 or hi <= lo:
        return [round((lo + hi) / 2.0, 3)]
    levels = [min(max(round(f, -3), lo), hi) for f in np.linspace(lo, hi, n)]
    return sorted(set(levels))


class SweepPolicy:
    """The sweep's commands, one (pzt, freq_hz, vpp) per env step.

    Args:
        n_pzt: PZTs wired (commands use 1..n_pzt, never 0).
        freqs_hz: frequency levels (Hz), stepped through in order and cycled.
        vpps: Vpp levels, one drawn at random per action (one level: always it).
        freq_every: actions per frequency level; 0: one level per episode
            (:meth:`new_episode` steps it).
        seed: the random PZT order and Vpp draws.
    """

    def __init__(self, n_pzt: int, freqs_hz: Sequence[float], vpps: Sequence[float],
                 freq_every: int = DEFAULT_FREQ_EVERY, seed: int = 0) -> None:
        self.n_pzt = int(n_pzt)
        self.freqs_hz = [float(f) for f in freqs_hz]
        self.vpps = [float(v) for v in vpps]
        self.freq_every = int(freq_every)
        if self.n_pzt < 1:
            raise ValueError(f"sweep: n_pzt must be >= 1, got {n_pzt}")
        if not self.freqs_hz or not all(math.isfinite(f) and f > 0 for f in self.freqs_hz):
            raise ValueError(f"sweep: frequencies must be > 0 Hz, got {list(freqs_hz)}")
        if not self.vpps or not all(math.isfinite(v) and v > 0 for v in self.vpps):
            raise ValueError(f"sweep: Vpp levels must be > 0, got {list(vpps)}")
        if self.freq_every < 0:
            raise ValueError(f"sweep: freq_every must be >= 0, got {freq_every}")
        self.rng = np.random.default_rng(seed)
        self._block: list[int] = []
        self._level = 0
        self._held = 0            # actions at the current frequency level
        self._episodes = 0

    @property
    def freq_hz(self) -> float:
        """The current frequency level."""
        return self.freqs_hz[self._level]

    def new_episode(self) -> None:
        """An episode starts: with ``freq_every == 0`` the next frequency level."""
        if self.freq_every == 0 and self._episodes:
            self._level = (self._level + 1) % len(self.freqs_hz)
        self._episodes += 1

    def __call__(self) -> tuple[int, float, float]:
        """The next command (pzt 1..n_pzt, frequency Hz, Vpp)."""
        if self.freq_every and self._held >= self.freq_every:
            self._level = (self._level + 1) % len(self.freqs_hz)
            self._held = 0
        if not self._block:
            self._block = [int(p) + 1 for p in self.rng.permutation(self.n_pzt)]
        pzt = self._block.pop()
        vpp = self.vpps[int(self.rng.integers(len(self.vpps)))] if len(self.vpps) > 1 \
            else self.vpps[0]
        self._held += 1
        return pzt, self.freq_hz, vpp


def drive_action(actions: ActionMap, pzt: int, freq_hz: float, vpp: float) -> np.ndarray:
    """The continuous action of ``actions`` that drives ``pzt`` alone at (freq_hz, vpp)."""
    if actions.action_type != "continuous":
        raise ValueError(f"the sweep drives the env through its continuous action type, "
                         f"this env's is '{actions.action_type}': build it with "
                         f"overrides {SWEEP_OVERRIDES}")
    if not 1 <= pzt <= actions.n_pzt:
        raise ValueError(f"PZT {pzt} outside 1..{actions.n_pzt}")
    lo, hi = actions.freq_range_hz
    a = np.full((actions.n_pzt, 2), -1.0)
    a[pzt - 1, 0] = 0.0 if hi <= lo else 2.0 * (freq_hz - lo) / (hi - lo) - 1.0
    a[pzt - 1, 1] = 2.0 * vpp / actions.vpp_range[1] - 1.0
    return a.reshape(-1)


def _fmt(v: float, digits: int) -> float:
    """A float rounded for the log (hides the action round trip's last bits)."""
    return float(round(float(v), digits))


class FrameRecorder:
    """Rows of the lab's log from the env's per-frame hook (``env.frame_hook = rec``).

    Rows wait in :attr:`pending` until the step is over (:meth:`end_step` adds the step's
    reward and flags), then :meth:`take` hands them out.
    """

    def __init__(self, env: Any) -> None:
        self.env = env
        self.scale = float(env.pipeline.mask_per_frame_px)   # mask px per frame px
        self.h, self.w = env.layout.mask.shape
        self.pending: list[dict[str, Any]] = []
        self.state = 0
        self.new_episode = True
        self.cumulative = 0.0
        self.lost = 0           # frames left out (robot not tracked)
        self.t0 = time.monotonic()

    def start_episode(self) -> None:
        """The next recorded frame starts an episode (``state`` 0)."""
        self.new_episode = True

    def __call__(self, obs: Any, pzt: int, freq_hz: float, vpp: float) -> None:
        xy = obs.robot_mask_xy
        if xy is None:
            self.lost += 1
            self.start_episode()   # no jump across the gap: a new episode after it
            return
        if self.new_episode:
            self.state, self.cumulative, self.new_episode = 0, 0.0, False
        else:
            self.state += 1
        env, s = self.env, self.scale
        bw, bh = (obs.bbox[2], obs.bbox[3]) if obs.bbox is not None else (0, 0)
        self.pending.append({
            "elapsed_steps": env.steps + 1, "state": self.state,
            "agent_location_x": min(max(int(round(float(xy[0]))), 0), self.w - 1),
            "agent_location_y": min(max(int(round(float(xy[1]))), 0), self.h - 1),
            "target_location_x": int(round(float(env.target[0]))),
            "target_location_y": int(round(float(env.target[1]))),
            "piezo": int(pzt), "vpp": _fmt(vpp, 6), "frequency": _fmt(freq_hz, 3),
            "reward": 0.0, "cumulative_reward": self.cumulative,
            "terminated": False, "truncated": False, "collision_reset_step": False,
            "bbox_width": int(round(bw * s)), "bbox_height": int(round(bh * s)),
            "x_bound": 0, "y_bound": 0, "width_bound": 0, "height_bound": 0,
            "blue_area": int(round(float(obs.area) * s * s)),
            "time_since_start": round(time.monotonic() - self.t0, 3),
        })

    def end_step(self, reward: float, terminated: bool, truncated: bool) -> None:
        """The step's reward and end flags on its last recorded row."""
        if self.pending:
            self.cumulative += float(reward)
            self.pending[-1].update(reward=float(reward), cumulative_reward=self.cumulative,
                                    terminated=bool(terminated), truncated=bool(truncated))
        if terminated or truncated:
            self.start_episode()

    def take(self) -> list[dict[str, Any]]:
        """The rows recorded since the last call."""
        rows, self.pending = self.pending, []
        return rows


@dataclass
class SweepResult:
    """What a sweep recorded."""

    csv: Path
    chip: Path | None
    rows: int
    log_episodes: int                 # episodes in the log (env episodes, split at gaps)
    env_episodes: int
    lost_frames: int                  # frames left out (robot not tracked)
    fps: float
    seconds: float
    pzt_frames: dict[int, int] = field(default_factory=dict)
    freq_frames: dict[float, int] = field(default_factory=dict)
    vpp_frames: dict[float, int] = field(default_factory=dict)
    complete: bool = True

    @property
    def minutes(self) -> float:
        """The log's duration at the camera rate."""
        return self.rows / self.fps / 60.0


def _temp_next_to(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def write_chip(layout: Any, path: str | Path) -> Path:
    """The layout's mask as a PNG (white = free), written atomically."""
    path = Path(path)
    img = np.where(layout.mask, 255, 0).astype(np.uint8)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise OSError(f"cannot encode the chip mask for '{path}'")
    tmp = _temp_next_to(path)
    try:
        tmp.write_bytes(buf.tobytes())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def record_sweep(env: Any, out: str | Path, chip_out: str | Path | None = None,
                 minutes: float | None = None, episodes: int | None = None,
                 policy: SweepPolicy | None = None, seed: int = 0,
                 log: Callable[[str], None] | None = print) -> SweepResult:
    """Run a sweep on ``env`` (a :class:`~microdreamer.bench.env.BenchEnv` built with
    :data:`SWEEP_OVERRIDES`) and write the log ``out`` and the chip mask ``chip_out``.

    Exactly one of ``minutes`` (rows = ``minutes * 60 * fps``) and ``episodes`` (env
    episodes). ``policy``: default frequency levels over the limits, the env's drive Vpp.
    The caller closes ``env`` (outputs off) in a ``finally``.
    """
    if (minutes is None) == (episodes is None):
        raise ValueError("record_sweep: give minutes or episodes (one of them)")
    cfg = env.cfg
    fps = float(cfg.camera.fps or FALLBACK_FPS)
    target_rows = None
    if minutes is not None:
        if not (math.isfinite(minutes) and minutes > 0):
            raise ValueError(f"minutes must be > 0, got {minutes}")
        target_rows = max(1, int(round(minutes * 60.0 * fps)))
    elif episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if policy is None:
        policy = SweepPolicy(cfg.limits.n_pzt, frequency_levels(cfg.limits.freq_hz),
                             [cfg.env.drive_vpp], seed=seed)
    drive_action(env.actions, 1, policy.freqs_hz[0], policy.vpps[0])  # the right action type
    say = log or (lambda _msg: None)
    out = Path(out)
    chip = write_chip(env.layout, chip_out) if chip_out is not None else None
    rec = FrameRecorder(env)
    counts: dict[str, dict] = {"piezo": {}, "frequency": {}, "vpp": {}}
    stats = {"rows": 0, "episodes": 0, "env_episodes": 0}
    t0 = time.monotonic()
    tmp = _temp_next_to(out)
    done = False
    try:
        with open(tmp, "w", newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow(LOG_COLUMNS)
            _sweep_loop(env, policy, rec, writer, counts, stats, target_rows, episodes, seed,
                        log)
        done = True
    finally:
        env.frame_hook = None
        if stats["rows"]:
            os.replace(tmp, out)      # complete rows only: the file was closed first
            if not done:
                say(f"sweep stopped: kept the {stats['rows']} frames recorded so far in {out}")
        tmp.unlink(missing_ok=True)
    return SweepResult(out, chip, stats["rows"], stats["episodes"], stats["env_episodes"],
                       rec.lost, fps, time.monotonic() - t0,
                       dict(sorted(counts["piezo"].items())),
                       dict(sorted(counts["frequency"].items())),
                       dict(sorted(counts["vpp"].items())), complete=done)


def _sweep_loop(env: Any, policy: SweepPolicy, rec: FrameRecorder, writer: Any,
                counts: dict[str, dict], stats: dict[str, int], target_rows: int | None,
                episodes: int | None, seed: int, log: Callable[[str], None] | None) -> None:
    """Episodes until ``target_rows`` rows or ``episodes`` env episodes; rows to ``writer``."""

    def write(rows: list[dict[str, Any]]) -> None:
        if target_rows is not None:
            rows = rows[:target_rows - stats["rows"]]
        for r in rows:
            writer.writerow([r[c] for c in LOG_COLUMNS])
            stats["episodes"] += r["state"] == 0
            for key, c in counts.items():
                c[r[key]] = c.get(r[key], 0) + 1
        stats["rows"] += len(rows)

    def finished() -> bool:
        return (stats["env_episodes"] >= episodes if episodes is not None
                else stats["rows"] >= target_rows)

    env.frame_hook = rec
    empty = 0
    while not finished():
        rec.start_episode()
        policy.new_episode()
        env.reset(seed=seed if stats["env_episodes"] == 0 else None)
        stats["env_episodes"] += 1
        rows_before = stats["rows"]
        ended = False
        while not ended and not (target_rows is not None and stats["rows"] >= target_rows):
            pzt, freq, vpp = policy()
            _, reward, term, trunc, _ = env.step(drive_action(env.actions, pzt, freq, vpp))
            ended = bool(term or trunc)
            rec.end_step(reward, term, trunc)
            write(rec.take())
        empty = empty + 1 if stats["rows"] == rows_before else 0
        if empty >= EMPTY_EPISODES_LIMIT:
            raise BenchError(f"sweep: the robot was not tracked in {empty} episodes in a row: "
                             "check the focus, the lighting and env.area_threshold")
        if log is not None:
            goal = f"{target_rows} frames" if target_rows is not None else f"{episodes} episodes"
            log(f"episode {stats['env_episodes']}: {stats['rows']} frames of {goal}")
