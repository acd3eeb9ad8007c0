"""Vector observations: scaling by the space's bounds and the two-hot vector decoder."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from microdreamer.agent import AgentConfig
from microdreamer.agent.world_model import MultiDecoder, VectorScale

SMALL = dict(deter=64, hidden=32, units=32, classes=4, stoch=4, blocks=4, cnn_depth=4)


def box(low: float, high: float, n: int = 2) -> gym.spaces.Box:
    return gym.spaces.Box(low, high, (n,), np.float32)


def test_bounded_dimensions_map_to_unit_range_and_back():
    scale = VectorScale([box(0.0, 1.0), box(-np.inf, np.inf, 1), box(0.0, 640.0)], "bounds")
    raw = torch.tensor([[0.0, 1.0, -50.0, 0.0, 640.0], [0.25, 0.5, 3.0, 160.0, 320.0]])
    unit = scale(raw)
    assert torch.allclose(unit[0], torch.tensor([-1.0, 1.0, -float(np.log1p(50.0)), -1.0, 1.0]))
    assert torch.allclose(unit[1, [0, 3]], torch.tensor([-0.5, -0.5]))
    assert torch.allclose(scale.inverse(unit), raw, rtol=1e-5, atol=1e-4)
    assert torch.allclose(scale.from_bins(scale.to_bins(raw)), raw, rtol=1e-5, atol=1e-4)
    # the unbounded dimension's symlog range is shrunk into the bins' [-1, 1]
    assert abs(float(scale.to_bins(raw)[0, 2]) - (-np.log1p(50.0) / 20.0)) < 1e-6


def test_huge_bounds_count_as_unbounded_and_symlog_mode_ignores_bounds():
    huge = gym.spaces.Box(-3.4e38, 3.4e38, (1,), np.float32)
    assert not bool(VectorScale([huge], "bounds").bounded[0])
    scale = VectorScale([box(0.0, 640.0)], "symlog")
    raw = torch.tensor([[10.0, 100.0]])
    assert torch.allclose(scale(raw), torch.log1p(raw))


def decoder_loss(space_high: float, mode: str, values: torch.Tensor,
                 state: dict | None) -> tuple[float, dict]:
    torch.manual_seed(0)
    obs_space = gym.spaces.Dict({"xy": box(0.0, space_high)})
    cfg = AgentConfig.from_preset("tiny", **SMALL, vector_scale=mode)
    dec = MultiDecoder(obs_space, 64, cfg)
    if state is not None:
        dec.load_state_dict(state)
    feat = torch.linspace(-1, 1, 64 * 8).view(8, 64)
    with torch.no_grad():
        loss = dec.loss(feat, {"xy": values * space_high})
    return float(loss.mean()), dec.state_dict()


def test_two_hot_decoder_loss_does_not_depend_on_the_units():
    values = torch.rand(8, 2, generator=torch.Generator().manual_seed(1))
    unit_loss, state = decoder_loss(1.0, "bounds", values, None)
    pixel_loss, _ = decoder_loss(640.0, "bounds", values, state)
    assert pixel_loss == pytest.approx(unit_loss, rel=1e-5)
    # the reference's symlog MSE is not: the same positions in pixels cost far more
    unit_mse, state = decoder_loss(1.0, "symlog", values, None)
    pixel_mse, _ = decoder_loss(640.0, "symlog", values, state)
    assert pixel_mse > 10 * unit_mse


@pytest.mark.parametrize("high", [1.0, 640.0])
def test_two_hot_decoder_learns_positions_to_a_fraction_of_their_range(high):
    # A decoder fed a fixed random projection of the position learns to read it back to
    # within 2.5% of the range, in either unit, with the same settings.
    torch.manual_seed(0)
    obs_space = gym.spaces.Dict({"xy": box(0.0, high)})
    cfg = AgentConfig.from_preset("tiny", **SMALL)
    dec = MultiDecoder(obs_space, 64, cfg)
    proj = torch.randn(2, 64)
    opt = torch.optim.Adam(dec.parameters(), 1e-3)
    for _ in range(1000):
        xy = torch.rand(256, 2)
        loss = dec.loss(torch.tanh(xy @ proj), {"xy": xy * high}).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    xy = torch.rand(512, 2)
    with torch.no_grad():
        pred = dec.predict(torch.tanh(xy @ proj))["xy"]
    assert float((pred / high - xy).abs().mean()) < 0.025


def test_unknown_vector_scale_is_refused():
    with pytest.raises(ValueError, match="vector_scale"):
        AgentConfig(vector_scale="minmax")


def test_runs_saved_before_vector_scale_load_with_the_loss_they_were_trained_with():
    saved = AgentConfig().to_dict()
    del saved["vector_scale"]
    assert AgentConfig.from_saved(saved).vector_scale == "symlog"
    assert AgentConfig.from_saved(AgentConfig().to_dict()).vector_scale == "bounds"
