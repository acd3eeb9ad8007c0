"""``microdreamer bench check | run | train``: the bench (or, with ``--twin``, its twin).

* ``bench check CONFIG``: every instrument answers (``*IDN?``, the error queue, the
  relay board), a frame arrives (size, rate), every output reads back off.
* ``bench run RUN --config CONFIG``: a trained run's policy on the bench, greedy, for
  ``--episodes``; an annotated video of every episode and a summary in ``RUN/bench/``.
* ``bench train --config CONFIG [key=value ...]``: fine-tune (or train) on the bench with
  the parallel actor/learner and the adaptive ratio (``configs/bench.yaml``); pass
  ``init_checkpoint=runs/SIM/checkpoints/best.pt`` to start from a simulation run, whose
  agent settings are then taken over.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

CONFIGS = Path(__file__).resolve().parent / "configs"


def _config_path(name: str) -> Path:
    p = Path(name)
    if not p.is_file() and (CONFIGS / f"{name}.yaml").is_file():
        p = CONFIGS / f"{name}.yaml"
    return p


def _load(args: argparse.Namespace):
    from .config import BenchConfigError, load_bench_config

    try:
        return load_bench_config(_config_path(args.config), twin=args.twin,
                                 overrides=_overrides(getattr(args, "set", None) or []))
    except BenchConfigError as err:
        raise SystemExit(f"error: {err}") from None


def _overrides(items: list[str]) -> dict[str, Any]:
    from microdreamer.cli import parse_overrides

    return parse_overrides(items)


# ---------------------------------------------------------------------- check
def check(cfg, twin: bool, frames: int = 30) -> dict[str, Any]:
    """Open the bench, query everything, read frames, switch off; a report per part."""
    from .session import Bench

    report: dict[str, Any] = {"config": cfg.source, "twin": twin, "ok": False}
    t0 = time.monotonic()
    bench = Bench.open(cfg, twin=twin)
    try:
        report["open_s"] = round(time.monotonic() - t0, 3)
        gens = []
        for i, g in enumerate(bench.generators):
            entry = {"name": g.name, "idn": g.idn(), "channels": {}}
            g.check_errors()
            for ch in cfg.generators[i].channels:
                entry["channels"][ch] = g.readback(ch)
            gens.append(entry)
        report["generators"] = gens
        board = getattr(bench.driver, "board", None)
        if board is not None:
            report["switch"] = {"kind": "relay", "id": board.identify(),
                                "selected": board.selected}
        else:
            report["switch"] = {"kind": "channels", "map": {str(k): list(v) for k, v in
                                                            cfg.switch.channel_map.items()}}
        t1 = time.monotonic()
        frame, _ = bench.camera.read()
        first = time.monotonic() - t1
        for _ in range(frames - 1):
            bench.camera.read()
        dt = time.monotonic() - t1
        report["camera"] = {"frame_size": list(frame.shape[:2][::-1]),
                            "channels": 1 if frame.ndim == 2 else int(frame.shape[2]),
                            "first_frame_s": round(first, 3),
                            "fps_measured": round(frames / max(dt, 1e-9), 1)}
        bench.all_off()
        off = all(not g.readback(ch)["output"] for i, g in enumerate(bench.generators)
                  for ch in cfg.generators[i].channels)
        report["outputs_off"] = off
        report["ok"] = bool(off)
    finally:
        bench.close()
    return report


def cmd_check(args: argparse.Namespace) -> int:
    """``bench check``: print the report; exit 1 when something does not answer."""
    cfg = _load(args)
    try:
        report = check(cfg, args.twin)
    except Exception as err:  # noqa: BLE001 - the message is the report
        print(f"bench check FAILED ({type(err).__name__}): {err}", file=sys.stderr)
        print("outputs were switched off on the way out", file=sys.stderr)
        return 1
    for g in report["generators"]:
        print(f"generator  {g['name']}: {g['idn']}")
        for ch, rb in g["channels"].items():
            print(f"           channel {ch}: {rb}")
    print(f"switch     {report['switch']}")
    c = report["camera"]
    print(f"camera     {c['frame_size'][0]}x{c['frame_size'][1]} px, {c['channels']} "
          f"channel(s), first frame {c['first_frame_s']} s, {c['fps_measured']} fps")
    print(f"outputs    {'all off' if report['outputs_off'] else 'NOT ALL OFF'}")
    print("bench check OK" if report["ok"] else "bench check FAILED")
    return 0 if report["ok"] else 1


# ---------------------------------------------------------------------- run
def run_policy(env, agent, episodes: int, seed: int = 0,
               log: Any = print) -> dict[str, Any]:
    """Greedy episodes of ``agent`` on ``env``; success, steps, collisions, latency."""
    results = []
    for ep in range(episodes):
        obs, info = env.reset(seed=seed + ep)
        state, first, done = None, np.array([True]), False
        ret, steps, col = 0.0, 0, 0
        while not done:
            action, state = agent.policy({k: v[None] for k, v in obs.items()}, state, first,
                                         greedy=True)
            obs, r, term, trunc, info = env.step(action[0])
            first = np.array([False])
            ret, steps, col = ret + float(r), steps + 1, col + int(info.get("collided", 0))
            done = term or trunc
        results.append({"success": bool(info["is_success"]), "return": ret, "steps": steps,
                        "collisions": col, "lost": bool(info.get("lost", False))})
        log(f"episode {ep + 1}/{episodes}: {'reached' if info['is_success'] else 'missed'} "
            f"in {steps} steps, return {ret:.2f}, {col} collisions")
    lat = np.asarray(getattr(env.unwrapped, "latencies_ms", []) or [np.nan])
    return {"episodes": episodes,
            "success_rate": float(np.mean([r["success"] for r in results])),
            "mean_steps": float(np.mean([r["steps"] for r in results])),
            "mean_return": float(np.mean([r["return"] for r in results])),
            "mean_collisions": float(np.mean([r["collisions"] for r in results])),
            "lost_episodes": int(sum(r["lost"] for r in results)),
            "latency_ms_p50": float(np.nanpercentile(lat, 50)),
            "latency_ms_p95": float(np.nanpercentile(lat, 95)),
            "per_episode": results}


def check_spaces(env, agent_obs_space, agent_act_space, where: str) -> None:
    """The bench env must offer the spaces the policy was trained on."""
    if env.action_space != agent_act_space:
        raise SystemExit(f"error: {where}: the bench's action space {env.action_space} differs "
                         f"from the policy's {agent_act_space}: set env.action_type (and "
                         "amplitude/frequency levels) in the bench YAML as in training")
    for key, space in agent_obs_space.spaces.items():
        if key not in env.observation_space.spaces or \
                env.observation_space[key].shape != space.shape:
            raise SystemExit(f"error: {where}: the policy sees '{key}' {space.shape}, the bench "
                             f"gives {env.observation_space.spaces.get(key)}: set env.obs_size")


def cmd_run(args: argparse.Namespace) -> int:
    """``bench run``: a trained policy on the bench; videos and a summary in RUN/bench/."""
    from microdreamer.cli import _load_run

    from .env import BenchEnv
    from .session import BenchError

    cfg = _load(args)
    _, agent, ckpt = _load_run(args.run)
    out = Path(args.run) / ("bench-twin" if args.twin else "bench")
    env = BenchEnv(cfg, twin=args.twin, video_dir=str(out / "videos"))
    try:
        check_spaces(env, agent.obs_space, agent.act_space, cfg.source)
        summary = run_policy(env, agent, args.episodes, seed=args.seed)
    except BenchError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    finally:
        env.close()
    summary.update(checkpoint=str(ckpt), config=cfg.source, twin=args.twin)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"success {summary['success_rate']:.2f} over {args.episodes} episodes, latency "
          f"p50 {summary['latency_ms_p50']:.1f} ms p95 {summary['latency_ms_p95']:.1f} ms; "
          f"wrote {out / 'summary.json'} and {out / 'videos'}")
    return 0


# ---------------------------------------------------------------------- train
def train_config(config_path: Path, twin: bool, overrides: dict[str, Any], name: str | None,
                 runs: str, preset: str = "bench") -> dict[str, Any]:
    """The TrainConfig mapping of a bench run: the bench preset, the env, the overrides.

    With ``init_checkpoint`` inside a run folder, that run's agent settings (preset and
    overrides) are taken unless given here, so the weights fit.
    """
    import yaml

    from microdreamer.cli import load_config
    from microdreamer.runs import RunDir

    data = load_config(preset, overrides)
    init = data.get("init_checkpoint")
    if init:
        ckpt = Path(init)
        if not ckpt.is_file():
            raise SystemExit(f"error: init_checkpoint '{init}' not found")
        run_cfg = ckpt.resolve().parent.parent / "config.yaml"
        if run_cfg.is_file():
            train = (yaml.safe_load(run_cfg.read_text()) or {}).get("train", {})
            for key in ("preset", "agent"):
                if key not in overrides and key in train:
                    data[key] = train[key]
    if "run_dir" not in data:
        data["run_dir"] = str(Path(runs) / (name or RunDir.new_name(
            "bench-twin" if twin else "bench")))
    data["env"] = "microdreamer/Bench-v0"
    data["env_kwargs"] = {"config": str(config_path.resolve()), "twin": twin,
                          "video_dir": str(Path(data["run_dir"]) / "videos"),
                          **data.get("env_kwargs", {})}
    return data


def cmd_train(args: argparse.Namespace) -> int:
    """``bench train``: train on the bench with the run folder of ``microdreamer train``."""
    from microdreamer.cli import _progress
    from microdreamer.train import TrainConfig, train

    cfg = _load(args)  # validated before anything is created
    overrides = _overrides(args.overrides)
    data = train_config(Path(cfg.source), args.twin, overrides, args.name, args.runs)
    try:
        tcfg = TrainConfig.from_dict(data)
    except (TypeError, ValueError) as err:
        raise SystemExit(f"error: {err}") from None
    print(f"run folder: {tcfg.run_dir} ({'twin' if args.twin else 'bench'}: {cfg.source})")
    summary = train(tcfg, progress=_progress)
    summary.pop("history", None)
    (Path(tcfg.run_dir) / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    return 0


def add_parser(sub) -> None:
    """Add ``bench`` and its subcommands to the ``microdreamer`` parser."""
    p = sub.add_parser("bench", help="the real bench (or --twin): check | run | train",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    bsub = p.add_subparsers(dest="bench_command", required=True)
    shipped = ", ".join(sorted(c.stem for c in CONFIGS.glob("*.yaml")))

    def common(q) -> None:
        q.add_argument("--twin", action="store_true",
                       help="the digital twin behind the same drivers (no hardware)")

    q = bsub.add_parser("check", help="every instrument answers, a frame arrives, outputs off")
    q.add_argument("config", help=f"bench YAML (or a shipped one: {shipped})")
    q.add_argument("--set", nargs="*", default=[], help="bench YAML overrides key=value")
    common(q)
    q.set_defaults(func=cmd_check)

    q = bsub.add_parser("run", help="a trained run's policy on the bench")
    q.add_argument("run", help="run folder (its best checkpoint)")
    q.add_argument("--config", required=True, help=f"bench YAML (shipped: {shipped})")
    q.add_argument("--episodes", type=int, default=10)
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--set", nargs="*", default=[], help="bench YAML overrides key=value")
    common(q)
    q.set_defaults(func=cmd_run)

    q = bsub.add_parser("train", help="fine-tune or train on the bench")
    q.add_argument("overrides", nargs="*", help="TrainConfig overrides key=value "
                   "(init_checkpoint=runs/SIM/checkpoints/best.pt, total_steps=...)")
    q.add_argument("--config", required=True, help=f"bench YAML (shipped: {shipped})")
    q.add_argument("--name", default=None, help="run name (default: bench + time)")
    q.add_argument("--runs", default="runs", help="parent folder of run folders")
    common(q)
    q.set_defaults(func=cmd_train)
