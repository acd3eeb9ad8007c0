"""LayoutFamilyEnv (microdreamer/Family-v0): one env over several chips, one per episode."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import microdreamer  # noqa: F401  (registers the ids)
from microdreamer.baselines import PlannerPolicy
from microdreamer.envs import LayoutFamilyEnv, MicroRobotEnv, simulated
from microdreamer.evaluation import evaluate_policy

MAZES = [{"layout": "maze", "layout_kwargs": {"cells": 2, "seed": s}} for s in (0, 1, 2)]


def _family(**kw) -> LayoutFamilyEnv:
    return gym.make("microdreamer/Family-v0", layouts=MAZES + ["vascular"], max_steps=60,
                    **kw).unwrapped


def test_family_passes_the_gymnasium_checker():
    check_env(_family(), skip_render_check=True)


def test_each_reset_picks_a_member_and_a_seed_replays_it():
    env = _family()
    picked = {env.reset(seed=s)[1]["layout_index"] for s in range(40)}
    assert picked == {0, 1, 2, 3}
    a_obs, a_info = env.reset(seed=7)
    a_next = env.step(1)[0]
    b_obs, b_info = env.reset(seed=7)
    assert a_info["layout_index"] == b_info["layout_index"]
    assert np.array_equal(a_obs["image"], b_obs["image"])
    assert np.array_equal(a_next["agent_xy"], env.step(1)[0]["agent_xy"])
    # The env behind the episode is the member the info names.
    assert simulated(env) is env.members[b_info["layout_index"]]
    assert env.layout is env.members[b_info["layout_index"]].layout


def test_members_differ_and_are_labelled():
    env = _family()
    assert env.labels == ["maze2x2-seed0", "maze2x2-seed1", "maze2x2-seed2", "vascular3"]
    masks = [m.layout.mask for m in env.members[:3]]
    assert not all(np.array_equal(masks[0], m) for m in masks[1:]), "seeds made one maze"
    obs, info = env.reset(seed=0, options={"layout": 3})
    assert info["layout"] == "vascular3" and info["layout_index"] == 3
    assert env.step(0)[4]["layout"] == "vascular3"


def test_shared_keywords_apply_to_every_member_and_a_member_overrides_them():
    env = LayoutFamilyEnv([MAZES[0], {**MAZES[1], "max_steps": 9}], max_steps=30)
    assert [m.max_steps for m in env.members] == [30, 9]


@pytest.mark.parametrize("layouts, match", [
    (None, "non-empty list"),
    ([], "non-empty list"),
    ("maze", "non-empty list"),
    ([MAZES[0], 3], r"layouts\[1\] is 3"),
    ([MAZES[0], {"layout": "nope"}], r"layouts\[1\]"),
])
def test_bad_families_are_refused_with_the_member_named(layouts, match):
    with pytest.raises(ValueError, match=match):
        LayoutFamilyEnv(layouts)


def test_members_with_other_spaces_are_refused():
    with pytest.raises(ValueError, match=r"layouts\[1\] has other spaces.*action_type"):
        LayoutFamilyEnv([MAZES[0], {**MAZES[1], "action_type": "continuous"}])
    with pytest.raises(ValueError, match="options"):
        LayoutFamilyEnv(MAZES).reset(seed=0, options={"layout": 5})


def test_registered_id_without_layouts_says_how():
    with pytest.raises(ValueError, match="layouts="):
        gym.make("microdreamer/Family-v0")


def test_shared_evaluation_and_planner_run_on_a_family():
    """The one evaluation function scores the planner on a family (its path efficiency
    comes from each episode's own chip), and the planner solves 2x2 mazes."""
    env = gym.make("microdreamer/Family-v0", layouts=MAZES, max_steps=120)
    r = evaluate_policy(env, PlannerPolicy(), episodes=12, seed=0)
    assert r["success_rate"] >= 0.9
    assert np.isfinite(r["path_efficiency"]) and r["path_efficiency"] >= 0.9
    assert isinstance(simulated(env), MicroRobotEnv)


def test_readme_family_snippet_runs_as_written():
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    block = next(b for b in readme.split("```python")[1:] if "Family-v0" in b)
    scope: dict = {}
    exec("import gymnasium as gym\nimport microdreamer\n" + block.split("```")[0], scope)
    info = scope["info"]
    assert info["layout_index"] == 3 and info["layout"].startswith("vascular")
    assert scope["family"].unwrapped.labels[:3] == [f"maze3x2-seed{s}" for s in (0, 1, 2)]
