"""The calibration (microdreamer.calibration): statistics, log reader, session factors,
randomisation coverage, and the calibrated defaults."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from microdreamer import calibration as cal
from microdreamer.layouts import from_mask
from microdreamer.physics import BENCH_UM_PER_PX, PhysicsConfig, Randomization

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
LOGS = SHARED / "bench-logs"
SESSIONS = (SHARED / "bench-logs", SHARED / "bench-logs-validation")
CHIP = SHARED / "chips" / "default_segmentation_vascular_large.png"

needs_data = pytest.mark.skipif(
    not (LOGS.is_dir() and any(LOGS.glob("*.csv")) and CHIP.is_file()),
    reason=f"the lab's bench logs are not here ({LOGS}); they live outside the repository")
needs_sessions = pytest.mark.skipif(
    not all(p.is_dir() and any(p.glob("*.csv")) for p in SESSIONS) or not CHIP.is_file(),
    reason=f"the lab's three bench sessions are not here ({SHARED}); they live outside the "
           "repository")


# Two episodes: rows 0-3 and rows 4-6 (state resets at row 4).
X = [0, 3, 3, 3, 10, 10, 14]
Y = [0, 4, 4, 5, 0, 0, 0]
PIEZO = [2, 1, 1, 4, 2, 2, 1]
STATE = [0, 1, 2, 3, 0, 1, 2]
HEADER = ("elapsed_steps,state,agent_location_x,agent_location_y,piezo,vpp,frequency,"
          "blue_area\n")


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


def test_zero_motion_log_has_defined_errors():
    """A swarm that never moves (median 0 px): errors are finite, in units of a pixel."""
    n = 200
    piezo = np.tile(np.arange(1, 9), n // 8)
    start = np.zeros(n, bool)
    start[::50] = True
    still = cal.motion_statistics(np.full(n, 5), np.full(n, 7), piezo, start)
    assert still["displacement"]["median"] == 0 and still["displacement"]["p90"] == 0
    assert still["displacement"]["median_interp"] == 0
    err = cal.relative_errors(still, still)
    assert all(np.isfinite(v) for v in err.values() if isinstance(v, float))
    assert err["displacement_median_rel_err"] == 0 and err["drift_rel_err"] == 0
    moving = cal.motion_statistics(np.arange(n) * 2, np.full(n, 7), piezo, start)
    err = cal.relative_errors(moving, still)  # sim moves 2 px/frame, real 0
    assert err["displacement_median_rel_err"] == pytest.approx(2 / cal.DISPLACEMENT_FLOOR_PX)
    assert np.isfinite(err["drift_rel_err"]) and np.isfinite(err["lag_profile_rel_err"])
    # Nothing to compare at all (single-frame episodes): a clear error, not a traceback.
    none = cal.motion_statistics([1, 2], [1, 2], [1, 1], [True, True])
    with pytest.raises(cal.CalibrationError, match="no within-episode moves"):
        cal.relative_errors(none, still)


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_log_reader_errors(tmp_path):
    with pytest.raises(cal.CalibrationError, match="does not exist"):
        cal.read_log(tmp_path / "nope.csv")
    with pytest.raises(cal.CalibrationError, match="is empty"):
        cal.read_log(_write(tmp_path / "empty.csv", ""))
    with pytest.raises(cal.CalibrationError, match="no frames"):
        cal.read_log(_write(tmp_path / "header.csv", HEADER))
    with pytest.raises(cal.CalibrationError, match=r"\['piezo', 'vpp'\]"):
        cal.read_log(_write(tmp_path / "cols.csv", "state,agent_location_x,agent_location_y,"
                            "frequency\n0,1,2,2e6\n"))
    with pytest.raises(cal.CalibrationError, match="non-numeric value 'abc' on data row 2"):
        cal.read_log(_write(tmp_path / "text.csv", HEADER + "1,0,5,5,1,10,2e6,100\n"
                            "2,1,abc,5,1,10,2e6,100\n"))
    with pytest.raises(cal.CalibrationError, match="piezo must be 0"):
        cal.read_log(_write(tmp_path / "pzt.csv", HEADER + "1,0,5,5,9,10,2e6,100\n"))
    (tmp_path / "sub").mkdir()
    with pytest.raises(cal.CalibrationError, match="no \\*.csv"):
        cal.session_files([tmp_path / "sub"])
    log = cal.read_log(_write(tmp_path / "ok.csv", HEADER + "1,0,5,5,1,10,2e6,100\n"
                              "2,1,6,5,2,10,2e6,100\n3,0,7,5,0,10,2e6,100\n"))
    assert len(log) == 3 and log.start.tolist() == [True, False, True]
    assert log.radius_px[0] == pytest.approx(np.sqrt(100 / np.pi))


def test_log_of_another_chip_is_a_clear_error(tmp_path):
    layout = from_mask(np.ones((60, 60), bool), um_per_px=2.0, max_side_px=None)
    log = cal.read_log(_write(tmp_path / "big.csv", HEADER + "1,0,500,400,1,10,2e6,100\n"
                              "2,1,501,400,1,10,2e6,100\n"))
    with pytest.raises(cal.CalibrationError, match="another chip"):
        cal.check_log_on_chip(log, layout)
    walls = np.zeros((60, 60), bool)
    walls[:, :10] = True
    layout = from_mask(walls, um_per_px=2.0, max_side_px=None, robot_radius_um=2.0)
    log = cal.read_log(_write(tmp_path / "wall.csv", HEADER + "".join(
        f"{i},{i},40,{i + 5},1,10,2e6,100\n" for i in range(10))))
    with pytest.raises(cal.CalibrationError, match="lie on walls"):
        cal.check_log_on_chip(log, layout)


def test_factors_compose_and_randomization_draws_them():
    cfg = PhysicsConfig()
    pzt = np.linspace(0.8, 1.25, 8)
    a = Randomization.apply_factors(cfg, drive=0.7, pzt=pzt, noise=1.3, burst=0.8)
    v0 = np.asarray(cfg.gain_um_s) + np.asarray(cfg.bias_um_s)
    v1 = np.asarray(a.gain_um_s) + np.asarray(a.bias_um_s)
    np.testing.assert_allclose(v1, 0.7 * pzt[:, None] * v0)
    np.testing.assert_allclose(a.bias_um_s, 0.7 * np.asarray(cfg.bias_um_s))
    assert a.noise_um == pytest.approx(1.3 * cfg.noise_um)
    assert a.burst_shape == pytest.approx(0.8 * cfg.burst_shape)
    b = Randomization.apply_factors(Randomization.apply_factors(cfg, drive=0.5), drive=1.4)
    np.testing.assert_allclose(b.gain_um_s, Randomization.apply_factors(cfg, drive=0.7).gain_um_s)
    # Session-factor randomisation alone stays inside its ranges.
    rnd = Randomization(drive=(0.5, 0.8), noise_scale=(1.1, 1.2))
    rng = np.random.default_rng(0)
    for _ in range(20):
        s = rnd.sample(cfg, rng)
        ratio = np.linalg.norm(s.bias_um_s) / np.linalg.norm(cfg.bias_um_s)
        assert 0.5 <= ratio <= 0.8 and 1.1 <= s.noise_um / cfg.noise_um <= 1.2
    with pytest.raises(ValueError, match="randomize.drive"):
        Randomization(drive=(1.2, 0.5))


def _sweep_log(layout, cfg: PhysicsConfig, n: int, seed: int) -> cal.BenchLog:
    """A simulated sweep log: PZTs in turn (held 6 frames), 10-12 Vpp, 2.4-2.8 MHz,
    episodes of 250 frames from spread-out starts, positions as the replay moves them."""
    rng = np.random.default_rng(seed)
    piezo = np.repeat(rng.integers(1, 9, size=n // 6 + 1), 6)[:n]
    vpp = np.repeat(rng.uniform(10, 12, size=n // 6 + 1), 6)[:n]
    freq = np.repeat(rng.uniform(2.4e6, 2.8e6, size=n // 6 + 1), 6)[:n]
    start = np.zeros(n, bool)
    start[::250] = True
    h, w = layout.mask.shape
    x = np.full(n, w // 2)
    y = np.full(n, h // 2)
    idx = np.flatnonzero(start)
    x[idx] = rng.integers(w // 3, 2 * w // 3, size=len(idx))
    y[idx] = rng.integers(h // 3, 2 * h // 3, size=len(idx))
    log = cal.BenchLog(x, y, piezo, vpp, freq, start)
    xs, ys = cal.replay(log, layout, cfg, seed=seed + 7)
    return cal.BenchLog(np.rint(xs).astype(np.int64), np.rint(ys).astype(np.int64), piezo, vpp,
                        freq, start, files=("simulated.csv",))


@pytest.fixture(scope="module")
def chamber():
    mask = np.zeros((240, 240), bool)
    mask[8:-8, 8:-8] = True
    return from_mask(mask, um_per_px=BENCH_UM_PER_PX, max_side_px=None)


def test_session_fit_recovers_known_factors(chamber):
    """Generate a log with known session factors, fit them back: the fit must find the
    slower drive and the larger noise, not stay at 1."""
    base = PhysicsConfig()
    truth = cal.SessionFactors(drive=0.55, noise=1.6)
    log = _sweep_log(chamber, truth.apply(base), 6000, seed=1)
    steps = []
    f = cal.fit_session(log, chamber, base, ("drive", "noise"), seed=3, repeats=1,
                        on_step=steps.append)
    assert f.drive == pytest.approx(truth.drive, rel=0.15)
    # The progress bar's total is the number of simulations the fit really runs.
    assert len(steps) == cal.fit_steps(("drive", "noise")) == 11
    assert f.noise == pytest.approx(truth.noise, rel=0.3)


def test_shared_fit_and_heldout_progress_counts(chamber):
    """The calibration benchmark's bars: fit_shared and heldout_check report every session
    fit's simulations, as many as shared_fit_steps / heldout_steps say."""
    base = PhysicsConfig()
    logs = [_sweep_log(chamber, cal.SessionFactors(drive=d).apply(base), 1200, seed=i)
            for i, d in enumerate((0.7, 1.0, 1.3))]
    factors = ("drive", "noise")
    steps = []
    cal.fit_shared(logs[:2], chamber, base, factors, rounds=1, quick=True,
                   on_step=steps.append)
    assert len(steps) == cal.shared_fit_steps(2, factors, rounds=1, quick=True) > 0
    steps.clear()
    h = cal.heldout_check(logs, chamber, 0, base, factors, quick=True, head_factors=("drive",),
                          on_step=steps.append, drive_laws=((2.0, 1.0), (0.5, 0.0)))
    assert len(steps) == cal.heldout_steps(3, factors, ("drive",), quick=True)
    # The law is chosen among the candidates on the training sessions, and the held-out
    # rest's own sampling noise is reported beside its errors.
    assert (h["drive_law"]["vpp_exponent"], h["drive_law"]["size_exponent"]) in (
        (2.0, 1.0), (0.5, 0.0))
    assert 0 < h["sampling_floor"]["drift_rel_err"] < 1


@pytest.fixture(scope="module")
def bench_slice():
    logs = cal.load_sessions([LOGS], max_rows=3000)
    return cal.concat(logs), cal.load_chip(CHIP)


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
    cal.check_log_on_chip(log, layout)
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


def _outside(f: cal.SessionFactors, rnd: Randomization) -> list[str]:
    out = []
    for name, value in (("drive", f.drive), ("resonance_scale", f.resonance),
                        ("noise_scale", f.noise), ("burst", f.burst)):
        lo, hi = getattr(rnd, name)
        if not lo <= value <= hi:
            out.append(f"{name} {value:.3f} outside ({lo}, {hi})")
    lo, hi = rnd.pzt
    out += [f"pzt {v:.3f} outside ({lo}, {hi})" for v in f.pzt if not lo <= v <= hi]
    return out


@needs_sessions
def test_session_factors_inside_default_randomization():
    """Coverage, fast: each whole session's drive efficiency and resonance (the factors that
    differ most between the lab's sessions), fitted on the default physics with the coarse
    grid, lie inside the default randomisation ranges."""
    layout = cal.load_chip(CHIP)
    rnd = Randomization.default()
    for log in cal.load_sessions(SESSIONS):
        steps = []
        f = cal.fit_session(log, layout, PhysicsConfig(), cal.SHORT_LOG_FACTORS, repeats=1,
                            quick=True, on_step=steps.append)
        assert f.resonance != 1.0 or f.drive != 1.0, "nothing was fitted"
        assert len(steps) == cal.fit_steps(cal.SHORT_LOG_FACTORS, quick=True)
        assert not _outside(f, rnd), (log.name, f.as_dict())


@pytest.mark.slow
@needs_sessions
def test_session_factors_inside_default_randomization_full_logs():
    """Coverage on every whole session with all default factors (per-PZT included), as
    fitted by the benchmark."""
    layout = cal.load_chip(CHIP)
    rnd = Randomization.default()
    for log in cal.load_sessions(SESSIONS):
        f = cal.fit_session(log, layout, PhysicsConfig(), cal.DEFAULT_FACTORS)
        assert not _outside(f, rnd), (log.name, f.as_dict())


def _two_voltage_log(layout, cfg: PhysicsConfig, n: int, seed: int) -> cal.BenchLog:
    """A simulated sweep at 14 Vpp for its first 30% and at 10 Vpp after (as the lab's runs
    change the voltage along the run), with a logged blob radius, positions as ``cfg``
    moves them."""
    log = _sweep_log(layout, cfg, n, seed)
    log.vpp = np.where(np.arange(n) < 0.3 * n, 14.0, 10.0)
    log.radius_px = np.full(n, 7.0)
    xs, ys = cal.replay(log, layout, cfg, seed=seed + 7)
    log.x, log.y = np.rint(xs).astype(np.int64), np.rint(ys).astype(np.int64)
    return log


def test_drive_cells_count_frames_by_voltage_and_radius():
    """along_by_drive: the drift along the commanded PZT, by the Vpp band and blob radius
    band of the command's row (the drive-law fit's statistics)."""
    x = np.array([0, 1, 2, 2, 2, 4])
    y = np.zeros(6, int)
    piezo = np.full(6, 2)  # right (+x)
    vpp = np.array([10, 10, 14, 14, 14, 14.0])
    radius = np.array([5, 5, 9, 9, 11, 11.0])
    st = cal.motion_statistics(x, y, piezo, np.r_[True, np.zeros(5, bool)], drift_lag=0,
                               vpp=vpp, radius_px=radius)
    nr = len(cal.RADIUS_BANDS_PX) - 1
    cell = lambda v, r: (np.digitize(v, cal.VPP_BANDS[1:-1]) * nr  # noqa: E731
                         + np.digitize(r, cal.RADIUS_BANDS_PX[1:-1]))
    counts = st["count_by_drive"]
    assert counts.sum() == 5 and counts[cell(10, 5)] == 2 and counts[cell(14, 9)] == 2
    assert st["along_by_drive"][cell(10, 5)] == 1.0
    assert st["along_by_drive"][cell(14, 9)] == 0.0
    assert st["along_by_drive"][cell(14, 11)] == 2.0


@pytest.mark.parametrize("truth", [(2.0, 1.0), (0.5, 0.0)])
def test_drive_law_fit_finds_the_law_that_made_the_log(chamber, truth):
    """A log made with a known drive law (push ~ Vpp^p, 14 V first, 10 V after):
    fit_drive_law picks that law, not the other one."""
    base = PhysicsConfig()
    made = base.with_updates(vpp_exponent=truth[0], size_exponent=truth[1])
    log = _two_voltage_log(chamber, made, 10000, seed=4)
    record = []
    cfg = cal.fit_drive_law([log], chamber, base, ((2.0, 1.0), (0.5, 0.0)), seed=2,
                            record=record)
    assert (cfg.vpp_exponent, cfg.size_exponent) == truth, record
    assert len(record) == 2


def test_sampling_floor_shrinks_with_more_data(chamber):
    """The episode-bootstrap floor of a log's statistics is positive and smaller for a
    longer log of the same bench."""
    cfg = PhysicsConfig()
    short = _sweep_log(chamber, cfg, 1500, seed=5)
    long = _sweep_log(chamber, cfg, 9000, seed=5)
    a = cal.sampling_floor(short, chamber, resamples=10)
    b = cal.sampling_floor(long, chamber, resamples=10)
    assert a["resamples"] == 10
    assert 0 < b["drift_rel_err"] < a["drift_rel_err"]


def test_heldout_folds_start_from_physics_that_saw_no_log(chamber, monkeypatch):
    """The defaults are fitted on every lab session, the held-out one too: a fold starts
    from uninformed_physics, which shares none of their fitted numbers."""
    start = cal.uninformed_physics()
    fitted = PhysicsConfig()
    from microdreamer.physics import BENCH_DIRECTIONS

    assert np.allclose(np.asarray(start.gain_um_s), BENCH_DIRECTIONS * 200.0)
    assert start.bias_um_s == (0.0, 0.0) and start.gain_um_s != fitted.gain_um_s
    for name in ("noise_um", "noise_dof", "bubble_radius_um"):
        assert getattr(start, name) != getattr(fitted, name), name
    assert np.asarray(cal.uninformed_physics(4).gain_um_s).shape == (4, 2)

    seen = []

    def spy(train, layout, base, *args, **kwargs):
        seen.append(base)
        raise RuntimeError("stop after the start is known")

    monkeypatch.setattr(cal, "fit_shared", spy)
    logs = [_sweep_log(chamber, fitted, 300, seed=i) for i in range(2)]
    with pytest.raises(RuntimeError, match="start is known"):
        cal.heldout_check(logs, chamber, 0, quick=True)
    assert seen == [start]
