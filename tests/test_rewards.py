import pytest

from microdreamer.rewards import (
    RewardConfig,
    flow_reward,
    inverse_reward,
    linear_reward,
    navigation_reward,
    printed_reward,
    progress_reward,
)


def test_printed_form_literal():
    assert printed_reward(0.4, True, False) == 10.0
    assert printed_reward(0.4, False, True) == -2.0
    # -gamma / (d + eps) = -0.1 / 0.5
    assert printed_reward(0.4, False, False) == pytest.approx(-0.2)
    # As printed it punishes approaching: closer is worse.
    assert printed_reward(0.1, False, False) < printed_reward(0.9, False, False)


def test_inverse_form_lab_config():
    # 0.001 / (0.4 + 0.1) - 0.01 = -0.008
    assert inverse_reward(0.4, False, False) == pytest.approx(-0.008)
    assert inverse_reward(0.1, False, False) > inverse_reward(0.9, False, False)
    assert inverse_reward(0.4, True, False) == 10.0


def test_linear_form():
    assert linear_reward(0.4, False, False) == pytest.approx(-0.04)
    assert linear_reward(0.4, False, True) == -2.0


def test_progress_form():
    # 10 * (0.5 - 0.4) - 0.01 = 0.99
    assert progress_reward(0.4, 0.5, False, False) == pytest.approx(0.99)
    assert progress_reward(0.5, 0.4, False, False) == pytest.approx(-1.01)
    assert progress_reward(0.5, 0.4, True, False) == 10.0


def test_reached_beats_collision():
    for form in ("printed", "inverse", "linear", "progress"):
        cfg = RewardConfig(form=form)
        assert navigation_reward(cfg, 0.1, 0.2, True, True) == 10.0


def test_flow_reward_cases():
    assert flow_reward(0.3, True, True, False, mu=0.05) == -0.05
    # Sliding along the wall (not pushing into it) is not penalised.
    assert flow_reward(0.3, True, False, False, lam=0.02, flow_gain=0.001, eps=0.1) == \
        pytest.approx(0.001 / 0.4 - 0.02)
    assert flow_reward(0.3, False, False, True, kappa=0.05) == -0.05
    assert flow_reward(0.3, False, False, False, lam=0.02, flow_gain=1.0, eps=0.1) == \
        pytest.approx(1 / 0.4 - 0.02)


def test_bad_config():
    with pytest.raises(ValueError, match="form"):
        RewardConfig(form="nope")
    with pytest.raises(ValueError, match="distance"):
        RewardConfig(distance="manhattan")
    with pytest.raises(ValueError, match="eps"):
        RewardConfig(eps=0)
