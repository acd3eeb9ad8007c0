"""Which reward form trains best: the paper's four navigation forms compared.

A cheap, fixed learner isolates the reward: Stable-Baselines3 PPO with an MLP on the
position vectors (``agent_xy``, ``target_xy``; no images), the same env-step budget and
seeds for each form, on the maze. Success (reaching the target) is what is compared, not
the returns, which are on different scales. Headline: ``success`` per form and ``best``.
"""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np

import microdreamer  # noqa: F401
from microdreamer.cli import int_at_least
from microdreamer.rewards import FORMS

try:
    from common import parser, write_result
except ImportError:
    from benchmarks.common import parser, write_result


def make(form: str, cells: int, max_steps: int) -> gym.Env:
    """The maze with one reward form, observation flattened to the position vectors."""
    env = gym.make("microdreamer/Maze-v0", layout_kwargs={"cells": cells},
                   max_steps=max_steps, reward={"form": form})
    env = gym.wrappers.FilterObservation(env, ["agent_xy", "target_xy"])
    return gym.wrappers.FlattenObservation(env)


def success_rate(model, env: gym.Env, episodes: int, seed: int) -> float:
    """Greedy success over ``episodes``."""
    wins = 0
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        done = False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, term, trunc, info = env.step(action)
            done = term or trunc
        wins += bool(info.get("is_success"))
    return wins / episodes


def main() -> None:
    """Train PPO once per form and seed; write the JSON and PNG."""
    from stable_baselines3 import PPO

    started = time.time()
    p = parser("rewards", __doc__.splitlines()[0])
    p.add_argument("--steps", type=int_at_least(1), default=60_000)
    p.add_argument("--seeds", type=int_at_least(1), default=2)
    p.add_argument("--cells", type=int_at_least(1), default=3)
    p.add_argument("--max-steps", type=int_at_least(1), default=150)
    args = p.parse_args()
    if args.quick:
        args.steps, args.seeds = 2_048, 1
    results: dict[str, list[float]] = {}
    for form in FORMS:
        results[form] = []
        for seed in range(args.seeds):
            env = make(form, args.cells, args.max_steps)
            model = PPO("MlpPolicy", env, seed=seed, verbose=0, n_steps=1024, device="cpu")
            model.learn(args.steps)
            rate = success_rate(model, make(form, args.cells, args.max_steps), 20, 1000)
            results[form].append(rate)
            print(f"{form:9s} seed {seed}: success {rate:.2f}")
    mean = {f: float(np.mean(v)) for f, v in results.items()}
    best = max(mean, key=mean.get)
    headline = {"success": mean, "best": best}
    path = write_result("rewards", args, headline, {"per_seed": results}, started)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3))
    ax.bar(list(mean), list(mean.values()))
    ax.set_ylabel(f"PPO success after {args.steps} steps")
    fig.tight_layout()
    fig.savefig(path.with_suffix(".png"), dpi=100)


if __name__ == "__main__":
    main()
