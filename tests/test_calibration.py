"""The calibration statistics (benchmarks/calibration.py) and the calibrated defaults."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from microdreamer.physics import BENCH_UM_PER_PX, PhysicsConfig

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
LOGS = SHARED / "bench-logs"


def _load_calibration():
    spec = importlib.util.spec_from_file_location("calibration_bench",
                                                  ROOT / "benchmarks" / "calibration.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


cal = _load_calibration()

needs_data = pytest.mark.skipif(
    not (LOGS.is_dir() and any(LOGS.glob("*.csv"))),
    reason=f"the lab's bench logs are not here ({LOGS}); they live outside the repository")


# Two episodes: rows 0-3 and rows 4-6 (state resets at row 4).
X = [0, 3, 3, 3, 10, 10, 14]
Y = [0, 4, 4, 5, 0, 0, 0]
PIEZO = [2, 1, 1, 4, 2, 2, 1]
STATE = [0, 1, 2, 3, 0, 1, 2]


def test_episode_starts():
    assert cal.episode_starts(np.array(STATE)).tolist() == [True, False, False, False,
                                                           True, False, False]
    assert cal.episode_starts(np.array([0, 0, 1])).tolist() == [True, True, False]


def test_displacement_statistics_exact():
    start = cal.episode_starts(np.array(STATE))
    st = cal.motion_statistics(X, Y, PIEZO, start, lags=(0, 1), drift_lag=0)
    d = st["displacement"]
    # Within-episode moves: (3,4) (0,0) (0,1) | (0,0) (4,0); the 3 -> 4 jump is a reset.
    assert d["n"] == 5
    assert d["median"] == 1.0
    assert d["mean"] == pytest.approx((5 + 0 + 1 + 0 + 4) / 5)
    assert d["zero_frac"] == pytest.approx(0.4)
    assert d["p90"] == pytest.approx(np.percentile([5, 0, 1, 0, 4], 90))
    assert d["cdf"]["0"] == pytest.approx(0.4) and d["cdf"]["1"] == pytest.approx(0.6)
    np.testing.assert_allclose(st["mean_motion"], [7 / 5, 5 / 5])


def test_drift_per_pzt_and_lag_exact():
    start = cal.episode_starts(np.array(STATE))
    st = cal.motion_statistics(X, Y, PIEZO, start, lags=(0, 1), drift_lag=0)
    # Lag 0: PZT index 1 (piezo 2) commands moves 0, 4, 5; index 0 moves 1, 2.
    np.testing.assert_allclose(st["drift"][1], [7 / 3, 4 / 3])
    np.testing.assert_allclose(st["drift"][0], [0, 0.5])
    np.testing.assert_allclose(st["spread"][1], [np.std([3, 0, 4]), np.std([4, 0, 0])])
    assert st["count"].tolist() == [2, 3, 0, 0, 0, 0, 0, 0]
    assert np.isnan(st["drift"][3]).all()  # piezo 4 only before the reset
    # Lag 1: the command one row earlier, same episode only.
    np.testing.assert_allclose(st["drift_by_lag"][1][1], [2, 0])
    np.testing.assert_allclose(st["drift_by_lag"][1][0], [0, 1])
    # Projection on the ideal direction: PZT 1 is "right" (+x).
    assert st["along_by_lag"][0][1] == pytest.approx(7 / 3)


def test_positions_rounded_to_pixels():
    start = cal.episode_starts(np.array(STATE))
    jitter = np.array([0.2, -0.3, 0.1, 0.4, -0.2, 0.3, -0.4])
    a = cal.motion_statistics(X, Y, PIEZO, start)
    b = cal.motion_statistics(np.array(X) + jitter, np.array(Y) - jitter, PIEZO, start)
    assert a["displacement"] == b["displacement"]
    np.testing.assert_array_equal(a["drift"], b["drift"])


def test_relative_errors_definition():
    start = cal.episode_starts(np.array(STATE))
    st = cal.motion_statistics(X, Y, PIEZO, start, drift_lag=0)
    err = cal.relative_errors(st, st)
    assert err["displacement_median_rel_err"] == 0 and err["drift_rel_err"] == 0


@pytest.fixture(scope="module")
def bench_slice():
    log = cal.load_logs(LOGS, max_rows=3000)
    return log, cal.load_chip(LOGS)


@needs_data
def test_real_log_slice_statistics(bench_slice):
    log, _ = bench_slice
    st = cal.log_statistics(log)
    d = st["displacement"]
    assert d["n"] > 5000
    assert 0.5 <= d["median"] <= 3 and 4 <= d["p90"] <= 15 and d["p99"] > d["p90"]
    # Each PZT pushes the swarm roughly its way (positive drift along its direction).
    assert (st["along_by_lag"][cal.DRIFT_LAG] > 0).all()


@needs_data
def test_chip_scale_and_blob_radius(bench_slice):
    log, layout = bench_slice
    assert layout.um_per_px == BENCH_UM_PER_PX and layout.mask.shape == (831, 831)
    # The logged blob (median area ~130 px) is a ~15 um swarm at the bench scale.
    r_um = np.median(log.radius_px) * BENCH_UM_PER_PX
    assert 8 <= r_um <= 22
    real = cal.log_statistics(log, layout)
    assert 0.2 < real["open_frac"] < 0.8 and np.isfinite(real["drift_open"]).all()


@needs_data
def test_default_physics_reproduces_displacement(bench_slice):
    """The default PhysicsConfig replayed on a slice of the bench's commands matches the real
    per-frame displacement within 25%: p90 and the interpolated median (the plain median of
    integer-pixel moves jumps between 1, 1.41 and 2 px, too coarse for a tolerance)."""
    log, layout = bench_slice
    real = cal.log_statistics(log, layout)
    xs, ys = cal.replay(log, layout, PhysicsConfig(), seed=3)
    sim = cal.sim_statistics(log, layout, PhysicsConfig(), positions=(xs, ys))
    r, s = real["displacement"], sim["displacement"]
    assert s["median_interp"] == pytest.approx(r["median_interp"], rel=0.25)
    assert s["p90"] == pytest.approx(r["p90"], rel=0.25)
    # Same seed, same replay.
    xs2, _ = cal.replay(log, layout, PhysicsConfig(), seed=3)
    np.testing.assert_array_equal(xs, xs2)
    # Physically sensible gains: no open-channel speed above the fastest real motion (the
    # p99 per-frame displacement, ~35 px/frame x 2 um/px x 33 fps ~ 2.3 mm/s).
    fastest = r["p99"] * layout.um_per_px * PhysicsConfig().fps
    assert (cal.open_channel_speed(PhysicsConfig()) < fastest).all()
