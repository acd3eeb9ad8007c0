"""DreamerV3 (tiny preset) on microdreamer/Maze-v0: env steps and wall time to 90% success.

Trains with a training preset (by default ``configs/default.yaml``, the run of
``make run``), evaluating greedily every ``eval_every`` env steps, and stops at 90% eval
success or the budget.
Headline: ``steps_to_90``, ``final_success``, ``wall_s``. The lab's DreamerV3 "large"
needed 430k env steps on its maze (GPU).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from microdreamer.cli import int_at_least, parse_overrides

try:
    from common import parser, write_result
    from training import QUICK_RUN, plot_success, preset, run, steps_to
except ImportError:
    from benchmarks.common import parser, write_result
    from benchmarks.training import QUICK_RUN, plot_success, preset, run, steps_to


def resume(run_dir: Path, budget: int | None, threads: int | None) -> dict[str, Any]:
    """Continue a stopped benchmark run; the summary covers both parts."""
    import yaml

    from microdreamer.runs import read_metrics
    from microdreamer.train import TrainConfig, train

    data = yaml.safe_load((run_dir / "config.yaml").read_text())["train"]
    if budget is not None:
        data["total_steps"] = budget
    if threads is not None:
        data["threads"] = threads
    earlier = [m for m in read_metrics(run_dir / "metrics.jsonl") if "eval/success_rate" in m]
    # each part's eval wall times restart at 0: sum the parts (to each one's last eval)
    offset, last = 0.0, 0.0
    for m in earlier:
        if m["wall_s"] < last:
            offset += last
        last = m["wall_s"]
        m["wall_s"] += offset
    offset += last
    from microdreamer.progress import TrainProgress

    started = time.time()
    with TrainProgress() as progress:
        summary = train(TrainConfig.from_dict(data), resume=True, progress=progress)
    later = [{**h, "wall_s": h["wall_s"] + offset} for h in summary["history"]]
    summary["history"] = [{k: m[k] for k in later[0] if k in m} for m in earlier] + later \
        if later else earlier
    summary["steps_to_90"] = steps_to(summary["history"], 0.9)
    summary["wall_s"] = offset + time.time() - started
    summary["config"] = data
    summary["resumed_at_step"] = earlier[-1]["step"] if earlier else 0
    return summary


def main() -> None:
    """Run the maze benchmark and write its JSON and PNG."""
    started = time.time()
    p = parser("agent_maze", __doc__.splitlines()[0])
    p.add_argument("--config", default="default", help="training preset (default: make run's)")
    p.add_argument("--cells", type=int_at_least(1), default=None, help="maze cells per side")
    p.add_argument("--budget", type=int_at_least(1), default=None, help="env steps at most")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int_at_least(1), default=None,
                   help="torch threads (default: preset's)")
    p.add_argument("--resume", type=Path, default=None, metavar="RUN_DIR",
                   help="continue a run folder of this benchmark to --budget env steps; the "
                        "history and wall time include the earlier part")
    p.add_argument("settings", nargs="*", metavar="KEY=VALUE",
                   help="config overrides as for `microdreamer train` (agent.amp=bf16)")
    args = p.parse_args()
    if args.resume is not None:
        summary = resume(args.resume, args.budget, args.threads)
        cfg = summary["config"]
    else:
        cfg = preset(args.config, cells=args.cells, seed=args.seed,
                     settings=parse_overrides(args.settings))
        if args.threads is not None:
            cfg["threads"] = args.threads
        if args.budget is not None:
            cfg["total_steps"] = args.budget
        if args.quick:
            cfg.update(QUICK_RUN)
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
