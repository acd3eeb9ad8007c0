"""benchmarks/generalisation.py: the family split and a quick run as written."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import generalisation  # noqa: E402
from common import LAB_CHIPS  # noqa: E402

from microdreamer.envs import MicroRobotEnv  # noqa: E402


def test_family_holds_out_distinct_mazes_of_known_sizes():
    seen, unseen = generalisation.family([(2, 2), (3, 2)], holdout=1, per_size=6)
    labels = [generalisation.label(s) for s in seen + unseen]
    assert len(set(labels)) == len(labels)
    # 2x2 has only two distinct mazes: both are trained on, none held out
    assert [generalisation.label(s) for s in unseen] == [
        lab for lab in labels if lab.startswith("maze3x2")][-1:]
    assert sum(lab.startswith("maze2x2") for lab in labels) == 2
    # held out means another wall layout, not just another seed of the same maze
    walls = {generalisation.label(s): MicroRobotEnv(**s).layout.mask.tobytes()
             for s in seen + unseen}
    assert len(set(walls.values())) == len(walls)


needs_chips = pytest.mark.skipif(not (LAB_CHIPS / "maze_1.png").is_file(),
                                 reason="../shared/data/chips (the lab's chip maps) is not "
                                        "beside this checkout")


@needs_chips
def test_the_lab_chips_join_the_family_with_the_last_held_out():
    seen, unseen = generalisation.chip_members("maze_1, 4_squares,maze_2", holdout=1)
    assert [generalisation.label(s) for s in seen] == ["maze_1", "4_squares"]
    assert [generalisation.label(s) for s in unseen] == ["maze_2"]
    assert all(s["max_steps"] == 400 and Path(s["layout"]).is_file() for s in seen + unseen)
    assert generalisation.chip_members("", holdout=1) == ([], [])
    with pytest.raises(SystemExit, match="no chip mask 'maze_9'.*one of 4_squares"):
        generalisation.chip_members("maze_1,maze_9", holdout=1)
    with pytest.raises(SystemExit, match="leaves none of the 1 chips to train on"):
        generalisation.chip_members("maze_1", holdout=1)


def test_bad_size_is_refused():
    with pytest.raises(SystemExit, match="not COLSxROWS"):
        generalisation.parse_size("3by2")


@needs_chips
def test_quick_run_as_written(tmp_path):
    # README: python benchmarks/generalisation.py (here its --quick smoke form)
    out = tmp_path / "generalisation.json"
    run = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "generalisation.py"),
                          "--quick", "--sizes", "2x2,3x2", "--chips", "maze_1,4_squares",
                          "--out", str(out)],
                         capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-2000:]
    record = json.loads(out.read_text())
    head = record["headline"]
    assert set(record["detail"]["seen"]) and set(record["detail"]["unseen"])
    assert not set(record["detail"]["seen"]) & set(record["detail"]["unseen"])
    assert head["finetune_maze"] in record["detail"]["unseen"]
    assert head["budget"] == 600 and head["finetune_budget"] == 600
    for key in ("seen_success", "unseen_success"):
        assert 0.0 <= head[key] <= 1.0
    assert np.isclose(head["seen_success"], np.mean(
        [v["success"] for v in record["detail"]["seen"].values()]), atol=1e-3)
    assert out.with_suffix(".png").stat().st_size > 0
    # random actions and the planner on the same mazes and episodes, beside the agent
    ref = record["detail"]["reference"]
    assert set(ref["planner"]["seen"]) == set(record["detail"]["seen"])
    assert head["planner_seen"] == ref["planner"]["seen_success"]
    assert {"random_seen", "random_unseen", "planner_unseen"} <= set(head)
    # the lab's chips: one trained on, the last held out and scored on its own
    assert "maze_1" in record["detail"]["seen"] and "4_squares" in record["detail"]["unseen"]
    assert head["unseen_chip_success"] == record["detail"]["unseen"]["4_squares"]["success"]


def test_reference_only_evaluates_the_baselines_without_training(tmp_path):
    out = tmp_path / "reference.json"
    run = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "generalisation.py"),
                          "--reference-only", "--episodes", "4", "--sizes", "2x2,3x2",
                          "--out", str(out)],
                         capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-2000:]
    record = json.loads(out.read_text())
    assert record["detail"]["episodes_per_maze"] == 4 and "train" not in run.stdout
    # the planner knows the maze: it beats random actions on the mazes it is shown
    assert record["headline"]["planner_seen"] > record["headline"]["random_seen"]
