"""Generalisation to unseen chips: one agent on a family of mazes, zero-shot on mazes it never
saw, then fine-tuned on one of them.

The family (``microdreamer/Family-v0``, :class:`~microdreamer.envs.LayoutFamilyEnv`): for
each maze size of ``--sizes`` the distinct perfect mazes the generator makes
(:func:`~microdreamer.layouts.distinct_mazes`); the last ``--holdout`` of every size with
more than ``--holdout + 1`` of them are held out (mazes of a size the agent knows, with a
topology it never saw), the others are trained on, one drawn per episode. The agent is the
default run's (``configs/default.yaml``) with the 64x64 view encoded and decoded beside the
position vectors (on a fixed maze the vectors are enough; across mazes only the view shows
the walls), at ``--budget`` env steps. Then:

* ``seen_success``: greedy success on each training maze (``--episodes`` each, the shared
  :func:`~microdreamer.evaluation.evaluate_policy`), mean over the mazes;
* ``unseen_success``: the same on each held-out maze, before any training on it;
* fine-tuning (``init_checkpoint``) on the first held-out maze alone for at most
  ``--finetune-budget`` env steps, evaluated every 1,000: ``finetune_steps`` (env steps to
  90%, null if not reached) and ``unseen_after_finetune`` (its final success there).
  ``--scratch`` adds a run from random weights on that maze at the same budget.

``--chips`` adds the lab's chip masks (``shared/data/chips``) to the family, the last
``--holdout-chips`` of them unseen: ``unseen_chip_success`` is the zero-shot success on those
(new channels of the lab's own style, the paper's test). The fine-tuning maze stays the
first held-out maze.

The paper's generalised model: 50% zero-shot on new channels, over 90% after 30 minutes.

Beside them, on the same mazes and episodes: random actions and the geodesic planner
(privileged state), the floor and the ceiling of a policy there (``reference``;
``--reference-only`` evaluates just these, in a minute, into ``generalisation_reference``).

Usage::

    python benchmarks/generalisation.py [--budget 20000] [--finetune-budget 8000] [--quick]
        [--chips maze_1,4_squares,maze_2]
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from microdreamer.cli import int_at_least

try:
    from common import LAB_CHIPS, parser, write_result
    from training import QUICK_RUN, plot_success, preset, run
except ImportError:
    from benchmarks.common import LAB_CHIPS, parser, write_result
    from benchmarks.training import QUICK_RUN, plot_success, preset, run

KEYS = ["image", "agent_xy", "target_xy"]
EVAL_SEED = 50_000  # the evaluation episodes' first seed, the same for every policy


def parse_size(text: str) -> tuple[int, int]:
    """``"3x2"`` -> (3, 2): columns x rows."""
    try:
        cols, rows = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise SystemExit(f"--sizes: '{text}' is not COLSxROWS, e.g. 3x2") from None
    return cols, rows


def family(sizes: list[tuple[int, int]], holdout: int, per_size: int
           ) -> tuple[list[dict], list[dict]]:
    """(seen, unseen) member specs of ``Family-v0``: distinct mazes per size."""
    from microdreamer.layouts import distinct_mazes

    seen, unseen = [], []
    for cells in sizes:
        # as many distinct ones as exist, up to per_size
        seeds = distinct_mazes(cells, per_size, max_seed=300, strict=False)
        cut = len(seeds) - holdout if len(seeds) > holdout + 1 else len(seeds)
        specs = [{"layout": "maze", "layout_kwargs": {"cells": list(cells), "seed": s}}
                 for s in seeds]
        seen += specs[:cut]
        unseen += specs[cut:]
    return seen, unseen


def chip_members(names: str, holdout: int) -> tuple[list[dict], list[dict]]:
    """(seen, unseen) members for the lab's chip masks ``names`` (a comma list of file
    stems in ``shared/data/chips``, or mask paths): the last ``holdout`` are held out. Each
    chip keeps the env's own episode limit (400 steps: they are several mazes wide)."""
    specs = []
    for name in (n.strip() for n in names.split(",") if n.strip()):
        is_path = name.endswith((".png", ".npy", ".npz"))
        path = Path(name) if is_path else LAB_CHIPS / f"{name}.png"
        if not path.is_file():
            known = ", ".join(sorted(f.stem for f in LAB_CHIPS.glob("*.png")))
            raise SystemExit(f"--chips: no chip mask {name!r} ({path}): give a mask path or "
                             f"one of {known}")
        specs.append({"layout": str(path), "max_steps": 400})
    if specs and holdout >= len(specs):
        raise SystemExit(f"--holdout-chips {holdout} leaves none of the {len(specs)} chips to "
                         "train on: give more chips or a smaller --holdout-chips")
    cut = len(specs) - holdout
    return specs[:cut], specs[cut:]


def label(spec: dict) -> str:
    """The member's name, as ``Family-v0`` labels it."""
    from microdreamer.envs import MicroRobotEnv, layout_label

    return layout_label(MicroRobotEnv(**spec))


def success_on(policy, specs: list[dict], shared: dict, episodes: int, seed: int) -> dict:
    """Greedy success of ``policy`` (an agent, or a baseline policy) on each member alone
    (the same seeds for each)."""
    from microdreamer.envs import MicroRobotEnv
    from microdreamer.evaluation import AgentPolicy, evaluate_policy

    if not hasattr(policy, "reset"):
        policy = AgentPolicy(policy)
    out = {}
    for spec in specs:
        env = MicroRobotEnv(**{**shared, **spec})
        r = evaluate_policy(env, policy, episodes=episodes, seed=seed)
        out[label(spec)] = {"success": r["success_rate"], "steps": r["steps_to_target"],
                            "collisions": r["collisions"],
                            "path_efficiency": r["path_efficiency"]}
        print(f"  {label(spec):<18} success {r['success_rate']:.2f}", flush=True)
    return out


def reference(seen: list[dict], unseen: list[dict], shared: dict, episodes: int) -> dict:
    """Random actions and the geodesic planner on the benchmark's mazes and episodes."""
    from microdreamer.baselines import PlannerPolicy, RandomPolicy

    out = {}
    for name, policy in (("random", RandomPolicy(seed=0)), ("planner", PlannerPolicy())):
        print(f"{name}:", flush=True)
        per = {"seen": success_on(policy, seen, shared, episodes, seed=EVAL_SEED),
               "unseen": success_on(policy, unseen, shared, episodes, seed=EVAL_SEED)}
        out[name] = {**per, **{f"{k}_success": round(mean_success(v), 3)
                               for k, v in per.items()}}
    return out


def mean_success(per_maze: dict) -> float:
    return sum(v["success"] for v in per_maze.values()) / len(per_maze)


def main() -> None:
    """Train on the family, evaluate seen and unseen mazes, fine-tune on one unseen."""
    started = time.time()
    p = parser("generalisation", __doc__.splitlines()[0])
    p.add_argument("--sizes", default="2x2,3x2,2x3", help="maze sizes COLSxROWS")
    p.add_argument("--holdout", type=int_at_least(1), default=1, help="unseen mazes per size")
    p.add_argument("--per-size", type=int_at_least(1), default=6,
                   help="distinct mazes per size at most")
    p.add_argument("--max-steps", type=int_at_least(1), default=80,
                   help="episode limit of the mazes")
    p.add_argument("--chips", default="",
                   help="the lab's chips in the family too: a comma list of masks in "
                        "shared/data/chips (e.g. maze_1,maze_2,4_squares) or mask paths")
    p.add_argument("--holdout-chips", type=int_at_least(0), default=1,
                   help="of --chips, the last this many are held out (unseen)")
    p.add_argument("--budget", type=int_at_least(1), default=20_000,
                   help="family training env steps")
    p.add_argument("--finetune-budget", type=int_at_least(1), default=8_000)
    p.add_argument("--episodes", type=int_at_least(1), default=20,
                   help="evaluation episodes per maze")
    p.add_argument("--scratch", action="store_true", help="also train from scratch on the "
                   "fine-tuning maze (same budget)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--reference-only", action="store_true",
                   help="only random actions and the planner on the same mazes (no training)")
    args = p.parse_args()

    from microdreamer.cli import _load_run

    seen, unseen = family([parse_size(s) for s in args.sizes.split(",")], args.holdout,
                          args.per_size)
    if not unseen:
        raise SystemExit("no maze is held out: give sizes with more distinct mazes "
                         "(e.g. 3x3) or a smaller --holdout")
    seen_chips, unseen_chips = chip_members(args.chips, args.holdout_chips)
    seen, unseen = seen + seen_chips, unseen + unseen_chips
    shared = {"max_steps": args.max_steps}
    print(f"family: {len(seen)} seen {[label(s) for s in seen]}, {len(unseen)} unseen "
          f"{[label(s) for s in unseen]}", flush=True)
    episodes = 2 if args.quick else args.episodes
    if args.reference_only:
        ref = reference(seen, unseen, shared, episodes)
        headline = {f"{name}_{k}": r[f"{k}_success"] for name, r in ref.items()
                    for k in ("seen", "unseen")}
        write_result("generalisation_reference", args, headline,
                     {"reference": ref, "episodes_per_maze": episodes}, started)
        return
    work = Path(tempfile.mkdtemp(prefix="mdbench-generalisation-"))
    agent_keys = {"agent.encoder_keys": KEYS, "agent.decoder_keys": KEYS}
    overrides = dict(env="microdreamer/Family-v0", env_kwargs={"layouts": seen, **shared},
                     total_steps=args.budget, target_success=None, eval_every=2000,
                     eval_episodes=args.episodes, seed=args.seed)
    cfg = preset("default", settings=agent_keys, **{**overrides,
                                                     **(QUICK_RUN if args.quick else {})})
    fam = run("family", out_dir=work, **cfg)
    _, agent, ckpt = _load_run(fam["run_dir"])
    print("seen mazes:", flush=True)
    seen_r = success_on(agent, seen, shared, episodes, seed=EVAL_SEED)
    print("unseen mazes (zero-shot):", flush=True)
    unseen_r = success_on(agent, unseen, shared, episodes, seed=EVAL_SEED)
    ref = reference(seen, unseen, shared, episodes)

    target = unseen[0]
    tune = dict(env="microdreamer/Maze-v0", env_kwargs={**shared, **target},
                total_steps=args.finetune_budget, target_success=0.9, eval_every=1000,
                eval_episodes=args.episodes, prefill=1000, seed=args.seed)
    tune["env_kwargs"].pop("layout")
    if args.quick:
        tune.update(QUICK_RUN, prefill=200)
    runs = {"finetune": run("finetune", out_dir=work, **{**cfg, **tune,
                                                        "init_checkpoint": str(ckpt)})}
    if args.scratch:
        runs["scratch"] = run("scratch", out_dir=work, **{**cfg, **tune, "prefill": 4000
                                                          if not args.quick else 200})

    chips_r = {name: unseen_r[name] for name in map(label, unseen_chips)}
    headline = {"seen_success": round(mean_success(seen_r), 3),
                "unseen_success": round(mean_success(unseen_r), 3),
                **({"unseen_chip_success": round(mean_success(chips_r), 3)} if chips_r
                   else {}),
                "unseen_after_finetune": runs["finetune"]["final_success"],
                "finetune_steps": runs["finetune"]["steps_to_90"],
                "finetune_maze": label(target), "budget": cfg["total_steps"],
                "finetune_budget": tune["total_steps"],
                "family_wall_min": round(fam["wall_s"] / 60, 1),
                **{f"{name}_{k}": r[f"{k}_success"] for name, r in ref.items()
                   for k in ("seen", "unseen")}}
    if "scratch" in runs:
        headline["scratch_steps"] = runs["scratch"]["steps_to_90"]
        headline["scratch_final_success"] = runs["scratch"]["final_success"]
    detail = {"seen": seen_r, "unseen": unseen_r, "reference": ref, "family_run": fam,
              "runs": runs,
              "checkpoint": str(ckpt), "episodes_per_maze": episodes}
    path = write_result("generalisation", args, headline, detail, started)
    curves = {"family (eval on seen)": fam["history"],
              **{f"{k} on {label(target)}": r["history"] for k, r in runs.items()}}
    plot_success(curves, path.with_suffix(".png"), threshold=0.9)


if __name__ == "__main__":
    main()
