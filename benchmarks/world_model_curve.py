"""How many world-model updates the default run's model needs to know the robot's position.

For each env: the default run's prefill (4,000 random-policy env steps), then world-model-only
updates as in its head start (``agent.wm_head_start``, microdreamer.diagnose.world_model_curve),
scoring the posterior's decoded ``agent_xy`` (and every other decoded key) on held-out
random-policy episodes every ``--every`` updates. A model that has not yet learned a key sits
at its ``spread`` (the error of the best constant guess). This sizes the head start: the
default (``wm_head_start: prefill``) is the updates the training ratio owes the prefill,
1,000 in the default run; an actor that starts on a position-blind model commits to one
action (README, "Learning").
Headline per env: ``updates_to_half_spread`` (agent_xy's error at most half its spread; None:
not within ``--updates``), ``mae_at_head_start`` (at the default head start's size) and
``spread``, with ``head_start`` the default's size.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from microdreamer.cli import int_at_least
from microdreamer.diagnose import updates_to_learn, world_model_curve
from microdreamer.train import TrainConfig, Trainer, agent_config

try:
    from common import parser, write_result
    from training import QUICK_RUN, preset
except ImportError:
    from benchmarks.common import parser, write_result
    from benchmarks.training import QUICK_RUN, preset

ENVS = ("Maze-v0", "Vascular-v0", "Racetrack-v0", "Aneurysm-v0", "FlowChannel-v0")
KEY = "agent_xy_mae"


def one_env(env: str, updates: int, every: int, episodes: int, seed: int, quick: bool,
            run_dir: Path, prefill_hold: float | None = None) -> dict:
    """The curve of one env at the default run's settings (its registered env_kwargs)."""
    cfg = preset("default", settings={"env": f"microdreamer/{env}"}, env_kwargs={},
                 seed=seed, run_dir=str(run_dir))
    if prefill_hold is not None:
        cfg["prefill_hold"] = prefill_hold
    if quick:
        cfg.update({k: QUICK_RUN[k] for k in ("prefill", "train_ratio")})
    head_start = agent_config(TrainConfig(**cfg)).wm_head_start  # the default's size
    cfg["agent"] = {**cfg.get("agent", {}), "wm_head_start": max(updates, head_start)}
    trainer = Trainer(TrainConfig(**cfg))
    try:
        result = world_model_curve(trainer, updates, every=every, episodes=episodes, seed=seed)
    finally:
        trainer.close()
    at_head_start = next((p[KEY] for p in result["curve"] if p["updates"] >= head_start), None)
    result.update(env=env, seed=seed, head_start=head_start,
                  prefill_hold=trainer.cfg.prefill_hold,
                  updates_to_half_spread=updates_to_learn(result, KEY, 0.5),
                  mae_at_head_start=at_head_start)
    last = result["curve"][-1]
    print(f"{env} seed {seed}: agent_xy spread {result['spread'][KEY]:.3f}, error "
          f"{result['curve'][0][KEY]:.3f} -> {last[KEY]:.3f} in {last['updates']} updates "
          f"({last['wall_s']:.0f} s); half the spread after "
          f"{result['updates_to_half_spread']} updates; at the head start's "
          f"{head_start}: {at_head_start if at_head_start is None else round(at_head_start, 3)}",
          flush=True)
    return result


def plot(results: list[dict], path: Path) -> None:
    """agent_xy's error over its spread against world-model updates, one line per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for r in results:
        xs = [p["updates"] for p in r["curve"]]
        ys = [p[KEY] / r["spread"][KEY] for p in r["curve"]]
        ax.plot(xs, ys, label=f"{r['env']} s{r['seed']}")
    ax.axhline(0.5, color="grey", ls=":", lw=1)
    if results:
        ax.axvline(results[0]["head_start"], color="grey", ls="--", lw=1,
                   label="default head start")
    ax.set_xlabel("world-model updates on the random prefill")
    ax.set_ylabel("agent_xy error / constant guess's")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8)
    ax.set_title("How fast the world model learns the position")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    """Run every env's curve and write the JSON and PNG."""
    started = time.time()
    p = parser("world_model_curve", __doc__.splitlines()[0])
    p.add_argument("--envs", default=",".join(ENVS),
                   help=f"comma-separated registered envs (default {','.join(ENVS)})")
    p.add_argument("--seeds", default="0", help="comma-separated seeds (default 0)")
    p.add_argument("--updates", type=int_at_least(1), default=None,
                   help="world-model updates per env (default 1500; --quick 20)")
    p.add_argument("--every", type=int_at_least(1), default=None,
                   help="score every this many updates (default 50; --quick 10)")
    p.add_argument("--episodes", type=int_at_least(1), default=None,
                   help="held-out random-policy episodes (default 8; --quick 1)")
    p.add_argument("--prefill-hold", type=float, default=None,
                   help="the prefill's mean action hold (default: default.yaml's)")
    args = p.parse_args()
    if args.prefill_hold is not None and not args.prefill_hold >= 1:
        p.error(f"--prefill-hold {args.prefill_hold:g}: give a mean hold >= 1 (1: a fresh "
                "action every step)")
    envs = [e.strip() for e in args.envs.split(",") if e.strip()]
    unknown = [e for e in envs if e not in ENVS]
    if unknown or not envs:
        p.error(f"--envs {args.envs}: unknown {', '.join(unknown) or 'empty list'}; "
                f"choose from {', '.join(ENVS)}")
    try:
        seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        p.error(f"--seeds {args.seeds}: give whole numbers separated by commas, e.g. 0,1")
    updates = args.updates or (20 if args.quick else 1500)
    every = args.every or (10 if args.quick else 50)
    episodes = args.episodes or (1 if args.quick else 8)
    results = []
    with tempfile.TemporaryDirectory(prefix="mdwmcurve-") as tmp:
        for env in envs:
            for seed in seeds:
                results.append(one_env(env, updates, every, episodes, seed, args.quick,
                                       Path(tmp) / f"{env}-s{seed}", args.prefill_hold))
    headline = {f"{r['env']}/s{r['seed']}": {
        "updates_to_half_spread": r["updates_to_half_spread"],
        "mae_at_head_start": r["mae_at_head_start"], "spread": r["spread"][KEY]}
        for r in results}
    headline["head_start"] = results[0]["head_start"]
    headline["prefill_hold"] = results[0]["prefill_hold"]
    path = write_result("world_model_curve", args, headline, {"runs": results}, started)
    plot(results, path.with_suffix(".png"))


if __name__ == "__main__":
    main()
