"""``microdreamer report``: one self-contained HTML page of runs and benchmark results.

A lab compares runs by looking, not by reading JSONL: this module turns run folders
(``runs/<name>/``, see :mod:`microdreamer.runs`) and benchmark result JSONs
(``benchmarks/results/NAME.json``) into a single HTML file that opens anywhere, offline,
and can be mailed as is: every figure is an embedded base64 PNG, every GIF a data URI.

Sections (each has an ``id`` so a test, or a link, can find it):

* ``learning-curves``  greedy eval success vs env steps and vs wall time; seeds of one
  config are drawn as their mean with a min-max band (and faint seed lines);
* ``success``          per config and run: final and best success, steps to 90%,
  collisions, steps to target; the training runs recorded inside benchmark results;
* ``benchmarks``       each benchmark's ``headline`` as a table, beside its own figure;
* ``training-ratio``   success vs steps per training ratio and steps to 90% per ratio
  (``training_ratio.json``, or its PNG);
* ``trajectories``     a few greedy episodes of each run's best checkpoint, drawn over
  the chip's free-space mask;
* ``episodes``         GIFs of one reached and one failed episode of those rollouts;
* ``machine`` and ``commands``  where the numbers come from and how to reproduce them.

Bad input (a missing path, a folder with nothing usable, a JSON that is not a benchmark
result, an output folder that does not exist) raises :class:`ReportError` before anything
is written; ``microdreamer report`` prints it as one ``error: ...`` line, exit status 2.
"""

from __future__ import annotations

import base64
import dataclasses
import html
import io
import json
import math
import os
import re
import shlex
import tempfile
import time
import warnings
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from microdreamer.runs import machine_info, read_machines

__all__ = ["ReportError", "build_report", "collect_inputs"]

SUCCESS_KEY = "eval/success_rate"
THRESHOLD = 0.9
# Config keys that do not change what is learned: runs differing only in these are seeds
# of one config and are drawn as one curve with a band.
NOT_CONFIG = {"seed", "run_dir", "device", "threads", "adapt_threads", "ray_address"}
# Folders never searched for inputs (a virtualenv or a run's replay holds no results).
SKIP_DIRS = {"__pycache__", "node_modules", "site-packages", "replay", "tb", "gifs"}
MAX_GIF_RUNS = 6        # GIF pairs embedded (a report of 20 seeds stays a few MB)
MAX_GIF_FRAMES = 150    # longer episodes are subsampled
GIF_UPSCALE = 4


class ReportError(ValueError):
    """Input the report cannot use; the message (one line) names the input and the fix."""


# ----------------------------------------------------------------------------- inputs


@dataclasses.dataclass
class Benchmark:
    """One benchmark result JSON (and the PNG figure of the same name beside it)."""

    path: Path
    data: dict[str, Any]
    png: Path | None = None

    @property
    def name(self) -> str:
        return self.path.stem

    @property
    def is_training_ratio(self) -> bool:
        return self.name.startswith("training_ratio") or \
            self.data.get("benchmark") == "training_ratio"


@dataclasses.dataclass
class Inputs:
    """What the report draws: run folders, benchmark results, loose figures (PNG)."""

    runs: list[Path] = dataclasses.field(default_factory=list)
    benchmarks: list[Benchmark] = dataclasses.field(default_factory=list)
    figures: list[Path] = dataclasses.field(default_factory=list)

    def empty(self) -> bool:
        return not (self.runs or self.benchmarks or self.figures)


def _run_config(folder: Path) -> dict[str, Any] | None:
    """The mapping in ``folder/config.yaml`` if it is a microdreamer run's, else None."""
    import yaml

    path = folder / "config.yaml"
    if not path.is_file():
        return None
    try:
        data = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, OSError, UnicodeDecodeError):
        return None
    if not isinstance(data, dict) or not isinstance(data.get("train"), dict):
        return None
    return data


def _benchmark_json(path: Path) -> tuple[dict[str, Any] | None, str]:
    """``(data, "")`` for a benchmark result, else ``(None, why not)``."""
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as err:
        return None, f"cannot be read ({err})"
    except json.JSONDecodeError as err:
        return None, f"is not valid JSON (line {err.lineno}: {err.msg})"
    if not isinstance(data, dict) or not isinstance(data.get("headline"), dict):
        return None, "has no top-level 'headline' object"
    if "command" not in data and "machine" not in data:
        return None, "has a 'headline' but neither 'command' nor 'machine'"
    return data, ""


def _is_png(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(8) == b"\x89PNG\r\n\x1a\n"
    except OSError:
        return False


def _add_benchmark(found: Inputs, path: Path, data: dict[str, Any]) -> None:
    png = path.with_suffix(".png")
    found.benchmarks.append(Benchmark(path, data, png if _is_png(png) else None))


def _scan(folder: Path, found: Inputs) -> None:
    """Run folders and benchmark JSONs under ``folder`` (a run folder is not descended)."""
    for root, dirs, files in os.walk(folder):
        here = Path(root)
        if _run_config(here) is not None:
            found.runs.append(here)
            dirs[:] = []
            continue
        dirs[:] = sorted(d for d in dirs if not d.startswith(".") and d not in SKIP_DIRS)
        for name in sorted(files):
            if name.endswith(".json"):
                data, _ = _benchmark_json(here / name)
                if data is not None:
                    _add_benchmark(found, here / name, data)


def collect_inputs(inputs: Iterable[str | Path]) -> Inputs:
    """Sort the given paths into runs, benchmarks and figures; ReportError on bad input.

    A path is a run folder (``config.yaml`` with a ``train`` section), a benchmark result
    JSON (a top-level ``headline`` object), a PNG figure, or a folder searched recursively
    for the first two. Every path is checked before anything is drawn.
    """
    found = Inputs()
    paths = [Path(p) for p in inputs]
    if not paths:
        raise ReportError("no input: give run folders, benchmark result JSONs or folders "
                          "holding them, e.g. microdreamer report runs/ benchmarks/results/")
    for path in paths:
        if not path.exists():
            raise ReportError(f"{path} does not exist: give a run folder, a benchmark result "
                              "JSON or a folder holding them")
        if path.is_dir():
            if _run_config(path) is not None:
                found.runs.append(path)
                continue
            if (path / "config.yaml").is_file():
                raise ReportError(f"{path / 'config.yaml'} has no 'train' section: is {path} "
                                  "a run folder written by microdreamer train?")
            before = (len(found.runs), len(found.benchmarks))
            _scan(path, found)
            if (len(found.runs), len(found.benchmarks)) == before:
                raise ReportError(f"{path} holds nothing usable: no run folder (config.yaml) "
                                  "and no benchmark result JSON (with a 'headline') in it")
        elif path.suffix.lower() == ".json":
            data, why = _benchmark_json(path)
            if data is None:
                raise ReportError(f"{path} is not a benchmark result: it {why} (benchmarks/"
                                  "NAME.py writes one to benchmarks/results/NAME.json)")
            _add_benchmark(found, path, data)
        elif path.suffix.lower() == ".png":
            if not _is_png(path):
                raise ReportError(f"{path} is not a PNG image (its first bytes are not a PNG "
                                  "signature)")
            found.figures.append(path)
        else:
            raise ReportError(f"{path} is neither a run folder, a benchmark result JSON nor "
                              "a PNG figure")
    # The same run or result given twice (directly and inside a folder) is shown once;
    # a PNG given beside its benchmark's JSON is that benchmark's figure.
    found.runs = _unique(found.runs, lambda p: p)
    found.benchmarks = _unique(found.benchmarks, lambda b: b.path)
    attached = {b.png.resolve() for b in found.benchmarks if b.png is not None}
    found.figures = [p for p in _unique(found.figures, lambda p: p)
                     if p.resolve() not in attached]
    return found


def _unique(items: list, path_of: Callable[[Any], Path]) -> list:
    seen: set[Path] = set()
    out = []
    for item in items:
        key = path_of(item).resolve()
        if key not in seen:
            seen.add(key)
            out.append(item)
    return out


# ------------------------------------------------------------------------------ curves


@dataclasses.dataclass
class Curve:
    """The greedy evaluations of one training run (a run folder, or one in a benchmark)."""

    name: str
    origin: str                      # "run" or the benchmark result's file stem
    records: list[dict[str, Any]]    # eval records, by step, with a cumulative "wall_s"
    config: dict[str, Any] | None
    folder: Path | None = None
    summary: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def seed(self) -> Any:
        return (self.config or {}).get("seed")

    def values(self, key: str) -> np.ndarray:
        return np.array([_num(r.get(key)) for r in self.records], dtype=float)

    @property
    def steps(self) -> np.ndarray:
        return self.values("step")

    @property
    def success(self) -> np.ndarray:
        return self.values(SUCCESS_KEY)

    @property
    def wall(self) -> np.ndarray:
        return self.values("wall_s")

    def final(self, key: str) -> float:
        return _num(self.records[-1].get(key)) if self.records else math.nan

    def best_success(self) -> float:
        s = self.success
        return float(np.nanmax(s)) if len(s) and np.isfinite(s).any() else math.nan

    def steps_to(self, threshold: float = THRESHOLD) -> float | None:
        for r in self.records:
            if _num(r.get(SUCCESS_KEY)) >= threshold:
                return float(r["step"])
        return None


def _num(v: Any) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return math.nan
    return f


def _eval_records(records: Iterable[Any]) -> list[dict[str, Any]]:
    """Eval records by step; ``wall_s`` made cumulative across resumes (each resume
    restarts the run's clock), or taken from the records' ``time`` when absent."""
    evals = [dict(r) for r in records
             if isinstance(r, dict) and "step" in r and math.isfinite(_num(r.get(SUCCESS_KEY)))]
    evals.sort(key=lambda r: _num(r["step"]))
    offset, last = 0.0, -math.inf
    t0 = next((_num(r["time"]) for r in evals if "time" in r), math.nan)
    for r in evals:
        w = _num(r.get("wall_s"))
        if not math.isfinite(w):
            w = _num(r.get("time")) - t0
        if w < last:  # a resume restarted the clock
            offset += last
        last = w
        r["wall_s"] = w + offset
    return evals


def _run_curve(folder: Path) -> Curve:
    from microdreamer.runs import read_metrics

    data = _run_config(folder) or {}
    summary: dict[str, Any] = {}
    records = read_metrics(folder / "metrics.jsonl")
    steps = [r["step"] for r in records if isinstance(r.get("step"), int | float)]
    summary["env_steps"] = max(steps) if steps else None
    ratio = [r["train_ratio_achieved"] for r in records
             if isinstance(r.get("train_ratio_achieved"), int | float)]
    summary["train_ratio_achieved"] = ratio[-1] if ratio else None
    config = dict(data.get("train") or {})
    return Curve(folder.name, "run", _eval_records(records), config, folder, summary)


def _histories(obj: Any, path: tuple[str, ...] = (), depth: int = 0):
    """``(path, holder)`` for every mapping under ``obj`` with an eval ``history`` list."""
    if depth > 4:
        return
    if isinstance(obj, dict):
        h = obj.get("history")
        if isinstance(h, list) and any(isinstance(r, dict) and SUCCESS_KEY in r and "step" in r
                                       for r in h):
            yield path, obj
        for k, v in obj.items():
            if k != "history" and isinstance(v, dict | list):
                yield from _histories(v, (*path, str(k)), depth + 1)
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            if isinstance(v, dict):
                label = next((str(v[k]) for k in ("task", "name", "label") if k in v), str(i))
                yield from _histories(v, (*path, label), depth + 1)


def _benchmark_curves(bench: Benchmark) -> list[Curve]:
    curves = []
    for path, holder in _histories(bench.data.get("detail", {})):
        name = bench.name if not path else f"{bench.name} · {path[-1]}"
        config = holder.get("config")
        if not isinstance(config, dict):
            env = {k: holder[k] for k in ("env", "env_kwargs") if k in holder}
            config = env or None
        summary = {k: holder.get(k) for k in ("env_steps", "train_ratio_achieved")}
        if summary["env_steps"] is None and holder["history"]:
            summary["env_steps"] = holder["history"][-1].get("step")
        curves.append(Curve(name, bench.name, _eval_records(holder["history"]), config,
                            summary=summary))
    return curves


@dataclasses.dataclass
class Group:
    """The runs of one config (seeds), drawn and tabulated together."""

    label: str
    curves: list[Curve]
    differs: str = ""   # the config values that set this group apart from the others

    @property
    def origin(self) -> str:
        return ", ".join(sorted({c.origin for c in self.curves}))


def _config_key(curve: Curve) -> str:
    if curve.config is None:
        return f"{curve.origin}/{curve.name}"
    plain = {k: v for k, v in curve.config.items() if k not in NOT_CONFIG}
    return json.dumps(plain, sort_keys=True, default=str)


def _seedless(name: str) -> str:
    return re.sub(r"(?:[-_ ]?seed\d+|[-_]s\d+)$", "", name) or name


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        out.update(_flat(v, key) if isinstance(v, dict) and v else {key: v})
    return out


def group_curves(curves: Sequence[Curve]) -> list[Group]:
    """Curves of the same config (ignoring seed, folder, device) as one group each."""
    keyed: dict[str, list[Curve]] = {}
    for c in curves:
        keyed.setdefault(_config_key(c), []).append(c)
    groups = []
    for members in keyed.values():
        stems = {_seedless(c.name) for c in members}
        label = (members[0].name if len(members) == 1 else stems.pop() if len(stems) == 1
                 else f"{members[0].name} (+{len(members) - 1})")
        groups.append(Group(label, members))
    # What tells the groups apart: the config keys whose values differ between them.
    flats = [_flat({k: v for k, v in (g.curves[0].config or {}).items()
                    if k not in NOT_CONFIG}) for g in groups]
    keys = sorted({k for f in flats for k in f})
    varying = [k for k in keys if len({json.dumps(f.get(k), default=str) for f in flats}) > 1]
    for g, f in zip(groups, flats, strict=True):
        if g.curves[0].config is not None:
            parts = [f"{k}={_short(f.get(k))}" for k in varying if k in f]
            g.differs = ", ".join(parts[:5]) + (" ..." if len(parts) > 5 else "")
    return groups


def _short(v: Any) -> str:
    text = json.dumps(v, default=str) if not isinstance(v, str) else v
    return text if len(text) <= 40 else text[:37] + "..."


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


def _file_uri(path: Path, mime: str) -> str:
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
    ratios.sort(key=lambda kv: _num(kv[0]) if math.isfinite(_num(kv[0])) else math.inf)
    budget = _num(bench.data["headline"].get("budget_env_steps"))
    fig = _figure(12, 3.8)
    ax1, ax2, ax3 = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1.2, 1.2, 0.8]})
    names, reached, walls = [], [], []
    for color, (ratio, d) in zip(_colors(len(ratios)), ratios, strict=True):
        ev = _eval_records(d["history"])
        steps = np.array([_num(r["step"]) for r in ev])
        succ = np.array([_num(r[SUCCESS_KEY]) for r in ev])
        wall = np.array([_num(r["wall_s"]) for r in ev]) / 60.0
        ax1.plot(steps, succ, color=color, marker="o", ms=3, label=f"ratio {ratio}")
        ax2.plot(wall, succ, color=color, marker="o", ms=3, label=f"ratio {ratio}")
        names.append(str(ratio))
        reached.append(_num(d.get("steps_to_90")))
        walls.append(_num(d.get("wall_s")) / 60.0)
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
    env_id = str((_run_config(folder) or {}).get("train", {}).get("env", ""))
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


def _gif_uri(frames: Sequence[np.ndarray]) -> str:
    from microdreamer.runs import write_gif

    if len(frames) > MAX_GIF_FRAMES:
        idx = np.linspace(0, len(frames) - 1, MAX_GIF_FRAMES).round().astype(int)
        frames = [frames[i] for i in idx]
    with tempfile.TemporaryDirectory(prefix="microdreamer-report-") as tmp:
        path = write_gif(frames, Path(tmp) / "episode.gif", fps=8)
        return _file_uri(path, "image/gif")


# ------------------------------------------------------------------------------- html


def _fmt(v: Any, key: str = "") -> str:
    """A value for a table cell: short numbers, 'not reached' for a missing steps-to."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "not reached" if "steps_to" in key or "to_90" in key else "&mdash;"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return f"{v:,}"
    if isinstance(v, float):
        if math.isinf(v):
            return "inf"
        if v == int(v) and abs(v) >= 100:
            return f"{int(v):,}"
        a = abs(v)
        return f"{v:,.0f}" if a >= 1000 else f"{v:.1f}" if a >= 100 else f"{v:.3g}"
    if isinstance(v, list):
        if all(not isinstance(x, dict | list) for x in v):
            return ", ".join(_fmt(x, key) for x in v) or "&mdash;"
        return html.escape(_short(v))
    return html.escape(str(v))


def _is_matrix(v: Any) -> bool:
    """A mapping of at least two mappings of plain values, sharing most of their keys."""
    if not isinstance(v, dict) or len(v) < 2:
        return False
    inner = list(v.values())
    if not all(isinstance(x, dict) and x and all(not isinstance(y, dict | list)
                                                 for y in x.values()) for x in inner):
        return False
    keys = set().union(*inner)
    return len(keys) <= 12 and all(len(x) >= 0.6 * len(keys) for x in inner)


def _matrix_table(d: dict[str, dict[str, Any]], key: str) -> str:
    cols = list(dict.fromkeys(k for row in d.values() for k in row))
    # Long snake_case column names may break after an underscore.
    head = "<tr><th></th>" + "".join(f"<th>{html.escape(str(c)).replace('_', '_<wbr>')}</th>"
                                     for c in cols) + "</tr>"
    rows = "".join(f"<tr><th>{html.escape(str(r))}</th>"
                   + "".join(f'<td class="num">{_fmt(row.get(c), f"{key}.{c}")}</td>'
                             for c in cols) + "</tr>" for r, row in d.items())
    return f'<table class="matrix">{head}{rows}</table>'


def _kv_table(d: dict[str, Any], depth: int = 0, key: str = "") -> str:
    """A nested mapping as a table (nested mappings as tables inside their cell; a
    mapping of like mappings as one matrix)."""
    if depth == 0 and _is_matrix(d):
        return _matrix_table(d, key)
    rows = []
    for k, v in d.items():
        full = f"{key}.{k}"
        if _is_matrix(v):
            cell = _matrix_table(v, full)
        elif isinstance(v, dict) and v and depth < 2:
            cell = _kv_table(v, depth + 1, full)
        elif isinstance(v, dict):
            cell = html.escape(_short(v))
        else:
            cell = _fmt(v, full)
        rows.append(f"<tr><th>{html.escape(str(k))}</th><td>{cell}</td></tr>")
    return f'<table class="kv{" inner" if depth else ""}">{"".join(rows)}</table>'


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "&mdash;"
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"


def _success_cell(values: Sequence[float]) -> str:
    """Success as a number over a bar (mean; min-max below it for several seeds)."""
    vals = [v for v in values if math.isfinite(v)]
    if not vals:
        return '<td class="num">&mdash;</td>'
    mean = float(np.mean(vals))
    tone = "good" if mean >= THRESHOLD else "mid" if mean >= 0.5 else "bad"
    spread = (f'<span class="spread">{min(vals):.2f}&ndash;{max(vals):.2f}</span>'
              if len(vals) > 1 else "")
    return (f'<td class="num succ {tone}">{mean:.2f}<span class="bar"><i style="width:'
            f'{mean * 100:.0f}%"></i></span>{spread}</td>')


def _mean_cell(values: Sequence[float], fmt: str = "{:.1f}") -> str:
    vals = [v for v in values if math.isfinite(v)]
    if not vals:
        return '<td class="num">&mdash;</td>'
    spread = (f'<span class="spread">{fmt.format(min(vals))}&ndash;{fmt.format(max(vals))}'
              "</span>" if len(vals) > 1 else "")
    return f'<td class="num">{fmt.format(float(np.mean(vals)))}{spread}</td>'


def _steps90_cell(curves: Sequence[Curve]) -> str:
    got = [c.steps_to() for c in curves]
    hit = [g for g in got if g is not None]
    if not hit:
        return '<td class="num miss">not reached</td>'
    text = f"{np.median(hit):,.0f}"
    if len(curves) > 1:
        text += f'<span class="spread">{len(hit)}/{len(curves)} seeds reached' + \
            (", median" if len(hit) > 1 else "") + "</span>"
    return f'<td class="num">{text}</td>'


def _row(name: str, curves: Sequence[Curve], cls: str = "", differs: str = "") -> str:
    evals = [c for c in curves if c.records]
    cells = [f'<td class="name">{name}'
             + (f'<span class="differs">{html.escape(differs)}</span>' if differs else "")
             + "</td>",
             f'<td class="num">{len(curves)}</td>']
    if not evals:
        cells.append('<td colspan="7" class="miss">no greedy evaluation yet</td>')
        return f'<tr class="{cls}">{"".join(cells)}</tr>'
    cells += [_success_cell([c.final(SUCCESS_KEY) for c in evals]),
              _success_cell([c.best_success() for c in evals]),
              _steps90_cell(evals),
              _mean_cell([c.final("eval/collisions") for c in evals]),
              _mean_cell([c.final("eval/steps_to_target") for c in evals]),
              _mean_cell([_num(c.summary.get("env_steps")) for c in evals], "{:,.0f}"),
              _mean_cell([c.final("wall_s") / 60.0 for c in evals], "{:.1f}")]
    return f'<tr class="{cls}">{"".join(cells)}</tr>'


def success_table(groups: Sequence[Group]) -> str:
    """One row per config (mean and min-max over its seeds), then one per run under it."""
    head = ("<tr><th>config / run</th><th>seeds</th><th>final success</th>"
            "<th>best success</th><th>env steps to 90%</th><th>collisions*</th>"
            "<th>steps to target*</th><th>env steps</th><th>wall time (min)</th></tr>")
    body = []
    for g in groups:
        body.append(_row(f"<b>{html.escape(g.label)}</b>", g.curves, "group", g.differs))
        if len(g.curves) > 1:
            for c in g.curves:
                seed = f" <small>seed {c.seed}</small>" if c.seed is not None else ""
                body.append(_row(f"&nbsp;&nbsp;&#8627; {html.escape(c.name)}{seed}", [c],
                                 "member"))
    return (f'<table class="results"><thead>{head}</thead><tbody>{"".join(body)}</tbody>'
            '</table><p class="note small">Success: greedy evaluations (several seeds: the mean, '
            "min&ndash;max below it). *Per episode at the final evaluation; steps to target "
            "over the episodes that reached it.</p>")


MACHINE_KEYS = ("cpu", "cores", "threads", "isa", "torch_threads", "gpu", "python", "platform")


def machine_table(benchmarks: Sequence[Benchmark], runs: Sequence[Path]) -> str:
    """Distinct machines of the benchmark results (and this one), with what ran on each."""
    machines: dict[str, tuple[dict[str, Any], list[str]]] = {}
    for b in benchmarks:
        m = b.data.get("machine")
        if not isinstance(m, dict):
            continue
        key = json.dumps({k: m.get(k) for k in MACHINE_KEYS}, sort_keys=True, default=str)
        machines.setdefault(key, (m, []))[1].append(b.name)
    unrecorded = []
    for run in runs:
        recorded = read_machines(run)
        if not recorded:
            unrecorded.append(Path(run).name)
        for m in recorded:
            key = json.dumps({k: m.get(k) for k in MACHINE_KEYS}, sort_keys=True, default=str)
            names = machines.setdefault(key, (m, []))[1]
            if f"run {Path(run).name}" not in names:
                names.append(f"run {Path(run).name}")
    here = machine_info()
    what = "this report" + (f" and the rollouts of {len(runs)} run(s)" if runs else "") + (
        f" (runs {', '.join(unrecorded)} predate machine.json: their training machine is "
        "not recorded)" if unrecorded else "")
    rows = []
    entries = [*machines.values(), (here, [what])]
    for m, names in entries:
        isa = m.get("isa")
        isa_text = ", ".join(isa) if isinstance(isa, list) and isa else (
            "not recorded" if isa is None else _fmt(isa))
        cores = m.get("cores", m.get("threads"))
        rows.append("<tr>" + "".join([
            f"<td>{_fmt(m.get('cpu'))}</td>", f'<td class="num">{_fmt(cores)}</td>',
            f"<td>{html.escape(isa_text)}</td>",
            f'<td class="num">{_fmt(m.get("torch_threads"))}</td>',
            f"<td>{_fmt(m.get('gpu')) if m.get('gpu') else 'none'}</td>",
            f"<td><small>{_fmt(m.get('platform'))}</small></td>",
            f"<td><small>{html.escape(', '.join(names))}</small></td>"]) + "</tr>")
    head = ("<tr><th>CPU</th><th>cores</th><th>ISA</th><th>torch threads</th><th>GPU</th>"
            "<th>platform</th><th>used for</th></tr>")
    return f'<table class="results">{head}{"".join(rows)}</table>'


def train_command(train: dict[str, Any], folder: Path) -> str:
    """A ``microdreamer train`` line that trains ``train`` (a run's config) again.

    It lists the values that differ from the default preset with the run's env; a
    mapping (``env_kwargs``, ``agent``) is given whole, as the override replaces the
    preset's mapping rather than merging into it.
    """
    from microdreamer.cli import CLIError, load_config
    from microdreamer.train import ConfigError, TrainConfig

    env = str(train.get("env", ""))
    try:
        base = dataclasses.asdict(TrainConfig.from_dict(load_config("default", {}, env=env)))
    except (CLIError, ConfigError, TypeError, ValueError):
        base = dataclasses.asdict(TrainConfig())
    words = ["microdreamer", "train", env]
    for k, v in train.items():
        if k in ("env", "run_dir") or base.get(k) == v:
            continue
        text = v if isinstance(v, str) else json.dumps(v, separators=(",", ":"))
        words.append(f"{k}={text}")
    words += ["--runs", str(folder.parent), "--name", f"{folder.name}-again"]
    return " ".join(shlex.quote(w) for w in words)


def _bench_command(b: Benchmark) -> str:
    cmd = str(b.data.get("command", "(not recorded)"))
    return cmd if cmd.startswith(("python", "(")) else f"python {cmd}"


CSS = """
:root { --ink:#1f2933; --muted:#62707f; --line:#e3e8ee; --bg:#f7f9fb; --accent:#2b6cb0;
        --good:#1a9850; --mid:#d08c00; --bad:#d73027; }
* { box-sizing: border-box; }
body { margin:0; font:14px/1.45 system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;
       color:var(--ink); background:var(--bg); }
header { background:#1f2d3d; color:#fff; padding:22px 32px 16px; }
header h1 { margin:0 0 4px; font-size:22px; font-weight:600; }
header p { margin:0; color:#c5d0dc; font-size:13px; }
nav { position:sticky; top:0; z-index:2; background:#fff; border-bottom:1px solid var(--line);
      padding:8px 32px; display:flex; flex-wrap:wrap; gap:4px 18px; font-size:13px; }
nav a { color:var(--accent); text-decoration:none; }
nav a.empty { color:#a0aab5; }
main { max-width:1240px; margin:0 auto; padding:8px 24px 48px; }
section { background:#fff; border:1px solid var(--line); border-radius:8px;
          padding:16px 20px 18px; margin:18px 0; }
h2 { margin:0 0 10px; font-size:18px; font-weight:600; }
h3 { margin:16px 0 8px; font-size:15px; font-weight:600; }
p.note { color:var(--muted); margin:6px 0; }
p.note.small { font-size:12px; }
img.fig { display:block; max-width:100%; height:auto; margin:8px auto; }
.cards { display:flex; flex-wrap:wrap; gap:10px; margin:4px 0 8px; }
.card { flex:1 1 170px; max-width:260px; border:1px solid var(--line); border-radius:6px;
        padding:8px 12px; background:var(--bg); }
.card .big { font-size:24px; font-weight:600; }
.card .lbl { color:var(--muted); font-size:12px; overflow-wrap:anywhere; }
table { border-collapse:collapse; }
table.results { width:100%; font-size:13px; }
table.results th { text-align:left; font-weight:600; color:var(--muted); font-size:12px;
                   border-bottom:2px solid var(--line); padding:6px 8px; vertical-align:bottom; }
table.results td { border-bottom:1px solid var(--line); padding:5px 8px; vertical-align:top; }
tr.member td { color:var(--muted); font-size:12px; }
td.num { text-align:right; white-space:nowrap; font-variant-numeric:tabular-nums; }
td.succ { font-weight:600; }
td.succ .bar { display:block; width:64px; height:5px; margin:2px 0 0 auto; border-radius:3px;
               background:#e6eaef; overflow:hidden; }
td.succ .bar i { display:block; height:100%; background:var(--tone); }
tr td.good { --tone:var(--good); color:var(--good); }
tr td.mid { --tone:var(--mid); color:#a86f00; }
tr td.bad { --tone:var(--bad); color:var(--bad); }
td.miss { color:var(--muted); font-style:italic; }
.spread { display:block; font-size:11px; color:var(--muted); font-weight:400; }
.differs { display:block; font-size:11px; color:var(--muted); font-family:ui-monospace,monospace;
           overflow-wrap:anywhere; }
table.kv { font-size:13px; }
table.kv th { text-align:left; font-weight:500; color:var(--muted); padding:3px 12px 3px 0;
              vertical-align:top; white-space:nowrap; }
table.kv td { padding:3px 0; font-variant-numeric:tabular-nums; }
table.kv.inner th { font-size:12px; }
table.matrix { font-size:12px; margin:2px 0 6px; }
table.matrix th { font-weight:500; color:var(--muted); padding:2px 8px; text-align:right;
                  vertical-align:bottom; border-bottom:1px solid var(--line); }
table.matrix tr th:first-child { text-align:left; white-space:nowrap; }
table.matrix td { padding:2px 8px; border-bottom:1px solid var(--line); }
.bench { display:grid; grid-template-columns:minmax(260px, 1fr) minmax(0, 1.5fr); gap:16px;
         border-top:1px solid var(--line); padding:12px 0 4px; }
.bench:first-of-type { border-top:none; }
.bench h3 { margin:0 0 4px; }
.bench .meta { color:var(--muted); font-size:12px; margin-bottom:8px; }
.bench img.thumb { display:block; max-width:100%; max-height:400px; width:auto;
                   height:auto; margin-left:auto; border:1px solid var(--line);
                   border-radius:4px; }
.bench.noimg, .bench.wide { grid-template-columns:1fr; }
.bench.wide img.thumb { margin:0 auto; }
.bench > div { min-width:0; overflow-x:auto; }
label.zoom { display:block; cursor:zoom-in; }
label.zoom input { display:none; }
label.zoom input:checked + img { position:fixed; z-index:10; inset:1vh 1vw; width:98vw;
    height:98vh; max-width:none; max-height:none; margin:0; object-fit:contain;
    background:#fff; border:1px solid var(--line); border-radius:6px;
    box-shadow:0 8px 40px rgba(0,0,0,.35); cursor:zoom-out; }
code, pre { font-family:ui-monospace,SFMono-Regular,Menlo,monospace; font-size:12px; }
pre { background:var(--bg); border:1px solid var(--line); border-radius:4px; padding:8px 10px;
      white-space:pre-wrap; overflow-wrap:anywhere; margin:4px 0 10px; }
.gifs { display:flex; flex-wrap:wrap; gap:18px; }
.gifrun { border:1px solid var(--line); border-radius:6px; padding:10px; }
.gifrun h3 { margin:0 0 6px; font-size:14px; }
.gifpair { display:flex; gap:12px; flex-wrap:wrap; }
figure { margin:0; text-align:center; }
figure img.gif { width:256px; height:256px; image-rendering:pixelated;
                 border:1px solid var(--line); }
figcaption { font-size:12px; color:var(--muted); margin-top:2px; }
figcaption b.ok { color:var(--good); } figcaption b.fail { color:var(--bad); }
details { margin:6px 0; } summary { cursor:pointer; color:var(--accent); }
"""

SECTIONS = [("learning-curves", "Learning curves"), ("success", "Success"),
            ("training-ratio", "Training ratio"), ("trajectories", "Trajectories"),
            ("episodes", "Episodes"), ("benchmarks", "Benchmarks"), ("machine", "Machine"),
            ("commands", "Commands")]


def _section(sid: str, title: str, body: str) -> str:
    return f'<section id="{sid}"><h2>{html.escape(title)}</h2>{body}</section>'


def _img(uri: str, alt: str, cls: str = "fig") -> str:
    """An embedded image; a click shows it over the page at full size (CSS only)."""
    return (f'<label class="zoom" title="click to enlarge"><input type="checkbox">'
            f'<img class="{cls}" src="{uri}" alt="{html.escape(alt)}"></label>')


def _bench_card(b: Benchmark) -> str:
    meta = [f"<code>{html.escape(str(b.data.get('command', '')))}</code>"]
    if b.data.get("date") or b.data.get("time"):
        meta.append(html.escape(str(b.data.get("date") or b.data.get("time"))))
    if isinstance(b.data.get("wall_s"), int | float):
        meta.append(f"ran {_duration(float(b.data['wall_s']))}")
    if b.data.get("quick"):
        meta.append("<b>--quick smoke run: not quoted</b>")
    img = (f'<div>{_img(_file_uri(b.png, "image/png"), b.name, "thumb")}</div>'
           if b.png else "")
    headline = b.data["headline"]
    wide = _is_matrix(headline) or any(_is_matrix(v) for v in headline.values())
    kind = " noimg" if not img else " wide" if wide else ""
    return (f'<div class="bench{kind}" id="bench-{html.escape(b.name)}">'
            f'<div><h3>{html.escape(b.name)}</h3><div class="meta">{" &middot; ".join(meta)}'
            f"</div>{_kv_table(b.data['headline'])}</div>{img}</div>")


def _cards(groups: Sequence[Group]) -> str:
    cards = []
    for g in groups[:8]:
        evals = [c for c in g.curves if c.records]
        if not evals:
            continue
        best = float(np.mean([c.best_success() for c in evals]))
        hit = [c.steps_to() for c in evals if c.steps_to() is not None]
        reach = (f"90% at {np.median(hit):,.0f} steps" if hit else "90% not reached")
        tone = "var(--good)" if best >= THRESHOLD else "var(--mid)" if best >= .5 else \
            "var(--bad)"
        cards.append(f'<div class="card"><div class="big" style="color:{tone}">{best:.2f}</div>'
                     f'<div class="lbl">best success &middot; {html.escape(g.label)}'
                     f"{f' ({len(evals)} seeds)' if len(evals) > 1 else ''}<br>{reach}</div>"
                     "</div>")
    return f'<div class="cards">{"".join(cards)}</div>' if cards else ""


def _families(groups: Sequence[Group]) -> list[tuple[str, list[Group]]]:
    """Groups split into figures: the run folders, then each benchmark's runs."""
    fam: dict[str, list[Group]] = {}
    for g in groups:
        fam.setdefault("run folders" if g.origin == "run" else g.origin, []).append(g)
    return list(fam.items())


def build_report(inputs: Iterable[str | Path], out: str | Path, episodes: int = 3,
                 seed: int = 123, log: Callable[[str], None] | None = None) -> Path:
    """Write the HTML report of ``inputs`` (runs, benchmark JSONs, PNGs, folders) to ``out``.

    ``episodes`` greedy episodes of each run's best checkpoint are rolled out for the
    trajectory map and the GIFs (0: none, the report is then instant). Everything is
    checked before anything is computed or written (ReportError, one line). Returns ``out``.
    """
    out = Path(out)
    if episodes < 0:
        raise ReportError(f"episodes={episodes}: give 0 (no rollouts) or more")
    if out.is_dir():
        raise ReportError(f"output {out} is a folder: give a file name, e.g. -o report.html")
    if not out.parent.is_dir():
        raise ReportError(f"output folder {out.parent} does not exist: create it or pick "
                          "another -o path")
    found = collect_inputs(inputs)
    say = log or (lambda _msg: None)
    started = time.time()

    run_curves = [_run_curve(p) for p in found.runs]
    ratio_benches = [b for b in found.benchmarks if b.is_training_ratio]
    bench_curves = [c for b in found.benchmarks if not b.is_training_ratio
                    for c in _benchmark_curves(b)]
    run_groups = group_curves(run_curves)
    bench_groups = group_curves(bench_curves)

    parts: dict[str, str] = {}
    # Learning curves.
    body = []
    for title, gs in _families(run_groups):
        for i in range(0, len(gs), 8):     # at most 8 configs per figure stay readable
            body.append(_img(curves_figure(gs[i:i + 8], title), f"learning curves: {title}"))
    families = _families(bench_groups)
    if families:
        body.append("<h3>Training runs recorded in benchmark results</h3>"
                    + _img(small_multiples(families, "steps"), "benchmark learning curves")
                    + "<details><summary>the same against wall time</summary>"
                    + _img(small_multiples(families, "wall"), "benchmark learning curves, "
                           "wall time") + "</details>")
    if not body:
        body.append('<p class="note">No run folder and no benchmark result with an eval '
                    "history among the inputs.</p>")
    elif len(run_curves) or bench_curves:
        body.insert(0, '<p class="note">Greedy evaluation success (fraction of episodes '
                       "that reached the target). Several seeds of one config: the mean line, "
                       "the min-max band and each seed faintly. Dashed: 90%.</p>")
    parts["learning-curves"] = "".join(body)

    # Success tables.
    body = [_cards(run_groups or bench_groups)]
    if run_groups:
        body.append("<h3>Run folders</h3>" + success_table(run_groups))
    if bench_groups:
        body.append("<h3>Training runs recorded in benchmark results</h3>"
                    + success_table(bench_groups))
    if not (run_groups or bench_groups):
        body.append('<p class="note">No training runs among the inputs: see the benchmark '
                    "headlines below.</p>")
    parts["success"] = "".join(body)

    # Benchmarks: each headline as a table, beside its own figure.
    if found.benchmarks or found.figures:
        body = [_bench_card(b) for b in found.benchmarks]
        loose = [p for p in found.figures if not p.stem.startswith("training_ratio")]
        for p in loose:
            body.append(f"<h3>{html.escape(p.name)}</h3>" + _img(_file_uri(p, "image/png"),
                                                                   p.name))
        parts["benchmarks"] = "".join(body)
    else:
        parts["benchmarks"] = '<p class="note">No benchmark result JSON among the inputs.</p>'

    # Training ratio.
    body = []
    for b in ratio_benches:
        uri = training_ratio_figure(b)
        if uri:
            body.append(_img(uri, "training ratio"))
        if not uri and b.png is not None:  # its own figure is also in its Benchmarks card
            body.append(_img(_file_uri(b.png, "image/png"), b.png.name))
        elif not uri:
            body.append(f'<p class="note">{html.escape(b.name)} has no per-ratio history and '
                        "no figure beside it.</p>")
    for p in found.figures:
        if p.stem.startswith("training_ratio"):
            body.append(_img(_file_uri(p, "image/png"), p.name))
    if body:
        body.insert(0, '<p class="note">The same run at several training ratios (replayed '
                       "steps per env step): success per env step and per minute, and the "
                       "env steps each ratio needed to reach 90%.</p>")
    else:
        body.append('<p class="note">benchmarks/results/training_ratio.json (or its PNG) is '
                    "not among the inputs.</p>")
    parts["training-ratio"] = "".join(body)

    # Rollouts: trajectories and GIFs.
    rollouts: list[Rollout] = []
    if episodes:
        for p in found.runs:
            say(f"report: {episodes} greedy episode(s) of {p}")
            try:
                rollouts.append(rollout_run(p, episodes, seed))
            except Exception as err:  # one broken run (diverged weights...) keeps the rest
                first = (str(err).strip().splitlines() or [""])[0]
                rollouts.append(Rollout(p, note=f"the rollout failed: {type(err).__name__}: "
                                                f"{first}"))
    drawn = [r for r in rollouts if r.mask is not None and r.episodes]
    body = []
    if drawn:
        body.append(f'<p class="note">{episodes} greedy episode(s) per run (env seeds '
                    f"{seed}&ndash;{seed + episodes - 1}) of its best checkpoint on its own "
                    "layout: the swarm's centre, green where it reached the target.</p>")
        body.append(_img(trajectories_figure(drawn), "trajectories"))
    elif not found.runs:
        body.append('<p class="note">No run folder among the inputs.</p>')
    elif not episodes:
        body.append('<p class="note">Not rolled out (--episodes 0).</p>')
    for r in rollouts:
        if r.note:
            body.append(f'<p class="note">{html.escape(r.run.name)}: {html.escape(r.note)}</p>')
    parts["trajectories"] = "".join(body)

    body = []
    for r in [r for r in drawn if any(e.frames for e in r.episodes)][:MAX_GIF_RUNS]:
        figs = []
        for ep in (e for e in r.episodes if e.frames):
            word = '<b class="ok">reached</b>' if ep.success else '<b class="fail">failed</b>'
            figs.append(f'<figure><img class="gif" src="{_gif_uri(ep.frames)}" '
                        f'alt="{"reached" if ep.success else "failed"} episode">'
                        f"<figcaption>{word} &middot; {ep.steps} steps &middot; return "
                        f"{ep.ret:.1f} &middot; {ep.collisions} collisions</figcaption></figure>")
        missing = [w for w, s in (("reached", True), ("failed", False))
                   if not any(e.success == s for e in r.episodes)]
        if missing:
            figs.append(f'<p class="note">no {" or ".join(missing)} episode in '
                        f"{len(r.episodes)}.</p>")
        body.append(f'<div class="gifrun"><h3>{html.escape(r.run.name)}</h3>'
                    f'<div class="gifpair">{"".join(figs)}</div></div>')
    parts["episodes"] = (f'<div class="gifs">{"".join(body)}</div>' if body else
                         '<p class="note">No rollout to show (no simulated run folder among the '
                         "inputs, or --episodes 0).</p>")
    if len(drawn) > MAX_GIF_RUNS:
        parts["episodes"] += (f'<p class="note">GIFs of the first {MAX_GIF_RUNS} runs of '
                              f"{len(drawn)}.</p>")

    parts["machine"] = machine_table(found.benchmarks, found.runs)

    # Commands: the benchmarks' command lines, the runs' configs.
    body = []
    if found.benchmarks:
        body.append("<h3>Benchmarks</h3>" + "".join(
            f"<div><b>{html.escape(b.name)}</b><pre>{html.escape(_bench_command(b))}</pre></div>"
            for b in found.benchmarks))
    if found.runs:
        body.append("<h3>Runs</h3>")
        for p in found.runs:
            data = _run_config(p) or {}
            body.append(f"<div><b>{html.escape(p.name)}</b> <small>({html.escape(str(p))})"
                        f"</small><pre>{html.escape(train_command(data.get('train', {}), p))}"
                        "</pre><details><summary>config.yaml</summary><pre>"
                        f"{html.escape((p / 'config.yaml').read_text())}</pre></details></div>")
        body.append('<p class="note">Each line trains the same config again (the values '
                    "that differ from the default preset; a mapping replaces the preset's "
                    "whole mapping).</p>")
    parts["commands"] = "".join(body) or '<p class="note">Nothing to list.</p>'

    empty = {"benchmarks": not (found.benchmarks or found.figures),
             "training-ratio": not ratio_benches and not any(
                 p.stem.startswith("training_ratio") for p in found.figures),
             "trajectories": not drawn, "episodes": not drawn,
             "learning-curves": not (run_curves or bench_curves)}
    nav = "".join(f'<a href="#{sid}"{" class=empty" if empty.get(sid) else ""}>{t}</a>'
                  for sid, t in SECTIONS)
    stamp = time.strftime("%Y-%m-%d %H:%M")
    what = (f"{len(found.runs)} run folder(s) in {len(run_groups)} config(s), "
            f"{len(found.benchmarks)} benchmark result(s)"
            + (f", {len(found.figures)} figure(s)" if found.figures else ""))
    page = (f"<!DOCTYPE html><html lang=en><head><meta charset=utf-8>"
            f'<meta name="viewport" content="width=device-width, initial-scale=1">'
            f"<title>microdreamer report</title><style>{CSS}</style></head><body>"
            f"<header><h1>microdreamer report</h1><p>{html.escape(what)} &middot; built "
            f"{stamp} in {time.time() - started:.0f} s</p></header><nav>{nav}</nav><main>"
            + "".join(_section(sid, t, parts[sid]) for sid, t in SECTIONS)
            + "</main></body></html>")
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(page, encoding="utf-8")
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return out
