"""One recipe for every task: the shipped agent settings, unchanged, on each task of a suite.

A task is an environment (its id, its settings: layout, episode limit, action type, target
scheme, chip map) and the observation the agent is given, with a step budget. Every task
trains with the agent settings of ``configs/default.yaml``; nothing else is tuned per task.
The evaluation schedule scales with the budget (16 evaluations). Each task runs in its own
process (``--jobs`` at a time, the cores split between them).
Two standard Gymnasium tasks (CartPole-v1, Pendulum-v1: plain Box observations, which the
trainer wraps into the agent's Dict) have no success flag: their goal is a greedy
evaluation return (Gymnasium's ``reward_threshold`` 475 for CartPole; -200 for Pendulum,
which has none). Headline: ``tasks_solved_with_defaults`` (the task's goal reached within
the budget: greedy success >= 0.9, or the return), ``tasks``, and per task
``steps_to_goal`` (``steps_to_90`` for the success tasks) or the best success / return at
the budget, beside the best per-task config found so far where there is one
(``configs/maze4.yaml``: its own run). Each row also holds the task's references on the
episodes of one evaluation (``microdreamer.baselines.reference_scores``: random actions, every
PZT off, the geodesic planner) beside the agent's final greedy return: a run that scores
the "off" return has learned to stay still.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from itertools import pairwise
from pathlib import Path
from typing import Any

from microdreamer.cli import int_at_least

try:
    from common import LAB_CHIPS, in_fresh_process, parser, write_result
    from training import QUICK_RUN, plot_success, preset, run
except ImportError:
    from benchmarks.common import LAB_CHIPS, in_fresh_process, parser, write_result
    from benchmarks.training import QUICK_RUN, plot_success, preset, run

MAZE2 = {"layout_kwargs": {"cells": 2}, "max_steps": 60}
#: name -> env, env settings, observation the agent sees ("vectors": the positions the
#: default run uses; "image": the lab's 64x64 view only), budget in env steps, and the goal
#: (default: greedy success >= 0.9)
TASKS: dict[str, dict[str, Any]] = {
    "maze2": dict(env="Maze-v0", env_kwargs=MAZE2, budget=16000),
    "maze2-image": dict(env="Maze-v0", env_kwargs=MAZE2, obs="image", budget=24000),
    "maze2-levels": dict(env="Maze-v0", env_kwargs={**MAZE2, "action_type": "levels"},
                         budget=16000),
    "maze2-continuous": dict(env="Maze-v0", env_kwargs={**MAZE2, "action_type": "continuous"},
                             budget=24000),
    # the lab's scheme (issue 16's other simulator): targets around a random start, 200 steps
    "maze4-around": dict(env="Maze-v0", env_kwargs={"max_steps": 200, "target_mode": "around",
                                                    "start_mode": "random"}, budget=32000),
    "maze4": dict(env="Maze-v0", env_kwargs={"max_steps": 200}, budget=64000,
                  best=("configs/maze4.yaml", "agent_maze_4x4.json")),
    "vascular": dict(env="Vascular-v0", env_kwargs={}, budget=32000),
    "racetrack": dict(env="Racetrack-v0", env_kwargs={}, budget=32000),
    "aneurysm": dict(env="Aneurysm-v0", env_kwargs={}, budget=32000),
    "flow": dict(env="FlowChannel-v0", env_kwargs={}, budget=32000),
    **{f"chip-{name}": dict(env="FromMask-v0", env_kwargs={"path": str(LAB_CHIPS / f"{file}.png")},
                            budget=32000)
       for name, file in (("maze_1", "maze_1"), ("maze_2", "maze_2"),
                          ("4_squares", "4_squares"),
                          ("racetrack", "default_mask_racetrack_segmented"),
                          ("vascular", "default_segmentation_vascular_large"))},
    "cartpole": dict(env="CartPole-v1", env_kwargs={}, budget=32000, goal=("return", 475.0)),
    "pendulum": dict(env="Pendulum-v1", env_kwargs={}, budget=32000, goal=("return", -200.0)),
}
SUCCESS_GOAL = ("success", 0.9)
GOAL_KEYS = {"success": "eval/success_rate", "return": "eval/return"}
EVALS_PER_RUN = 16


def task_config(name: str, budget: int | None, threads: int, quick: bool = False
                ) -> dict[str, Any]:
    """The TrainConfig fields of task ``name``: default.yaml's agent, the task's env."""
    task = TASKS[name]
    # named as `microdreamer train ENV` names it: the preset's maze settings are dropped
    cfg = preset("default", settings={"env": task["env"]}, env_kwargs=dict(task["env_kwargs"]))
    total = budget or task["budget"]
    every = max(1000, total // EVALS_PER_RUN // 1000 * 1000)
    cfg.update(total_steps=total, eval_every=every, checkpoint_every=every * 4,
               threads=threads)
    if quick:
        cfg.update(QUICK_RUN)
    if task.get("obs") == "image":
        cfg["agent"] = {**cfg["agent"], "encoder_keys": ["image"], "decoder_keys": ["image"]}
    return cfg


def goal_columns(name: str, hist: list[dict]) -> dict:
    """The task's goal, the first env step whose greedy evaluation reached it (None if
    never), and its best and final evaluation values."""
    kind, level = TASKS[name].get("goal", SUCCESS_GOAL)
    values = [(h["step"], h[GOAL_KEYS[kind]]) for h in hist if GOAL_KEYS[kind] in h]
    reached = next((step for step, v in values if v >= level), None)
    out = {"goal": f"{kind} >= {level:g}", "steps_to_goal": reached,
           f"best_{kind}": max((v for _, v in values), default=None),
           f"final_{kind}": values[-1][1] if values else None}
    if kind == "success":
        out["steps_to_90"] = reached
        returns = [h[GOAL_KEYS["return"]] for h in hist if GOAL_KEYS["return"] in h]
        out["final_return"] = returns[-1] if returns else None  # beside the references'
    return out


def reference_columns(name: str, cfg: dict[str, Any]) -> dict[str, dict[str, float]]:
    """Random actions, every PZT off and the geodesic planner (those that apply) on task
    ``name``'s env, over as many episodes as one of its evaluations, from the trainer's
    first evaluation seed: an agent whose greedy return is the "off" one has learned to
    stay still. A task with a return goal gets the return only."""
    from microdreamer.baselines import reference_scores
    from microdreamer.train import EVAL_SEED, TrainConfig, make_env

    env = make_env(TrainConfig(**cfg))
    try:
        scores = reference_scores(env, episodes=cfg["eval_episodes"], seed=EVAL_SEED)
    finally:
        env.close()
    if TASKS[name].get("goal", SUCCESS_GOAL)[0] == "return":
        scores = {k: {"return": s["return"]} for k, s in scores.items()}
    return scores


def run_one(name: str, budget: int | None, threads: int, out_dir: Path | None,
            quick: bool = False) -> dict:
    """Train task ``name`` once; its summary row."""
    cfg = task_config(name, budget, threads, quick)
    summary = run(f"recipe-{name}", out_dir=out_dir, **cfg)
    hist = summary["history"]
    return {"task": name, "env": cfg["env"], "env_kwargs": cfg["env_kwargs"],
            "budget": cfg["total_steps"], **goal_columns(name, hist),
            "updates": summary["updates"], "wall_s": round(summary["wall_s"], 1),
            "references": reference_columns(name, cfg), "history": hist}


def training_clock(records: list[dict], num_envs: int) -> list[float]:
    """Seconds of training up to each metrics record. A run continued later with
    ``microdreamer train --resume`` has a pause in its records: a gap of over a minute in
    which at most one step of its ``num_envs`` envs was taken (the resume's first step)
    is not counted."""
    clock, total = [0.0], 0.0
    for a, b in pairwise(records):
        gap = b["time"] - a["time"]
        if not (gap > 60 and b["step"] - a["step"] <= num_envs):
            total += gap
        clock.append(total)
    return clock


def row_from_run(name: str, run_dir: Path) -> dict:
    """A task's row from its run folder (``--collect``: a suite stopped part-way, or runs
    trained elsewhere); ``finished`` says whether it reached 90% or its budget."""
    import yaml

    from microdreamer.runs import read_metrics

    cfg = yaml.safe_load((run_dir / "config.yaml").read_text())["train"]
    records = read_metrics(run_dir / "metrics.jsonl")
    if not records:
        raise SystemExit(f"{run_dir}: no metrics yet")
    clock = training_clock(records, cfg["num_envs"])
    hist = [{"step": m["step"], "wall_s": round(s, 1),
             **{k: m[k] for k in GOAL_KEYS.values() if k in m}}
            for m, s in zip(records, clock, strict=True) if "eval/success_rate" in m]
    steps = records[-1]["step"]
    goal = goal_columns(name, hist)
    reached = goal["steps_to_goal"]
    return {"task": name, "env": cfg["env"], "env_kwargs": cfg["env_kwargs"],
            "budget": cfg["total_steps"], **goal,
            "updates": records[-1].get("updates"), "env_steps": steps,
            "finished": reached is not None or steps >= cfg["total_steps"],
            "wall_s": round(clock[-1], 1),
            "references": reference_columns(name, cfg), "history": hist}


def report(args: argparse.Namespace, rows: list[dict], started: float) -> None:
    """Print the table; write the JSON and the PNG (after every finished task)."""
    for row in rows:
        row["best_known"] = best_known(row["task"])
    print(f"{'task':18s} {'goal':>15s} {'budget':>7s} {'steps_to_goal':>13s} {'best':>7s} "
          f"{'wall min':>8s}   final greedy return; random / off / planner: success, return")
    for r in rows:
        best = r.get("best_success", r.get("best_return"))
        best = "-" if best is None else f"{best:.2f}"
        final = r.get("final_return")
        refs = " / ".join(f"{s['success_rate']:.2f}, {s['return']:.1f}" if "success_rate" in s
                          else f"{s['return']:.1f}" for s in r.get("references", {}).values())
        print(f"{r['task']:18s} {r['goal']:>15s} {r['budget']:7d} "
              f"{str(r['steps_to_goal']):>13s} {best:>7s} {r['wall_s'] / 60:8.1f}   "
              f"{'-' if final is None else f'{final:.1f}'}; {refs}")
    headline = {"tasks_solved_with_defaults": sum(r["steps_to_goal"] is not None for r in rows),
                "tasks": len(rows),
                "steps_to_goal": {r["task"]: r["steps_to_goal"] for r in rows},
                "best_success": {r["task"]: r["best_success"] for r in rows
                                 if "best_success" in r},
                "best_return": {r["task"]: r["best_return"] for r in rows
                                if "best_return" in r}}
    unfinished = [r["task"] for r in rows if not r.get("finished", True)]
    if unfinished:  # --collect of a suite still running or stopped: not judged yet
        headline["unfinished"] = unfinished
    path = write_result("recipe", args, headline, {"tasks": rows}, started)
    plot_success({r["task"]: r["history"] for r in rows if "best_success" in r},
                 path.with_suffix(".png"), threshold=0.9)


def best_known(name: str) -> dict | None:
    """The best per-task config's result, where a committed benchmark JSON has one."""
    best = TASKS[name].get("best")
    if not best:
        return None
    config, result = best
    path = Path(__file__).resolve().parent / "results" / result
    if not path.exists():
        return {"config": config}
    headline = json.loads(path.read_text())["headline"]
    return {"config": config, "steps_to_90": headline.get("steps_to_90"), "result": result}


def main() -> None:
    """Run the suite (or ``--tasks``) and write the JSON and PNG."""
    started = time.time()
    p = parser("recipe", __doc__.splitlines()[0])
    p.add_argument("--tasks", default=",".join(TASKS),
                   help=f"comma-separated task names (default: all): {', '.join(TASKS)}")
    p.add_argument("--budget", type=int_at_least(1), default=None,
                   help="env steps per task (default: each task's own)")
    p.add_argument("--jobs", type=int_at_least(1), default=1, help="tasks trained at once")
    p.add_argument("--runs", type=Path, default=None, help="keep the run folders here")
    p.add_argument("--collect", type=Path, default=None, metavar="RUNS",
                   help="no training: the table from the recipe-TASK run folders under RUNS "
                        "(an earlier --runs), finished or not")
    p.add_argument("--one", default=None, help=argparse.SUPPRESS)  # the worker's task
    args = p.parse_args()
    names = [n.strip() for n in args.tasks.split(",") if n.strip()]
    unknown = [n for n in names if n not in TASKS]
    if unknown:
        p.error(f"unknown task(s) {unknown}: choose from {', '.join(TASKS)}")
    threads = max(1, (os.cpu_count() or 2) // max(1, args.jobs))
    if args.one:  # a worker process: one task, its row on a RESULT line
        row = run_one(args.one, args.budget, threads, args.runs, args.quick)
        print("RESULT " + json.dumps(row, default=float))
        return
    if args.collect is not None:
        found = [n for n in names if (args.collect / f"recipe-{n}" / "config.yaml").exists()]
        if not found:
            p.error(f"no recipe-TASK run folders under {args.collect}")
        report(args, [row_from_run(n, args.collect / f"recipe-{n}") for n in found], started)
        return
    if args.quick:
        names = names[:2]

    def one(name: str) -> dict:
        extra = ["--budget", str(args.budget)] if args.budget else []
        extra += ["--runs", str(args.runs)] if args.runs else []
        extra += ["--quick"] if args.quick else []
        return in_fresh_process(__file__, ["--one", name, "--jobs", str(args.jobs), *extra],
                                f"task {name}", timeout=24 * 3600)

    rows: list[dict] = []
    with ThreadPoolExecutor(max(1, args.jobs)) as pool:
        for future in as_completed([pool.submit(one, n) for n in names]):
            rows.append(future.result())
            rows.sort(key=lambda r: names.index(r["task"]))
            report(args, rows, started)  # a suite stopped part-way keeps what finished


if __name__ == "__main__":
    sys.exit(main())
