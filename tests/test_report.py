"""``microdreamer report``: every section of the HTML, embedded images, bad input.

Two micro runs (seeds of one config) are trained in a temp folder beside copies of real
benchmark results; the report of that folder must hold every section, images that decode,
nothing fetched from outside; bad input is one error line, exit 2, and no file written.
"""

from __future__ import annotations

import base64
import json
import re
import shutil
from pathlib import Path

import pytest

from microdreamer.cli import main
from microdreamer.report import ReportError, build_report
from microdreamer.train import TrainConfig, train

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results"
MICRO = dict(deter=32, hidden=32, stoch=4, classes=4, blocks=1, units=32, cnn_depth=4,
             mlp_layers=1)
SECTION_IDS = ["learning-curves", "success", "benchmarks", "training-ratio", "trajectories",
               "episodes", "machine", "commands"]


@pytest.fixture(scope="module")
def results(tmp_path_factory) -> Path:
    """A folder with two seeds of one micro run and copies of three benchmark results."""
    root = tmp_path_factory.mktemp("results")
    for seed in (0, 1):
        train(TrainConfig(env_kwargs={"layout_kwargs": {"cells": 2}, "max_steps": 20},
                          agent=MICRO, num_envs=2, total_steps=120, prefill=40,
                          batch_size=2, batch_length=8, train_ratio=2.0, eval_every=40,
                          eval_episodes=2, log_every=40, checkpoint_every=40, threads=1,
                          seed=seed, run_dir=str(root / "runs" / f"micro-seed{seed}")))
    bench = root / "bench"
    bench.mkdir()
    for name in ("training_ratio", "agent_maze", "recipe"):
        shutil.copy(RESULTS / f"{name}.json", bench)
        if (RESULTS / f"{name}.png").is_file():
            shutil.copy(RESULTS / f"{name}.png", bench)
    return root


def _data_uris(page: str) -> list[tuple[str, bytes]]:
    return [(mime, base64.b64decode(data, validate=True))
            for mime, data in re.findall(r'src="data:([a-z/]+);base64,([A-Za-z0-9+/=]+)"',
                                         page)]


def test_report_holds_every_section_with_embedded_images(results, tmp_path):
    out = build_report([results], tmp_path / "report.html", episodes=2)
    page = out.read_text()
    for sid in SECTION_IDS:
        assert f'<section id="{sid}">' in page, sid
    for heading in ("Learning curves", "Success", "Benchmarks", "Training ratio",
                    "Trajectories", "Episodes", "Machine", "Commands"):
        assert f"<h2>{heading}</h2>" in page
    # Self-contained: every image is a data URI, nothing refers outside the file.
    assert not re.search(r'(src|href)="(?!data:|#)', page)
    images = _data_uris(page)
    pngs = [b for mime, b in images if mime == "image/png"]
    gifs = [b for mime, b in images if mime == "image/gif"]
    assert len(pngs) >= 5 and all(b.startswith(b"\x89PNG\r\n\x1a\n") for b in pngs)
    assert gifs and all(b[:6] in (b"GIF87a", b"GIF89a") for b in gifs)
    for alt in ("learning curves: run folders", "training ratio", "trajectories"):
        assert f'alt="{alt}"' in page
    # The two seeds are one config (a group row), each run a row under it.
    assert "<b>micro</b>" in page and "micro-seed0" in page and "micro-seed1" in page
    # Benchmark headlines as tables, their command lines and machines.
    for name in ("training_ratio", "agent_maze", "recipe"):
        assert f'id="bench-{name}"' in page
    headline = json.loads((RESULTS / "agent_maze.json").read_text())["headline"]
    assert all(f"<th>{k}</th>" in page for k in headline)
    assert "benchmarks/training_ratio.py" in page and "AMD EPYC" in page
    # each run folder's machine.json (written by train) names the machine it trained on
    assert "run micro-seed0" in page and "run micro-seed1" in page
    assert "predate machine.json" not in page
    assert "microdreamer train microdreamer/Maze-v0" in page and "--name micro-seed0-again" in page


def test_cli_report_without_rollouts(results, tmp_path, capsys):
    out = tmp_path / "r.html"
    assert main(["report", str(results / "bench" / "agent_maze.json"), str(results / "runs"),
                 "-o", str(out), "--episodes", "0"]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    page = out.read_text()
    assert "Not rolled out (--episodes 0)" in page and "image/gif" not in page


def _bad_inputs(tmp_path: Path, results: Path) -> dict[str, list[str]]:
    empty = tmp_path / "empty"
    empty.mkdir()
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.json").write_text('{"a": 1}')
    (tmp_path / "plain.json").write_text('{"steps": [1, 2]}')
    (tmp_path / "broken.json").write_text('{"headline": ')
    (tmp_path / "notes.txt").write_text("hello")
    bench = str(results / "bench" / "agent_maze.json")
    return {
        "missing": [str(tmp_path / "nope")],
        "empty folder": [str(empty)],
        "folder of other JSON": [str(other)],
        "not a benchmark": [str(tmp_path / "plain.json")],
        "invalid JSON": [bench, str(tmp_path / "broken.json")],
        "text file": [str(tmp_path / "notes.txt")],
    }


@pytest.mark.parametrize("case", ["missing", "empty folder", "folder of other JSON",
                                  "not a benchmark", "invalid JSON", "text file",
                                  "no output folder", "negative episodes"])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(case, results, tmp_path, capsys):
    bad = _bad_inputs(tmp_path, results)
    out = tmp_path / "report.html"
    args = bad.get(case, [str(results / "bench")])
    extra = []
    if case == "no output folder":
        out = tmp_path / "no" / "such" / "report.html"
    if case == "negative episodes":
        extra = ["--episodes", "-1"]
    before = sorted(p.name for p in tmp_path.rglob("*"))
    assert main(["report", *args, "-o", str(out), *extra]) == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in err
    assert not out.exists() and sorted(p.name for p in tmp_path.rglob("*")) == before


def test_build_report_raises_report_error_for_a_run_folder_without_train_section(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text("foo: 1\n")
    with pytest.raises(ReportError, match="no 'train' section"):
        build_report([run], tmp_path / "r.html")
    assert not (tmp_path / "r.html").exists()


def test_train_command_of_a_run_gives_its_config_again(results, tmp_path, capsys):
    import shlex

    import yaml

    from microdreamer.report import train_command

    run = results / "runs" / "micro-seed1"
    train_cfg = yaml.safe_load((run / "config.yaml").read_text())["train"]
    words = shlex.split(train_command(train_cfg, run))
    assert words[:2] == ["microdreamer", "train"]
    capsys.readouterr()
    assert main([*words[1:], "--dry-run"]) == 0
    printed = capsys.readouterr().out
    again = yaml.safe_load(printed[:printed.index("config OK")])["train"]
    assert again.pop("run_dir").endswith("micro-seed1-again")
    assert again == {k: v for k, v in train_cfg.items() if k != "run_dir"}
