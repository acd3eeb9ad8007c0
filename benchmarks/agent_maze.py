"""DreamerV3 (tiny preset) on microdreamer/Maze-v0: env steps and wall time to 90% success.

Trains with the default preset's run settings on the maze at the given size, evaluating
greedily every ``--eval-every`` env steps, and stops at 90% eval success or the budget.
Headline: ``steps_to_90``, ``final_success``, ``wall_s``. The lab's DreamerV3 "large"
needed 430k env steps on its maze (GPU).
"""

from __future__ import annotations

import time

try:
    from common import parser, write_result
    from training import plot_success, run
except ImportError:
    from benchmarks.common import parser, write_result
    from benchmarks.training import plot_success, run


def main() -> None:
    """Run the maze benchmark and write its JSON and PNG."""
    started = time.time()
    p = parser("agent_maze", __doc__.splitlines()[0])
    p.add_argument("--cells", type=int, default=3, help="maze cells per side")
    p.add_argument("--max-steps", type=int, default=150, help="episode limit")
    p.add_argument("--budget", type=int, default=40_000, help="env steps at most")
    p.add_argument("--train-ratio", type=float, default=64.0)
    p.add_argument("--eval-every", type=int, default=2_500)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    cfg = dict(env="microdreamer/Maze-v0",
               env_kwargs={"layout_kwargs": {"cells": args.cells}, "max_steps": args.max_steps},
               total_steps=args.budget, train_ratio=args.train_ratio, prefill=2_000,
               eval_every=args.eval_every, eval_episodes=20, target_success=0.9,
               num_envs=4, seed=args.seed, log_every=1_000)
    if args.quick:
        cfg.update(total_steps=600, prefill=200, eval_every=300, eval_episodes=2,
                   train_ratio=8.0, target_success=None)
    summary = run("agent_maze", **cfg)
    headline = {"steps_to_90": summary["steps_to_90"], "final_success": summary["final_success"],
                "wall_s": round(summary["wall_s"], 1), "cells": args.cells}
    path = write_result("agent_maze", args, headline, summary, started)
    plot_success({f"maze {args.cells}x{args.cells}": summary["history"]},
                 path.with_suffix(".png"), threshold=0.9)


if __name__ == "__main__":
    main()
