"""A policy pre-trained in simulation, run on the digital twin with vision in the loop.

The policy is the default run's (``configs/default.yaml``: the tiny DreamerV3 on the 2x2
bench maze), trained here unless ``--run`` names a finished run folder. It then plays
``--episodes`` greedy episodes in simulation (``Maze-v0``, the true state) and as many on
the twin (``bench/configs/twin_maze.yaml``: the same chip behind the bench's own drivers:
microscope-like camera frames, detection and CSRT tracking, the processed view rebuilt
from the tracked position, SCPI to the generator and ``P<n>`` lines to the relay board,
per-episode videos), through ``microdreamer.bench.env.run_policy`` as ``bench run`` does.

Headline: ``sim_success``, ``twin_success`` (target: within 10 points of sim),
``step_latency_ms`` p50/p95 from the last camera frame of a step to the next step's
command (the pipeline on that frame, the video write, the policy and the driver; the bench
runs at 33 fps with frame skip 4, so this must stay well under 120 ms).
"""

from __future__ import annotations

import time
from pathlib import Path

from microdreamer.cli import int_at_least

try:
    from common import parser, write_result
    from training import preset, run
except ImportError:
    from benchmarks.common import parser, write_result
    from benchmarks.training import preset, run


def main() -> None:
    """Pre-train (or load), evaluate in sim and on the twin, write JSON and PNG."""
    started = time.time()
    p = parser("twin", __doc__.splitlines()[0])
    p.add_argument("--run", type=Path, default=None,
                   help="a finished run of configs/default.yaml (default: train one here)")
    p.add_argument("--episodes", type=int_at_least(1), default=40)
    p.add_argument("--seed", type=int, default=1000)
    args = p.parse_args()

    from microdreamer.bench.cli import CONFIGS
    from microdreamer.bench.config import load_bench_config
    from microdreamer.bench.env import BenchEnv, check_policy_spaces, run_policy
    from microdreamer.cli import _load_run
    from microdreamer.train import evaluate

    episodes = 2 if args.quick else args.episodes
    pretrain = None
    run_dir = args.run
    if run_dir is None:
        cfg = preset("default")
        if args.quick:
            cfg.update(total_steps=400, prefill=200, eval_every=400, eval_episodes=1,
                       train_ratio=8.0, target_success=None)
        pretrain = run("twin_pretrain", **cfg)
        run_dir = Path(pretrain["run_dir"])
        pretrain = {k: pretrain[k] for k in ("steps_to_90", "final_success", "env_steps",
                                             "updates", "wall_s", "run_dir")}
    sim_cfg, agent, ckpt = _load_run(str(run_dir))
    t0 = time.time()
    sim = evaluate(agent, sim_cfg, episodes, seed=args.seed)
    sim_s = time.time() - t0

    bench_cfg = load_bench_config(CONFIGS / "twin_maze.yaml", twin=True)
    env = BenchEnv(bench_cfg, twin=True, video_dir=str(run_dir / "bench-twin" / "videos"))
    try:
        check_policy_spaces(env, agent.obs_space, agent.act_space, bench_cfg.source)
        t0 = time.time()
        twin = run_policy(env, agent, episodes, seed=args.seed)
        twin_s = time.time() - t0
        latencies = list(env.latencies_ms)
        frames = env.bench.world.frame
    finally:
        env.close()

    headline = {
        "sim_success": sim["eval/success_rate"],
        "twin_success": twin["success_rate"],
        "gap_points": round(100 * (sim["eval/success_rate"] - twin["success_rate"]), 1),
        "step_latency_ms": {"p50": round(twin["latency_ms_p50"], 1),
                            "p95": round(twin["latency_ms_p95"], 1)},
        "episodes": episodes,
    }
    detail = {"checkpoint": str(ckpt), "pretrain": pretrain, "sim": sim, "sim_wall_s": sim_s,
              "twin": twin, "twin_wall_s": twin_s, "twin_frames": frames,
              "twin_steps_per_s": sum(r["steps"] for r in twin["per_episode"]) / twin_s,
              "bench_config": bench_cfg.to_dict()}
    path = write_result("twin", args, headline, detail, started)
    plot(latencies, sim, twin, path.with_suffix(".png"))


def plot(latencies: list[float], sim: dict, twin: dict, path: Path) -> None:
    """Latency histogram and the two success rates."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.5))
    a.hist(latencies, bins=40, color="tab:blue")
    a.axvline(120, color="grey", ls="--", lw=1, label="one action (4 frames at 33 fps)")
    a.set_xlabel("frame in -> command out (ms)")
    a.set_ylabel("steps")
    a.legend(fontsize=8)
    b.bar(["sim", "twin"], [sim["eval/success_rate"], twin["success_rate"]],
          color=["tab:green", "tab:orange"])
    b.set_ylim(0, 1.05)
    b.set_ylabel("greedy success")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main()
