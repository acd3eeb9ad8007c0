"""Fine-tuning a sim-pretrained agent on a twin with changed dynamics, against scratch.

The twin of ``bench/configs/twin_maze.yaml`` is set to a slow bench day: every PZT at half
its fitted gain and an extra sideways bias of ``--bias`` um/s while driving. Two runs of
``bench train`` on it (one env, the bench preset ``configs/bench.yaml``: parallel
actor/learner with the adaptive ratio), each until a greedy evaluation on the twin
reaches 90% or ``--budget`` env steps:

* fine-tune: ``init_checkpoint`` = the default run's best checkpoint (``--run``, or
  trained here), its agent settings taken over;
* scratch: the same agent settings, random weights, the preset's random prefill.

Headline: ``finetune_steps_to_90``, ``scratch_steps_to_90`` (null when not reached in the
budget), ``zero_shot_success`` (the pre-trained policy on the slow twin before any
fine-tuning) and the wall times. The paper: ~17.6k real steps after sim pre-training
against ~392k from scratch.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from microdreamer.cli import int_at_least

try:
    from common import parser, write_result
    from training import plot_success, preset, run
except ImportError:
    from benchmarks.common import parser, write_result
    from benchmarks.training import plot_success, preset, run


def slow_day_config(folder: Path, bias_um_s: float) -> Path:
    """``twin_maze.yaml`` with the twin's PZTs at half gain and an extra bias."""
    from microdreamer.bench.cli import CONFIGS
    from microdreamer.physics import BENCH_BIAS_UM_S, BENCH_GAIN_UM_S

    data = yaml.safe_load((CONFIGS / "twin_maze.yaml").read_text())
    data["twin"]["physics"] = {
        "gain_um_s": (0.5 * BENCH_GAIN_UM_S).round(1).tolist(),
        "bias_um_s": (BENCH_BIAS_UM_S + np.array([bias_um_s, 0.0])).round(1).tolist(),
    }
    path = folder / "twin_slow_day.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def main() -> None:
    """Pre-train (or load), zero-shot, fine-tune and scratch on the slow twin."""
    started = time.time()
    p = parser("finetune", __doc__.splitlines()[0])
    p.add_argument("--run", type=Path, default=None,
                   help="a finished run of configs/default.yaml (default: train one here)")
    p.add_argument("--budget", type=int_at_least(1), default=16_000,
                   help="env steps per run at most")
    p.add_argument("--bias", type=float, default=100.0, help="extra +x bias, um/s")
    p.add_argument("--eval-episodes", type=int_at_least(1), default=10)
    p.add_argument("--eval-every", type=int_at_least(1), default=1000)
    p.add_argument("--only", choices=("finetune", "scratch"), default=None)
    args = p.parse_args()

    from microdreamer.bench.cli import train_config
    from microdreamer.bench.config import load_bench_config
    from microdreamer.bench.env import BenchEnv, run_policy
    from microdreamer.cli import _load_run
    from microdreamer.progress import TrainProgress
    from microdreamer.train import TrainConfig, train

    work = Path(tempfile.mkdtemp(prefix="mdbench-finetune-"))
    run_dir = args.run
    if run_dir is None:
        cfg = preset("default")
        if args.quick:
            cfg.update(total_steps=400, prefill=200, eval_every=400, eval_episodes=1,
                       train_ratio=8.0, target_success=None)
        run_dir = Path(run("finetune_pretrain", out_dir=work, **cfg)["run_dir"])
    _, agent, ckpt = _load_run(str(run_dir))
    config = slow_day_config(work, args.bias)

    episodes = 2 if args.quick else 20
    env = BenchEnv(load_bench_config(config, twin=True), twin=True)
    try:
        zero_shot = run_policy(env, agent, episodes, seed=500)
    finally:
        env.close()

    budget = 150 if args.quick else args.budget
    common = {"total_steps": budget, "eval_every": 60 if args.quick else args.eval_every,
              "eval_episodes": 1 if args.quick else args.eval_episodes,
              "target_success": 0.9, "log_every": 500}
    if args.quick:
        common.update(prefill=50, max_ratio=64, min_ratio=8)
    runs = {}
    for name in ("finetune", "scratch"):
        if args.only and name != args.only:
            continue
        overrides = dict(common)
        if name == "finetune":
            overrides["init_checkpoint"] = str(ckpt)
        else:
            # the pre-trained run's agent settings, without its weights
            sim = yaml.safe_load((run_dir / "config.yaml").read_text())["train"]
            overrides.update(preset=sim["preset"], agent=sim["agent"])
        data = train_config(config, True, overrides, name, str(work / "runs"))
        t0 = time.time()
        with TrainProgress() as progress:
            summary = train(TrainConfig.from_dict(data), progress=progress)
        summary["wall_s"] = time.time() - t0
        runs[name] = summary
        print(f"{name}: steps_to_90 {summary['steps_to_90']}, final "
              f"{summary['final_success']}, {summary['env_steps']} env steps, "
              f"{summary['wall_s'] / 60:.1f} min", flush=True)

    def field(name: str, key: str):
        return runs[name][key] if name in runs else None

    headline = {"finetune_steps_to_90": field("finetune", "steps_to_90"),
                "scratch_steps_to_90": field("scratch", "steps_to_90"),
                "zero_shot_success": zero_shot["success_rate"],
                "finetune_wall_s": round(field("finetune", "wall_s") or 0, 1),
                "scratch_wall_s": round(field("scratch", "wall_s") or 0, 1),
                "budget": budget}
    detail = {"checkpoint": str(ckpt), "slow_day": yaml.safe_load(config.read_text())["twin"],
              "zero_shot": zero_shot, "runs": runs}
    path = write_result("finetune", args, headline, detail, started)
    plot_success({name: r["history"] for name, r in runs.items()}, path.with_suffix(".png"),
                 threshold=0.9)


if __name__ == "__main__":
    main()
