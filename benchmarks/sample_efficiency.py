"""Sample efficiency: env steps to 90% greedy success, DreamerV3 against model-free RL.

Every registered microdreamer env at its default size (and ``maze2``, the default run's
2x2 maze with 60-step episodes), with these methods:

* ``microdreamer``: the shipped defaults (``configs/default.yaml``'s agent, as recipe.py
  trains every task), evaluated greedily every ``--eval-every`` env steps;
* ``ppo``, ``sac``, ``dqn``: Stable-Baselines3 with its own default hyper-parameters
  (``train_sb3``: untuned, as the agent is untuned per env), on the same env and the agent's
  observation keys (the position vectors); SAC needs a Box action space and trains on the
  env with ``action_type=continuous``;
* ``planner``, ``random``: no training, one evaluation: a flat line.

Every learner is evaluated on the same schedule and on the same episodes: the evaluation at
env step S runs episodes seeded 10,000 + S + i, as the trainer seeds the agent's.
Headline: ``steps_to_90`` (per env and method: the mean over seeds of the first env step
whose greedy success was >= 0.9; null unless every seed reached it within the budget, with
``reached: k/n``), ``best_success`` (mean, min, max over seeds) and
``fewer_steps_than_model_free`` (per env: the best model-free method's steps_to_90 over
microdreamer's; null when either never reached it). ``--agent-seeds`` gives the agent
fewer seeds than the model-free learners where a CPU cannot afford three. Each run is its
own process (``--jobs`` at a time, the cores split); the JSON and PNG are written after
every finished run, so a suite stopped part-way keeps what finished. ``--add-to PREV.json
[MORE.json ...]`` keeps previous results' finished runs (same schedule) and runs only the
rest, so the three seeds or the five envs can be filled in over several sittings, or on
several machines and merged.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import gymnasium as gym

from microdreamer.cli import int_at_least
from microdreamer.train import TrainConfig

try:
    from common import in_fresh_process, parser, write_result
    from recipe import MAZE2
    from training import QUICK_RUN, preset, run
except ImportError:
    from benchmarks.common import in_fresh_process, parser, write_result
    from benchmarks.recipe import MAZE2
    from benchmarks.training import QUICK_RUN, preset, run

NAME = "sample_efficiency"
NAMESPACE = "microdreamer/"
#: name -> the env id (without the namespace), its settings, its budget in env steps
ENVS: dict[str, dict[str, Any]] = {
    "Maze-v0": dict(env="Maze-v0", env_kwargs={}, budget=32_000),
    "Vascular-v0": dict(env="Vascular-v0", env_kwargs={}, budget=32_000),
    "Racetrack-v0": dict(env="Racetrack-v0", env_kwargs={}, budget=32_000),
    "Aneurysm-v0": dict(env="Aneurysm-v0", env_kwargs={}, budget=32_000),
    "FlowChannel-v0": dict(env="FlowChannel-v0", env_kwargs={}, budget=32_000),
    "maze2": dict(env="Maze-v0", env_kwargs=MAZE2, budget=16_000),
}
DEFAULT_ENVS = tuple(n for n in ENVS if n != "maze2")
QUICK_ENVS = ("maze2",)
MODEL_FREE = ("ppo", "sac", "dqn")
UNTRAINED = ("planner", "random")
METHODS = ("microdreamer", *MODEL_FREE, *UNTRAINED)
RATE = 0.9
#: torch threads of an SB3 run: its MLPs (64-256 wide, batches <= 256) gain nothing from a
#: second thread, which only contends with the other runs and the env
SB3_THREADS = 1
#: a micro agent for --quick (the smoke run checks the plumbing, not the learning)
QUICK_AGENT = dict(deter=32, hidden=32, stoch=4, classes=4, blocks=1, units=32, cnn_depth=4,
                   mlp_layers=1, fused_norm=False)
#: --quick evaluations: a multiple of the agent's 8 envs that its 200-step prefill ends on,
#: so the agent's points (none during its prefill) fall on the SB3 ones
QUICK_EVAL_EVERY = 200
#: --quick SB3: PPO rollouts that fit the tiny budget (its default 2048 would triple it);
#: fewer, smaller SAC updates (one per step of batch 256 is most of the smoke run)
QUICK_SB3 = {"ppo": dict(n_steps=200, batch_size=50),
             "sac": dict(learning_starts=400, batch_size=64)}
NOTES = {
    "steps_to_90": "per env and method: mean over seeds of the first env step whose greedy "
                   "success was >= 0.9; null unless every finished seed reached it within "
                   "the budget ('reached': k/n counts them; 'per_seed' has null for a seed "
                   "that never did). planner/random: one evaluation, 0 if it is >= 0.9.",
    "fewer_steps_than_model_free": "best (lowest) model-free steps_to_90 mean over "
                                   "microdreamer's; null when either is null",
    "eval": "greedy; the evaluation at env step S runs episodes seeded 10000 + S + i for "
            "every learner (the trainer's seeding of the agent's evaluations); planner and "
            "random run seeds 10000 + i. microdreamer is not evaluated during its random "
            "prefill (default.yaml: the first 4000 env steps): its curve starts there",
    "sb3": "Stable-Baselines3 default hyper-parameters; observation keys = the agent's "
           "encoder keys; SAC on action_type=continuous",
}


# ---------------------------------------------------------------------- one run (worker)


def schedule(args: argparse.Namespace, env: str) -> dict[str, int]:
    """Budget and evaluation schedule of ``env``: the same for every method."""
    default = QUICK_RUN if args.quick else preset("default")
    return {"budget": args.budget or (QUICK_RUN["total_steps"] if args.quick
                                      else ENVS[env]["budget"]),
            "eval_every": args.eval_every or (QUICK_EVAL_EVERY if args.quick
                                              else int(default["eval_every"])),
            "eval_episodes": args.eval_episodes or int(default["eval_episodes"])}


def curve(history: list[dict]) -> list[dict]:
    """A history in one shape for every method: step, success rate, return, wall time."""
    out = []
    for h in history:
        point = {"step": int(h["step"]),
                 "success_rate": float(h.get("success_rate", h.get("eval/success_rate"))),
                 "return": float(h.get("return", h.get("eval/return", math.nan)))}
        if "wall_s" in h:
            point["wall_s"] = round(float(h["wall_s"]), 1)
        out.append(point)
    return out


def row(env: str, method: str, seed: int | None, env_kwargs: dict, sched: dict,
        history: list[dict], wall_s: float, **extra: Any) -> dict:
    """One finished run: what it trained on, its curve and its figures."""
    from microdreamer.evaluation import steps_to_success

    hist = curve(history)
    return {"env": env, "method": method, "seed": seed, "env_id": NAMESPACE + ENVS[env]["env"],
            "env_kwargs": env_kwargs, **sched,
            "env_steps": hist[-1]["step"] if hist else 0,
            "steps_to_90": steps_to_success(hist, RATE),
            "best_success": max((h["success_rate"] for h in hist), default=None),
            "final_success": hist[-1]["success_rate"] if hist else None,
            "wall_s": round(wall_s, 1), **extra, "history": hist}


def agent_config(env: str, seed: int, sched: dict, threads: int, quick: bool) -> dict:
    """The TrainConfig fields of the agent's run: default.yaml's, ``env`` and the schedule."""
    spec = ENVS[env]
    cfg = preset("default", settings={"env": NAMESPACE + spec["env"]},
                 env_kwargs=dict(spec["env_kwargs"]))
    if quick:
        cfg.update(QUICK_RUN)
        cfg["agent"] = {**cfg["agent"], **QUICK_AGENT}
    # the full budget (no stop at 90%): best_success and the curve cover it as for SB3
    cfg.update(total_steps=sched["budget"], eval_every=sched["eval_every"],
               eval_episodes=sched["eval_episodes"], checkpoint_every=sched["budget"],
               target_success=None, seed=seed, threads=threads)
    return cfg


def run_agent(env: str, seed: int, sched: dict, threads: int, quick: bool,
              runs: Path | None) -> dict:
    """DreamerV3 with the shipped defaults (default.yaml's agent) on ``env``."""
    cfg = agent_config(env, seed, sched, threads, quick)
    with tempfile.TemporaryDirectory(prefix="mdbench-se-") as tmp:
        summary = run(f"se-{env}-s{seed}", out_dir=runs or Path(tmp), **cfg)
    return row(env, "microdreamer", seed, cfg["env_kwargs"], sched, summary["history"],
               summary["wall_s"], updates=summary["updates"], agent=cfg["agent"],
               training=recipe_of(cfg),
               preset=cfg.get("preset"), torch_threads=threads)


def run_model_free(method: str, env: str, seed: int, sched: dict, threads: int,
                   quick: bool) -> dict:
    """SB3 ``method`` (defaults) on ``env`` with the agent's observation keys."""
    import torch

    from microdreamer.baselines import train_sb3
    from microdreamer.baselines.sb3 import DEFAULT_EVAL_SEED

    threads = min(threads, SB3_THREADS)
    torch.set_num_threads(threads)
    spec = ENVS[env]
    env_kwargs = dict(spec["env_kwargs"])
    if method == "sac":
        env_kwargs["action_type"] = "continuous"
    obs_keys = preset("default", settings={"env": NAMESPACE + spec["env"]})["agent"][
        "encoder_keys"]
    algo_kwargs = QUICK_SB3.get(method, {}) if quick else {}
    started = time.time()
    result = train_sb3(NAMESPACE + spec["env"], algo=method, total_steps=sched["budget"], seed=seed,
                       env_kwargs=env_kwargs, obs_keys=obs_keys,
                       eval_every=sched["eval_every"], eval_episodes=sched["eval_episodes"],
                       eval_seed=DEFAULT_EVAL_SEED, algo_kwargs=algo_kwargs)
    wall = time.time() - started
    result.model.get_env().close()
    return row(env, method, seed, env_kwargs, sched, result.history, wall,
               obs_keys=list(obs_keys), algo_kwargs=algo_kwargs, torch_threads=threads)


def run_untrained(method: str, env: str, sched: dict) -> dict:
    """One evaluation of the planner or random actions: a flat line at step 0."""
    from microdreamer.baselines import PlannerPolicy, RandomPolicy
    from microdreamer.baselines.sb3 import DEFAULT_EVAL_SEED
    from microdreamer.evaluation import evaluate_policy

    spec = ENVS[env]
    env_kwargs = dict(spec["env_kwargs"])
    policy = PlannerPolicy() if method == "planner" else RandomPolicy(seed=0)
    started = time.time()
    e = gym.make(NAMESPACE + spec["env"], **env_kwargs)
    try:
        r = evaluate_policy(e, policy, episodes=sched["eval_episodes"], seed=DEFAULT_EVAL_SEED)
    finally:
        e.close()
    return row(env, method, None, env_kwargs, {**sched, "budget": 0},
               [{"step": 0, "success_rate": r["success_rate"], "return": r["return"]}],
               time.time() - started)


def run_one(args: argparse.Namespace, method: str, env: str, seed: int | None,
            threads: int) -> dict:
    """Run one (method, env, seed) in this process."""
    sched = schedule(args, env)
    if method == "microdreamer":
        return run_agent(env, int(seed), sched, threads, args.quick, args.runs)
    if method in MODEL_FREE:
        return run_model_free(method, env, int(seed), sched, threads, args.quick)
    return run_untrained(method, env, sched)


# ------------------------------------------------------------------------ figures, report


def _stats(values: list[float]) -> dict[str, float]:
    return {"mean": round(sum(values) / len(values), 4), "min": min(values),
            "max": max(values)}


def headline(rows: list[dict], envs: list[str], methods: list[str]) -> dict:
    """steps_to_90, best_success and fewer_steps_than_model_free over the finished rows."""
    steps: dict[str, dict] = {}
    best: dict[str, dict] = {}
    ratio: dict[str, float | None] = {}
    best_mf: dict[str, str | None] = {}
    for env in envs:
        steps[env], best[env] = {}, {}
        for m in methods:
            rs = sorted((r for r in rows if r["env"] == env and r["method"] == m),
                        key=lambda r: -1 if r["seed"] is None else r["seed"])
            if not rs:
                continue
            per = [r["steps_to_90"] for r in rs]
            reached = [s for s in per if s is not None]
            steps[env][m] = {"mean": (sum(reached) / len(per) if len(reached) == len(per)
                                      else None),
                             "reached": f"{len(reached)}/{len(per)}", "per_seed": per}
            best[env][m] = _stats([r["best_success"] for r in rs])
        agent = steps[env].get("microdreamer", {}).get("mean")
        mf = {m: steps[env][m]["mean"] for m in MODEL_FREE
              if m in steps[env] and steps[env][m]["mean"] is not None}
        best_mf[env] = min(mf, key=mf.get) if mf else None
        ratio[env] = (round(mf[best_mf[env]] / agent, 2) if mf and agent else None)
    return {"steps_to_90": steps, "best_success": best,
            "fewer_steps_than_model_free": ratio, "best_model_free": best_mf}


def print_table(rows: list[dict], head: dict) -> None:
    """Per env and method: seeds reached, mean steps to 90%, best success, wall time."""
    print(f"{'env':15s} {'method':12s} {'reached':>7s} {'steps_to_90':>11s} "
          f"{'best success (min-max)':>23s} {'wall min':>8s}")
    for env, per in head["steps_to_90"].items():
        for m, s in per.items():
            b = head["best_success"][env][m]
            wall = sum(r["wall_s"] for r in rows if r["env"] == env and r["method"] == m)
            mean = "-" if s["mean"] is None else f"{s['mean']:.0f}"
            print(f"{env:15s} {m:12s} {s['reached']:>7s} {mean:>11s} "
                  f"{b['mean']:10.2f} ({b['min']:.2f}-{b['max']:.2f}) {wall / 60:8.1f}")
        ratio = head["fewer_steps_than_model_free"].get(env)
        if ratio is not None:
            print(f"{env:15s} fewer steps than model-free ({head['best_model_free'][env]}): "
                  f"{ratio:.2f}x")


def plot(rows: list[dict], envs: list[str], methods: list[str], path: Path) -> None:
    """Per env: success vs env steps, the mean over seeds and its min-max band per method
    (planner and random: dashed flat lines)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    shown = [e for e in envs if any(r["env"] == e for r in rows)]
    if not shown:
        return
    cols = min(3, len(shown))
    nrows = math.ceil(len(shown) / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(4.6 * cols, 3.6 * nrows), squeeze=False)
    colors = {m: plt.cm.tab10(i) for i, m in enumerate(METHODS)}
    for ax, env in zip(axes.flat, shown, strict=False):
        for m in methods:
            rs = [r for r in rows if r["env"] == env and r["method"] == m and r["history"]]
            if not rs:
                continue
            if m in UNTRAINED:
                ax.axhline(rs[0]["history"][0]["success_rate"], color=colors[m], ls="--",
                           lw=1.2, label=f"{m} (no training)")
                continue
            grid = np.array(sorted({h["step"] for r in rs for h in r["history"]}))
            ys = np.array([np.interp(grid, [h["step"] for h in r["history"]],
                                     [h["success_rate"] for h in r["history"]]) for r in rs])
            ax.plot(grid, ys.mean(0), color=colors[m], lw=1.6, label=f"{m} (n={len(rs)})")
            ax.fill_between(grid, ys.min(0), ys.max(0), color=colors[m], alpha=0.18, lw=0)
        ax.axhline(RATE, color="grey", ls=":", lw=1)
        ax.set_title(env)
        ax.set_xlabel("env steps")
        ax.set_ylabel("greedy success rate")
        ax.set_ylim(-0.02, 1.02)
        ax.legend(fontsize=7, loc="best")
    for ax in list(axes.flat)[len(shown):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def report(args: argparse.Namespace, rows: list[dict], failed: list[dict], plan: list[tuple],
           envs: list[str], methods: list[str], seeds: list[int], agent_seeds: list[int],
           provenance: dict, started: float) -> None:
    """Print the table; write the JSON and the PNG (after every finished run)."""
    head = headline(rows, envs, methods)
    print_table(rows, head)
    head["runs_finished"] = f"{len(rows)}/{len(plan)}"
    done = {(r["method"], r["env"], r["seed"]) for r in rows}
    detail = {"envs": {e: {"env_id": NAMESPACE + ENVS[e]["env"],
                           "env_kwargs": ENVS[e]["env_kwargs"], **schedule(args, e)}
                       for e in envs},
              "methods": methods, "seeds": seeds, "agent_seeds": agent_seeds, "notes": NOTES,
              "pending": [list(p) for p in plan if p not in done
                          and p not in {(f["method"], f["env"], f["seed"]) for f in failed}],
              "failed": failed, "runs": rows,
              **({"added_to": provenance} if provenance else {})}
    path = write_result(NAME, args, head, detail, started)
    plot(rows, envs, methods, path.with_suffix(".png"))


# ------------------------------------------------------------------------------- the CLI


def choose(p: argparse.ArgumentParser, text: str | None, options: tuple[str, ...],
           default: tuple[str, ...], what: str) -> list[str]:
    """A comma list of names from ``options`` (case-insensitive), or an argparse error."""
    if text is None:
        return list(default)
    lower = {o.lower(): o for o in options}
    names = [n.strip().removeprefix(NAMESPACE) for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n.lower() not in lower]
    if unknown or not names:
        p.error(f"--{what}: unknown {what} {unknown or text!r}: choose from "
                f"{', '.join(options)}")
    return list(dict.fromkeys(lower[n.lower()] for n in names))


def seeds_of(p: argparse.ArgumentParser, text: str | None, quick: bool,
             flag: str = "--seeds") -> list[int]:
    """The training seeds (default 0,1,2; --quick 0,1)."""
    if text is None:
        return [0, 1] if quick else [0, 1, 2]
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        p.error(f"{flag} {text!r}: a comma list of integers, e.g. 0,1,2")
    if not seeds:
        p.error(f"{flag}: give at least one seed, e.g. 0,1,2")
    return list(dict.fromkeys(seeds))


SCHEDULE_KEYS = ("budget", "eval_every", "eval_episodes")
#: default.yaml's training settings that are part of the agent's recipe (a row's "training")
RECIPE_KEYS = ("num_envs", "train_ratio", "batch_length", "prefill", "prefill_hold")
#: what a row that predates its "training" record ran with, where known for certain
#: (prefill_hold did not exist: a fresh random action every step)
BEFORE_RECORDED = {"prefill_hold": 1.0}


def recipe_of(cfg: dict) -> dict:
    """``RECIPE_KEYS`` of a run's TrainConfig fields (TrainConfig's defaults where unset)."""
    full = TrainConfig(**cfg)
    return {k: getattr(full, k) for k in RECIPE_KEYS}


def changed_agent_settings(r: dict, args: argparse.Namespace) -> str:
    """The agent settings (and ``RECIPE_KEYS``) in which a kept microdreamer run differs from
    the shipped defaults ("" if none): a run of other settings does not measure today's
    defaults."""
    cfg = agent_config(r["env"], r["seed"], schedule(args, r["env"]), 1, args.quick)
    now, then = json.loads(json.dumps(cfg["agent"])), r.get("agent") or {}
    changed = [f"{k}: {then.get(k)!r} then, {now.get(k)!r} now"
               for k in sorted({*now, *then}) if now.get(k) != then.get(k)]
    trained, recipe = r.get("training") or BEFORE_RECORDED, recipe_of(cfg)
    changed += [f"{k}: {trained[k]!r} then, {recipe[k]!r} now" for k in RECIPE_KEYS
                if k in trained and trained[k] != recipe[k]]
    return ", ".join(changed)


def previous_runs(p: argparse.ArgumentParser, args: argparse.Namespace) -> tuple[list[dict], dict]:
    """The finished runs of ``--add-to``'s results (kept, not rerun; a run two of them hold is
    taken from the first) and what they recorded of their provenance; an argparse error if
    one is not a result this run can add to (another benchmark, --quick or not, another
    schedule for an env)."""
    rows: dict[tuple, dict] = {}
    provenance: dict[str, list] = {"commands": [], "machines": []}
    for path in args.add_to:
        try:
            record = json.loads(Path(path).read_text())
            runs = record["detail"]["runs"]
        except (OSError, ValueError, KeyError, TypeError) as err:
            p.error(f"--add-to {path}: not a readable {NAME} result ({type(err).__name__}: "
                    f"{err}); give a JSON this benchmark wrote")
        if record.get("benchmark") != NAME or bool(record.get("quick")) != args.quick:
            p.error(f"--add-to {path}: a {record.get('benchmark')!r} result"
                    f"{' (--quick)' if record.get('quick') else ''}; give a {NAME} result of "
                    f"the same kind{' (--quick)' if args.quick else ''}")
        for r in runs:
            if r.get("env") not in ENVS or r.get("method") not in METHODS:
                p.error(f"--add-to {path}: a run of {r.get('method')!r} on {r.get('env')!r}, "
                        "which this benchmark does not know")
            want = schedule(args, r["env"])
            keys = ("eval_episodes",) if r["method"] in UNTRAINED else SCHEDULE_KEYS
            if any(r.get(k) != want[k] for k in keys):
                p.error(f"--add-to {path}: its {r['method']} run on {r['env']} used "
                        + ", ".join(f"{k} {r.get(k)}" for k in keys) + "; this run uses "
                        + ", ".join(f"{k} {want[k]}" for k in keys)
                        + ": give the same --budget, --eval-every and --eval-episodes")
            if r["method"] == "microdreamer":
                changed = changed_agent_settings(r, args)
                if changed:
                    print(f"[{NAME}] --add-to {path}: its microdreamer run on {r['env']} (seed "
                          f"{r['seed']}) trained with other agent settings than today's "
                          f"defaults ({changed}); not kept, so it runs again if asked for",
                          flush=True)
                    continue
            rows.setdefault((r["method"], r["env"], r["seed"]), r)
        earlier = record["detail"].get("added_to", {})
        provenance["commands"] += [*earlier.get("commands", []), record.get("command")]
        provenance["machines"] += [*earlier.get("machines", []), record.get("machine")]
    return list(rows.values()), provenance


def plan_of(envs: list[str], methods: list[str], seeds: list[int],
            agent_seeds: list[int]) -> list[tuple[str, str, int | None]]:
    """The (method, env, seed) runs: the untrained lines first (seconds), then seed by seed,
    so that a stopped suite has whole seeds; microdreamer trains on ``agent_seeds``."""
    plan: list[tuple[str, str, int | None]] = [(m, e, None) for e in envs for m in methods
                                               if m in UNTRAINED]
    plan += [(m, e, s) for s in dict.fromkeys(seeds + agent_seeds) for e in envs
             for m in methods if m not in UNTRAINED
             and s in (agent_seeds if m == "microdreamer" else seeds)]
    return plan


def main() -> int:
    """Run every (method, env, seed), each in its own process; write the JSON and PNG."""
    started = time.time()
    p = parser(NAME, __doc__.splitlines()[0])
    p.add_argument("--envs", default=None,
                   help=f"comma-separated envs (default: {', '.join(DEFAULT_ENVS)}; --quick: "
                        f"{', '.join(QUICK_ENVS)}); also: maze2 (2x2 maze, 60 steps)")
    p.add_argument("--methods", default=None,
                   help=f"comma-separated methods (default: all): {', '.join(METHODS)}")
    p.add_argument("--seeds", default=None, help="training seeds (default 0,1,2; --quick 0,1)")
    p.add_argument("--agent-seeds", default=None,
                   help="microdreamer's training seeds (default: --seeds): an agent run "
                        "took ~25 min on one CPU thread, PPO and DQN 1-2 min, SAC ~6, so a "
                        "short suite may give the agent fewer")
    p.add_argument("--budget", type=int_at_least(1), default=None,
                   help="env steps per run (default: per env, "
                        + ", ".join(f"{k} {v['budget']}" for k, v in ENVS.items())
                        + f"; --quick {QUICK_RUN['total_steps']})")
    p.add_argument("--eval-every", type=int_at_least(1), default=None,
                   help="env steps between evaluations (default: default.yaml's 1000; "
                        f"--quick {QUICK_EVAL_EVERY})")
    p.add_argument("--eval-episodes", type=int_at_least(1), default=None,
                   help="episodes per evaluation (default: default.yaml's 20; --quick "
                        f"{QUICK_RUN['eval_episodes']})")
    p.add_argument("--jobs", type=int_at_least(1), default=1,
                   help="runs at once (the cores are split)")
    p.add_argument("--add-to", type=Path, nargs="+", default=None,
                   help="previous results of this benchmark: their finished runs are kept "
                        "and not rerun (more seeds or envs over several sittings, or "
                        "machines); the schedule must be the same")
    p.add_argument("--runs", type=Path, default=None,
                   help="keep the agent's run folders here (default: deleted after each run)")
    p.add_argument("--one", nargs=3, default=None, help=argparse.SUPPRESS)  # the worker's run
    args = p.parse_args()
    threads = max(1, (os.cpu_count() or 2) // args.jobs)
    if args.one:  # a worker process: one run, its row on a RESULT line
        method, env, seed = args.one
        result = run_one(args, method, env, None if seed == "-" else int(seed), threads)
        print("RESULT " + json.dumps(result, default=float))
        return 0
    envs = choose(p, args.envs, tuple(ENVS), QUICK_ENVS if args.quick else DEFAULT_ENVS,
                  "envs")
    methods = choose(p, args.methods, METHODS, METHODS, "methods")
    seeds = seeds_of(p, args.seeds, args.quick)
    agent_seeds = seeds if args.agent_seeds is None else seeds_of(p, args.agent_seeds,
                                                                   args.quick, "--agent-seeds")
    wanted = [m for m in methods if m in MODEL_FREE]
    if wanted and importlib.util.find_spec("stable_baselines3") is None:
        p.error(f"methods {wanted} need Stable-Baselines3, which is not installed: "
                "pip install 'microdreamer[baselines]' (or leave them out of --methods)")
    asked = set(plan_of(envs, methods, seeds, agent_seeds))
    kept, provenance = previous_runs(p, args) if args.add_to else ([], {})
    done = {(r["method"], r["env"], r["seed"]) for r in kept}
    if kept:  # the result covers both: the previous runs' envs, methods and seeds too
        envs = list(dict.fromkeys([*(r["env"] for r in kept), *envs]))
        methods = [m for m in METHODS if m in methods or any(r["method"] == m for r in kept)]
        seeds = sorted({*seeds, *(r["seed"] for r in kept if r["method"] in MODEL_FREE)})
        agent_seeds = sorted({*agent_seeds, *(r["seed"] for r in kept
                                              if r["method"] == "microdreamer")})
    plan = [job for job in plan_of(envs, methods, seeds, agent_seeds)
            if job in asked or job in done]
    todo = [job for job in plan if job not in done]

    def one(job: tuple) -> dict:
        method, env, seed = job
        if method in UNTRAINED:  # one evaluation, no torch: here, not in a process of its own
            return run_untrained(method, env, schedule(args, env))
        extra = [f"--{k.replace('_', '-')}={getattr(args, k)}"
                 for k in ("budget", "eval_every", "eval_episodes", "runs")
                 if getattr(args, k) is not None]
        extra += ["--quick"] if args.quick else []
        return in_fresh_process(__file__, ["--one", method, env, "-" if seed is None
                                           else str(seed), "--jobs", str(args.jobs), *extra],
                                f"{method} on {env} (seed {seed})", timeout=24 * 3600)

    def in_plan(r: dict) -> int:  # a row's place in the plan, the order of the table
        return plan.index((r["method"], r["env"], r["seed"]))

    rows: list[dict] = sorted(kept, key=in_plan)
    failed: list[dict] = []

    def write() -> None:
        report(args, rows, failed, plan, envs, methods, seeds, agent_seeds, provenance, started)

    with ThreadPoolExecutor(args.jobs) as pool:
        futures = {pool.submit(one, job): job for job in todo}
        for future in as_completed(futures):
            method, env, seed = futures[future]
            try:
                rows.append(future.result())
            except Exception as err:  # recorded; the other runs still count
                failed.append({"method": method, "env": env, "seed": seed,
                               "error": f"{type(err).__name__}: {str(err)[-2000:]}"})
                print(f"[{NAME}] {method} on {env} (seed {seed}) failed: {err}", flush=True)
            rows.sort(key=in_plan)
            write()
    if not todo:  # every run asked for was kept: the merged result is still written
        write()
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
