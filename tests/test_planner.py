"""The geodesic planner is a strong classical baseline: it reaches the target in >= 95% of
40 episodes (seeds 0..39) on every lab chip map and every registered env without flow.

Each map and env is its own case, so a failure names it. The lab's maps live outside the
repository (``../shared/data/chips``, as ``benchmarks/common.py``'s ``LAB_DATA``); without
that folder the map cases skip with the reason.
"""

from __future__ import annotations

import copy
from pathlib import Path

import cv2
import gymnasium as gym
import numpy as np
import pytest

import microdreamer  # noqa: F401  (registers the ids)
from microdreamer.baselines import GeodesicPlanner, run_planner
from microdreamer.layouts import mask_problem
from microdreamer.registration import ENV_IDS

EPISODES, SEED, GOAL = 40, 0, 0.95
CHIPS = Path(__file__).resolve().parents[2] / "shared" / "data" / "chips"
MAPS = sorted(p.name for p in CHIPS.glob("*.png")) if CHIPS.is_dir() else ["(no lab data)"]

# Every registered env without flow, with its default kwargs, plus the maze sizes.
ENVS = [(f"microdreamer/{name}", {}) for name, kw in ENV_IDS.items()
        if not kw.get("flow_speed_um_s")]
ENVS += [("microdreamer/Maze-v0", {"layout_kwargs": {"cells": n}}) for n in (2, 3, 4)]


def channel_mask_problem(path: Path) -> str | None:
    """Why a PNG is not a binary channel mask (None if it is one)."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    return "not readable as an image" if image is None else mask_problem(image)


def check(env: gym.Env, what: str) -> None:
    result = run_planner(env.unwrapped, episodes=EPISODES, seed=SEED)
    result.pop("frames")
    assert result["success_rate"] >= GOAL, f"{what}: {result}"


@pytest.mark.parametrize("name", MAPS)
def test_planner_solves_every_chip_map(shared_data, name):
    path = shared_data / "chips" / name
    problem = channel_mask_problem(path)
    if problem is not None:
        pytest.skip(f"{name} is {problem}")
    check(gym.make("microdreamer/FromMask-v0", path=str(path)), name)


@pytest.mark.parametrize(("env_id", "kwargs"), ENVS, ids=lambda v: str(v))
def test_planner_solves_every_env_without_flow(env_id, kwargs):
    check(gym.make(env_id, **kwargs), f"{env_id} {kwargs}")


def test_planner_steers_against_the_flow():
    """FlowChannel-v0: the target is upstream; the planner predicts the flow's drift."""
    check(gym.make("microdreamer/FlowChannel-v0"), "FlowChannel-v0")


@pytest.mark.parametrize("action_type", ["continuous", "levels"])
def test_planner_handles_every_action_type(action_type):
    check(gym.make("microdreamer/Maze-v0", layout_kwargs={"cells": 3},
                   action_type=action_type), action_type)


def test_the_photo_of_the_racetrack_is_not_a_channel_mask(shared_data):
    photo = shared_data / "chips" / "default_mask_racetrack.png"
    if not photo.exists():
        pytest.skip(f"{photo} is absent")
    assert "photo" in channel_mask_problem(photo)
    assert channel_mask_problem(shared_data / "chips" / "default_mask_racetrack_segmented.png") \
        is None


def test_planner_reads_the_env_and_never_changes_it():
    env = gym.make("microdreamer/Maze-v0", layout_kwargs={"cells": 3}).unwrapped
    env.reset(seed=3)
    for _ in range(5):
        env.step(env.action_space.sample())
    planner = GeodesicPlanner()
    state, rng = copy.deepcopy(env.state), copy.deepcopy(env.np_random.bit_generator.state)
    first = planner.act(env)
    assert planner.act(env) == first  # the same state gives the same action
    assert env.state.__dict__.keys() == state.__dict__.keys()
    for key, value in state.__dict__.items():
        assert np.array_equal(np.asarray(getattr(env.state, key), dtype=object),
                              np.asarray(value, dtype=object)), key
    assert env.np_random.bit_generator.state == rng


def test_planner_relaxes_the_wall_margin_when_it_makes_no_progress():
    """Held in place (the drive off, no random motion), it escapes after ``patience``
    steps for ``escape_steps``, and again while it still makes no progress."""
    env = gym.make("microdreamer/Maze-v0", layout_kwargs={"cells": 3},
                   physics={"noise_um": 0.0}).unwrapped
    planner = GeodesicPlanner(patience=4, escape_steps=3)
    env.reset(seed=0)
    radius = env.radius_px
    cost = planner._cost_field(env, planner._grid(env.layout), radius)
    seen = []
    for _ in range(12):
        seen.append(planner._escaping(env, cost, radius))
        env.step(0)
    assert seen == [False] * 4 + [True] * 3 + [False] + [True] * 3 + [False]
