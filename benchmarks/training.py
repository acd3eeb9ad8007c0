"""Shared helpers of the learning benchmarks: one training run, curves, steps to a rate."""

from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path
from typing import Any

from microdreamer.progress import TrainProgress
from microdreamer.train import TrainConfig, train

#: a learning benchmark's --quick run: a few hundred env steps with updates and evaluations
QUICK_RUN: dict[str, Any] = dict(total_steps=600, prefill=200, eval_every=300,
                                 eval_episodes=2, train_ratio=8.0, target_success=None)


def preset(name: str, cells: int | None = None, max_steps: int | None = None,
           settings: dict[str, Any] | None = None, **overrides: Any) -> dict[str, Any]:
    """A training preset (``configs/NAME.yaml`` or a file) with the maze size, the episode
    limit and TrainConfig fields overridden: the learning benchmarks' common set-up.
    ``settings``: dotted ``key: value`` overrides as ``microdreamer train`` takes them."""
    from microdreamer.cli import load_config

    cfg = load_config(name, settings or {})
    cfg.update(overrides)
    env_kwargs = cfg.setdefault("env_kwargs", {})
    if cells is not None:
        env_kwargs["layout_kwargs"] = {**env_kwargs.get("layout_kwargs", {}), "cells": cells}
    if max_steps is not None:
        env_kwargs["max_steps"] = max_steps
    return cfg


def run(name: str, out_dir: Path | None = None, **cfg: Any) -> dict[str, Any]:
    """Train once with ``cfg`` (TrainConfig fields); return the summary with wall time."""
    parent = Path(out_dir) if out_dir else Path(tempfile.mkdtemp(prefix="mdbench-"))
    cfg.setdefault("run_dir", str(parent / name))
    started = time.time()
    with TrainProgress() as progress:  # the live bar on a terminal, the 1,000-step lines
        summary = train(TrainConfig(**cfg), progress=progress)
    summary["wall_s"] = time.time() - started
    summary["config"] = cfg
    return summary


def steps_to(history: list[dict], rate: float) -> int | None:
    """First env step whose evaluation reached success ``rate`` (None if never)."""
    return next((h["step"] for h in history if h["eval/success_rate"] >= rate), None)


def wall_to(history: list[dict], rate: float) -> float | None:
    """Wall-clock seconds to the first evaluation at success ``rate`` (None if never)."""
    return next((h["wall_s"] for h in history if h["eval/success_rate"] >= rate), None)


def plot_success(curves: dict[str, list[dict]], path: Path, x: str = "step",
                 xlabel: str = "env steps", threshold: float | None = None) -> None:
    """Success-rate curves of several runs in one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    for label, hist in curves.items():
        xs = [h[x] for h in hist]
        ys = [h["eval/success_rate"] for h in hist]
        ax.plot(xs, ys, marker="o", ms=3, label=label)
    if threshold is not None:
        ax.axhline(threshold, color="grey", ls="--", lw=1)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("eval success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def none_if_nan(x: float | None) -> float | None:
    """JSON-friendly: NaN becomes None."""
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else x
