"""`microdreamer calibrate` end to end, and physics YAML files in the env and the twin."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import gymnasium as gym
import numpy as np
import pytest

import microdreamer  # noqa: F401  (registers the envs)
from microdreamer import calibration as cal
from microdreamer.bench.session import twin_physics
from microdreamer.cli import main as cli_main
from microdreamer.layouts import from_mask
from microdreamer.physics import PhysicsConfig

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
REAL_LOG = SHARED / "bench-logs-validation" / "sweeping_20240424-201505.csv"
CHIP = SHARED / "chips" / "default_segmentation_vascular_large.png"
COLUMNS = ["elapsed_steps", "state", "agent_location_x", "agent_location_y", "piezo", "vpp",
           "frequency", "blue_area"]


def _simulated_session(tmp_path: Path, n: int = 1500, drive: float = 0.6,
                       chip_name: str = "chamber.png") -> tuple[Path, Path]:
    """A chip mask PNG and a sweep log CSV simulated on it with a slow drive."""
    mask = np.zeros((200, 200), bool)
    mask[6:-6, 6:-6] = True
    chip = tmp_path / chip_name
    cv2.imwrite(str(chip), mask.astype(np.uint8) * 255)
    layout = from_mask(chip, um_per_px=2.0, max_side_px=None)
    rng = np.random.default_rng(0)
    piezo = np.repeat(rng.integers(1, 9, size=n // 5 + 1), 5)[:n]
    vpp = np.full(n, 10.0)
    freq = np.repeat(rng.uniform(2.4e6, 2.8e6, size=n // 5 + 1), 5)[:n]
    state = np.arange(n) % 200
    start = cal.episode_starts(state)
    x = np.full(n, 100)
    y = np.full(n, 100)
    log = cal.BenchLog(x, y, piezo, vpp, freq, start)
    cfg = cal.SessionFactors(drive=drive).apply(PhysicsConfig())
    xs, ys = cal.replay(log, layout, cfg, seed=5)
    path = tmp_path / "sweep.csv"
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(COLUMNS)
        for i in range(n):
            w.writerow([i, state[i], int(round(xs[i])), int(round(ys[i])), piezo[i], vpp[i],
                        freq[i], 707])
    return path, chip


def _check_physics_file(out: Path) -> None:
    """The written YAML loads, builds the env (as a dict and as a path) and the twin."""
    loaded = cal.read_physics_file(out)
    cfg = PhysicsConfig(**loaded)
    for physics in (loaded, str(out)):
        env = gym.make("microdreamer/Maze-v0", physics=physics)
        env.reset(seed=0)
        for a in (1, 2, 3):
            env.step(a)
        assert env.unwrapped.physics_cfg.gain_um_s == cfg.gain_um_s
        env.close()
    assert twin_physics(str(out)).gain_um_s == cfg.gain_um_s
    assert out.read_text().startswith("# microdreamer calibrate")


def test_calibrate_simulated_log_end_to_end(tmp_path, capsys):
    log, chip = _simulated_session(tmp_path)
    out = tmp_path / "physics.yaml"
    rc = cli_main(["calibrate", str(log), "--chip", str(chip), "-o", str(out), "--quick",
                   "--factors", "drive,noise", "--minutes", "0.25"])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "displacement median" in text and "how much data" in text and "wrote" in text
    _check_physics_file(out)
    # The slower simulated session is found slower than the defaults.
    speed = np.linalg.norm(np.asarray(PhysicsConfig(**cal.read_physics_file(out)).bias_um_s))
    assert speed < 0.85 * np.linalg.norm(PhysicsConfig().bias_um_s)


@pytest.mark.skipif(not (REAL_LOG.is_file() and CHIP.is_file()),
                    reason=f"the lab's bench logs are not here ({SHARED}); they live outside "
                           "the repository")
def test_calibrate_real_log_end_to_end(tmp_path, capsys):
    out = tmp_path / "bench.yaml"
    rc = cli_main(["calibrate", str(REAL_LOG), "--chip", str(CHIP), "-o", str(out), "--quick",
                   "--max-rows", "1200", "--minutes", "0.25"])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "session factors" in text and "0.25 min" in text
    _check_physics_file(out)


def test_calibrate_clear_errors(tmp_path, capsys):
    log, chip = _simulated_session(tmp_path, n=300)
    assert cli_main(["calibrate", str(tmp_path / "none.csv"), "--chip", str(chip)]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert cli_main(["calibrate", str(log), "--chip", str(tmp_path / "none.png")]) == 2
    assert "does not exist" in capsys.readouterr().err
    bad = tmp_path / "bad.csv"
    bad.write_text("state,agent_location_x,agent_location_y\n0,1,1\n")
    assert cli_main(["calibrate", str(bad), "--chip", str(chip)]) == 2
    assert "['piezo', 'vpp', 'frequency']" in capsys.readouterr().err
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.full((50, 50), 255, np.uint8))
    assert cli_main(["calibrate", str(log), "--chip", str(small)]) == 2
    assert "another chip" in capsys.readouterr().err
    assert cli_main(["calibrate", str(log), "--chip", str(chip), "--factors", "warp"]) == 2
    assert "--factors" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        cli_main(["calibrate", "--help"])
    assert exc.value.code == 0 and "physics.yaml" in capsys.readouterr().out


def test_env_physics_yaml_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="calibrate"):
        gym.make("microdreamer/Maze-v0", physics=str(tmp_path / "missing.yaml"))
    bad = tmp_path / "bad.yaml"
    bad.write_text("noise_um: 0.3\nwarp_drive: 9\n")
    with pytest.raises(ValueError, match="warp_drive"):
        gym.make("microdreamer/Maze-v0", physics=str(bad))
    nested = tmp_path / "nested.yml"
    nested.write_text("physics:\n  noise_um: 0.5\n  gain_um_s: [[1, 2], [3, 4], [5, 6], [7, 8], "
                      "[1, 2], [3, 4], [5, 6], [7, 8]]\n")
    env = gym.make("microdreamer/Maze-v0", physics=str(nested))
    assert env.unwrapped.physics_cfg.noise_um == 0.5
    assert env.unwrapped.physics_cfg.gain_um_s[1] == (3, 4)
    env.close()


def test_readme_calibrate_lines(tmp_path, capsys, monkeypatch):
    """The README's `calibrate` and `train physics=...` lines as written (in a folder where
    sweep.csv and chip.png are a simulated session; the fit quick, the training a dry run)."""
    monkeypatch.chdir(tmp_path)
    _simulated_session(tmp_path, chip_name="chip.png")
    found = [line.split("#")[0].strip() for line in (ROOT / "README.md").read_text().splitlines()
             if line.startswith(("microdreamer calibrate ", "microdreamer train physics="))]
    lines = [line.split()[1:] for line in dict.fromkeys(found)]  # each distinct line once
    assert [a[0] for a in lines] == ["calibrate", "train"], lines
    calibrate, train = lines
    assert cli_main([*calibrate, "--quick", "--minutes", ""]) == 0, capsys.readouterr().err
    assert (tmp_path / "physics.yaml").is_file()
    assert cli_main([*train, "--dry-run"]) == 0, capsys.readouterr().err
    text = capsys.readouterr().out
    assert "physics: physics.yaml" in text and "randomize: true" in text
    assert not (tmp_path / "runs").exists()
