"""Training-ratio sweep: env steps to a success threshold for each training ratio.

Reproduces the paper's finding that higher ratios need fewer environment interactions.
The ratio is DreamerV3's (replayed steps trained per env step; see microdreamer.train).
Each ratio gets the same env-step budget; higher ratios cost more wall time per env step,
so ``--max-minutes`` caps each run's wall time (the trainer's ``max_minutes``): a ratio
that runs out of time first is reported with the env steps it got to (``stopped``). The
paper's ratios are the default: 1, 10, 100 and 1000.
Every run uses a training preset (by default ``configs/default.yaml``, the agent settings
of ``make run``) with only the ratio, budget, layout size and episode limit changed.
Headline: ``steps_to_90`` and ``wall_min_to_90`` per ratio (None: not reached within the
budget), with each run's env steps, updates and why it stopped.
"""

from __future__ import annotations

import time

from microdreamer.cli import int_at_least

try:
    from common import parser, write_result
    from training import plot_success, preset, run, steps_to, wall_to
except ImportError:
    from benchmarks.common import parser, write_result
    from benchmarks.training import plot_success, preset, run, steps_to, wall_to


def main() -> None:
    """Run the sweep and write its JSON and PNG."""
    started = time.time()
    p = parser("training_ratio", __doc__.splitlines()[0])
    p.add_argument("--ratios", type=float, nargs="+", default=[1, 10, 100, 1000])
    p.add_argument("--config", default="default", help="training preset (default: make run's)")
    p.add_argument("--threads", type=int_at_least(1), default=None,
                   help="torch threads (preset's if unset)")
    p.add_argument("--env", default="microdreamer/Maze-v0")
    p.add_argument("--cells", type=int_at_least(1), default=2)
    p.add_argument("--max-steps", type=int_at_least(1), default=60)
    p.add_argument("--budget", type=int_at_least(1), default=16_000, help="env steps per ratio")
    p.add_argument("--threshold", type=float, default=0.9)
    p.add_argument("--max-minutes", type=float, default=60.0,
                   help="wall-time cap per ratio (the largest ratios hit it first)")
    args = p.parse_args()
    if not args.max_minutes > 0:
        p.error(f"--max-minutes {args.max_minutes:g}: give a positive cap, e.g. 20")
    runs = {}
    for ratio in args.ratios:
        cfg = preset(args.config, args.cells, args.max_steps, env=args.env,
                     total_steps=args.budget, train_ratio=ratio,
                     eval_every=max(args.budget // 8, 500), target_success=args.threshold,
                     max_minutes=args.max_minutes)
        if args.threads is not None:
            cfg["threads"] = args.threads
        if args.quick:
            cfg.update(total_steps=400, prefill=200, eval_every=200, eval_episodes=2,
                       train_ratio=min(ratio, 8.0), target_success=None)
        runs[ratio] = run(f"ratio_{ratio:g}", **cfg)
        print(f"ratio {ratio:g}: steps_to_{args.threshold:g} = "
              f"{steps_to(runs[ratio]['history'], args.threshold)}, "
              f"wall {runs[ratio]['wall_s']:.0f} s, stopped by {runs[ratio]['stopped']}")

    def minutes(s: dict) -> float | None:
        wall = wall_to(s["history"], args.threshold)
        return None if wall is None else round(wall / 60, 1)

    headline = {"steps_to_90": {f"{r:g}": steps_to(s["history"], args.threshold)
                                for r, s in runs.items()},
                "wall_min_to_90": {f"{r:g}": minutes(s) for r, s in runs.items()},
                "runs": {f"{r:g}": {"env_steps": s["env_steps"], "updates": s["updates"],
                                    "stopped": s["stopped"],
                                    "wall_min": round(s["wall_s"] / 60, 1)}
                         for r, s in runs.items()},
                "budget_env_steps": args.budget, "max_minutes": args.max_minutes,
                "threshold": args.threshold}
    detail = {f"{r:g}": s for r, s in runs.items()}
    path = write_result("training_ratio", args, headline, detail, started)
    plot_success({f"ratio {r:g}": s["history"] for r, s in runs.items()},
                 path.with_suffix(".png"), threshold=args.threshold)


if __name__ == "__main__":
    main()
