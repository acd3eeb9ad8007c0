"""mode=ray (Ray env actors, one learner) and the sweep helper, on a local 2-CPU Ray.

The Ray tests share one local Ray (starting it and each worker process, which imports
torch, costs most of this file's time); they are skipped when Ray is not installed. The
bad-input tests need no Ray.
"""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from microdreamer.cli import main
from microdreamer.distributed import RAY_MISSING, ray_available
from microdreamer.train import ConfigError, TrainConfig, train

torch.set_num_threads(1)

MICRO = dict(deter=32, hidden=32, stoch=4, classes=4, blocks=1, units=32, cnn_depth=4,
             mlp_layers=1)
ENV_KW = {"layout_kwargs": {"cells": 2}, "max_steps": 30}
needs_ray = pytest.mark.skipif(not ray_available(),
                               reason="Ray is not installed (pip install 'microdreamer[ray]')")


def tiny(run_dir: Path, **kw) -> dict:
    base = dict(env_kwargs=ENV_KW, agent=MICRO, num_envs=1, total_steps=160, prefill=48,
                batch_size=2, batch_length=8, train_ratio=4.0, eval_every=10_000,
                eval_episodes=1, log_every=40, checkpoint_every=80, threads=1,
                run_dir=str(run_dir))
    base.update(kw)
    return base


@pytest.fixture(scope="module")
def local_ray():
    import ray

    ray.init(num_cpus=2, include_dashboard=False, logging_level="warning")
    yield ray
    ray.shutdown()


def streams(replay_dir: Path) -> dict[str, dict[str, np.ndarray]]:
    """Every env stream in a replay folder: its chunk files in order, concatenated."""
    parts: dict[str, list[tuple[int, dict]]] = {}
    for path in replay_dir.glob("*.npz"):
        prefix, _, index = path.stem.rpartition("-")
        with np.load(path) as z:
            parts.setdefault(prefix, []).append((int(index), {k: z[k] for k in z.files}))
    out = {}
    for prefix, chunks in parts.items():
        chunks.sort(key=lambda c: c[0])
        out[prefix] = {k: np.concatenate([c[k] for _, c in chunks]) for k in chunks[0][1]}
    return out


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: "), err
    return err


def test_bad_ray_inputs_give_one_line_and_create_nothing(tmp_path, capsys):
    with pytest.raises(ConfigError, match=r"^ray_actors=0 must be >= 1: e\.g\. ray_actors=4$"):
        TrainConfig(mode="ray", ray_actors=0)
    for bad, says in ((["ray_actors=0"], "ray_actors=0 must be >= 1"),
                      (["ray_actors=two"], "ray_actors='two' is not an integer"),
                      (["ray_address=''"], "ray_address is empty"),
                      (["mode=rey"], "mode=ray")):
        assert main(["train", "mode=ray", *bad, "--runs", str(tmp_path), "--name", "x"]) == 2
        assert says in _one_error_line(capsys)
    for args, says in ((["quick", "--seeds", "0,x"], "is not a whole number"),
                       (["quick", "--seeds", "1,1"], "distinct"),
                       (["no-such-config"], "neither a file nor a preset"),
                       (["total_steps=10"], "at least one CONFIG")):
        assert main(["sweep", *args, "--runs", str(tmp_path), "--name", "sw"]) == 2
        assert says in _one_error_line(capsys)
    assert list(tmp_path.iterdir()) == []


def test_mode_ray_without_ray_is_a_config_error(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    assert not ray_available()
    assert main(["train", "mode=ray", "--runs", str(tmp_path), "--name", "x"]) == 2
    assert _one_error_line(capsys) == f"error: {RAY_MISSING}"
    cfg = TrainConfig(**tiny(tmp_path / "direct", mode="ray"))
    with pytest.raises(ConfigError, match=r"needs Ray: pip install 'microdreamer\[ray\]'"):
        train(cfg)
    assert main(["sweep", "quick", "--runs", str(tmp_path), "--name", "sw"]) == 2
    assert "sweep needs Ray" in _one_error_line(capsys)
    assert list(tmp_path.iterdir()) == []


@needs_ray
def test_ray_mode_trains_into_one_run_folder(local_ray, tmp_path):
    cfg = tiny(tmp_path / "unused", mode="ray", ray_actors=2, min_ratio=2.0, max_ratio=6.0)
    cfg.pop("run_dir")
    config = tmp_path / "ray.yaml"
    config.write_text(yaml.safe_dump(cfg))
    # Through the CLI, as a user starts it: config check, run folder, summary.json.
    assert main(["train", "--config", str(config), "--runs", str(tmp_path), "--name",
                 "ray"]) == 0
    run = tmp_path / "ray"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["env_steps"] == cfg["total_steps"] and summary["updates"] > 0
    assert summary["ray_actors"] == 2 and summary["actor_restarts"] == 0
    assert min(summary["actor_env_steps"]) > 0
    # The actors are held below min_ratio and the learner trains up to it at the end; it
    # trains only while at most the target (<= max_ratio), so it ends at most one update
    # (B*T replayed steps over the post-prefill steps) above max_ratio.
    one_update = 2 * 8 / (summary["env_steps"] - cfg["prefill"])
    assert 2.0 <= summary["train_ratio_achieved"] <= 6.0 + one_update, summary
    assert (run / "config.yaml").is_file() and list((run / "checkpoints").glob("ckpt-*.pt"))
    assert list((run / "gifs").glob("*.gif")) and (run / "plots" / "curves.png").is_file()
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert any("eval/success_rate" in r for r in lines)
    assert any("train_ratio_achieved" in r for r in lines)
    # One replay stream per actor env (slots e000, e001), each env's steps in order.
    found = streams(run / "replay")
    assert sorted(p.rpartition("-")[2] for p in found) == ["e000", "e001"]
    assert sorted(len(s["_t"]) for s in found.values()) == sorted(summary["actor_env_steps"])
    for s in found.values():
        assert s["is_first"][0] and np.all(np.diff(s["_t"]) > 0)
        # The target moves only when an episode starts: no other env's steps inside.
        moved = np.any(s["target_xy"][1:] != s["target_xy"][:-1], axis=-1)
        assert not np.any(moved & ~s["is_first"][1:])
        assert np.all(s["is_first"][1:][s["is_terminal"][:-1]])
        assert np.all(s["action"][s["is_first"]] == 0)


@needs_ray
def test_sweep_runs_configs_as_ray_tasks(local_ray, tmp_path):
    from microdreamer.distributed import sweep

    configs = [tiny(tmp_path / f"seed{s}", seed=s, total_steps=64) for s in (0, 1)]
    summaries = sweep(configs)
    assert [s["run_dir"] for s in summaries] == [str((tmp_path / f"seed{s}").resolve())
                                                for s in (0, 1)]
    for s in summaries:
        assert s["env_steps"] == 64 and s["updates"] > 0
        written = json.loads((Path(s["run_dir"]) / "summary.json").read_text())
        assert written["env_steps"] == 64 and "history" not in written


@needs_ray
@pytest.mark.slow
def test_ray_mode_resumes(local_ray, tmp_path):
    cfg = tiny(tmp_path / "run", mode="ray", ray_actors=2, min_ratio=2.0, max_ratio=6.0,
               total_steps=96)
    first = train(TrainConfig(**cfg))
    assert main(["train", "--resume", cfg["run_dir"], "total_steps=160"]) == 0
    summary = json.loads((Path(cfg["run_dir"]) / "summary.json").read_text())
    assert summary["env_steps"] == 160 and summary["updates"] > first["updates"]
    # The resumed session's actors open fresh streams, as every mode does after a resume.
    found = streams(Path(cfg["run_dir"]) / "replay")
    assert len(found) == 4 and sum(len(s["_t"]) for s in found.values()) == 160


@needs_ray
def test_readme_sweep_line(local_ray, tmp_path, monkeypatch):
    """The README's `sweep` line as written, with a tiny agent and budget appended."""
    monkeypatch.chdir(tmp_path)
    readme = Path(__file__).resolve().parents[1] / "README.md"
    line = next(x for x in readme.read_text().splitlines() if x.startswith("microdreamer sweep "))
    argv = line.split("#")[0].split()[1:]
    small = {k: v for k, v in tiny(tmp_path).items() if k not in ("run_dir", "env_kwargs")}
    assert main([*argv, *(f"{k}={json.dumps(v)}" for k, v in small.items()),
                 "total_steps=64"]) == 0
    name = argv[argv.index("--name") + 1]
    summaries = json.loads((tmp_path / "runs" / name / "sweep.json").read_text())
    assert len(summaries) == 2 and all(s["env_steps"] == 64 for s in summaries)
