"""The one-hot gather of the heads' first layers (agent/onehot.py) against dense maths."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from microdreamer.agent import Agent, AgentConfig, nets, world_model
from microdreamer.agent.onehot import OneHot, onehot_linear, pays

torch.set_num_threads(2)
LATENTS, CLASSES, DETER = 5, 4, 3


def _features(rows: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    idx = torch.randint(0, CLASSES, (rows, LATENTS), generator=g)
    hot = F.one_hot(idx, CLASSES).float().flatten(1)
    return torch.cat([torch.randn(rows, DETER, generator=g), hot], 1), idx


def test_onehot_positions_rows_tail_and_transpose():
    feat, idx = _features(12)
    hot = OneHot.of(feat.view(3, 4, -1), LATENTS, CLASSES)
    assert hot.start == DETER and hot.width == LATENTS * CLASSES
    assert torch.equal(hot.index, idx + torch.arange(LATENTS) * CLASSES)
    # straight-through samples are one-hot up to rounding (1 +- ulp): still read exactly
    nudged = feat.clone()
    nudged[:, DETER:] *= 1 + 1e-7
    assert torch.equal(OneHot.of(nudged, LATENTS, CLASSES).index, hot.index)
    assert torch.equal(hot.rows((3, 4), slice(None, -1)).index,
                       hot.index.view(3, 4, -1)[:, :-1].reshape(-1, LATENTS))
    assert hot.tail().start == 0 and hot.tail().index is hot.index
    rows, offsets = hot.transposed()
    dense = feat[:, DETER:]
    bounds = offsets.tolist() + [rows.numel()]
    for col in range(hot.width):
        want = torch.nonzero(dense[:, col]).flatten()
        assert torch.equal(rows[bounds[col]:bounds[col + 1]], want), col


@pytest.mark.parametrize("bias", [True, False])
def test_onehot_linear_equals_dense_linear_and_its_weight_gradient(bias):
    feat, _ = _features(64, seed=1)
    x = feat.view(8, 8, -1)
    hot = OneHot.of(x, LATENTS, CLASSES)
    w = torch.randn(7, feat.shape[1], requires_grad=True)
    b = torch.randn(7, requires_grad=True) if bias else None
    g = torch.randn(8, 8, 7)
    want = F.linear(x, w, b)
    gw_want, *gb_want = torch.autograd.grad(want, [w] + ([b] if bias else []), g)
    got = onehot_linear(x, w, b, hot)
    assert got.shape == want.shape
    torch.testing.assert_close(got, want)
    gw, *gb = torch.autograd.grad(got, [w] + ([b] if bias else []), g)
    torch.testing.assert_close(gw, gw_want)
    if bias:
        torch.testing.assert_close(gb[0], gb_want[0])
    with pytest.raises(ValueError, match="no gradient to its input"):
        onehot_linear(x.clone().requires_grad_(), w, b, hot)
    with torch.no_grad():  # the traced (no autograd function) form, and a pure one-hot
        torch.testing.assert_close(onehot_linear(x, w, b, hot), want)
        tail = x[..., DETER:]
        torch.testing.assert_close(onehot_linear(tail, w[:, DETER:], b, hot.tail()),
                                   F.linear(tail, w[:, DETER:], b))


def test_gather_pays_only_for_float32_cpu_features_without_gradient():
    x = torch.zeros(2, 3)
    assert pays(x)
    assert not pays(x.requires_grad_())
    assert not pays(torch.zeros(2, 3, dtype=torch.float64))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert not pays(torch.zeros(2, 3))
    # and only for one-hots sparse enough (MIN_CLASSES): with few classes the GEMM is faster
    obs = gym.spaces.Dict({"image": gym.spaces.Box(0, 255, (16, 16, 3), np.uint8)})
    for classes, used in ((4, False), (16, True)):
        cfg = AgentConfig.from_preset("tiny", deter=16, hidden=8, units=8, cnn_depth=2,
                                      classes=classes, stoch=2, blocks=2)
        wm = Agent(obs, gym.spaces.Discrete(2), cfg).wm
        feat = torch.cat([torch.randn(3, 16), F.one_hot(torch.zeros(3, 2).long(),
                                                         classes).float().flatten(1)], 1)
        assert (wm.onehot(feat) is not None) == used, classes


def test_an_update_with_the_gather_equals_the_dense_update(monkeypatch):
    assert world_model.MIN_CLASSES <= 16
    obs = gym.spaces.Dict({"image": gym.spaces.Box(0, 255, (16, 16, 3), np.uint8)})
    cfg = AgentConfig.from_preset("tiny", deter=64, hidden=32, units=32, cnn_depth=4,
                                  classes=16, stoch=4, blocks=2, warmup=0)
    rng = np.random.default_rng(0)
    b, t = 3, 6
    batch = {"image": rng.integers(0, 256, (b, t, 16, 16, 3), dtype=np.uint8),
             "action": rng.integers(0, 3, (b, t)),
             "reward": rng.normal(size=(b, t)).astype(np.float32),
             "is_first": np.zeros((b, t), bool), "is_terminal": np.zeros((b, t), bool)}
    batch["is_first"][:, 0] = True
    torch.manual_seed(0)
    agents = [Agent(obs, gym.spaces.Discrete(3), cfg) for _ in range(2)]
    agents[1].load_state_dict(agents[0].state_dict())
    calls = []
    real = nets.onehot_linear
    monkeypatch.setattr(nets, "onehot_linear", lambda *a: calls.append(1) or real(*a))
    torch.manual_seed(1)
    gathered = agents[0].train(batch)
    assert len(calls) >= 6  # rollout (actor, in_stoch), actor, critic, heads, replay value
    monkeypatch.setattr(world_model, "onehot_pays", lambda x: False)
    torch.manual_seed(1)
    dense = agents[1].train(batch)
    for key in ("loss/policy", "loss/value", "loss/repval", "imag_ret", "loss/total"):
        assert gathered[key] == pytest.approx(dense[key], rel=1e-5, abs=1e-6), key
    for p, q in zip(agents[0].critic.parameters(), agents[1].critic.parameters(), strict=True):
        torch.testing.assert_close(p, q)
