import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import microdreamer  # noqa: F401  (registers the ids)
from microdreamer.baselines import run_planner
from microdreamer.envs import MicroRobotEnv
from microdreamer.layouts import LayoutError
from microdreamer.registration import ENV_IDS

IDS = [f"microdreamer/{name}" for name in ENV_IDS]


@pytest.mark.parametrize("env_id", IDS)
def test_gymnasium_checker(env_id):
    env = gym.make(env_id)
    check_env(env.unwrapped, skip_render_check=True)


@pytest.mark.parametrize("env_id", IDS)
def test_sb3_checker(env_id):
    sb3 = pytest.importorskip("stable_baselines3.common.env_checker")
    sb3.check_env(gym.make(env_id).unwrapped, warn=False)


def test_from_mask_env(shared_data):
    env = gym.make("microdreamer/FromMask-v0",
                   path=str(shared_data / "chips" / "maze_2.png"))
    check_env(env.unwrapped, skip_render_check=True)


def test_from_mask_needs_path():
    with pytest.raises(ValueError, match="path="):
        gym.make("microdreamer/FromMask-v0")


@pytest.mark.parametrize("action_type", ["discrete", "levels", "continuous"])
def test_action_types(action_type):
    env = MicroRobotEnv(action_type=action_type)
    check_env(env, skip_render_check=True)
    env.reset(seed=0)
    for _ in range(5):
        env.step(env.action_space.sample())


def test_observation_matches_state():
    env = MicroRobotEnv()
    obs, _ = env.reset(seed=0)
    h, w = env.layout.shape
    np.testing.assert_allclose(obs["agent_xy"], [env.state.x / w, env.state.y / h], atol=1e-6)
    img = obs["image"]
    blue = (img[..., 2] == 255) & (img[..., 0] == 0) & (img[..., 1] == 0)
    red = (img[..., 0] == 255) & (img[..., 1] == 0) & (img[..., 2] == 0)
    assert blue.any() and red.any()
    ys, xs = np.nonzero(blue)
    view = env.view.transform.apply(np.array([env.state.x, env.state.y]))
    assert abs(xs.mean() + 0.5 - view[0]) < 1.5 and abs(ys.mean() + 0.5 - view[1]) < 1.5


def test_same_seed_same_trajectory():
    def run(seed):
        env = MicroRobotEnv(layout="racetrack")
        env.reset(seed=seed)
        out = []
        for i in range(50):
            obs, r, *_ = env.step(i % 9)
            out.append((obs["agent_xy"].tolist(), r))
        return out

    assert run(4) == run(4)
    assert run(4) != run(5)


def test_target_around_robot():
    env = MicroRobotEnv(layout="racetrack", target_mode="around", target_distance_um=(60, 120))
    for seed in range(5):
        env.reset(seed=seed)
        d_um = np.hypot(env.state.x - env.target[0], env.state.y - env.target[1]) * \
            env.layout.um_per_px
        assert 60 <= d_um <= 120


def test_progress_reward_does_not_jump_at_walls():
    # Against a wall the swarm sits where its nominal size does not fit. The geodesic
    # distance there was once replaced by the straight line: it then changed by up to 47 px
    # more than the swarm moved in a step (a progress reward of ~+-1.6 for nothing) on
    # these episodes; a few px of grid error remain.
    env = MicroRobotEnv(layout="maze", max_steps=200, target_mode="around",
                        start_mode="random")
    env.action_space.seed(0)
    rc, excess = env.reward_cfg, []
    for seed in range(4):
        env.reset(seed=seed)
        done = False
        while not done:
            before = (env.state.x, env.state.y)
            _, reward, terminated, truncated, info = env.step(env.action_space.sample())
            done = terminated or truncated
            if not (info["collided"] or terminated):
                change_px = abs(reward + rc.step_cost) * env._diag / rc.progress_gain
                excess.append(change_px - math.dist(before, (env.state.x, env.state.y)))
    assert len(excess) > 500 and max(excess) < 10.0


def test_bad_kwargs():
    with pytest.raises(ValueError, match="action_type"):
        MicroRobotEnv(action_type="joystick")
    with pytest.raises(ValueError, match="unknown physics"):
        MicroRobotEnv(physics={"warp": 1})
    with pytest.raises(ValueError, match="layout_kwargs"):
        MicroRobotEnv(layout="maze", layout_kwargs={"rooms": 3})
    with pytest.raises(ValueError, match="drive_vpp"):
        MicroRobotEnv(drive_vpp=100)
    with pytest.raises(LayoutError, match="inlet"):
        MicroRobotEnv(layout="maze", flow_speed_um_s=50)
    env = MicroRobotEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="outside Discrete"):
        env.step(42)


def test_flow_env_pushes_downstream():
    env = MicroRobotEnv(layout="channel", flow_speed_um_s=100.0, reward={"flow": True})
    env.reset(seed=0, options={"start": (40, env.layout.shape[0] / 2)})
    x0 = env.state.x
    for _ in range(20):
        env.step(0)  # all PZTs off
    assert env.state.x > x0 + 20


@pytest.mark.parametrize("env_id", [i for i in IDS if "Flow" not in i])
def test_planner_solves_every_layout(env_id):
    """The geodesic planner reaches the target in >= 95% of episodes: solvable physics."""
    env = gym.make(env_id).unwrapped
    result = run_planner(env, episodes=40, seed=100)
    assert result["success_rate"] >= 0.95, result


def test_render_draws_the_path():
    env = MicroRobotEnv(layout="channel")
    env.reset(seed=0, options={"start": (40, env.layout.shape[0] / 2)})
    first = env.render()
    assert first.shape == (256, 256, 3) and first.dtype == np.uint8
    for _ in range(15):
        env.step(2)  # push right along the channel
    frame = env.render()
    green = (frame[..., 1] > 100) & (frame[..., 0] < 60) & (frame[..., 2] < 60)
    assert green.sum() >= 10  # the trail from the start to the robot
    obs_view = np.repeat(np.repeat(env._obs()["image"], 4, 0), 4, 1)
    assert not np.array_equal(frame, obs_view)
