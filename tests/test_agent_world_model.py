"""World-model check: open-loop predictions on a small deterministic task improve with training.

The task (written here; the agent never imports environments): a bright 4x4 block on a ring
of 4 positions in a 16x16 RGB image. Actions: 0 left, 1 stay, 2 right. Reward 1 when the
block is at position 0 after the move. After filtering 4 frames, the model predicts the next
8 frames and rewards from the actions alone. Stated factor: after 400 updates (batch 16 x 12,
~30 s on 2 cores) the open-loop image MSE drops at least 10x and the reward MSE at least 5x
versus the untrained model (measured: 0.287 -> 0.0027 and 0.305 -> 0.029, i.e. ~100x and ~10x).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

from microdreamer.agent import Agent, AgentConfig

torch.set_num_threads(2)
SIZE, CELLS = 16, 4


def render(pos: np.ndarray) -> np.ndarray:
    """(N,) positions -> (N, SIZE, SIZE, 3) uint8 images."""
    img = np.zeros((len(pos), SIZE, SIZE, 3), np.uint8)
    img[..., 2] = 40  # blue background
    for i, p in enumerate(pos):
        img[i, 6:10, p * 4:p * 4 + 4, 0] = 255
    return img


def rollouts(n: int, t: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Random-action episodes; action[:, k] produced obs k (zero at the first step)."""
    pos = rng.integers(0, CELLS, n)
    images, actions, rewards = [render(pos)], [np.zeros(n, np.int64)], [np.zeros(n)]
    for _ in range(t - 1):
        act = rng.integers(0, 3, n)
        pos = (pos + act - 1) % CELLS
        images.append(render(pos))
        actions.append(act)
        rewards.append((pos == 0).astype(np.float64))
    first = np.zeros((n, t), bool)
    first[:, 0] = True
    return {"image": np.stack(images, 1), "action": np.stack(actions, 1),
            "reward": np.stack(rewards, 1).astype(np.float32), "is_first": first,
            "is_terminal": np.zeros((n, t), bool)}


def openloop_errors(agent: Agent, data: dict[str, np.ndarray], context: int) -> tuple[float, float]:
    pred = agent.openloop(data, context)
    img = data["image"][:, context:].astype(np.float32) / 255.0
    img_mse = float(((pred["image"].numpy() - img) ** 2).mean())
    rew_mse = float(((pred["reward"].numpy() - data["reward"][:, context:]) ** 2).mean())
    return img_mse, rew_mse


def test_openloop_prediction_improves():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    obs_space = gym.spaces.Dict({"image": gym.spaces.Box(0, 255, (SIZE, SIZE, 3), np.uint8)})
    cfg = AgentConfig.from_preset("tiny", deter=128, hidden=64, units=64, cnn_depth=8,
                                  classes=8, stoch=8, blocks=4, lr=1e-3, warmup=0)
    agent = Agent(obs_space, gym.spaces.Discrete(3), cfg)
    test = rollouts(32, 12, np.random.default_rng(123))
    img0, rew0 = openloop_errors(agent, test, 4)
    train = rollouts(256, 12, rng)
    for _ in range(400):
        idx = rng.integers(0, 256, 16)
        agent.train({k: v[idx] for k, v in train.items()})
    img1, rew1 = openloop_errors(agent, test, 4)
    print(f"open-loop image MSE {img0:.4f} -> {img1:.4f}, reward MSE {rew0:.4f} -> {rew1:.4f}")
    assert img1 < img0 / 10, (img0, img1)
    assert rew1 < rew0 / 5, (rew0, rew1)
