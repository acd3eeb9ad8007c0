"""The report's inputs: run folders and benchmark JSONs found, their curves grouped by config."""


from __future__ import annotations

import dataclasses
import json
import math
import os
import re
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

SUCCESS_KEY = "eval/success_rate"
THRESHOLD = 0.9
# Config keys that do not change what is learned: runs differing only in these are seeds
# of one config and are drawn as one curve with a band.
NOT_CONFIG = {"seed", "run_dir", "device", "threads", "adapt_threads", "ray_address"}
# Folders never searched for inputs (a virtualenv or a run's replay holds no results).
SKIP_DIRS = {"__pycache__", "node_modules", "site-packages", "replay", "tb", "gifs"}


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


def run_config(folder: Path) -> dict[str, Any] | None:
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
        if run_config(here) is not None:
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
            if run_config(path) is not None:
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
        return np.array([as_float(r.get(key)) for r in self.records], dtype=float)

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
        return as_float(self.records[-1].get(key)) if self.records else math.nan

    def best_success(self) -> float:
        s = self.success
        return float(np.nanmax(s)) if len(s) and np.isfinite(s).any() else math.nan

    def steps_to(self, threshold: float = THRESHOLD) -> float | None:
        for r in self.records:
            if as_float(r.get(SUCCESS_KEY)) >= threshold:
                return float(r["step"])
        return None


def as_float(v: Any) -> float:
    """``v`` as a float; NaN where it is none (None, a string, a dict)."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        return math.nan
    return f


def eval_records(records: Iterable[Any]) -> list[dict[str, Any]]:
    """Eval records by step; ``wall_s`` made cumulative across resumes (each resume
    restarts the run's clock), or taken from the records' ``time`` when absent."""
    evals = [dict(r) for r in records
             if isinstance(r, dict) and "step" in r and math.isfinite(as_float(r.get(SUCCESS_KEY)))]
    evals.sort(key=lambda r: as_float(r["step"]))
    offset, last = 0.0, -math.inf
    t0 = next((as_float(r["time"]) for r in evals if "time" in r), math.nan)
    for r in evals:
        w = as_float(r.get("wall_s"))
        if not math.isfinite(w):
            w = as_float(r.get("time")) - t0
        if w < last:  # a resume restarted the clock
            offset += last
        last = w
        r["wall_s"] = w + offset
    return evals


def run_curve(folder: Path) -> Curve:
    from microdreamer.runs import read_metrics

    data = run_config(folder) or {}
    summary: dict[str, Any] = {}
    records = read_metrics(folder / "metrics.jsonl")
    steps = [r["step"] for r in records if isinstance(r.get("step"), int | float)]
    summary["env_steps"] = max(steps) if steps else None
    ratio = [r["train_ratio_achieved"] for r in records
             if isinstance(r.get("train_ratio_achieved"), int | float)]
    summary["train_ratio_achieved"] = ratio[-1] if ratio else None
    config = dict(data.get("train") or {})
    return Curve(folder.name, "run", eval_records(records), config, folder, summary)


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


def benchmark_curves(bench: Benchmark) -> list[Curve]:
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
        curves.append(Curve(name, bench.name, eval_records(holder["history"]), config,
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
            parts = [f"{k}={short_value(f.get(k))}" for k in varying if k in f]
            g.differs = ", ".join(parts[:5]) + (" ..." if len(parts) > 5 else "")
    return groups


def short_value(v: Any) -> str:
    """``v`` as at most 40 characters of text (a table cell of a config value)."""
    text = json.dumps(v, default=str) if not isinstance(v, str) else v
    return text if len(text) <= 40 else text[:37] + "..."
