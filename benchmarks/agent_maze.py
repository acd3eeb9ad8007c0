"""DreamerV3 (tiny preset) on microdreamer/Maze-v0: env steps and wall time to 90% success.

Trains with a training preset (by default ``configs/default.yaml``, the run of
``make run``), evaluating greedily every ``eval_every`` env steps, and stops at 90% eval
success or the budget.
Headline: ``steps_to_90``, ``final_success``, ``wall_s``. The lab's DreamerV3 "large"
needed 430k env steps on its maze (GPU).
"""

from __future__ import annotations

import time

try:
    from common import parser, write_result
    from training import plot_success, preset, run
except ImportError:
    from benchmarks.common import parser, write_result
    from benchmarks.training import plot_success, preset, run


def main() -> None:
    """Run the maze benchmark and write its JSON and PNG."""
    started = time.time()
    p = parser("agent_maze", __doc__.splitlines()[0])
    p.add_argument("--config", default="default", help="training preset (default: make run's)")
    p.add_argument("--cells", type=int, default=None, help="maze cells per side")
    p.add_argument("--budget", type=int, default=None, help="env steps at most")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: preset's)")
    args = p.parse_args()
    cfg = preset(args.config, cells=args.cells, seed=args.seed)
    if args.threads is not None:
        cfg["threads"] = args.threads
    if args.budget is not None:
        cfg["total_steps"] = args.budget
    if args.quick:
        cfg.update(total_steps=600, prefill=200, eval_every=300, eval_episodes=2,
                   train_ratio=8.0, target_success=None)
    summary = run("agent_maze", **cfg)
    cells = cfg["env_kwargs"].get("layout_kwargs", {}).get("cells")
    headline = {"steps_to_90": summary["steps_to_90"], "final_success": summary["final_success"],
                "best_success": summary["best_success"], "wall_s": round(summary["wall_s"], 1),
                "cells": cells}
    path = write_result("agent_maze", args, headline, summary, started)
    plot_success({f"maze {cells}x{cells}": summary["history"]}, path.with_suffix(".png"),
                 threshold=0.9)


if __name__ == "__main__":
    main()
