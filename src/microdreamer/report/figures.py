"""The report's figures (learning curves, training ratio, trajectories) and rollouts."""


from __future__ import annotations

import base64
import dataclasses
import io
import math
import tempfile
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from microdreamer.report.inputs import (
    SUCCESS_KEY,
    THRESHOLD,
    Benchmark,
    Group,
    as_float,
    eval_records,
    run_config,
)

MAX_GIF_RUNS = 6        # GIF pairs embedded (a report of 20 seeds stays a few MB)
MAX_GIF_FRAMES = 150    # longer episodes are subsampled
GIF_UPSCALE = 4


# ----------------------------------------------------------------------------- figures


def _figure(width: float, height: float, layout: str | None = None):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100, layout=layout)
    FigureCanvasAgg(fig)
    return fig


def _png_uri(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def file_uri(path: Path, mime: str) -> str:
    return f"data:{mime};base64," + base64.b64encode(path.read_bytes()).decode()


def _colors(n: int) -> list:
    from matplotlib import colormaps

    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(n)]


def _band(xs_list: list[np.ndarray], ys_list: list[np.ndarray]):
    """Mean, min and max of several curves on the union of their x values (each curve
    interpolated inside its own x range only)."""
    grid = np.unique(np.concatenate([x[np.isfinite(x)] for x in xs_list]))
    stack = np.full((len(xs_list), len(grid)), np.nan)
    for i, (x, y) in enumerate(zip(xs_list, ys_list, strict=True)):
        ok = np.isfinite(x) & np.isfinite(y)
        if ok.sum() == 0:
            continue
        x, y = x[ok], y[ok]
        inside = (grid >= x.min()) & (grid <= x.max())
        stack[i, inside] = np.interp(grid[inside], x, y)
    with warnings.catch_warnings():  # a grid point no curve covers: NaN, quietly
        warnings.simplefilter("ignore", RuntimeWarning)
        return grid, np.nanmean(stack, 0), np.nanmin(stack, 0), np.nanmax(stack, 0)


def _draw_group(ax, g: Group, color: Any, xkey: str, label: str, lw: float = 1.8) -> None:
    """One group on ``ax``: its curve, or the mean, min-max band and faint seed lines."""
    xs = [getattr(c, xkey) / (60.0 if xkey == "wall" else 1.0) for c in g.curves]
    ys = [c.success for c in g.curves]
    if len(g.curves) == 1:
        ax.plot(xs[0], ys[0], color=color, marker="o", ms=3, lw=lw, label=label)
        return
    for x, y in zip(xs, ys, strict=True):
        ax.plot(x, y, color=color, lw=0.7, alpha=0.35)
    grid, mean, lo, hi = _band(xs, ys)
    ax.fill_between(grid, lo, hi, color=color, alpha=0.18, lw=0)
    ax.plot(grid, mean, color=color, lw=lw + 0.4, label=label)


def _success_axes(ax, xlabel: str, ylabel: bool = True) -> None:
    ax.axhline(THRESHOLD, color="0.5", ls="--", lw=0.9)
    ax.set_ylim(-0.04, 1.04)
    ax.set_xlabel(xlabel)
    if ylabel:
        ax.set_ylabel("greedy eval success")
    ax.grid(alpha=0.3)
    ax.set_xlim(left=0)


def curves_figure(groups: Sequence[Group], title: str) -> str:
    """Success vs env steps and vs wall time, a mean line and min-max band per group."""
    fig = _figure(11.5, 3.9)
    axes = fig.subplots(1, 2)
    for color, g in zip(_colors(len(groups)), groups, strict=True):
        n = len(g.curves)
        label = g.label + (f"  (mean of {n} seeds, band min-max)" if n > 1 else "")
        for ax, xkey in zip(axes, ("steps", "wall"), strict=True):
            _draw_group(ax, g, color, xkey, label)
    for ax, xlabel in zip(axes, ("env steps", "wall time (min)"), strict=True):
        _success_axes(ax, xlabel)
    axes[0].set_title(f"{title}: success vs env steps", fontsize=10)
    axes[1].set_title("success vs wall time", fontsize=10)
    handles, labels = axes[0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="lower center", ncol=min(3, len(handles)),
                   fontsize=8.5, frameon=False, bbox_to_anchor=(0.5, -0.02 - 0.045 *
                                                                ((len(handles) - 1) // 3)))
    fig.tight_layout(rect=(0, 0.08 + 0.05 * ((len(handles) - 1) // 3), 1, 1))
    return _png_uri(fig)


def small_multiples(families: Sequence[tuple[str, list[Group]]], xkey: str) -> str:
    """One small panel per benchmark (its training runs): many results at a glance."""
    cols = min(4, len(families))
    rows = math.ceil(len(families) / cols)
    width = min(max(11.5 / cols, 3.0), 4.6)     # a few benchmarks: bigger panels
    fig = _figure(width * cols, 0.82 * width * rows)
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    xlabel = "env steps" if xkey == "steps" else "wall time (min)"
    for i, (ax, (title, groups)) in enumerate(zip(axes, families, strict=False)):
        for color, g in zip(_colors(len(groups)), groups, strict=True):
            short = g.label.split(" · ", 1)[-1]
            n = len(g.curves)
            _draw_group(ax, g, color, xkey, short + (f" ({n} seeds)" if n > 1 else ""), 1.4)
        _success_axes(ax, xlabel, ylabel=i % cols == 0)
        ax.set_title(title if len(title) <= 38 else title[:35] + "...", fontsize=9)
        ax.tick_params(labelsize=7.5)
        ax.xaxis.label.set_size(8)
        ax.yaxis.label.set_size(8)
        if len(groups) > 1 or len(groups[0].curves) > 1:
            ax.legend(fontsize=6.5, loc="upper left", frameon=True, framealpha=0.8,
                      handlelength=1.2, borderpad=0.3, labelspacing=0.2)
    for ax in axes[len(families):]:
        ax.set_visible(False)
    fig.tight_layout(h_pad=1.0, w_pad=0.6)
    return _png_uri(fig)


def training_ratio_figure(bench: Benchmark) -> str | None:
    """Success vs env steps and wall time per training ratio, and steps to 90% per ratio."""
    detail = bench.data.get("detail")
    if not isinstance(detail, dict):
        return None
    ratios = [(k, v) for k, v in detail.items()
              if isinstance(v, dict) and isinstance(v.get("history"), list)]
    if not ratios:
        return None
    ratios.sort(key=lambda kv: as_float(kv[0]) if math.isfinite(as_float(kv[0])) else math.inf)
    budget = as_float(bench.data["headline"].get("budget_env_steps"))
    fig = _figure(12, 3.8)
    ax1, ax2, ax3 = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1.2, 1.2, 0.8]})
    names, reached, walls = [], [], []
    for color, (ratio, d) in zip(_colors(len(ratios)), ratios, strict=True):
        ev = eval_records(d["history"])
        steps = np.array([as_float(r["step"]) for r in ev])
        succ = np.array([as_float(r[SUCCESS_KEY]) for r in ev])
        wall = np.array([as_float(r["wall_s"]) for r in ev]) / 60.0
        ax1.plot(steps, succ, color=color, marker="o", ms=3, label=f"ratio {ratio}")
        ax2.plot(wall, succ, color=color, marker="o", ms=3, label=f"ratio {ratio}")
        names.append(str(ratio))
        reached.append(as_float(d.get("steps_to_90")))
        walls.append(as_float(d.get("wall_s")) / 60.0)
        if not math.isfinite(budget):
            budget = max(budget if math.isfinite(budget) else 0, float(np.nanmax(steps)))
    for ax, xlabel in ((ax1, "env steps"), (ax2, "wall time (min)")):
        ax.axhline(THRESHOLD, color="0.5", ls="--", lw=0.9)
        ax.set_ylim(-0.04, 1.04)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("greedy eval success")
        ax.grid(alpha=0.3)
    ax1.legend(fontsize=8)
    ax1.set_title("success vs env steps", fontsize=10)
    ax2.set_title("success vs wall time", fontsize=10)
    colors = _colors(len(ratios))
    for i, (r, w) in enumerate(zip(reached, walls, strict=True)):
        if math.isfinite(r):
            ax3.bar(i, r, color=colors[i])
            note = f"{r:,.0f}" + (f"\n{w:.0f} min" if math.isfinite(w) else "")
            ax3.text(i, r, note, ha="center", va="bottom", fontsize=8)
        else:
            ax3.bar(i, budget, color="none", edgecolor=colors[i], hatch="//")
            ax3.text(i, budget, "not\nreached", ha="center", va="bottom", fontsize=8)
    ax3.set_xticks(range(len(names)), [f"ratio {n}" for n in names], fontsize=8)
    ax3.set_ylabel("env steps to 90% success")
    ax3.set_ylim(0, budget * 1.3 if math.isfinite(budget) and budget > 0 else None)
    ax3.set_title("steps to 90% (hatched: budget, not reached)", fontsize=10)
    ax3.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return _png_uri(fig)


# --------------------------------------------------------------------------- rollouts


@dataclasses.dataclass
class Episode:
    trail: np.ndarray          # (T+1, 2) swarm centre in layout px (x, y)
    start: np.ndarray
    target: np.ndarray
    success: bool
    steps: int
    ret: float
    collisions: int
    frames: list[np.ndarray] | None = None


@dataclasses.dataclass
class Rollout:
    run: Path
    checkpoint: str = ""
    episodes: list[Episode] = dataclasses.field(default_factory=list)
    mask: np.ndarray | None = None
    target_radius_px: float = 0.0
    layout_name: str = ""
    note: str = ""             # why there is no rollout, when there is none


def _simulated(env_id: str) -> bool:
    """True for the simulated microdreamer envs (never opens a real bench)."""
    import gymnasium as gym

    import microdreamer  # noqa: F401  (registers the ids)

    try:
        entry = gym.spec(env_id).entry_point
    except Exception:  # an unknown id: the rollout would fail anyway
        return False
    return isinstance(entry, str) and entry.startswith("microdreamer.envs:")


def rollout_run(folder: Path, episodes: int, seed: int) -> Rollout:
    """Greedy episodes of a run's best checkpoint on its own env, with the swarm's path
    and the frames of the first reached and the first failed episode."""
    import torch

    from microdreamer.cli import CLIError, _load_run
    from microdreamer.runs import CheckpointError
    from microdreamer.train import ConfigError, make_env

    out = Rollout(folder)
    env_id = str((run_config(folder) or {}).get("train", {}).get("env", ""))
    if not _simulated(env_id):
        out.note = f"{env_id or 'its env'} is not a simulated microdreamer env: not rolled out"
        return out
    try:
        cfg, agent, ckpt = _load_run(str(folder))
    except (CLIError, CheckpointError, ConfigError) as err:
        out.note = str(err)
        return out
    out.checkpoint = ckpt.name
    env = make_env(cfg)
    # The policy samples its latent state even when greedy: seed torch for a report that
    # draws the same paths each time, without touching the caller's generator.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        try:
            _episodes(out, env, agent, episodes, seed)
        finally:
            env.close()
    return out


def _episodes(out: Rollout, env: Any, agent: Any, episodes: int, seed: int) -> None:
    """Play ``episodes`` greedy episodes into ``out`` (paths, and frames of the first reached
    and the first failed one)."""
    from microdreamer.envs import MicroRobotEnv

    sim = env.unwrapped
    if not isinstance(sim, MicroRobotEnv):
        out.note = f"{type(sim).__name__} is not a MicroRobotEnv: no layout to draw on"
        return
    out.mask = sim.layout.mask
    out.target_radius_px = float(sim.target_radius_px)
    out.layout_name = sim.layout.name
    want = {True: True, False: True}   # frames still wanted for a reached / failed one
    for ep in range(episodes):
        obs, info = env.reset(seed=seed + ep)
        trail = [(sim.state.x, sim.state.y)]
        frames = [sim.render(upscale=GIF_UPSCALE)]
        state, first, done = None, np.array([True]), False
        ret, n, col = 0.0, 0, 0
        while not done:
            action, state = agent.policy({k: v[None] for k, v in obs.items()}, state,
                                         first, greedy=True)
            obs, r, term, trunc, info = env.step(action[0])
            first = np.array([False])
            ret, n = ret + float(r), n + 1
            col += int(info.get("collided", False))
            trail.append((sim.state.x, sim.state.y))
            frames.append(sim.render(upscale=GIF_UPSCALE))
            done = term or trunc
        success = bool(info.get("is_success", False))
        keep = want[success]
        want[success] = False
        out.episodes.append(Episode(np.array(trail), np.array(trail[0]),
                                    np.asarray(sim.target, float).copy(), success, n, ret,
                                    col, frames if keep else None))


def trajectories_figure(rollouts: Sequence[Rollout]) -> str:
    """Each run's greedy episodes over its chip's free space: green reached, red failed."""
    drawn = [r for r in rollouts if r.mask is not None and r.episodes]
    cols = min(3, len(drawn))
    rows = math.ceil(len(drawn) / cols)
    h, w = drawn[0].mask.shape
    aspect = h / max(w, 1)
    fig = _figure(4.0 * cols, (4.0 * aspect + 0.5) * rows + 0.4, layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    from matplotlib.colors import ListedColormap
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle

    walls = ListedColormap(["#3b4252", "#f4f6f8"])
    for ax, r in zip(axes, drawn, strict=False):
        mh, mw = r.mask.shape
        ax.imshow(r.mask.astype(float), cmap=walls, vmin=0, vmax=1, interpolation="nearest",
                  extent=(-0.5, mw - 0.5, mh - 0.5, -0.5))
        for ep in r.episodes:
            color = "#1a9850" if ep.success else "#d73027"
            ax.add_patch(Circle(tuple(ep.target), max(r.target_radius_px, 1.0), fc="#e41a1c",
                                ec="white", alpha=0.35, lw=0.8))
            ax.plot(ep.trail[:, 0], ep.trail[:, 1], color=color, lw=1.6, alpha=0.9)
            ax.plot(*ep.start, "o", color="#2b6cb0", ms=5, mec="white", mew=0.8)
            ax.plot(*ep.trail[-1], "X" if not ep.success else "*", color=color, ms=8,
                    mec="white", mew=0.6)
        ok = sum(e.success for e in r.episodes)
        ax.set_title(f"{r.run.name}\n{ok}/{len(r.episodes)} reached ({r.checkpoint})",
                     fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    for ax in axes[len(drawn):]:
        ax.set_visible(False)
    legend = [Line2D([], [], color="#1a9850", lw=2, label="reached the target"),
              Line2D([], [], color="#d73027", lw=2, label="failed"),
              Line2D([], [], marker="o", ls="", color="#2b6cb0", label="start"),
              Line2D([], [], marker="o", ls="", color="#e41a1c", alpha=0.4, ms=10,
                     label="target (radius)")]
    fig.legend(handles=legend, loc="outside lower center", ncol=4, fontsize=8.5, frameon=False)
    return _png_uri(fig)


def gif_uri(frames: Sequence[np.ndarray]) -> str:
    from microdreamer.runs import write_gif

    if len(frames) > MAX_GIF_FRAMES:
        idx = np.linspace(0, len(frames) - 1, MAX_GIF_FRAMES).round().astype(int)
        frames = [frames[i] for i in idx]
    with tempfile.TemporaryDirectory(prefix="microdreamer-report-") as tmp:
        path = write_gif(frames, Path(tmp) / "episode.gif", fps=8)
        return file_uri(path, "image/gif")
