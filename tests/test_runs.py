"""Run folders: config, metrics, checkpoints (atomic, weights_only, keep-last/best), plots, GIFs."""

from __future__ import annotations

import dataclasses
import json

import imageio.v3 as iio
import numpy as np
import pytest
import torch

from microdreamer import runs
from microdreamer.runs import (
    CheckpointError,
    CheckpointManager,
    MetricsLogger,
    RunDir,
    load_checkpoint,
    plot_curves,
    read_metrics,
    save_checkpoint,
    write_gif,
)


@dataclasses.dataclass
class Cfg:
    env: str = "microdreamer/Maze-v0"
    ratio: float = 512.0
    sizes: tuple = (64, 64)


def test_run_dir_layout_and_config(tmp_path):
    run = RunDir(tmp_path / "runs" / RunDir.new_name("maze v0/x"))
    for sub in ("tb", "checkpoints", "replay", "gifs", "plots"):
        assert (run.path / sub).is_dir()
    assert run.name.startswith("maze-v0-x-")
    run.write_config(Cfg())
    assert run.read_config() == {"env": "microdreamer/Maze-v0", "ratio": 512.0, "sizes": [64, 64]}
    assert RunDir(run.path).read_config()["ratio"] == 512.0  # reopening (resume) keeps it
    with pytest.raises(FileNotFoundError, match="config.yaml"):
        RunDir(tmp_path / "empty").read_config()


def test_metrics_jsonl_and_tensorboard(tmp_path):
    run = RunDir(tmp_path / "run")
    with run.logger() as log:
        log.log(10, {"eval/return": np.float32(1.5), "loss": float("nan"), "n": np.int64(3),
                     "lr": torch.tensor(0.1), "note": "ok"})
        log.log(20, {"eval/return": 2.0})
    recs = read_metrics(run.metrics_path)
    assert recs[0]["step"] == 10 and recs[0]["eval/return"] == 1.5 and recs[0]["loss"] is None
    assert recs[0]["n"] == 3 and abs(recs[0]["lr"] - 0.1) < 1e-6 and recs[1]["step"] == 20
    assert list(run.tb_dir.glob("events.out.tfevents.*"))
    # A run killed mid-line: the partial line is skipped and appending starts a fresh line.
    with open(run.metrics_path, "a") as f:
        f.write('{"step": 30, "eval/ret')
    with MetricsLogger(run.metrics_path) as log:
        log.log(40, {"eval/return": 4.0})
    assert [r["step"] for r in read_metrics(run.metrics_path)] == [10, 20, 40]


def test_checkpoint_round_trip_converts_numpy(tmp_path):
    state = {"nets": {"w": torch.randn(3, 2)}, "obs_norm": np.arange(4, dtype=np.float32),
             "step": np.int64(7), "name": "maze", "hist": [1.0, 2.0, {"a": (1, 2)}]}
    path = save_checkpoint(tmp_path / "c.pt", state)
    out = load_checkpoint(path, required=["nets", "step"])
    assert torch.equal(out["nets"]["w"], state["nets"]["w"])
    assert isinstance(out["obs_norm"], torch.Tensor) and out["obs_norm"].tolist() == [0, 1, 2, 3]
    assert out["step"] == 7 and out["name"] == "maze" and out["hist"][2]["a"] == (1, 2)
    with pytest.raises(TypeError, match=r"state\['bad'\]"):
        save_checkpoint(tmp_path / "d.pt", {"bad": object()})


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    path = save_checkpoint(tmp_path / "c.pt", {"v": torch.tensor(1)})

    def broken_save(obj, f):  # dies halfway through writing
        f.write(b"PK\x03\x04 partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(path, {"v": torch.tensor(2)})
    monkeypatch.undo()
    assert load_checkpoint(path)["v"].item() == 1  # the old checkpoint is intact
    assert [p.name for p in tmp_path.iterdir()] == ["c.pt"]  # no temp file left behind


def test_corrupt_truncated_and_foreign_checkpoints_name_the_file(tmp_path):
    path = save_checkpoint(tmp_path / "ckpt.pt", {"nets": {"w": torch.zeros(1000)}})
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CheckpointError, match="ckpt.pt.*corrupt or truncated"):
        load_checkpoint(path)
    path.write_bytes(b"garbage" * 10)
    with pytest.raises(CheckpointError, match="ckpt.pt"):
        load_checkpoint(path)
    torch.save({"w": torch.zeros(1)}, path)
    with pytest.raises(CheckpointError, match="not a microdreamer checkpoint"):
        load_checkpoint(path)
    save_checkpoint(path, {"nets": {}})
    with pytest.raises(CheckpointError, match=r"lacks \['opts'\]"):
        load_checkpoint(path, required=["nets", "opts"])
    with pytest.raises(CheckpointError, match="missing.pt does not exist"):
        load_checkpoint(tmp_path / "missing.pt")


def test_checkpoint_manager_keeps_last_k_and_best(tmp_path):
    mgr = CheckpointManager(tmp_path, keep_last=2)
    assert mgr.latest() is None and mgr.best() is None and mgr.load_latest() is None
    for step, score in [(100, 0.2), (200, 0.9), (300, 0.5), (400, float("nan"))]:
        mgr.save({"step": step}, step=step, score=score)
    assert [p.name for p in mgr.checkpoints()] == ["ckpt-000000300.pt", "ckpt-000000400.pt"]
    assert mgr.latest().name == "ckpt-000000400.pt"
    assert load_checkpoint(mgr.best())["step"] == 200 and mgr.best_info["score"] == 0.9
    path, state = mgr.load_latest()
    assert state["step"] == 400
    # A new manager (a resumed run) knows the best score: a worse one does not replace it.
    again = CheckpointManager(tmp_path, keep_last=2)
    again.save({"step": 500}, step=500, score=0.8)
    assert load_checkpoint(again.best())["step"] == 200
    low = CheckpointManager(tmp_path / "low", mode="min")
    low.save({"step": 1}, 1, score=3.0)
    low.save({"step": 2}, 2, score=1.0)
    assert low.best_info["step"] == 2
    json.loads((tmp_path / "best.json").read_text())


def test_plot_curves_writes_png(tmp_path):
    metrics = tmp_path / "metrics.jsonl"
    with MetricsLogger(metrics) as log:
        for s in range(0, 500, 50):
            log.log(s, {"eval/return": s / 10, "eval/success_rate": s / 500, "train/loss": 1.0})
    out = plot_curves(metrics, tmp_path / "plots" / "curves.png", title="maze")
    img = iio.imread(out)
    assert img.ndim == 3 and img.shape[0] > 200
    assert plot_curves(tmp_path / "none.jsonl", tmp_path / "empty.png").is_file()
    assert plot_curves(metrics, tmp_path / "loss.png", keys=["train/loss"]).is_file()


def test_write_gif(tmp_path):
    frames = [np.random.default_rng(i).random((16, 16, 3)) for i in range(6)]
    path = write_gif(frames, tmp_path / "gifs" / "ep.gif", fps=12, scale=2)
    gif = iio.imread(path)
    assert gif.shape == (6, 32, 32, 3)
    write_gif([np.zeros((8, 8), np.uint8)] * 2, tmp_path / "gray.gif")
    with pytest.raises(ValueError, match="frame 1"):
        write_gif([np.zeros((8, 8, 3)), np.zeros((9, 8, 3))], tmp_path / "bad.gif")
    with pytest.raises(ValueError, match="no frames"):
        write_gif([], tmp_path / "none.gif")
    assert not list(tmp_path.glob(".*.tmp"))
    assert runs.__all__


def test_run_folder_records_every_machine_it_ran_on(tmp_path):
    from microdreamer.runs import ISA_FLAGS, RunDir, machine_info, read_machines

    run = RunDir(tmp_path / "r")
    assert run.machines() == [] and read_machines(tmp_path / "missing") == []
    run.record_machine(env_step=0)
    run.record_machine(env_step=4000)  # a resume on another (here: the same) machine
    entries = read_machines(run.path)
    assert [e["env_step"] for e in entries] == [0, 4000]
    here = machine_info()
    assert entries[0]["cpu"] == here["cpu"] and entries[0]["cores"] == here["cores"]
    assert set(entries[0]["isa"]) <= set(ISA_FLAGS) and "started" in entries[0]
    run.machine_path.write_text("{not json")
    assert run.machines() == []  # unreadable: no machine, no traceback
