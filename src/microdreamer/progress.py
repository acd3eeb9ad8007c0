"""Live progress of long runs: a rich bar that moves every second, an ETA from measured costs.

The ETA of a training run counts the work still to do, each part at its measured cost:
the env steps left at the seconds per env step seen so far, and the updates left (the
updates the training ratio still owes) at the seconds per update seen so far. During the
random prefill no update has run yet, so the bar says so instead of extrapolating from
the prefill's speed (which has no updates in it). With the parallel actor/learner (and
Ray's env actors) the two run at the same time and the ETA is the larger of the two.

On a terminal the bar redraws in place; in a log file (no terminal) rich draws nothing
live, and the per-``log_every`` lines printed through :meth:`TrainProgress.log` remain.
"""

from __future__ import annotations

import math
import time
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

REFRESH_S = 1.0  # the bar's text is recomputed at most this often


class TrainProgress:
    """Progress of :func:`microdreamer.train.train`: use as a context manager and pass it as
    ``progress``; the training loops call :meth:`tick` often and :meth:`log` every
    ``log_every`` env steps."""

    def __init__(self, console: Console | None = None, refresh_s: float = REFRESH_S) -> None:
        self.console = console or Console()
        self.refresh_s = refresh_s
        self._bar = Progress(TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(),
                             TextColumn("{task.fields[info]}"), console=self.console,
                             transient=False, auto_refresh=True, refresh_per_second=2)
        self._task = None
        self._next = 0.0
        self._start: tuple[float, int, int] | None = None

    def __enter__(self) -> TrainProgress:
        self._bar.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._bar.stop()

    # ---------------------------------------------------------------- measurements
    def eta_s(self, trainer: Any) -> float | None:
        """Seconds still to go (None until an update has been timed)."""
        cfg = trainer.cfg
        steps = max(trainer.env_steps_timed, 1)
        t_env = trainer.env_seconds / steps
        left_env = max(cfg.total_steps - trainer.env_steps, 0)
        left_updates = trainer.updates_left()
        if trainer.updates_timed == 0:
            return None if left_updates > 0 else left_env * t_env
        t_update = trainer.update_seconds / trainer.updates_timed
        if cfg.mode in ("parallel", "ray"):
            return max(left_env * t_env, left_updates * t_update)
        return left_env * t_env + left_updates * t_update

    def describe(self, trainer: Any) -> str:
        """The bar's text: updates, achieved ratio, updates/s, last eval, ETA."""
        now = time.monotonic()
        if self._start is None:
            self._start = (now, trainer.env_steps, trainer.updates)
        t0, _, u0 = self._start
        ups = (trainer.updates - u0) / max(now - t0, 1e-9)
        last = trainer.history[-1]["eval/success_rate"] if trainer.history else None
        eta = self.eta_s(trainer)
        if trainer.env_steps < trainer.cfg.prefill:
            eta_text = f"prefill {trainer.env_steps}/{trainer.cfg.prefill}"
        elif eta is None:
            eta_text = "ETA after the first updates"
        else:
            eta_text = f"ETA {_minutes(eta)}"
        return (f"updates {trainer.updates}  ratio {trainer.achieved_ratio():.0f}  "
                f"{ups:.2f} upd/s  eval {'-' if last is None else f'{last:.2f}'}  {eta_text}")

    # ---------------------------------------------------------------- loop hooks
    def tick(self, trainer: Any) -> None:
        """Called from the training loops: redraws at most every ``refresh_s``."""
        now = time.monotonic()
        if now < self._next:
            return
        self._next = now + self.refresh_s
        if self._task is None:
            self._task = self._bar.add_task("train", total=trainer.cfg.total_steps, info="")
        self._bar.update(self._task, completed=trainer.env_steps, info=self.describe(trainer))

    def log(self, trainer: Any, record: dict, rate: float) -> None:
        """The per-``log_every`` line (it stays in the log; the bar moves in between)."""
        cfg = trainer.cfg
        success = record.get("train/success_rate", float("nan"))
        ret = record.get("train/return", float("nan"))
        last = trainer.history[-1]["eval/success_rate"] if trainer.history else float("nan")
        eta = self.eta_s(trainer)
        self.console.print(
            f"step {trainer.env_steps:>8d}/{cfg.total_steps}  ep {trainer.episodes:>5d}  "
            f"success {success:5.2f} (eval {last:4.2f})  return {ret:7.2f}  "
            f"updates {trainer.updates:>6d}  ratio {trainer.achieved_ratio():6.1f}  "
            f"{rate:6.1f} steps/s  ETA {'-' if eta is None else _minutes(eta)}",
            highlight=False, soft_wrap=True)
        self.tick(trainer)


class StepProgress:
    """A bar over a known number of work items (evaluation episodes, the simulations of a
    calibration fit); it disappears when done, so the command's own report follows."""

    def __init__(self, total: int, label: str, console: Console | None = None) -> None:
        self._bar = Progress(TextColumn(f"[bold]{label}"), BarColumn(), MofNCompleteColumn(),
                             TextColumn("{task.fields[info]}"), console=console or Console(),
                             transient=True)
        self._task = self._bar.add_task(label, total=total, info="")

    def __enter__(self) -> StepProgress:
        self._bar.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._bar.stop()

    @property
    def completed(self) -> int:
        """Items done so far."""
        return int(self._bar.tasks[0].completed)

    def advance(self, info: str = "") -> None:
        """One item done; ``info`` replaces the text beside the bar."""
        self._bar.update(self._task, advance=1, info=info)


class EpisodeProgress(StepProgress):
    """A bar over evaluation episodes (``eval``, ``bench run``) with the success so far."""

    def __init__(self, total: int, label: str = "eval", console: Console | None = None) -> None:
        super().__init__(total, label, console)
        self._successes = 0

    def episode_done(self, success: bool) -> None:
        """Advance by one episode."""
        self._successes += int(success)
        self.advance(f"success {self._successes / (self.completed + 1):.2f}")


def _minutes(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "-"
    if seconds < 90:
        return f"{seconds:.0f} s"
    return f"{seconds / 60:.1f} min"
