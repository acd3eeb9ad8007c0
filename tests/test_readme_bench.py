"""The README's bench guide runs as written (shortened: fewer episodes and steps)."""

import re
import shlex
from pathlib import Path

import pytest

from microdreamer.bench import session as session_mod
from microdreamer.cli import main
from microdreamer.train import TrainConfig, train

README = Path(__file__).resolve().parents[1] / "README.md"
# Appended to each command so the test stays short; the commands are otherwise verbatim.
SHORTEN = {"run": ["--episodes", "1", "--set", "env.max_steps=15"],
           "train": ["total_steps=60", "prefill=30", "eval_every=100000", "eval_episodes=1",
                     "mode=sync", "batch_size=2", "batch_length=8", "train_ratio=1",
                     "env_kwargs.overrides={env.max_steps: 15}"],
           "check": [],
           "sweep": ["--minutes", "0.05", "--set", "env.max_steps=15"]}


def bench_commands() -> list[str]:
    text = README.read_text()
    blocks = re.findall(r"```bash\n(.*?)```", text, flags=re.S)
    cmds = []
    for block in blocks:
        for line in block.splitlines():
            line = line.split("#", 1)[0].strip()
            if line.startswith("microdreamer bench "):
                cmds.append(line)
    return cmds


def test_readme_shows_the_bench_guide():
    cmds = bench_commands()
    assert {shlex.split(c)[2] for c in cmds} == {"check", "run", "train", "sweep"}, cmds


def test_readme_bench_commands_run(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    # `microdreamer train --name maze-sim` (the default run) stands in as a tiny run here.
    train(TrainConfig(env="microdreamer/Maze-v0",
                      env_kwargs={"layout_kwargs": {"cells": 2}, "max_steps": 60},
                      preset="tiny", agent={"encoder_keys": ["agent_xy", "target_xy"],
                                            "decoder_keys": ["agent_xy", "target_xy"]},
                      num_envs=2, total_steps=60, prefill=60, eval_every=10**9,
                      eval_episodes=1, run_dir="runs/maze-sim"))
    assert Path("runs/maze-sim/checkpoints").is_dir()
    for cmd in bench_commands():
        argv = shlex.split(cmd)[1:]
        argv += SHORTEN[argv[1]]
        assert main(argv) == 0, cmd
        assert not session_mod._SESSIONS, f"{cmd} left the bench open"
    # The guide's calibrate line on the sweep it just recorded (a quick fit).
    calibrate = next(line for line in README.read_text().splitlines()
                     if line.startswith("microdreamer calibrate "))
    assert main([*shlex.split(calibrate.split("#")[0])[1:], "--quick", "--minutes", ""]) == 0
    assert Path("physics.yaml").is_file()
    assert Path("runs/maze-sim/bench-twin/summary.json").is_file()
    assert Path("runs/maze-twin/config.yaml").is_file()
    assert list(Path("runs/maze-twin/videos").glob("episode_*.mp4"))


@pytest.mark.parametrize("cmd", bench_commands())
def test_readme_commands_parse(cmd):
    from microdreamer.cli import build_parser

    args, extra = build_parser().parse_known_args(shlex.split(cmd)[1:])
    assert args.bench_command in ("check", "run", "train", "sweep")
