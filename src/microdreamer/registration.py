"""Registration of the ``microdreamer/*`` Gymnasium ids, without importing the simulator."""

from __future__ import annotations

import gymnasium as gym

# Default keyword arguments of each id; everything else is a gymnasium.make keyword.
ENV_IDS: dict[str, dict] = {
    "Maze-v0": dict(layout="maze"),
    "Vascular-v0": dict(layout="vascular"),
    "Racetrack-v0": dict(layout="racetrack"),
    "Aneurysm-v0": dict(layout="aneurysm"),
    "FlowChannel-v0": dict(layout="channel", flow_speed_um_s=60.0, reward={"flow": True}),
}


def register_envs() -> None:
    """Register every ``microdreamer/*`` id with Gymnasium (idempotent)."""
    for name, defaults in ENV_IDS.items():
        env_id = f"microdreamer/{name}"
        if env_id not in gym.registry:
            gym.register(env_id, entry_point="microdreamer.envs:MicroRobotEnv", kwargs=defaults)
    if "microdreamer/FromMask-v0" not in gym.registry:
        gym.register("microdreamer/FromMask-v0", entry_point="microdreamer.envs:make_from_mask")
    if "microdreamer/Family-v0" not in gym.registry:
        gym.register("microdreamer/Family-v0", entry_point="microdreamer.envs:LayoutFamilyEnv")
    if "microdreamer/Bench-v0" not in gym.registry:
        # The real bench (or its digital twin with twin=True): config= a bench YAML.
        gym.register("microdreamer/Bench-v0", entry_point="microdreamer.bench.env:make_bench_env",
                     nondeterministic=True)
