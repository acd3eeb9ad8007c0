"""Standard tasks: our DreamerV3 against sheeprl's on CartPole-v1 and Pendulum-v1.

Usage: ``python benchmarks/standard_tasks.py [--quick] [--budget 5000]
[--tasks cartpole,pendulum] [--agents ours,sheeprl] [--out FILE]``

Two Gymnasium tasks the agent was not designed for (plain Box observations: our trainer
wraps them into the agent's Dict; one discrete action, one continuous), each trained by both
agents at the same env-step budget, model size and training ratio, one after the other on
this machine, each in a fresh process:

* model: sheeprl's ``dreamer_v3_XS``, ours at its dimensions (``agent_speed.MATCHED``);
* batch 16 x 16 (the default run's; DreamerV3's 16 x 64 costs 4x per update, more than
  this 2-core machine affords at these budgets) and ``--train-ratio`` replayed steps per env
  step (default 64, the default run's: one update every 4 env steps); sheeprl's
  ``algo.replay_ratio`` (gradient steps per policy step) is that over 16 x 16;
* the same random prefill (sheeprl's ``algo.learning_starts``), number of envs, seed,
  float32 and threads;
* the rest is each agent's shipped defaults: ours the agent of ``configs/default.yaml``
  (as ``microdreamer train CartPole-v1`` trains it), sheeprl its ``exp=dreamer_v3``.

The curve is what both report alike: the mean return of the last 20 training episodes
(ours: ``train/return``; sheeprl: the episodes it prints) against env steps and wall
seconds. Ours also has a greedy evaluation at the budget (10 episodes), sheeprl its closing
test episode; both are in the wall times.
sheeprl is installed into its own venv (``common.SHEEPRL_VENV``) on first use; if that or
its run fails, the reason is recorded instead of a number. Headline: ``return_at_budget``
and ``wall_s`` per task per agent.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from microdreamer.cli import int_at_least

try:
    from agent_speed import MATCHED
    from common import in_fresh_process, parser, sheeprl_python, write_result
    from recipe import task_config
    from training import QUICK_RUN, run
except ImportError:  # run as a module from the project root
    from benchmarks.agent_speed import MATCHED
    from benchmarks.common import in_fresh_process, parser, sheeprl_python, write_result
    from benchmarks.recipe import task_config
    from benchmarks.training import QUICK_RUN, run

TASKS = {"cartpole": "CartPole-v1", "pendulum": "Pendulum-v1"}
AGENTS = ("ours", "sheeprl")
SIZE = "dreamer_v3_XS"
BATCH = (16, 16)
WINDOW = 20          # training episodes per point of the curve (the trainer's train/return)
LOG_EVERY = 1000     # env steps between points
EPISODE_LINE = re.compile(r"policy_step=(\d+), reward_env_\d+=(-?[\d.]+(?:e[-+]?\d+)?)")
TEST_LINE = re.compile(r"Test - Reward: (-?[\d.]+(?:e[-+]?\d+)?)")
# run by sheeprl's Python on its TensorBoard folder: the replay ratio it logged (gradient
# steps over policy steps so far), to check that it trained as often as ours
SHEEPRL_RATIO_SCRIPT = """
import json, sys
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
acc = EventAccumulator(sys.argv[1], size_guidance={"scalars": 0})
acc.Reload()
tag = "Params/replay_ratio"
points = [(e.step, e.value) for e in acc.Scalars(tag)] if tag in acc.Tags()["scalars"] else []
print("RESULT " + json.dumps(points))
"""


def ours_config(task: str, budget: int, ratio: float, prefill: int, num_envs: int,
                threads: int, seed: int, quick: bool) -> dict:
    """TrainConfig fields of our run: the recipe's (default.yaml's agent) at sheeprl's size."""
    cfg = task_config(task, budget, threads, quick)
    cfg["agent"] = {**cfg["agent"], **MATCHED[SIZE]}
    cfg.update(batch_size=BATCH[0], batch_length=BATCH[1], train_ratio=ratio, prefill=prefill,
               num_envs=num_envs, seed=seed, log_every=LOG_EVERY, target_success=None,
               adapt_threads=False, eval_every=budget, eval_episodes=10)
    if quick:
        cfg.update(log_every=100, eval_every=300)
    return cfg


def sheeprl_overrides(task: str, budget: int, ratio: float, prefill: int, num_envs: int,
                      seed: int) -> list[str]:
    """sheeprl's command-line settings for the same run (its CLI: hydra overrides)."""
    b, t = BATCH
    return ["exp=dreamer_v3", "env=gym", f"env.id={TASKS[task]}", f"algo={SIZE}",
            "algo.cnn_keys.encoder=[]", "algo.cnn_keys.decoder=[]",
            "algo.mlp_keys.encoder=[state]", "algo.mlp_keys.decoder=[state]",
            f"algo.per_rank_batch_size={b}", f"algo.per_rank_sequence_length={t}",
            f"algo.replay_ratio={ratio / (b * t):g}", f"algo.learning_starts={prefill}",
            f"algo.total_steps={budget}", f"env.num_envs={num_envs}", "env.sync_env=True",
            "env.capture_video=False", "fabric.accelerator=cpu", "fabric.precision=32-true",
            f"buffer.size={max(budget, 1000)}", "buffer.checkpoint=False",
            "checkpoint.save_last=False", f"checkpoint.every={10 * budget}",
            "metric.log_level=1", f"metric.log_every={LOG_EVERY // num_envs * num_envs}",
            "algo.run_test=True", f"seed={seed}"]


def curve(episodes: list[tuple[int, float, float]], every: int, budget: int) -> list[dict]:
    """Points every ``every`` env steps: the mean return of the last ``WINDOW`` episodes
    finished by then (``episodes``: (env step, wall s, return) in order), as our trainer
    logs ``train/return``."""
    out = []
    for step in range(every, budget + 1, every):
        done = [(w, r) for s, w, r in episodes if s <= step]
        if done:
            out.append({"step": step, "wall_s": round(done[-1][0], 1),
                        "return": float(np.mean([r for _, r in done[-WINDOW:]])),
                        "episodes": len(done)})
    return out


def parse_sheeprl(lines: list[tuple[float, str]]) -> tuple[list[tuple[int, float, float]],
                                                            float | None]:
    """sheeprl's (wall s, stdout line) pairs: its training episodes (env step, wall s,
    return) and its closing test episode's return (None if it printed none)."""
    episodes, test = [], None
    for wall, line in lines:
        if m := EPISODE_LINE.search(line):
            episodes.append((int(m.group(1)), wall, float(m.group(2))))
        elif m := TEST_LINE.search(line):
            test = float(m.group(1))
    return episodes, test


def run_sheeprl(task: str, budget: int, ratio: float, prefill: int, num_envs: int,
                threads: int, seed: int, quick: bool) -> dict:
    """One sheeprl run on ``task``; its curve, wall time and test return, or why it failed."""
    log: list[str] = []
    args = sheeprl_overrides(task, budget, ratio, prefill, num_envs, seed)
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    lines: list[tuple[float, str]] = []
    try:  # a failed install or start is recorded as the reason, as agent_speed.py does
        py = sheeprl_python(log)
        if py is None:
            return {"ok": False, "reason": "pip install sheeprl failed", "log": log}
        with tempfile.TemporaryDirectory(prefix="sheeprl-") as work:
            start = time.time()
            proc = subprocess.Popen([str(py), "-m", "sheeprl", *args], cwd=work, env=env,
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                    text=True)
            for line in proc.stdout:
                lines.append((time.time() - start, line.rstrip()))
            rc = proc.wait()
            wall = time.time() - start
            ratio_log = sheeprl_ratio_log(py, Path(work))
    except (subprocess.SubprocessError, OSError) as err:
        return {"ok": False, "reason": f"{type(err).__name__}: {err}", "log": log}
    episodes, test = parse_sheeprl(lines)
    if rc != 0 or not episodes:
        return {"ok": False, "reason": f"sheeprl exited {rc} with {len(episodes)} episodes",
                "overrides": args, "log": [ln for _, ln in lines[-60:]]}
    points = curve(episodes, LOG_EVERY if not quick else 100, budget)
    step, logged = ratio_log[-1] if ratio_log else (None, None)
    return {"ok": True, "overrides": args, "wall_s": round(wall, 1), "curve": points,
            "return_at_budget": points[-1]["return"] if points else None,
            "episodes": len(episodes), "test_return": test,
            "updates": round(step * logged) if ratio_log else None,
            "replay_ratio_logged": logged}


def sheeprl_ratio_log(py: Path, work: Path) -> list[tuple[int, float]]:
    """(policy step, replay ratio so far) as sheeprl logged them under ``work``; [] if its
    TensorBoard files cannot be read."""
    events = sorted(work.glob("logs/**/events.out.tfevents.*"))
    if not events:
        return []
    script = work / "read_ratio.py"
    script.write_text(SHEEPRL_RATIO_SCRIPT)
    run = subprocess.run([str(py), str(script), str(events[-1])], capture_output=True,
                         text=True, timeout=300)
    line = next((ln for ln in run.stdout.splitlines() if ln.startswith("RESULT ")), None)
    return [tuple(p) for p in json.loads(line[7:])] if line else []


def run_ours(task: str, budget: int, ratio: float, prefill: int, num_envs: int,
             threads: int, seed: int, quick: bool) -> dict:
    """One run of our trainer on ``task``; the same curve from its metrics, plus greedy
    evaluations (call it in a fresh process: ``--one``)."""
    from microdreamer.runs import read_metrics

    cfg = ours_config(task, budget, ratio, prefill, num_envs, threads, seed, quick)
    with tempfile.TemporaryDirectory(prefix="ours-") as work:
        summary = run(f"standard-{task}", out_dir=Path(work), **cfg)
        records = read_metrics(Path(work) / f"standard-{task}" / "metrics.jsonl")
    start = records[0]["time"] if records else 0.0
    points = [{"step": m["step"], "wall_s": round(m["time"] - start, 1),
               "return": m["train/return"], "episodes": m.get("episodes")}
              for m in records if "train/return" in m]
    evals = [{"step": h["step"], "wall_s": h["wall_s"], "return": h["eval/return"]}
             for h in summary["history"]]
    return {"ok": True, "config": cfg, "wall_s": round(summary["wall_s"], 1),
            "updates": summary["updates"], "curve": points,
            "return_at_budget": points[-1]["return"] if points else None,
            "greedy_evals": evals, "greedy_return_final": evals[-1]["return"] if evals else None}


def plot(rows: dict, path: Path) -> None:
    """Return against env steps and against wall time, per task, both agents."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, len(rows), figsize=(5.5 * len(rows), 7), squeeze=False)
    for j, (task, by_agent) in enumerate(rows.items()):
        for agent, r in by_agent.items():
            if not r.get("ok"):
                continue
            c = r["curve"]
            for i, x in enumerate(("step", "wall_s")):
                ax[i, j].plot([p[x] for p in c], [p["return"] for p in c], marker="o", ms=3,
                              label=agent)
        ax[0, j].set(title=f"{TASKS[task]}: mean of last {WINDOW} training episodes",
                     xlabel="env steps", ylabel="return")
        ax[1, j].set(xlabel="wall seconds", ylabel="return")
        for a in ax[:, j]:
            if a.lines:
                a.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = parser("standard_tasks", __doc__.splitlines()[0])
    p.add_argument("--tasks", default=",".join(TASKS), help=f"of {', '.join(TASKS)}")
    p.add_argument("--agents", default=",".join(AGENTS), help=f"of {', '.join(AGENTS)}")
    p.add_argument("--budget", type=int_at_least(1), default=5000, help="env steps per run")
    p.add_argument("--train-ratio", type=float, default=64.0,
                   help="replayed steps per env step, both agents (64: 1 update / 4 steps)")
    p.add_argument("--prefill", type=int_at_least(0), default=1024, help="random env steps first")
    p.add_argument("--num-envs", type=int_at_least(1), default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--one", default=None, help=argparse.SUPPRESS)  # worker: our run of a task
    args = p.parse_args(argv)
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    agents = [a.strip() for a in args.agents.split(",") if a.strip()]
    if bad := [t for t in tasks if t not in TASKS]:
        p.error(f"unknown task(s) {bad}: choose from {', '.join(TASKS)}")
    if bad := [a for a in agents if a not in AGENTS]:
        p.error(f"unknown agent(s) {bad}: choose from {', '.join(AGENTS)}")
    budget = 600 if args.quick else args.budget
    if budget < 2 * args.prefill and not args.quick:
        p.error(f"--budget {budget} leaves under half of it after --prefill {args.prefill}: "
                "raise the budget or lower the prefill")
    prefill = 200 if args.quick else args.prefill
    ratio = QUICK_RUN["train_ratio"] if args.quick else args.train_ratio
    num_envs = 2 if args.quick else args.num_envs  # a Pendulum episode (200 steps) ends
    threads = os.cpu_count() or 2
    common = (budget, ratio, prefill, num_envs, threads, args.seed, args.quick)
    if args.one:
        print("RESULT " + json.dumps(run_ours(args.one, *common), default=float))
        return 0
    started = time.time()
    rows: dict = {}
    for task in tasks:
        for agent in agents:
            print(f"[standard_tasks] {TASKS[task]}: {agent}, {budget} env steps ...", flush=True)
            if agent == "ours":
                passed = ["--one", task, "--budget", str(args.budget), "--train-ratio",
                          str(args.train_ratio), "--prefill", str(args.prefill),
                          "--num-envs", str(args.num_envs), "--seed", str(args.seed)]
                r = in_fresh_process(__file__, passed + (["--quick"] if args.quick else []),
                                     f"our run on {task}", timeout=6 * 3600)
            else:
                r = run_sheeprl(task, *common)
            rows.setdefault(task, {})[agent] = r
            say = (f"return {r['return_at_budget']:.1f} at the budget, {r['wall_s'] / 60:.1f} min"
                   if r.get("ok") and r.get("return_at_budget") is not None
                   else f"no result: {r.get('reason')}")
            print(f"  {agent}: {say}", flush=True)
    headline = {
        "return_at_budget": {t: {a: r.get("return_at_budget") for a, r in by.items()}
                             for t, by in rows.items()},
        "wall_s": {t: {a: r.get("wall_s") for a, r in by.items()} for t, by in rows.items()},
        "budget": budget, "train_ratio": ratio, "size": SIZE}
    path = write_result("standard_tasks", args, headline,
                        {"tasks": rows, "window": WINDOW, "batch": list(BATCH)}, started)
    plot(rows, path.with_suffix(".png"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
