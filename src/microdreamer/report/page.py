"""The report's HTML: tables, sections and :func:`build_report`."""


from __future__ import annotations

import dataclasses
import html
import json
import math
import os
import shlex
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from microdreamer.report.figures import (
    MAX_GIF_RUNS,
    Rollout,
    curves_figure,
    file_uri,
    gif_uri,
    rollout_run,
    small_multiples,
    training_ratio_figure,
    trajectories_figure,
)
from microdreamer.report.inputs import (
    SUCCESS_KEY,
    THRESHOLD,
    Benchmark,
    Curve,
    Group,
    ReportError,
    as_float,
    benchmark_curves,
    collect_inputs,
    group_curves,
    run_config,
    run_curve,
    short_value,
)
from microdreamer.runs import machine_info, read_machines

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
        return html.escape(short_value(v))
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
            cell = html.escape(short_value(v))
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
              _mean_cell([as_float(c.summary.get("env_steps")) for c in evals], "{:,.0f}"),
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
    img = (f'<div>{_img(file_uri(b.png, "image/png"), b.name, "thumb")}</div>'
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

    run_curves = [run_curve(p) for p in found.runs]
    ratio_benches = [b for b in found.benchmarks if b.is_training_ratio]
    bench_curves = [c for b in found.benchmarks if not b.is_training_ratio
                    for c in benchmark_curves(b)]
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
            body.append(f"<h3>{html.escape(p.name)}</h3>" + _img(file_uri(p, "image/png"),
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
            body.append(_img(file_uri(b.png, "image/png"), b.png.name))
        elif not uri:
            body.append(f'<p class="note">{html.escape(b.name)} has no per-ratio history and '
                        "no figure beside it.</p>")
    for p in found.figures:
        if p.stem.startswith("training_ratio"):
            body.append(_img(file_uri(p, "image/png"), p.name))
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
            figs.append(f'<figure><img class="gif" src="{gif_uri(ep.frames)}" '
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
            data = run_config(p) or {}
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
