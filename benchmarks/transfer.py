"""Transfer in simulation: a domain-randomised agent on the physics of each bench session.

The default run of ``microdreamer train`` (``configs/default.yaml``, what ``make run``
runs) with ``env_kwargs.randomize=True`` (:meth:`~microdreamer.physics.Randomization.default`
drawn per episode) is trained here (or taken from ``--run``); its best checkpoint is then
evaluated greedily (:func:`microdreamer.train.evaluate`, the same seeds for every physics)
on the default maze with randomisation off and

* the default physics, ``PhysicsConfig()``;
* each bench session's physics: the session factors
  :func:`~microdreamer.calibration.fit_session` fits on top of ``PhysicsConfig()`` to the
  session's CSV log (``DEFAULT_FACTORS``, chip ``default_segmentation_vascular_large.png``),
  applied to ``PhysicsConfig()``;
* for reference, the randomised training distribution itself.

Headline: ``success_default``, ``success_per_session``, ``worst_session_ratio`` (the
lowest session success over ``success_default``) and ``passed`` (ratio >= 0.9), with the
episodes per physics, the training steps and the wall time.

Usage::

    python benchmarks/transfer.py [--run RUN] [--episodes 50] [--max-train-min 80] [--quick]
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from common import LAB_CHIP, LAB_SESSIONS, parser, write_result  # noqa: E402
from training import preset  # noqa: E402

from microdreamer.cli import int_at_least  # noqa: E402

DEFAULT_LOGS, DEFAULT_CHIP = LAB_SESSIONS, LAB_CHIP
NAME = "transfer"
THRESHOLD = 0.9
QUICK_FACTORS = ("drive", "noise", "pzt")
EVAL_SEED = 100_000  # episode i of every physics resets with seed EVAL_SEED + i


def fit_sessions(paths, chip: Path, quick: bool) -> dict:
    """Per session (CSV file): the fitted factors and the session physics."""
    from microdreamer import calibration as cal
    from microdreamer.physics import PhysicsConfig

    layout = cal.load_chip(chip)
    out = {}
    for path in cal.session_files(paths):
        (log,) = cal.load_sessions([path], max_rows=3000 if quick else None)
        t0 = time.time()
        if quick:  # a smoke run: a short log, coarse grids, no resonance grid search
            f = cal.fit_session(log, layout, PhysicsConfig(), QUICK_FACTORS, quick=True,
                                repeats=1)
        else:
            f = cal.fit_session(log, layout, PhysicsConfig(), cal.DEFAULT_FACTORS)
        out[log.name] = {"factors": f.as_dict(), "physics": f.apply(PhysicsConfig()),
                         "fit_s": round(time.time() - t0, 1), "frames": len(log)}
        print(f"fit {log.name} ({len(log)} frames, {time.time() - t0:.0f} s): "
              f"{f.as_dict()}", flush=True)
    return out


class Budget:
    """Training progress: prints s/update once training has run ~1000 env steps and, with a
    wall-clock limit, sets ``total_steps`` at every log after that (never above the
    config's) so that the run fits it at the speed of the last ~1000 steps (the machine's
    load changes during a run); a lowered budget is noted."""

    def __init__(self, max_s: float | None) -> None:
        self.max_s, self.started, self.mark, self.note = max_s, time.time(), None, None
        self.s_per_update, self.planned, self.changes = None, None, []

    def __call__(self, trainer, record: dict, rate: float) -> None:
        cfg, now = trainer.cfg, time.time()
        self.planned = self.planned or cfg.total_steps
        last = trainer.history[-1]["eval/success_rate"] if trainer.history else float("nan")
        print(f"step {trainer.env_steps:>6d}/{cfg.total_steps}  updates {trainer.updates:>5d}  "
              f"train success {record.get('train/success_rate', float('nan')):4.2f}  "
              f"eval {last:4.2f}  {(now - self.started) / 60:5.1f} min", flush=True)
        if trainer.updates == 0:
            return
        if self.mark is None or trainer.env_steps - self.mark[2] < 1000:
            self.mark = self.mark or (now, trainer.updates, trainer.env_steps)
            return
        t0, u0, s0 = self.mark
        self.mark = (now, trainer.updates, trainer.env_steps)
        s_per_update = (now - t0) / max(trainer.updates - u0, 1)
        s_per_step = (now - t0) / (trainer.env_steps - s0)
        if self.s_per_update is None:
            self.s_per_update = s_per_update
        left = (cfg.total_steps - trainer.env_steps) * s_per_step
        print(f"speed: {s_per_update:.3f} s/update, {s_per_step:.3f} s/env step; "
              f"{left / 60:.1f} min left for {cfg.total_steps} steps", flush=True)
        if self.max_s is None:
            return
        fit = trainer.env_steps + int((self.max_s - (now - self.started)) / s_per_step)
        steps = min(self.planned, max(trainer.env_steps + 1, fit // 1000 * 1000))
        if steps != cfg.total_steps:
            self.changes.append({"step": trainer.env_steps, "total_steps": steps,
                                 "s_per_update": round(s_per_update, 3)})
            print(f"budget: total_steps {cfg.total_steps} -> {steps} to fit "
                  f"{self.max_s / 60:.0f} min at {s_per_update:.3f} s/update", flush=True)
            cfg.total_steps = steps
        self.note = None if cfg.total_steps >= self.planned else (
            f"total_steps lowered from {self.planned} to {cfg.total_steps} to fit "
            f"{self.max_s / 60:.0f} min of training at the measured speed ({self.changes})")


def train_randomised(args) -> tuple[Path, dict]:
    """The default run with randomize=True (one torch thread); its run folder and summary."""
    from microdreamer.train import TrainConfig, train

    cfg = preset("default", settings={"env_kwargs.randomize": True}, threads=1)
    if args.quick:
        cfg.update(num_envs=2, total_steps=400, prefill=200, eval_every=400, eval_episodes=1,
                   train_ratio=16.0, log_every=100, checkpoint_every=400)
    if args.total_steps is not None:
        cfg["total_steps"] = args.total_steps
    cfg["run_dir"] = str(args.runs / time.strftime(f"{NAME}-%Y%m%d-%H%M%S"))
    print(f"training {cfg['run_dir']}: {cfg['total_steps']} env steps at most, "
          f"env_kwargs {cfg['env_kwargs']}", flush=True)
    budget = Budget(None if args.max_train_min is None else 60 * args.max_train_min)
    t0 = time.time()
    summary = train(TrainConfig(**cfg), progress=budget)
    summary["wall_s"] = round(time.time() - t0, 1)
    summary["s_per_update"] = budget.s_per_update
    summary["note"] = budget.note
    summary["budget_changes"] = budget.changes
    summary["config"] = cfg
    print(f"trained: {summary['env_steps']} env steps, {summary['updates']} updates, "
          f"best eval {summary['best_success']}, {summary['wall_s'] / 60:.1f} min", flush=True)
    return Path(summary["run_dir"]), summary


def continue_run(run_dir: Path, args) -> dict:
    """Resume a run to ``--total-steps`` (one torch thread, the same budget rule)."""
    import yaml

    from microdreamer.train import TrainConfig, train

    data = yaml.safe_load((run_dir / "config.yaml").read_text())["train"]
    before = run_history(run_dir)["env_steps"]
    data.update(total_steps=args.total_steps, threads=1, run_dir=str(run_dir))
    print(f"continuing {run_dir} from {before} to {args.total_steps} env steps", flush=True)
    budget = Budget(None if args.max_train_min is None else 60 * args.max_train_min)
    t0 = time.time()
    summary = train(TrainConfig.from_dict(data), resume=True, progress=budget)
    summary.update(run_history(run_dir), wall_s=round(time.time() - t0, 1),
                   s_per_update=budget.s_per_update, budget_changes=budget.changes,
                   note=f"continued here from env step {before} (wall_s: this part)"
                   + (f"; {budget.note}" if budget.note else ""))
    return summary


def run_history(run_dir: Path) -> dict:
    """A finished run's env steps and eval history, read back from its ``metrics.jsonl``."""
    import json

    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()
            if line.strip()]
    return {"env_steps": max((r["step"] for r in rows), default=None),
            "history": [r for r in rows if "eval/success_rate" in r], "wall_s": None}


def evaluate_on(agent, cfg, physics, episodes: int) -> dict:
    """Greedy episodes of ``agent`` on the run's env with ``physics`` and no randomisation
    (``physics=None``: the run's own env, randomised)."""
    from microdreamer.train import evaluate

    kwargs = dict(cfg.env_kwargs)
    if physics is not None:
        kwargs.update(physics=physics, randomize=False)
    return evaluate(agent, dataclasses.replace(cfg, env_kwargs=kwargs), episodes,
                    seed=EVAL_SEED)


def plot(success: dict, curve: list, threshold: float, path: Path) -> None:
    """Bars: success per physics (the pass line at 0.9 x default); the training curve."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2 if curve else 1, figsize=(11 if curve else 6, 4),
                           squeeze=False)
    a = ax[0, 0]
    names = list(success)
    a.bar(range(len(names)), [success[n] for n in names],
          color=["tab:grey" if n.startswith(("default", "randomised")) else "tab:blue"
                 for n in names])
    a.axhline(threshold, color="tab:red", ls="--", lw=1, label="0.9 x default")
    a.set_xticks(range(len(names)), [n.replace("sweeping_", "") for n in names],
                 rotation=20, fontsize=8)
    a.set(ylim=(0, 1.05), ylabel="greedy success rate", title="success per physics")
    a.legend(fontsize=8)
    if curve:
        a = ax[0, 1]
        a.plot([h["step"] for h in curve], [h["eval/success_rate"] for h in curve], "o-")
        a.set(ylim=(-0.02, 1.02), xlabel="env steps",
              ylabel="eval success (randomised physics)", title="training")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    started = time.time()
    p = parser(NAME, __doc__.split("\n")[0])
    p.add_argument("--run", type=Path, default=None,
                   help="a finished randomised run folder (default: train one here)")
    p.add_argument("--runs", type=Path, default=ROOT / "runs",
                   help="where a run trained here goes (runs/transfer-DATE)")
    p.add_argument("--episodes", type=int_at_least(1), default=50,
                   help="greedy episodes per physics")
    p.add_argument("--total-steps", type=int_at_least(1), default=None,
                   help="env steps of the training run (default: the default run's); "
                        "with --run: continue that run to this many")
    p.add_argument("--max-train-min", type=float, default=None,
                   help="minutes of training at most: total_steps is set (never raised "
                        "above the config's) at the measured speed to fit")
    p.add_argument("--logs", type=Path, nargs="+", default=list(DEFAULT_LOGS),
                   help="bench CSV logs or folders of them (each file one session)")
    p.add_argument("--chip", type=Path, default=DEFAULT_CHIP)
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    from microdreamer.cli import _load_run
    from microdreamer.physics import PhysicsConfig

    episodes = 3 if args.quick else args.episodes
    sessions = fit_sessions(args.logs, args.chip, args.quick)

    if args.run is None:
        run_dir, summary = train_randomised(args)
    else:
        run_dir = args.run
        summary = (continue_run(run_dir, args) if args.total_steps is not None
                   else run_history(run_dir))
    cfg, agent, ckpt = _load_run(str(run_dir))
    if not cfg.env_kwargs.get("randomize"):
        print(f"warning: {run_dir} was trained without randomize=True", flush=True)
    print(f"evaluating {ckpt}: {episodes} greedy episodes per physics, seeds "
          f"{EVAL_SEED}..{EVAL_SEED + episodes - 1}", flush=True)

    evals = {}
    for name, physics in (("default", PhysicsConfig()),
                          *((n, s["physics"]) for n, s in sessions.items()),
                          ("randomised (training)", None)):
        t0 = time.time()
        evals[name] = evaluate_on(agent, cfg, physics, episodes)
        print(f"{name:28s} success {evals[name]['eval/success_rate']:.2f}  return "
              f"{evals[name]['eval/return']:7.2f}  ({time.time() - t0:.0f} s)", flush=True)

    success = {n: e["eval/success_rate"] for n, e in evals.items()}
    base = success["default"]
    per_session = {n: success[n] for n in sessions}
    ratios = {n: (s / base if base > 0 else None) for n, s in per_session.items()}
    worst = min(ratios.values(), default=None) if None not in ratios.values() else None
    headline = {"success_default": base, "success_per_session": per_session,
                "worst_session_ratio": None if worst is None else round(worst, 4),
                "passed": bool(worst is not None and worst >= THRESHOLD),
                "episodes_per_physics": episodes,
                "train_env_steps": summary["env_steps"], "train_wall_s": summary["wall_s"]}
    note = summary.get("note")
    if note:
        headline["note"] = note
    detail = {"run_dir": str(run_dir), "checkpoint": str(ckpt),
              "eval_seeds": [EVAL_SEED, EVAL_SEED + episodes - 1],
              "train_config": dataclasses.asdict(cfg), "evaluations": evals,
              "ratio_per_session": ratios,
              "sessions": {n: {k: v for k, v in s.items() if k != "physics"}
                           for n, s in sessions.items()},
              "training": {k: summary.get(k) for k in (
                  "env_steps", "updates", "episodes", "steps_to_90", "best_success",
                  "final_success", "wall_s", "s_per_update", "train_ratio_achieved",
                  "history", "note", "budget_changes")}}
    path = write_result(NAME, args, headline, detail, started)
    plot(success, summary["history"], THRESHOLD * base,
         path.with_suffix(".png"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
