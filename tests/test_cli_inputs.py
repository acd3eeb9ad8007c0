"""The CLI with every environment and with bad input (issue 14).

Every env builds from the README's command without the default preset's maze settings;
every bad input is one ``error: ...`` line, exit status 2, no traceback, and no run folder
left behind. Everything runs in-process through :func:`microdreamer.cli.main` (one
subprocess checks the real exit status and that no traceback is printed).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import gymnasium as gym
import numpy as np
import pytest
import yaml

import microdreamer  # noqa: F401 - registers the environments
from microdreamer import layouts
from microdreamer.cli import load_config, main
from microdreamer.train import ConfigError, TrainConfig, check_config, resolve_env_id

README = Path(__file__).resolve().parents[1] / "README.md"
SIM_ENVS = ["Maze-v0", "Vascular-v0", "Racetrack-v0", "Aneurysm-v0", "FlowChannel-v0"]
# A training that ends in seconds: size1m, 2 envs, a handful of updates, short episodes.
TINY = ["total_steps=48", "prefill=24", "num_envs=2", "preset=size1m", "batch_size=2",
        "batch_length=8", "train_ratio=4", "eval_every=100000", "eval_episodes=1",
        "env_kwargs.max_steps=10", "log_every=24", "checkpoint_every=24", "threads=1"]


@pytest.fixture()
def chip(tmp_path) -> Path:
    """A user's chip mask (the racetrack's free space, white) as chip.png."""
    path = tmp_path / "chip.png"
    cv2.imwrite(str(path), layouts.racetrack().mask.astype(np.uint8) * 255)
    return path


def _error_line(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


# ------------------------------------------------------------------ every environment
@pytest.mark.parametrize("env", SIM_ENVS + ["FromMask-v0"])
def test_readme_train_command_builds_every_env(env, chip, tmp_path, capsys):
    # microdreamer train Racetrack-v0 total_steps=100000 train_ratio=128 --name race
    extra = [f"env_kwargs.path={chip}"] if env == "FromMask-v0" else []
    overrides = {"total_steps": 100000, "train_ratio": 128}
    data = load_config("default", {**overrides, **({"env_kwargs.path": str(chip)}
                                                   if extra else {})}, env=env)
    cfg = TrainConfig.from_dict({**data, "run_dir": str(tmp_path / "runs" / "race")})
    assert cfg.env == f"microdreamer/{env}"
    if env == "Maze-v0":  # the preset's own env keeps the preset's 2x2 maze
        assert cfg.env_kwargs == {"layout_kwargs": {"cells": 2}, "max_steps": 60}
    else:  # another env: its own defaults, no maze layout_kwargs
        assert "layout_kwargs" not in cfg.env_kwargs
        assert cfg.env_kwargs == ({"path": str(chip)} if extra else {})
    check_config(cfg)  # builds the env and the agent config; creates nothing
    runs = tmp_path / "runs"
    rc = main(["train", env, "total_steps=100000", "train_ratio=128", "--name", "race",
               "--runs", str(runs), "--dry-run", *extra])
    out = capsys.readouterr().out
    assert rc == 0 and "config OK" in out
    assert not runs.exists()  # --dry-run creates nothing


def _dry_run_config(capsys) -> dict:
    """The resolved train config that ``train --dry-run`` printed."""
    out = capsys.readouterr().out
    return yaml.safe_load(out[out.index("train:"): out.index("config OK")])["train"]


def test_from_mask_layout_kwargs_reach_the_mask_loader(chip, tmp_path, capsys):
    # README: train FromMask-v0 env_kwargs.path=chip.png env_kwargs.layout_kwargs.um_per_px=2
    rc = main(["train", "FromMask-v0", f"env_kwargs.path={chip}",
               "env_kwargs.layout_kwargs.um_per_px=2", "--runs", str(tmp_path / "runs"),
               "--dry-run"])
    assert rc == 0
    cfg = TrainConfig.from_dict(_dry_run_config(capsys))
    assert cfg.env_kwargs == {"path": str(chip), "layout_kwargs": {"um_per_px": 2}}
    from microdreamer.train import make_env

    env = make_env(cfg)
    assert env.unwrapped.layout.um_per_px == 2.0
    env.close()


def test_agent_numbers_in_exponent_form_are_numbers(tmp_path, capsys):
    # YAML 1.1 reads 4e-5 (no decimal point) as text; the optimiser then failed mid-run
    rc = main(["train", "agent.lr=4e-5", "agent.ac_lr=null", "--runs", str(tmp_path / "runs"),
               "--dry-run"])
    assert rc == 0
    agent = _dry_run_config(capsys)["agent"]
    assert agent["lr"] == 4e-5 and isinstance(agent["lr"], float) and agent["ac_lr"] is None


@pytest.mark.parametrize("mask", ["missing", "black"])
def test_from_mask_missing_or_black_mask_fails_before_any_folder(mask, tmp_path, capsys):
    path = tmp_path / "chip.png"
    if mask == "black":
        cv2.imwrite(str(path), np.zeros((64, 64), np.uint8))
    runs = tmp_path / "runs"
    rc = main(["train", "FromMask-v0", f"env_kwargs.path={path}", "--runs", str(runs)])
    line = _error_line(capsys)
    assert rc == 2 and "chip.png" in line
    assert ("does not exist" if mask == "missing" else "no free space") in line
    assert not runs.exists()


def test_tiny_training_of_another_env_through_the_cli(tmp_path, capsys):
    runs = tmp_path / "runs"
    assert main(["train", "Racetrack-v0", *TINY, "--name", "race", "--runs", str(runs)]) == 0
    out = capsys.readouterr().out
    assert "is not the preset's env" in out  # the note: the maze settings were not used
    saved = yaml.safe_load((runs / "race" / "config.yaml").read_text())["train"]
    assert saved["env"] == "microdreamer/Racetrack-v0"
    assert saved["env_kwargs"] == {"max_steps": 10}
    assert (runs / "race" / "summary.json").is_file()


def test_gymnasium_ids_are_taken_as_given():
    for gym_id in ("CartPole-v1", "Pendulum-v1"):
        assert resolve_env_id(gym_id) == gym_id
        assert load_config(None, {}, env=gym_id)["env"] == gym_id
        data = load_config("default", {}, env=gym_id)
        assert data["env"] == gym_id and "env_kwargs" not in data
    assert resolve_env_id("Maze-v0") == "microdreamer/Maze-v0"
    assert resolve_env_id("microdreamer/Maze-v0") == "microdreamer/Maze-v0"
    assert load_config(None, {"env": "Vascular-v0"})["env"] == "microdreamer/Vascular-v0"


def test_standard_gymnasium_tasks_train_through_the_cli(tmp_path, capsys):
    # Plain Box observations (CartPole's 4 floats, Pendulum's 3) are wrapped into the Dict
    # the agent reads; the default preset's microdreamer keys (agent_xy...) are dropped.
    runs = tmp_path / "runs"
    tiny = [a for a in TINY if not a.startswith("env_kwargs.")]
    for gym_id, name in (("CartPole-v1", "cart"), ("Pendulum-v1", "pend")):
        assert main(["train", gym_id, *tiny, "--name", name, "--runs", str(runs)]) == 0
        out = capsys.readouterr().out
        assert "name microdreamer observations" in out
        saved = yaml.safe_load((runs / name / "config.yaml").read_text())["train"]
        assert saved["env"] == gym_id and "encoder_keys" not in saved.get("agent", {})
        assert (runs / name / "summary.json").is_file()


def test_env_with_an_unreadable_observation_space_is_a_clear_error(tmp_path, capsys):
    # A Tuple observation (Blackjack) is neither Dict, Box nor Discrete: one line, no folder.
    runs = tmp_path / "runs"
    assert main(["train", "Blackjack-v1", "--runs", str(runs)]) == 2
    line = _error_line(capsys)
    assert "env Blackjack-v1" in line and "neither a Dict, a Box nor a Discrete" in line
    assert not runs.exists()


def test_readme_commands_run(chip, tmp_path, capsys, monkeypatch):
    """Every ``microdreamer ...`` line of the README, in order, in a fresh folder (chip.png
    is the README's file name). Training lines run with a budget of seconds (the README's
    ``--name race`` run, resumed, then evaluated, played and diagnosed) or ``--dry-run``;
    segment and track are in test_vision_cli.py, bench in test_readme_bench.py, calibrate
    and training on its physics file in test_calibrate_cli.py, sweep in test_ray_mode.py."""
    monkeypatch.chdir(tmp_path)
    commands = [line.split("#")[0].split()[1:] for line in README.read_text().splitlines()
                if line.startswith("microdreamer ")]
    ran = set()
    for argv in commands:
        command = argv[0]
        name = argv[argv.index("--name") + 1] if "--name" in argv else None
        if command in ("segment", "track", "bench", "calibrate", "sweep") or any(
                a.startswith("physics=") for a in argv):
            continue  # in their own tests (a calibrated physics file needs `calibrate`)
        if command == "train" and "--resume" in argv:
            argv = [*argv, "total_steps=72"]
        elif command == "train" and name == "race":
            argv = [*argv, *TINY]
        elif command == "train":
            argv = [*argv, "--dry-run"]
        elif command == "diagnose":
            argv = [*argv, "--episodes", "1", "--states", "2", "--rollouts", "2"]
        elif command == "plan":
            argv = [*argv, "--episodes", "2"]
        rc = main(argv)
        assert rc == 0, (argv, capsys.readouterr().err)
        ran.add(command)
    assert ran == {"list-envs", "train", "eval", "play", "diagnose", "plan", "report"}
    assert "id=\"trajectories\"" in (tmp_path / "report.html").read_text()
    run = tmp_path / "runs" / "race"
    assert (run / "eval.json").is_file() and (run / "diagnose.json").is_file()
    assert (tmp_path / "race.gif").is_file()
    assert json.loads((run / "summary.json").read_text())["env_steps"] >= 72  # resumed
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == ["planner", "race"]
    # diagnose --checkpoint latest reads the newest checkpoint, not the best evaluation's
    assert json.loads((run / "diagnose.json").read_text())["checkpoint"].endswith("best.pt")
    assert main(["diagnose", str(run), "--checkpoint", "latest", "--episodes", "1",
                 "--states", "2", "--rollouts", "2"]) == 0
    newest = sorted((run / "checkpoints").glob("ckpt-*.pt"))[-1]
    assert json.loads((run / "diagnose.json").read_text())["checkpoint"] == str(newest)


def test_readme_per_env_commands_resolve_each_env(tmp_path, capsys, monkeypatch):
    """The README's table of what the agent needs per registered env: each row's command
    resolves (``--dry-run``) to that env, and every registered env has a row."""
    monkeypatch.chdir(tmp_path)
    text = README.read_text()
    table = text[text.index("What the agent needs on each registered env"):]
    table = table[:table.index("\n\n", table.index("| env |"))]
    rows = re.findall(r"^\| `([\w-]+)`[^|]*\| `(microdreamer train[^`]*)` \|", table, re.M)
    assert sorted(env for env, _ in rows) == sorted(SIM_ENVS)
    for env, command in rows:
        assert main([*command.split()[1:], "--dry-run"]) == 0, command
        assert f"env: microdreamer/{env}" in capsys.readouterr().out, command


# ------------------------------------------------------------------ bad config input
BAD = [
    (["total_steps=abc"], "total_steps='abc' is not an integer"),
    (["num_envs=0"], "num_envs=0 must be >= 1"),
    (["train_ratio=-5"], "train_ratio=-5 must be > 0"),
    (["adapt_threads=maybe"], "adapt_threads='maybe' is not true or false"),
    (["NoSuchEnv-v0"], "env 'NoSuchEnv-v0' is not a registered environment id"),
    (["preset=huge"], "preset='huge' is not an agent size"),
    (["total_step=100"], "unknown train config key(s) ['total_step']: did you mean "
                         "total_steps?"),
    (["agent.lrr=0.1"], "agent.lrr is not an agent setting (did you mean agent.lr?)"),
    (["agent.lr=abc"], "agent.lr='abc' is not a number: e.g. agent.lr=4e-05"),
    (["agent.policy_lr=abc"], "agent.policy_lr='abc' is not a number: e.g. "
                              "agent.policy_lr=1e-4 (or null)"),
    (["agent.policy_lr=-1"], "policy_lr=-1.0 must be >= 0 (a learning rate"),
    (["agent.fused_norm=maybe"], "agent.fused_norm='maybe' is not true or false"),
    (["agent.wm_head_start=soon"], "agent.wm_head_start='soon' is not an integer: e.g. "
                                   "agent.wm_head_start=0 or prefill"),
    (["agent.wm_head_start=-5"], "wm_head_start=-5 must be a whole number of updates"),
    (["prefill_hold=0.5"], "prefill_hold=0.5 must be >= 1: e.g. prefill_hold=16"),
    (["prefill_hold=long"], "prefill_hold='long' is not a number: e.g. prefill_hold=16"),
    (["agent.vector_scale=minmax"], "vector_scale must be 'bounds' or 'symlog'"),
    (["env_kwargs.max_step=3"], "env_kwargs.max_step is not an option of "
                                "microdreamer/Maze-v0 (did you mean env_kwargs.max_steps?)"),
    (["Racetrack-v0", "env_kwargs.layout_kwargs.cells=2"], "unexpected keyword argument "
                                                           "'cells'"),
    (["mode=rey"], "mode='rey' unknown"),
    (["device=gpu"], "device='gpu' unknown"),
    (["total_steps=[1,"], "override total_steps=[1,: the value is not valid YAML"),
    (["env_kwargs.max_steps.x=1"], "env_kwargs.max_steps is 60, not a mapping"),
    (["init_checkpoint=nope.pt"], "init_checkpoint: checkpoint nope.pt does not exist"),
    (["min_ratio=300"], "min_ratio=300 is above max_ratio=256"),
    (["Racetrack-v0", "env=Maze-v0"], "two envs given"),
    (["--config", "huge"], "config 'huge' is neither a file nor a preset"),
]


@pytest.mark.parametrize(("args", "message"), BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_train_input_is_one_line_and_creates_nothing(args, message, tmp_path, capsys,
                                                         monkeypatch):
    monkeypatch.chdir(tmp_path)
    runs = tmp_path / "runs"
    rc = main(["train", *args, "--runs", str(runs), "--name", "x"])
    line = _error_line(capsys)
    assert rc == 2
    assert message in line, line
    assert not runs.exists()


def test_yaml_syntax_error_names_the_file(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("env: microdreamer/Maze-v0\ntotal_steps: [1, 2\n")
    rc = main(["train", "--config", str(bad), "--runs", str(tmp_path / "runs")])
    line = _error_line(capsys)
    assert rc == 2 and f"{bad}: YAML syntax error at line" in line
    assert not (tmp_path / "runs").exists()
    lst = tmp_path / "list.yaml"
    lst.write_text("- 1\n- 2\n")
    assert main(["train", "--config", str(lst), "--runs", str(tmp_path / "runs")]) == 2
    assert "list.yaml: a config holds TrainConfig keys" in _error_line(capsys)


def test_config_values_are_checked_when_made():
    assert TrainConfig(total_steps="1e5").total_steps == 100_000  # YAML reads 1e5 as text
    assert TrainConfig(train_ratio=64).train_ratio == 64.0
    for bad in (dict(num_envs=True), dict(total_steps=1.5), dict(prefill=-1),
                dict(env_kwargs=[1]), dict(target_success=2), dict(batch_size=0),
                dict(max_minutes=0)):
        with pytest.raises(ConfigError):
            TrainConfig(**bad)
    TrainConfig(batch_size=None, target_success=None, seed_replay=None)


def test_exit_status_and_no_traceback_in_a_real_process(tmp_path):
    runs = tmp_path / "runs"
    r = subprocess.run([sys.executable, "-m", "microdreamer", "train", "total_steps=abc",
                        "--runs", str(runs)], capture_output=True, text=True,
                       env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip() == "error: total_steps='abc' is not an integer: e.g. " \
                               "total_steps=50000"
    assert not runs.exists()


def test_a_start_that_fails_leaves_no_run_folder(tmp_path, monkeypatch, capsys):
    from microdreamer import train as train_mod

    def boom(self, progress=None):
        raise RuntimeError("the env broke at its first step")

    monkeypatch.setattr(train_mod.Trainer, "run_loop", boom)
    runs = tmp_path / "runs"
    with pytest.raises(RuntimeError, match="first step"):
        main(["train", *TINY, "--name", "x", "--runs", str(runs)])
    assert not (runs / "x").exists()


# ------------------------------------------------------------------ run folders
@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """A finished tiny run (Racetrack, size1m) made through the CLI."""
    runs = tmp_path_factory.mktemp("runs")
    assert main(["train", "Racetrack-v0", *TINY, "--name", "race", "--runs", str(runs)]) == 0
    return runs / "race"


def _copy(run: Path, tmp_path: Path) -> Path:
    out = tmp_path / run.name
    shutil.copytree(run, out, ignore=shutil.ignore_patterns(".lock"))
    return out


def test_existing_run_name_is_refused_and_kept(trained, tmp_path, capsys):
    run = _copy(trained, tmp_path)
    before = (run / "config.yaml").read_text()
    rc = main(["train", "Racetrack-v0", *TINY, "--name", run.name, "--runs", str(tmp_path)])
    line = _error_line(capsys)
    assert rc == 2 and f"--resume {run}" in line
    assert (run / "config.yaml").read_text() == before


def test_resume_overrides_merge_into_the_saved_config(trained, tmp_path, capsys):
    run = _copy(trained, tmp_path)
    rc = main(["train", "--resume", str(run), "total_steps=96", "env_kwargs.frame_skip=2",
               "--dry-run"])
    assert rc == 0
    cfg = _dry_run_config(capsys)
    assert cfg["env_kwargs"] == {"max_steps": 10, "frame_skip": 2}  # merged, not replaced
    assert cfg["total_steps"] == 96 and cfg["run_dir"] == str(run)
    assert main(["train", "--resume", str(run), "Racetrack-v0"]) == 2
    assert "continues that run's env" in _error_line(capsys)


def test_a_resumed_budget_is_kept_for_the_next_resume(trained, tmp_path, capsys):
    # resumed to a larger budget, then resumed again without it (after a crash, say): the
    # second resume continues to the new budget (it used to read the first session's 48)
    run = _copy(trained, tmp_path)
    assert main(["train", "--resume", str(run), "total_steps=72"]) == 0
    saved = yaml.safe_load((run / "config.yaml").read_text())["train"]
    assert saved["total_steps"] == 72 and saved["run_dir"] == str(run)
    capsys.readouterr()
    assert main(["train", "--resume", str(run), "--dry-run"]) == 0
    assert _dry_run_config(capsys)["total_steps"] == 72


@pytest.mark.parametrize("damage", ["truncated", "random"])
@pytest.mark.parametrize("command", ["eval", "play"])
def test_damaged_checkpoint_is_one_clear_message(damage, command, trained, tmp_path, capsys):
    run = _copy(trained, tmp_path)
    for ckpt in (run / "checkpoints").glob("*.pt"):
        raw = ckpt.read_bytes()
        ckpt.write_bytes(raw[: len(raw) // 2] if damage == "truncated"
                         else np.random.default_rng(0).bytes(len(raw)))
    extra = ["--gif", str(tmp_path / "p.gif")] if command == "play" else ["--episodes", "1"]
    rc = main([command, str(run), *extra])
    line = _error_line(capsys)
    assert rc == 2
    assert "best.pt is corrupt or truncated" in line
    assert line.count("corrupt or truncated") == 1 and line.count("error") == 1  # once
    for wrong in ("does not fit", "weights_only", "Weights only", "allow_pickle"):
        assert wrong not in line
    assert not (tmp_path / "p.gif").exists()


def test_eval_and_play_on_trained_run_work(trained, tmp_path, capsys):
    run = _copy(trained, tmp_path)
    assert main(["eval", str(run), "--episodes", "1"]) == 0
    assert (run / "eval.json").is_file()
    gif = tmp_path / "gifs" / "race.gif"
    assert main(["play", str(run), "--gif", str(gif)]) == 0
    assert gif.is_file()


@pytest.mark.parametrize("command", ["eval", "play", "diagnose"])
def test_missing_run_path_is_an_error_and_creates_nothing(command, tmp_path, capsys):
    missing = tmp_path / "runs" / "nope"
    assert main([command, str(missing)]) == 2
    assert "does not exist" in _error_line(capsys)
    assert not (tmp_path / "runs").exists()
    plain = tmp_path / "plain"
    plain.mkdir()
    assert main([command, str(plain)]) == 2
    assert "is plain a run folder" in _error_line(capsys).replace(str(tmp_path) + "/", "")
    assert list(plain.iterdir()) == []  # no tb/, checkpoints/ ... made in it


@pytest.mark.parametrize("flag, value", [("--horizon", "0"), ("--rollouts", "-1"),
                                         ("--episodes", "0"), ("--states", "-1"),
                                         ("--horizon", "six")])
def test_diagnose_bad_counts_are_usage_errors(flag, value, tmp_path, capsys):
    # refused while parsing: the run folder is not even looked at, nothing is written
    with pytest.raises(SystemExit) as exit_info:
        main(["diagnose", str(tmp_path), flag, value])
    assert exit_info.value.code == 2
    assert f"argument {flag}: expected a whole number" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_run_without_checkpoint_is_an_error(trained, tmp_path, capsys):
    run = _copy(trained, tmp_path)
    shutil.rmtree(run / "checkpoints")
    assert main(["eval", str(run)]) == 2
    assert "holds no checkpoint yet" in _error_line(capsys)
    assert not (run / "checkpoints").exists()


# ------------------------------------------------------------------ actions
def test_discrete_env_refuses_non_integer_actions():
    env = gym.make("microdreamer/Maze-v0", layout_kwargs={"cells": 2})
    env.reset(seed=0)
    for bad, kind in ((3.7, "a float"), (3.0, "a float"), (np.float32(2), "a float"),
                      (True, "a bool"), ("2", "a str"), (None, "a NoneType"),
                      (np.array([1, 2]), "2 values")):
        with pytest.raises(ValueError, match=re.escape(kind)) as exc:
            env.step(bad)
        assert "not an integer action of Discrete(9)" in str(exc.value)
        assert repr(bad) in str(exc.value) or isinstance(bad, np.ndarray)
    for good in (2, np.int64(2), np.int32(1), np.uint8(3), np.array(4), np.array([5])):
        env.step(good)
    with pytest.raises(ValueError, match=r"action 9 outside Discrete\(9\)"):
        env.step(9)
    env.close()
