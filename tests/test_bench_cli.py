"""``microdreamer bench check | run | train`` end to end: twin, dry run, bad input.

Everything runs in-process through :func:`microdreamer.cli.main` (one subprocess checks
that a bad config gives a one-line error and no traceback); the trained runs are tiny
(``size1m``, a few hundred steps, no or very few updates) so the file stays fast.
"""

import contextlib
import io
import json
import logging
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml

import microdreamer  # noqa: F401  (registers microdreamer/Bench-v0)
from microdreamer import layouts
from microdreamer.bench import session as session_mod
from microdreamer.bench.cli import CONFIGS
from microdreamer.bench.config import load_bench_config
from microdreamer.bench.env import BenchEnv
from microdreamer.cli import main
from microdreamer.microscope import MicroscopeRenderer
from microdreamer.physics import PhysicsConfig
from microdreamer.runs import RunDir, load_checkpoint
from microdreamer.train import TrainConfig, train

SHIPPED = sorted(p.stem for p in CONFIGS.glob("*.yaml"))
TWIN = CONFIGS / "twin_maze.yaml"
SIM_ENV_KW = {"layout_kwargs": {"cells": 2}, "max_steps": 60}


pytestmark = pytest.mark.usefixtures("no_bench_session_left")


def _sim_run(root: Path, name: str, **env_kw) -> Path:
    """A tiny Maze-v0 run (2x2 maze, 60-step episodes) with a checkpoint."""
    run = root / name
    cfg = TrainConfig(env="microdreamer/Maze-v0", env_kwargs={**SIM_ENV_KW, **env_kw},
                      preset="size1m", num_envs=2, total_steps=120, prefill=120,
                      eval_every=10**9, eval_episodes=1, train_ratio=8, log_every=10**9,
                      checkpoint_every=10**9, threads=1, run_dir=str(run))
    train(cfg)
    return run


def _checkpoint(run: Path) -> Path:
    m = RunDir(run).checkpoints()
    path = m.best() or m.latest()
    assert path is not None and path.is_file(), f"{run} wrote no checkpoint"
    return path


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory) -> Path:
    """A discrete-action run whose spaces are twin_maze's."""
    return _sim_run(tmp_path_factory.mktemp("sim"), "sim")


# ---------------------------------------------------------------------- check --twin
@pytest.mark.parametrize("name", SHIPPED)
def test_check_twin_every_shipped_config(name, capsys):
    assert main(["bench", "check", name, "--twin"]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert lines[-1] == "bench check OK"
    assert "outputs    all off" in lines
    assert any(line.startswith("generator  generators[0]") for line in lines)
    assert any(line.startswith("camera     ") and " px, " in line for line in lines)
    switch = next(line for line in lines if line.startswith("switch     "))
    cfg = load_bench_config(CONFIGS / f"{name}.yaml", twin=True)
    assert f"'kind': '{cfg.switch.kind}'" in switch


def test_check_twin_reports_frame_size_of_the_twin_camera(capsys):
    assert main(["bench", "check", "twin_maze", "--twin"]) == 0
    mh, mw = layouts.maze(cells=2).mask.shape
    out = capsys.readouterr().out
    assert f"camera     {mw * 3}x{mh * 3} px, 1 channel(s)" in out
    assert "switch     {'kind': 'relay', 'id': 'ID microdreamer-pzt-switch 1 8', " \
           "'selected': 0}" in out


# ---------------------------------------------------------------------- dry run
def _dry_run_bench(tmp_path: Path, frames: int = 40) -> tuple[Path, tuple[int, int]]:
    """A dry-run bench YAML whose camera is an MJPG video of a still robot at a start."""
    lay = layouts.maze(cells=2)
    mh, mw = lay.mask.shape
    size = (mw * 3, mh * 3)
    ren = MicroscopeRenderer(lay, size, fill=1.0, seed=0)
    rng = np.random.default_rng(0)
    radius = PhysicsConfig().radius_um / lay.um_per_px
    video = tmp_path / "bench.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 33.0, size)
    assert writer.isOpened()
    for _ in range(frames):
        frame, _ = ren.render(lay.starts[0], radius, rng=rng, color=True)
        writer.write(frame)
    writer.release()
    data = {
        "camera": {"source": str(video), "fps": 33},     # kind auto: an existing file
        "generators": [{"family": "tektronix_afg3000"}],  # no resource: dry run
        "switch": {"kind": "relay"},                       # no port: dry run
        "env": {"layout": "maze", "layout_kwargs": {"cells": 2}, "max_steps": 60,
                "drive_vpp": 6.0, "reset": "none"},
        "dry_run": True,
    }
    path = tmp_path / "dry.yaml"
    path.write_text(yaml.safe_dump(data))
    return path, size


def test_dry_run_check_logs_the_exact_scpi_and_serial_lines(tmp_path, capsys, caplog):
    path, (w, h) = _dry_run_bench(tmp_path)
    caplog.set_level(logging.INFO, logger="microdreamer.bench")
    assert main(["bench", "check", str(path)]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[-1] == "bench check OK"
    assert "outputs    all off" in out
    assert f"camera     {w}x{h} px, 3 channel(s)" in out
    assert "channel 1: {'frequency': 0.0, 'vpp': 0.0, 'output': False}" in out
    msgs = caplog.messages
    for line in ("SCPI> *IDN?", "SCPI> *CLS", "SCPI> OUTPut1:STATe OFF",
                 "SCPI> SOURce1:FUNCtion:SHAPe SINusoid", "SCPI> SOURce1:VOLTage:UNIT VPP",
                 "SCPI> SYSTem:ERRor?", "SCPI> OUTPut1:STATe?",
                 "SCPI> SOURce1:FREQuency:FIXed?",
                 "SCPI> SOURce1:VOLTage:LEVel:IMMediate:AMPLitude?",
                 "serial> P0", "serial> I"):
        assert line in msgs, line
    # A check never switches anything on, and it ends with the outputs off.
    assert "SCPI> OUTPut1:STATe ON" not in msgs
    assert not any(m.startswith("serial> P") and m != "serial> P0" for m in msgs)
    scpi = [m for m in msgs if m.startswith("SCPI> ")]
    assert scpi[0] == "SCPI> OUTPut1:STATe OFF"          # off before the first command
    assert scpi[-2:] == ["SCPI> OUTPut1:STATe OFF", "SCPI> SYSTem:ERRor?"]
    assert msgs.index("SCPI> *IDN?") < msgs.index("SCPI> *CLS")


def test_dry_run_env_step_sends_relay_then_amplitude(tmp_path, caplog):
    path, _ = _dry_run_bench(tmp_path)
    caplog.set_level(logging.INFO, logger="microdreamer.bench")
    env = BenchEnv(load_bench_config(path))   # not the twin: the dry-run drivers
    try:
        assert not env.twin and env.bench.world is None
        obs, _ = env.reset(seed=0)
        assert env.observation_space.contains(obs)
        caplog.clear()
        _, _, term, trunc, info = env.step(3)
        assert (info["pzt"], info["vpp"], info["freq_hz"]) == (3, 6.0, 2.5e6)
        assert info["status"] == "tracking" and not term and not trunc
        assert caplog.messages == [
            "SCPI> OUTPut1:STATe OFF", "SCPI> SYSTem:ERRor?",      # off while switching
            "serial> P3",
            "SCPI> SOURce1:FREQuency:FIXed 2500000",
            "SCPI> SOURce1:VOLTage:LEVel:IMMediate:AMPLitude 6",
            "SCPI> SYSTem:ERRor?",
            "SCPI> OUTPut1:STATe ON", "SCPI> SYSTem:ERRor?",
        ]
        caplog.clear()
    finally:
        env.close()
    # Closing the env switches everything off.
    assert "SCPI> OUTPut1:STATe OFF" in caplog.messages
    assert caplog.messages[-1] in ("SCPI> SYSTem:ERRor?", "serial> P0")
    assert "serial> P0" in caplog.messages
    assert "SCPI> OUTPut1:STATe ON" not in caplog.messages


def test_dry_run_latency_is_a_real_latency(tmp_path):
    path, _ = _dry_run_bench(tmp_path)
    env = BenchEnv(load_bench_config(path))
    try:
        env.reset(seed=0)
        _, _, _, _, info = env.step(3)
    finally:
        env.close()
    assert 0.0 <= info["latency_ms"] < 1000.0, info["latency_ms"]


# ---------------------------------------------------------------------- bad input
def test_check_missing_file_is_a_one_line_error(tmp_path):
    missing = tmp_path / "missing.yaml"
    with pytest.raises(SystemExit) as exc:
        main(["bench", "check", str(missing)])
    assert str(exc.value).startswith(f"error: bench config '{missing}' not found")
    # As a command: exit status 1, the message on stderr, no traceback.
    proc = subprocess.run([sys.executable, "-m", "microdreamer", "bench", "check",
                           str(missing)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert f"error: bench config '{missing}' not found" in proc.stderr
    assert "Traceback" not in proc.stderr and proc.stdout == ""


@pytest.mark.parametrize("env_section, key", [({"frame_skip": 0}, "env.frame_skip"),
                                              ({"frame_skipp": 4}, "env.frame_skipp")])
def test_check_bad_key_names_file_and_key(tmp_path, env_section, key):
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"env": env_section}))
    with pytest.raises(SystemExit) as exc:
        main(["bench", "check", str(bad), "--twin"])
    msg = str(exc.value)
    assert msg.startswith(f"error: {bad}: ") and key in msg
    assert exc.value.__context__ is None or exc.value.__suppress_context__


def test_train_bad_config_creates_no_run_folder(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"env": {"frame_skip": 0}}))
    runs = tmp_path / "runs"
    with pytest.raises(SystemExit, match=r"env\.frame_skip: must be an integer >= 1, got 0"):
        main(["bench", "train", "--config", str(bad), "--twin", "--runs", str(runs),
              "--name", "x"])
    assert not runs.exists()
    # A bad TrainConfig key and a missing init checkpoint fail before anything is made too.
    with pytest.raises(SystemExit, match=r"unknown train config key\(s\) \['bogus_key'\]"):
        main(["bench", "train", "--config", "twin_maze", "--twin", "--runs", str(runs),
              "--name", "x", "bogus_key=1"])
    with pytest.raises(SystemExit, match="init_checkpoint '.*nope.pt' not found"):
        main(["bench", "train", "--config", "twin_maze", "--twin", "--runs", str(runs),
              "--name", "x", f"init_checkpoint={tmp_path / 'nope.pt'}"])
    assert not runs.exists()


def test_check_real_bench_without_resource_says_twin():
    with pytest.raises(SystemExit) as exc:
        main(["bench", "check", "twin_maze"])
    msg = str(exc.value)
    assert msg.startswith(f"error: {TWIN}: generators[0].resource: ")
    assert "--twin" in msg


# ---------------------------------------------------------------------- run
def test_run_on_twin_writes_summary_and_videos(sim_run, capsys):
    # --set shortens the episodes (20 steps, not the config's 60) to keep the test fast.
    rc = main(["bench", "run", str(sim_run), "--config", "twin_maze", "--twin",
               "--episodes", "2", "--set", "env.max_steps=20"])
    assert rc == 0
    out_dir = sim_run / "bench-twin"
    summary = json.loads((out_dir / "summary.json").read_text())
    assert summary["episodes"] == 2 and summary["twin"] is True
    assert summary["config"] == str(TWIN)
    assert Path(summary["checkpoint"]) == _checkpoint(sim_run)
    per = summary["per_episode"]
    assert len(per) == 2
    for ep in per:
        assert set(ep) == {"success", "return", "steps", "collisions", "lost"}
        assert 1 <= ep["steps"] <= 20
    assert summary["success_rate"] == pytest.approx(np.mean([ep["success"] for ep in per]))
    assert summary["mean_steps"] == pytest.approx(np.mean([ep["steps"] for ep in per]))
    assert 0.0 < summary["latency_ms_p50"] <= summary["latency_ms_p95"] < 10_000.0
    videos = sorted((out_dir / "videos").glob("episode_*_twin.mp4"))
    assert [v.name for v in videos] == ["episode_00001_twin.mp4", "episode_00002_twin.mp4"]
    for video, ep in zip(videos, per, strict=True):
        cap = cv2.VideoCapture(str(video))
        try:
            assert cap.isOpened(), video
            ok, frame = cap.read()
            assert ok and frame is not None and frame.ndim == 3
            # Every camera frame of the episode: 4 per step (frame skip), plus the reset's.
            assert cap.get(cv2.CAP_PROP_FRAME_COUNT) >= 4 * ep["steps"]
        finally:
            cap.release()
    out = capsys.readouterr().out
    assert f"success {summary['success_rate']:.2f} over 2 episodes" in out
    assert "episode 1/2: " in out and "episode 2/2: " in out


def test_run_with_other_action_space_is_a_clear_error(tmp_path, capsys):
    run = _sim_run(tmp_path, "cont", action_type="continuous")
    rc = main(["bench", "run", str(run), "--config", "twin_maze", "--twin",
               "--episodes", "1"])
    assert rc == 1
    err = capsys.readouterr().err
    assert err.startswith(f"error: {TWIN}: the bench's action space Discrete(")
    assert "differs from the policy's Box(" in err and "env.action_type" in err
    assert "Traceback" not in err
    assert not (run / "bench-twin").exists()


def test_run_when_the_bench_cannot_open_is_a_clear_error(sim_run, tmp_path, capsys):
    path, _ = _dry_run_bench(tmp_path)
    missing = tmp_path / "missing.avi"
    try:
        rc = main(["bench", "run", str(sim_run), "--config", str(path), "--episodes", "1",
                   "--set", f"camera.source={missing}"])
        msg = capsys.readouterr().err
        assert rc == 1
    except SystemExit as exc:
        msg = str(exc)
    assert "missing.avi" in msg and "camera" in msg


# ---------------------------------------------------------------------- train
# Short episodes, one frame per step, a micro batch: the twin renders and tracks every
# frame (~35 ms each), so this keeps a bench run to a few seconds.
FAST = ["eval_every=100000", "eval_episodes=1", "mode=sync", "log_every=50",
        "checkpoint_every=100000", "threads=1",
        "env_kwargs.overrides={env.max_steps: 20, env.frame_skip: 1}"]


def _run_config(run: Path) -> dict:
    return yaml.safe_load((run / "config.yaml").read_text())


@pytest.fixture(scope="module")
def twin_train(tmp_path_factory):
    """``bench train --config twin_maze --twin`` from scratch: (run folder, rc, stdout)."""
    runs = tmp_path_factory.mktemp("bench") / "runs"
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(["bench", "train", "--config", "twin_maze", "--twin", "--name", "t",
                   "--runs", str(runs), "total_steps=120", "prefill=60", "preset=size1m",
                   "batch_size=2", "batch_length=8", "train_ratio=1", *FAST])
    leaked = list(session_mod._SESSIONS)
    return runs / "t", rc, out.getvalue(), leaked


def test_train_on_twin_writes_a_run_folder(twin_train):
    run, rc, out, leaked = twin_train
    assert rc == 0 and not leaked
    cfg = _run_config(run)["train"]
    assert cfg["env"] == "microdreamer/Bench-v0"
    assert cfg["env_kwargs"] == {"config": str(TWIN), "twin": True,
                                 "video_dir": str(run / "videos"),
                                 "overrides": {"env.max_steps": 20, "env.frame_skip": 1}}
    assert (cfg["preset"], cfg["mode"], cfg["num_envs"]) == ("size1m", "sync", 1)
    assert cfg["min_ratio"] == 64 and cfg["max_ratio"] == 1024     # the bench preset's
    assert _run_config(run)["agent"]["preset"] == "size1m"
    assert list((run / "replay").iterdir()), "no replay written"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["env_steps"] == 120 and summary["run_dir"] == str(run)
    assert summary["updates"] > 0 and "history" not in summary
    assert summary["episodes"] >= 4          # 20-step episodes in 120 steps
    assert summary["final_success"] in (0.0, 1.0)
    videos = sorted((run / "videos").glob("episode_*_twin.mp4"))
    assert len(videos) >= summary["episodes"]
    cap = cv2.VideoCapture(str(videos[0]))
    try:
        assert cap.isOpened() and cap.read()[0]
    finally:
        cap.release()
    _checkpoint(run)
    assert out.startswith(f"run folder: {run} (twin: {TWIN})\n")
    assert json.loads(out[out.index("\n{") + 1:]) == summary


def test_train_eval_videos_do_not_overwrite_training_videos(twin_train):
    run, rc, _, _ = twin_train
    assert rc == 0
    summary = json.loads((run / "summary.json").read_text())
    records = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    evals = sum(1 for r in records if "eval/success_rate" in r)
    assert evals >= 1
    videos = list((run / "videos").glob("episode_*.mp4"))
    assert len(videos) >= summary["episodes"] + evals


def test_run_twin_on_a_bench_trained_run_needs_no_hardware(twin_train, tmp_path):
    run, rc, _, _ = twin_train
    assert rc == 0
    # The same run as if trained on a real (dry-run) bench whose camera is now unplugged.
    copy = tmp_path / "real"
    shutil.copytree(run, copy, ignore=shutil.ignore_patterns("replay", "videos", "tb"))
    bench_yaml, _ = _dry_run_bench(tmp_path)
    data = yaml.safe_load(bench_yaml.read_text())
    data["camera"]["source"] = str(tmp_path / "unplugged.avi")
    bench_yaml.write_text(yaml.safe_dump(data))
    cfg = _run_config(copy)
    cfg["train"]["env_kwargs"].update(config=str(bench_yaml), twin=False)
    cfg["train"]["run_dir"] = str(copy)
    (copy / "config.yaml").write_text(yaml.safe_dump(cfg))
    rc = main(["bench", "run", str(copy), "--config", "twin_maze", "--twin", "--episodes",
               "1", "--set", "env.max_steps=5"])
    assert rc == 0
    assert (copy / "bench-twin" / "summary.json").is_file()


def test_train_from_sim_checkpoint_takes_its_agent(sim_run, tmp_path):
    ckpt = _checkpoint(sim_run)
    runs = tmp_path / "runs"
    # No update (total_steps <= prefill) and another seed than the sim run's: the saved
    # weights equal the sim run's only if they were loaded from its checkpoint.
    rc = main(["bench", "train", "--config", "twin_maze", "--twin", "--name", "ft",
               "--runs", str(runs), "total_steps=20", "prefill=20", "seed=1",
               f"init_checkpoint={ckpt}", *FAST])
    assert rc == 0
    run = runs / "ft"
    sim_cfg, cfg = _run_config(sim_run), _run_config(run)
    assert cfg["train"]["preset"] == sim_cfg["train"]["preset"] == "size1m"  # not bench's tiny
    assert cfg["train"]["agent"] == sim_cfg["train"]["agent"]
    assert cfg["agent"] == sim_cfg["agent"]
    assert cfg["train"]["init_checkpoint"] == str(ckpt)
    assert cfg["train"]["env"] == "microdreamer/Bench-v0"
    assert cfg["train"]["env_kwargs"]["twin"] is True
    assert json.loads((run / "summary.json").read_text())["updates"] == 0
    before = _tensors(load_checkpoint(ckpt)["agent"])
    after = _tensors(load_checkpoint(_checkpoint(run))["agent"])
    assert before and before.keys() == after.keys()
    for k, v in before.items():
        assert torch.equal(v, after[k]), k


def _tensors(d, prefix=""):
    """The tensors of a nested state dict, by dotted key."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_tensors(v, f"{prefix}{k}."))
        elif isinstance(v, torch.Tensor):
            out[f"{prefix}{k}"] = v
    return out
