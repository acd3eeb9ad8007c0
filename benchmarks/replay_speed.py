"""Replay speed: add() steps/s by durability mode, sample() batches/s, resume (load) speed.

Steps look like the processed-view envs': a 64x64x3 uint8 image, agent and target xy
(float32), a 4-dim float32 action, reward and flags, from 4 parallel envs (episodes of
200 steps). add() is timed over whole chunks (the .npz chunk writes are included):

* memory:   ``Replay(None)``, no persistence (the floor);
* buffered: ``durable=False``, log writes buffered, reaching the OS on flush/chunk end;
* durable:  ``durable=True`` (default), one unbuffered write per step: survives kill -9;
* fsync:    ``fsync=True``, an fsync per step: survives power loss (the real bench).

sample() draws 16 windows of 64 steps (uniform, respect_episodes, recency=3).

    python benchmarks/replay_speed.py [--quick] [--out FILE]

A full run writes benchmarks/results/replay_speed.json (+ .png); headline: steps/s and
batches/s medians over repeats.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from microdreamer.replay import Replay  # noqa: E402

try:
    from common import machine
except ImportError:  # run as a module from the project root
    from benchmarks.common import machine

RESULTS = ROOT / "benchmarks" / "results"
ENVS = 4
EPISODE = 200


def make_steps(n: int) -> list[dict[str, np.ndarray]]:
    rng = np.random.default_rng(0)
    return [
        {
            "image": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
            "agent_xy": rng.random(2, dtype=np.float32),
            "target_xy": rng.random(2, dtype=np.float32),
            "action": rng.random(4, dtype=np.float32),
            "reward": np.float32(rng.random()),
            "is_first": np.bool_(i % EPISODE == 0),
            "is_terminal": np.bool_(False),
        }
        for i in range(n)
    ]


def time_add(steps: list[dict], n: int, mode: str, workdir: Path) -> float:
    """Steps/s of n add() calls spread over ENVS envs, in a fresh replay."""
    directory = None if mode == "memory" else workdir / mode
    if directory is not None and directory.exists():
        shutil.rmtree(directory)
    kw = {"durable": mode != "buffered", "fsync": mode == "fsync"}
    replay = Replay(directory, capacity=max(n, 1024), chunk_size=1024, **kw)
    t0 = time.perf_counter()
    for i in range(n):
        replay.add(steps[(i // ENVS) % len(steps)], env_index=i % ENVS)
    dt = time.perf_counter() - t0
    replay.close()
    return n / dt


def time_sample(replay: Replay, n: int, **kw) -> float:
    replay.sample(16, 64, **kw)  # builds the valid-start index once
    t0 = time.perf_counter()
    for _ in range(n):
        replay.sample(16, 64, **kw)
    return n / (time.perf_counter() - t0)


def plot(result: dict, path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 3.2), dpi=110)
    FigureCanvasAgg(fig)
    a, b = fig.subplots(1, 2)
    add = result["add_steps_per_s"]
    a.bar(list(add), [add[k]["median"] for k in add], color="tab:blue")
    a.set_yscale("log")
    a.set_ylabel("add() steps/s (log)")
    a.set_title("add(), 64x64x3 images, 4 envs")
    smp = result["sample_batches_per_s"]
    b.bar(list(smp), [smp[k]["median"] for k in smp], color="tab:orange")
    b.set_ylabel("sample(16, 64) batches/s")
    b.set_title(f"sample(), {result['sample_replay_steps']} steps held")
    fig.tight_layout()
    fig.savefig(path)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="smoke run (seconds; not quoted)")
    p.add_argument("--out", type=Path, default=None, help="JSON output path")
    args = p.parse_args(argv)
    t0 = time.time()
    repeats = 1 if args.quick else 3
    n_add = 4096 if args.quick else 40960
    n_fsync = 200 if args.quick else 1000
    n_sample = 20 if args.quick else 200
    steps = make_steps(2000)
    workdir = Path(tempfile.mkdtemp(prefix="replay_speed_"))
    try:
        add: dict[str, dict] = {}
        for mode in ("memory", "buffered", "durable", "fsync"):
            n = n_fsync if mode == "fsync" else n_add
            runs = [time_add(steps, n, mode, workdir) for _ in range(repeats)]
            add[mode] = {"median": round(float(np.median(runs))), "runs": [round(r) for r in runs],
                         "steps": n, "us_per_step": round(1e6 / float(np.median(runs)), 1)}
            print(f"add {mode:9s} {add[mode]['median']:>8} steps/s "
                  f"({add[mode]['us_per_step']} us/step)", flush=True)

        # A replay to sample from (and to time resuming): the durable run's directory.
        directory = workdir / "durable"
        t1 = time.perf_counter()
        replay = Replay.load(directory, capacity=10**6, seed=0)
        load_s = time.perf_counter() - t1
        held = len(replay)
        smp: dict[str, dict] = {}
        for name, kw in (("uniform", {}), ("respect_episodes", {"respect_episodes": True})):
            runs = [time_sample(replay, n_sample, **kw) for _ in range(repeats)]
            smp[name] = {"median": round(float(np.median(runs)), 1),
                         "runs": [round(r, 1) for r in runs]}
        replay.recency = 3.0
        runs = [time_sample(replay, n_sample) for _ in range(repeats)]
        smp["recency=3"] = {"median": round(float(np.median(runs)), 1),
                            "runs": [round(r, 1) for r in runs]}
        replay.close()
        for k, v in smp.items():
            print(f"sample {k:17s} {v['median']:>7} batches/s", flush=True)
        print(f"load {held} steps in {load_s:.2f} s", flush=True)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)

    headline = {
        "add_steps_per_s_durable": add["durable"]["median"],
        "add_steps_per_s_buffered": add["buffered"]["median"],
        "add_steps_per_s_memory": add["memory"]["median"],
        "add_steps_per_s_fsync": add["fsync"]["median"],
        "sample_batches_per_s_16x64": smp["uniform"]["median"],
        "load_steps_per_s": round(held / load_s),
    }
    out = args.out or RESULTS / ("replay_speed_quick.json" if args.quick else "replay_speed.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {
        "headline": headline,
        "add_steps_per_s": add,
        "sample_batches_per_s": smp,
        "sample_replay_steps": held,
        "load_s": round(load_s, 3),
        "setup": {"envs": ENVS, "chunk_size": 1024, "episode_len": EPISODE,
                  "step": "image 64x64x3 uint8, agent_xy/target_xy (2,) f32, action (4,) f32, "
                          "reward f32, is_first/is_terminal bool",
                  "repeats": repeats, "quick": args.quick,
                  "disk": f"temp folder on {tempfile.gettempdir()} (removed after)"},
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "machine": machine(),
        "wall_s": round(time.time() - t0, 1),
    }
    png = out.with_suffix(".png")
    plot(result, png)
    result["plot"] = str(png.relative_to(ROOT) if png.is_relative_to(ROOT) else png)
    out.write_text(json.dumps(result, indent=1))
    print(f"headline {headline} -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
