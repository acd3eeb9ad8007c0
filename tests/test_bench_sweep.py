"""``microdreamer bench sweep`` on the twin: a log that ``calibrate`` takes, outputs off.

One short sweep (0.1 min = 198 frames, 20-step episodes, the twin camera at 1.5 frame px
per mask px to keep it fast) is shared by the checks of its log; bad input is refused
before anything is opened; a fault mid-sweep leaves the outputs off and keeps the rows.
"""

import csv
import types

import numpy as np
import pytest

from microdreamer import calibration, layouts
from microdreamer.bench import session as session_mod
from microdreamer.bench.cli import CONFIGS
from microdreamer.bench.config import load_bench_config
from microdreamer.bench.env import BenchEnv
from microdreamer.bench.session import BenchError
from microdreamer.bench.sweep import (
    LOG_COLUMNS,
    SWEEP_OVERRIDES,
    FrameRecorder,
    SweepPolicy,
    frequency_levels,
    record_sweep,
)
from microdreamer.cli import main

TWIN = CONFIGS / "twin_maze.yaml"
FAST = ["env.max_steps=20", "twin.px_per_mask_px=1.5"]


pytestmark = pytest.mark.usefixtures("no_bench_session_left")


def _outputs_off(world) -> bool:
    return (not (world.drive()[:, 1] > 0).any() and world.relay == 0
            and not any(c["on"] for c in world.channels.values()))


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    """``bench sweep --twin`` once: (rc, csv, chip, stdout, the twin worlds it opened)."""
    tmp = tmp_path_factory.mktemp("sweep")
    worlds = []
    make_world = session_mod._make_world

    def recording(cfg):
        worlds.append(make_world(cfg))
        return worlds[-1]

    out, chip = tmp / "sweep.csv", tmp / "chip.png"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(session_mod, "_make_world", recording)
        cap = _Capture()
        with cap:
            rc = main(["bench", "sweep", "--config", "twin_maze", "--twin", "--minutes", "0.1",
                       "-o", str(out), "--chip-out", str(chip), "--seed", "3",
                       "--set", *FAST])
    leaked = list(session_mod._SESSIONS)
    return types.SimpleNamespace(rc=rc, csv=out, chip=chip, out=cap.text, worlds=worlds,
                                 leaked=leaked, tmp=tmp)


class _Capture:
    """stdout of a block (capsys is function-scoped; the sweep fixture is per module)."""

    def __enter__(self):
        import contextlib
        import io

        self._buf = io.StringIO()
        self._cm = contextlib.redirect_stdout(self._buf)
        self._cm.__enter__()
        return self

    def __exit__(self, *exc):
        self._cm.__exit__(*exc)
        self.text = self._buf.getvalue()


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.reader(fh))


# ---------------------------------------------------------------------- the log
def test_sweep_writes_the_lab_format_that_calibrate_reads(sweep):
    assert sweep.rc == 0 and not sweep.leaked
    rows = _rows(sweep.csv)
    assert tuple(rows[0]) == LOG_COLUMNS
    assert len(rows) - 1 == round(0.1 * 60 * 33)              # minutes at the camera fps
    assert all(len(r) == len(LOG_COLUMNS) for r in rows)
    log = calibration.read_log(sweep.csv)
    chip = calibration.load_chip(sweep.chip)
    calibration.check_log_on_chip(log, chip)                  # the chip the log is on
    np.testing.assert_array_equal(chip.mask, layouts.maze(cells=2).mask)
    assert log.radius_px is not None and (log.radius_px > 1).all()   # blue_area, mask px
    assert not list(sweep.tmp.glob(".*.tmp"))                 # no temporary file left
    assert f"wrote {sweep.csv} (198 frames" in sweep.out
    assert f"next: microdreamer calibrate {sweep.csv} --chip {sweep.chip} -o physics.yaml" \
        in sweep.out


def test_sweep_covers_every_pzt_and_the_frequency_range(sweep):
    log = calibration.read_log(sweep.csv)
    assert set(log.piezo.tolist()) == set(range(1, 9))
    freqs = sorted(set(log.freq.tolist()))
    assert freqs == frequency_levels((2.1e6, 2.9e6)) == [2.1e6, 2.367e6, 2.633e6, 2.9e6]
    # Every calibration frequency band gets frames.
    bands = np.digitize(log.freq, calibration.FREQ_BANDS_HZ[1:-1])
    assert set(bands.tolist()) == {0, 1, 2, 3}
    assert set(log.vpp.tolist()) == {6.0}                    # twin_maze's env.drive_vpp
    # One command per env step (4 frames): the drive changes only where the step does.
    step = np.array([int(r[0]) for r in _rows(sweep.csv)[1:]])
    new_step = np.r_[True, step[1:] != step[:-1]]
    assert np.bincount(np.cumsum(new_step))[1:].tolist() == [4] * 49 + [2]
    changed = np.r_[True, (log.piezo[1:] != log.piezo[:-1]) | (log.freq[1:] != log.freq[:-1])]
    assert not (changed & ~new_step).any()


def test_state_restarts_every_episode(sweep):
    rows = _rows(sweep.csv)[1:]
    state = np.array([int(r[1]) for r in rows])
    starts = np.flatnonzero(state == 0)
    assert len(starts) == 3                                   # 80 + 80 + 38 frames
    assert starts.tolist() == [0, 80, 160]
    for a, b in zip(starts, [*starts[1:], len(state)], strict=True):
        assert state[a:b].tolist() == list(range(b - a))
    # An episode's last row says how it ended (the target reached or 20 steps).
    ends = [i for i, r in enumerate(rows) if "True" in (r[11], r[12])]
    assert ends == [79, 159]
    assert calibration.read_log(sweep.csv).start.sum() == 3


def test_outputs_off_after_the_sweep(sweep):
    assert len(sweep.worlds) == 1
    world = sweep.worlds[0]
    assert world.drive_log, "the sweep drove nothing"
    assert {p for _, p, _, _ in world.drive_log} == set(range(1, 9))
    assert _outputs_off(world)
    assert "outputs off" in sweep.out


def test_calibrate_takes_the_sweep(sweep, tmp_path):
    physics = tmp_path / "physics.yaml"
    rc = main(["calibrate", str(sweep.csv), "--chip", str(sweep.chip), "-o", str(physics),
               "--quick", "--minutes", ""])
    assert rc == 0
    params = calibration.read_physics_file(physics)
    assert "gain_um_s" in params and "fps" in params


# ---------------------------------------------------------------------- bad input
@pytest.fixture
def nothing_opened(monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("bad input opened the bench")

    monkeypatch.setattr(session_mod.Bench, "open", refuse)


@pytest.mark.parametrize("argv, message", [
    (["--minutes", "0"], "error: --minutes must be > 0, got 0"),
    (["--minutes", "-2"], "error: --minutes must be > 0, got -2"),
    (["--episodes", "0"], "error: --episodes must be >= 1, got 0"),
    (["-o", "{tmp}/nope/sweep.csv"], "the folder '{tmp}/nope' does not exist"),
    (["-o", "{tmp}"], "error: -o '{tmp}' is a folder"),
    (["--chip-out", "{tmp}/chip.jpg"], "must be a .png file"),
    (["--chip-out", "{tmp}/nope/chip.png"], "the folder '{tmp}/nope' does not exist"),
    (["--freqs", "3.5e6"], "--freqs 3.5e+06 Hz is outside the bench limits 2.1..2.9 MHz"),
    (["--freqs", "2.1MHz"], "--freqs '2.1MHz': give comma-separated numbers"),
    (["--vpp", "6,20"], "--vpp 20 is outside (0, 14] Vpp"),
    (["--freq-every", "-1"], "--freq-every must be >= 0"),
    (["--set", "env.frame_skipp=4"], "env.frame_skipp"),
])
def test_bad_input_is_a_one_line_error_before_anything_is_driven(
        argv, message, tmp_path, capsys, nothing_opened):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    if "-o" not in argv:
        argv += ["-o", str(tmp_path / "sweep.csv")]
    rc = main(["bench", "sweep", "--config", "twin_maze", "--twin", *argv])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("error: ") and err.count("\n") == 1, err
    assert message.replace("{tmp}", str(tmp_path)) in err
    assert not list(tmp_path.glob("*.csv")) and not list(tmp_path.glob("*.png"))


def test_minutes_and_episodes_exclude_each_other(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["bench", "sweep", "--config", "twin_maze", "--twin", "--minutes", "1",
              "--episodes", "2"])
    assert exc.value.code == 2
    assert "not allowed with argument" in capsys.readouterr().err


# ---------------------------------------------------------------------- parts
def test_policy_every_pzt_equally_and_levels_in_turn():
    pol = SweepPolicy(8, [2.0e6, 2.5e6], [6.0], freq_every=8, seed=0)
    pol.new_episode()
    cmds = [pol() for _ in range(32)]
    for block in range(4):
        chunk = cmds[8 * block:8 * block + 8]
        assert sorted(p for p, _, _ in chunk) == list(range(1, 9))
        assert {f for _, f, _ in chunk} == {[2.0e6, 2.5e6][block % 2]}
    per_episode = SweepPolicy(8, [2.0e6, 2.5e6, 2.9e6], [6.0, 10.0], freq_every=0, seed=1)
    seen = []
    for _ in range(4):
        per_episode.new_episode()
        seen.append({per_episode()[1] for _ in range(20)})
    assert seen == [{2.0e6}, {2.5e6}, {2.9e6}, {2.0e6}]
    vpps = {per_episode()[2] for _ in range(50)}
    assert vpps == {6.0, 10.0}


def test_recorder_leaves_out_lost_frames_and_restarts_the_episode():
    env = types.SimpleNamespace(pipeline=types.SimpleNamespace(mask_per_frame_px=0.5),
                                layout=types.SimpleNamespace(mask=np.ones((50, 60), bool)),
                                steps=0, target=np.array([10.4, 20.6]))
    rec = FrameRecorder(env)

    def obs(xy):
        return types.SimpleNamespace(robot_mask_xy=None if xy is None else np.array(xy),
                                     bbox=None if xy is None else (0, 0, 20, 10),
                                     area=0.0 if xy is None else 400.0)

    for xy in [(5.2, 6.7), (6.0, 7.0), None, None, (30.0, 31.0), (70.0, -3.0)]:
        rec(obs(xy), 3, 2.5e6, 6.0)
    rec.end_step(-0.5, False, True)
    rows = rec.take()
    assert [r["state"] for r in rows] == [0, 1, 0, 1]        # a new episode after the gap
    assert rec.lost == 2
    assert [(r["agent_location_x"], r["agent_location_y"]) for r in rows] == \
        [(5, 7), (6, 7), (30, 31), (59, 0)]                   # integer mask px, on the chip
    r = rows[0]
    assert (r["target_location_x"], r["target_location_y"]) == (10, 21)
    assert (r["bbox_width"], r["bbox_height"], r["blue_area"]) == (10, 5, 100)   # mask px
    assert (r["piezo"], r["frequency"], r["vpp"]) == (3, 2.5e6, 6.0)
    assert rows[-1]["truncated"] and rows[-1]["reward"] == -0.5
    assert not rows[0]["truncated"] and rows[0]["reward"] == 0.0
    assert rec.new_episode                                    # the episode ended


def test_fault_mid_sweep_turns_outputs_off_and_keeps_the_rows(tmp_path):
    cfg = load_bench_config(TWIN, twin=True, overrides={
        **SWEEP_OVERRIDES, "env.max_steps": 20, "twin.px_per_mask_px": 1.5,
        "camera.timeout_s": 0.05})
    env = BenchEnv(cfg, twin=True)
    world = env.bench.world
    step = env.step
    calls = []

    def faulty_step(action):
        calls.append(action)
        if len(calls) == 3:
            world.faults.camera_stopped = True
        return step(action)

    env.step = faulty_step
    out = tmp_path / "sweep.csv"
    messages = []
    try:
        with pytest.raises(BenchError, match="outputs off: camera"):
            record_sweep(env, out, tmp_path / "chip.png", minutes=1.0, log=messages.append)
        assert _outputs_off(world)
    finally:
        env.close()
    assert _outputs_off(world)
    rows = _rows(out)
    assert tuple(rows[0]) == LOG_COLUMNS and len(rows) - 1 == 8     # the two steps before
    assert messages[-1] == f"sweep stopped: kept the 8 frames recorded so far in {out}"
    assert calibration.load_chip(tmp_path / "chip.png").mask.shape == world.layout.mask.shape
    assert not list(tmp_path.glob(".*.tmp"))


def test_plan_takes_the_levels_and_names_the_chip_next_to_the_csv(tmp_path, nothing_opened):
    from microdreamer.bench.cli import sweep_plan
    from microdreamer.cli import build_parser

    base = ["bench", "sweep", "--config", "example", "--twin", "-o", str(tmp_path / "s.csv")]
    cfg, policy, out, chip = sweep_plan(build_parser().parse_args(base))
    assert (out, chip) == (tmp_path / "s.csv", tmp_path / "s_chip.png")
    assert cfg.env.action_type == "continuous"
    assert cfg.env.vpp_rule is not None and policy.vpps == [cfg.env.drive_vpp]  # the lab's rule
    assert policy.freqs_hz == frequency_levels(cfg.limits.freq_hz) and policy.freq_every == 8
    args = build_parser().parse_args([*base, "--vpp", "8,12", "--freqs", "2.2e6,2.8e6",
                                      "--freq-every", "0"])
    cfg, policy, _, _ = sweep_plan(args)
    assert cfg.env.vpp_rule is None                          # the given Vpp levels, as given
    assert (policy.vpps, policy.freqs_hz, policy.freq_every) == ([8.0, 12.0], [2.2e6, 2.8e6], 0)
