"""Environment steps per second for each env: one process, observation included.

Frame skip 1 (one physics frame per step), random discrete actions, resets included,
through ``gymnasium.make`` with its default wrappers. Target (issue 2): at least 10,000
steps/s on one core of the dev machine; headline ``min_steps_per_s``.
"""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np

import microdreamer  # noqa: F401
from microdreamer.registration import ENV_IDS

try:
    from common import parser, write_result
except ImportError:  # run as a module from the project root
    from benchmarks.common import parser, write_result


def measure(env_id: str, steps: int, seed: int = 0) -> float:
    """Steps per second of ``env_id`` over ``steps`` random steps (after a warm-up)."""
    env = gym.make(env_id, frame_skip=1)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    actions = rng.integers(env.action_space.n, size=steps)
    for a in actions[:200]:  # warm-up: caches (geodesic fields, resonance)
        _, _, term, trunc, _ = env.step(int(a))
        if term or trunc:
            env.reset()
    start = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(int(a))
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - start)


def main() -> None:
    """Measure every registered env and write the result JSON and PNG."""
    started = time.time()
    args = parser("env_speed", __doc__.splitlines()[0]).parse_args()
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    steps = 2_000 if args.quick else 30_000
    ids = [f"microdreamer/{name}" for name in ENV_IDS]
    rates = {}
    for env_id in ids:
        rates[env_id] = measure(env_id, steps)
        print(f"{env_id:30s} {rates[env_id]:10.0f} steps/s")
    headline = {"min_steps_per_s": round(min(rates.values())),
                "target_steps_per_s": 10_000}
    path = write_result("env_speed", args, headline,
                        {"steps_per_s": {k: round(v) for k, v in rates.items()},
                         "steps_measured": steps, "frame_skip": 1}, started)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5))
    names = [i.split("/")[1] for i in rates]
    ax.barh(names, list(rates.values()))
    ax.axvline(10_000, color="r", ls="--", label="target 10k")
    ax.set_xlabel("env steps / s (frame skip 1, one core)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path.with_suffix(".png"), dpi=100)


if __name__ == "__main__":
    main()
