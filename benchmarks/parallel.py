"""Parallel actor/learner and Ray env actors against the synchronous loop on a slow env.

All train the same agent on the same task with the env slowed to ``--env-rate`` steps/s
(a sleep per step, as a bench camera imposes). The sync loop alternates stepping and
training at a fixed ratio; the parallel loop trains while the env waits, with the
adaptive ratio between ``--min-ratio`` and ``--max-ratio``; ``mode=ray`` steps
``--ray-actors`` such envs at once (one per Ray env actor, a local Ray unless
``--ray-address``) for one learner, with the same adaptive ratio. Headline:
``wallclock_speedup`` (sync wall time / parallel wall time to the success threshold; null
when the parallel run never reaches it; see :func:`speedups`), ``achieved_ratio``, and
``ray_wallclock_speedup`` / ``ray_achieved_ratio`` (sync against Ray, measured in the
same run; the Ray wall time includes starting Ray and its actors). ``--modes`` picks the
rows; a row that fails (Ray's actors never start) is recorded under ``failed`` and the
others are still written. All use a training
preset (by default ``configs/default.yaml``, the agent settings of ``make run``) with one
env per actor, the env delay, the budget and the ratios changed.
"""

from __future__ import annotations

import importlib.util
import time

from microdreamer.cli import int_at_least

try:
    from common import parser, write_result
    from training import plot_success, preset, run, wall_to
except ImportError:
    from benchmarks.common import parser, write_result
    from benchmarks.training import plot_success, preset, run, wall_to

QUICK_AGENT = dict(deter=32, hidden=32, stoch=4, classes=4, blocks=1, units=32, cnn_depth=4,
                   mlp_layers=1, fused_norm=False)


def speedups(runs: dict, threshold: float) -> dict:
    """Wall time to ``threshold`` success of each row and its speed-up over sync.

    A row that never reached the threshold within its budget has no speed-up (null, with
    its whole wall time and best success beside it): its time to the threshold is unknown,
    so sync's time over its wall time would overstate it. When sync never reached it but
    the row did, sync's whole wall time over the row's gives a lower bound
    (``..._lower_bound``)."""
    sync = runs["sync"]
    t_sync = wall_to(sync["history"], threshold)
    reached = {"sync": t_sync is not None}
    out: dict = {"sync_wall_s": round(t_sync if t_sync is not None else sync["wall_s"], 1),
                 "reached_threshold": reached, "threshold": threshold}
    for mode, prefix in (("parallel", ""), ("ray", "ray_")):
        if mode not in runs:
            continue
        r = runs[mode]
        t = wall_to(r["history"], threshold)
        reached[mode] = t is not None
        out[f"{prefix}achieved_ratio"] = round(r["train_ratio_achieved"], 1)
        out[f"{mode}_wall_s"] = round(t if t is not None else r["wall_s"], 1)
        out[f"{mode}_best_success"] = max((h["eval/success_rate"] for h in r["history"]),
                                          default=None)
        speedup = None
        if t is not None and t_sync is not None:
            speedup = round(t_sync / t, 2)
        elif t is not None:
            out[f"{prefix}wallclock_speedup_lower_bound"] = round(sync["wall_s"] / t, 2)
        out[f"{prefix}wallclock_speedup"] = speedup
    return out


def main() -> None:
    """Run sync and parallel and write the JSON and PNG."""
    started = time.time()
    p = parser("parallel", __doc__.splitlines()[0])
    p.add_argument("--env-rate", type=float, default=30.0, help="env steps per second")
    p.add_argument("--budget", type=int_at_least(1), default=12_000, help="env steps at most")
    p.add_argument("--threshold", type=float, default=0.8)
    p.add_argument("--train-ratio", type=float, default=128.0, help="the sync loop's ratio")
    p.add_argument("--min-ratio", type=float, default=32.0)
    p.add_argument("--max-ratio", type=float, default=512.0)
    p.add_argument("--cells", type=int_at_least(1), default=2)
    p.add_argument("--config", default="default", help="training preset (default: make run's)")
    p.add_argument("--ray-actors", type=int_at_least(0), default=4,
                   help="Ray env actors (0: no Ray row)")
    p.add_argument("--ray-address", default=None, help="Ray cluster (default: a local Ray)")
    p.add_argument("--modes", default="sync,parallel,ray",
                   help="rows to run, sync always among them (default: all three)")
    args = p.parse_args()
    base = preset(args.config, args.cells, env="microdreamer/Maze-v0",
                  env_delay_s=1.0 / args.env_rate, num_envs=1, total_steps=args.budget,
                  prefill=2_000, eval_every=1_000, eval_episodes=10,
                  target_success=args.threshold, log_every=500)
    base.pop("train_ratio", None)
    if args.quick:
        base.update(total_steps=300, prefill=100, eval_every=150, eval_episodes=2,
                    target_success=None, env_delay_s=0.005, batch_size=4, batch_length=16)
        # A micro agent (as the tests use): the smoke run checks the loops, not the speed.
        base["agent"] = {**base.get("agent", {}), **QUICK_AGENT}
        args.train_ratio, args.min_ratio, args.max_ratio = 16.0, 8.0, 32.0
        args.ray_actors = min(args.ray_actors, 2)
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    unknown = set(modes) - {"sync", "parallel", "ray"}
    if unknown or "sync" not in modes:
        p.error(f"--modes: {args.modes!r}: a comma list of sync, parallel, ray with sync "
                "(every speed-up is against it)")
    if "ray" in modes and (args.ray_actors < 1 or importlib.util.find_spec("ray") is None):
        print("note: no Ray row (Ray is not installed: pip install 'microdreamer[ray]', "
              "or --ray-actors 0)")
        modes.remove("ray")
    settings = {"sync": dict(mode="sync", train_ratio=args.train_ratio),
                "parallel": dict(mode="parallel", min_ratio=args.min_ratio,
                                 max_ratio=args.max_ratio),
                "ray": dict(mode="ray", min_ratio=args.min_ratio, max_ratio=args.max_ratio,
                            ray_actors=args.ray_actors, ray_address=args.ray_address)}
    runs: dict = {}
    failed: dict = {}
    for mode in modes:
        try:
            runs[mode] = run(mode, **base, **settings[mode])
        except Exception as err:  # a failed row is recorded; the others still count
            if mode == "sync":
                raise
            failed[mode] = f"{type(err).__name__}: {err}"
            print(f"[parallel] the {mode} row failed: {failed[mode]}", flush=True)
    headline = speedups(runs, args.threshold)
    headline.update(env_rate=args.env_rate)
    if "ray" in runs:
        headline["ray_actors"] = args.ray_actors
    if failed:
        headline["failed"] = failed
    path = write_result("parallel", args, headline, runs, started)
    plot_success({name: r["history"] for name, r in runs.items()},
                 path.with_suffix(".png"), x="wall_s", xlabel="wall-clock s",
                 threshold=args.threshold)


if __name__ == "__main__":
    main()
