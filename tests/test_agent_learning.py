"""Learning checks on tiny tasks: images with a discrete or a continuous action, and
vector observations in two units under the same settings.

The tasks (written here; the agent never imports environments) show a 16x16 RGB image of a
red block that starts in the middle of a horizontal track and a green goal marker at the
left or the right end (random per episode), or the same as two vectors (``pos`` and
``goal``, in units of ``scale``). Reaching the goal end gives +1 and ends the
episode; the time limit is 10 steps. Any fixed action sequence succeeds in at most half of
the episodes, so the stated threshold, a greedy success rate of at least 0.9 over 16
evaluation episodes (8 goals left, 8 right), requires reading the image.
"""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np
import pytest
import torch

from microdreamer.agent import Agent, AgentConfig

torch.set_num_threads(2)
SIZE = 16


class Track:
    """Vectorised track task: position in [0, 1], goal at 0 or 1, 10-step limit.

    ``scale`` None shows an image; a number shows ``pos`` and ``goal`` times ``scale``.
    """

    def __init__(self, n: int, discrete: bool, seed: int = 0,
                 scale: float | None = None) -> None:
        self.n, self.discrete, self.scale = n, discrete, scale
        self.rng = np.random.default_rng(seed)
        self.pos = np.zeros(n)
        self.goal = np.zeros(n)
        self.t = np.zeros(n, int)
        self.act_space = gym.spaces.Discrete(3) if discrete else gym.spaces.Box(
            -1.0, 1.0, (1,), np.float32)
        self.obs_space = gym.spaces.Dict(
            {"image": gym.spaces.Box(0, 255, (SIZE, SIZE, 3), np.uint8)} if scale is None
            else {k: gym.spaces.Box(0.0, scale, (1,), np.float32) for k in ("pos", "goal")})

    def obs(self) -> dict[str, np.ndarray]:
        if self.scale is not None:
            return {"pos": (self.pos[:, None] * self.scale).astype(np.float32),
                    "goal": (self.goal[:, None] * self.scale).astype(np.float32)}
        img = np.zeros((self.n, SIZE, SIZE, 3), np.uint8)
        img[..., 2] = 60
        col = np.round(self.pos * (SIZE - 4)).astype(int)
        for i, c in enumerate(col):
            img[i, 6:10, c:c + 4, 0] = 255
            g = 0 if self.goal[i] == 0 else SIZE - 2
            img[i, :, g:g + 2, 1] = 255
        return {"image": img}

    def reset(self, mask: np.ndarray, goals: np.ndarray | None = None) -> None:
        self.pos[mask] = 0.5
        self.goal[mask] = self.rng.integers(0, 2, int(mask.sum())) if goals is None else goals
        self.t[mask] = 0

    def step(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        # discrete: left / stay / right by a quarter; continuous: a quarter times the action
        move = (action - 1) * 0.25 if self.discrete else 0.25 * action[:, 0]
        self.pos = np.clip(self.pos + move, 0.0, 1.0)
        self.t += 1
        term = np.abs(self.pos - self.goal) <= 0.05
        return term.astype(np.float32), term, self.t >= 10


def run(discrete: bool, updates: int, seed: int = 0, eval_every: int = 200,
        log_every: int = 0, scale: float | None = None, **agent: object
        ) -> tuple[float, float, int]:
    """Train with 1 update per env step (4 envs) until a greedy evaluation (every
    ``eval_every`` updates) reaches 0.9 or ``updates`` are done; return that success, the
    wall time and the env steps. ``agent``: AgentConfig overrides."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    env = Track(4, discrete, seed, scale)
    cfg = AgentConfig.from_preset(
        "tiny", deter=128, hidden=64, units=64, cnn_depth=8, classes=8, stoch=8, blocks=4,
        lr=3e-4, warmup=0, mlp_layers=2, imag_horizon=10, **agent)
    agent = Agent(env.obs_space, env.act_space, cfg)
    n, tlen, bsz = env.n, 16, 16
    adim = () if discrete else (1,)
    keys = list(env.obs_space.spaces)
    streams: dict[str, list] = {k: [] for k in
                                (*keys, "action", "reward", "is_first", "is_terminal")}
    env.reset(np.ones(n, bool))
    first, done = np.ones(n, bool), np.zeros(n, bool)
    prev = np.zeros((n, *adim), np.int64 if discrete else np.float32)
    rew, term = np.zeros(n, np.float32), np.zeros(n, bool)
    state, start, step, success = agent.initial_state(n), time.time(), 0, 0.0
    while agent.step < updates and success < 0.9:
        obs = env.obs()
        for key, val in (*obs.items(), ("action", prev), ("reward", rew),
                         ("is_first", first), ("is_terminal", term)):
            streams[key].append(val.copy())
        action, state = agent.policy(obs, state, first)
        rew, term, trunc = env.step(action)
        if done.any():  # the obs just stored ended its episode: the next obs is a reset
            env.reset(done)
        prev = action.copy()
        # envs that were reset this step show their first obs next, with zero action/reward
        prev[done], rew[done], term[done] = 0, 0.0, False
        first, done = done.copy(), term | trunc
        done[first] = False
        step += n
        length = len(streams["action"])
        if length > tlen + 8:
            idx_t = rng.integers(0, length - tlen, bsz)
            idx_e = rng.integers(0, n, bsz)
            batch = {k: np.stack([np.stack(v[s:s + tlen])[:, e] for s, e in
                                  zip(idx_t, idx_e, strict=True)]) for k, v in streams.items()}
            metrics = agent.train(batch)
            if agent.step % eval_every == 0:
                success = evaluate(agent, discrete, scale)
            if log_every and agent.step % log_every == 0:
                print(f"update {agent.step} steps {step} {time.time() - start:.0f}s "
                      f"success {evaluate(agent, discrete, scale):.2f} "
                      f"ret {metrics['imag_ret']:.3f} ent {metrics['actor_ent']:.2f}", flush=True)
    return success, time.time() - start, step


def evaluate(agent: Agent, discrete: bool, scale: float | None = None,
             episodes: int = 16) -> float:
    env = Track(episodes, discrete, 99, scale)
    env.reset(np.ones(episodes, bool), np.arange(episodes) % 2)
    state, first = agent.initial_state(episodes), np.ones(episodes, bool)
    success, alive = np.zeros(episodes, bool), np.ones(episodes, bool)
    for _ in range(10):
        action, state = agent.policy(env.obs(), state, first, greedy=True)
        _, term, _ = env.step(action)
        success |= term & alive
        alive &= ~term
        first[:] = False
    return float(success.mean())


@pytest.mark.slow
def test_learns_discrete_track():
    # Measured on the dev CPU: 1.0 success at the 1,200-update evaluation (76 s), 0.0 at 400.
    success, wall, steps = run(discrete=True, updates=2000)
    print(f"discrete: success {success:.2f} after {steps} env steps, {wall:.0f}s")
    assert success >= 0.9


@pytest.mark.slow
def test_learns_continuous_track():
    # REINFORCE, as before dynamics backpropagation became the continuous default. Measured
    # on the dev CPU: 1.0 success at the 2,000-update evaluation (127 s; 292 s on a 2-core
    # AMD EPYC). With the default (backpropagation) this sparse, terminal +1 task reached
    # only 0.50 after 3,000 updates (590 s, same EPYC), while it learns Pendulum-v1 and the
    # continuous 2x2 maze that REINFORCE did not: which estimator suits which task is open
    # (issue 16).
    success, wall, steps = run(discrete=False, updates=3000, backprop_dynamics=False)
    print(f"continuous: success {success:.2f} after {steps} env steps, {wall:.0f}s")
    assert success >= 0.9


@pytest.mark.parametrize("scale", [1.0, 1000.0])
def test_learns_vector_track_in_any_unit(scale):
    # The same settings learn the task whether positions are fractions or micrometres: the
    # vector decoder's loss is measured in bins of each key's range (vector_scale="bounds").
    success, wall, steps = run(discrete=True, updates=1500, scale=scale)
    print(f"vector x{scale:g}: success {success:.2f} after {steps} env steps, {wall:.0f}s")
    assert success >= 0.9
