"""Command line: ``microdreamer COMMAND ...`` (see ``microdreamer --help``)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

DEFAULT_ENV = "microdreamer/Maze-v0"


def parse_overrides(items: list[str]) -> dict:
    """``key=value`` pairs to a dict; values parsed as YAML (numbers, bools, lists)."""
    import yaml

    out = {}
    for item in items:
        if "=" not in item:
            raise SystemExit(f"error: override '{item}' is not key=value (e.g. max_steps=200)")
        key, value = item.split("=", 1)
        out[key] = yaml.safe_load(value)
    return out


def cmd_list_envs(args: argparse.Namespace) -> int:
    """Print the registered environment ids with their layouts."""
    import microdreamer  # noqa: F401
    from microdreamer.registration import ENV_IDS

    for name, kwargs in ENV_IDS.items():
        print(f"microdreamer/{name:16s} {kwargs}")
    print("microdreamer/FromMask-v0      path=<mask.png|layout.npz> (your own chip)")
    return 0


def cmd_plan(args: argparse.Namespace) -> int:
    """Run the geodesic planner baseline on an env; write a GIF and a summary JSON."""
    import gymnasium as gym

    import microdreamer  # noqa: F401
    from microdreamer.baselines import run_planner
    from microdreamer.runs import write_gif

    env = gym.make(args.env, **parse_overrides(args.overrides)).unwrapped
    result = run_planner(env, episodes=args.episodes, seed=args.seed, record=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    frames = result.pop("frames")
    write_gif([f.repeat(4, 0).repeat(4, 1) for f in frames], out / "planner.gif", fps=8)
    result["env"] = args.env
    (out / "summary.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    print(f"wrote {out / 'planner.gif'} and {out / 'summary.json'}")
    return 0


CONFIGS = Path(__file__).resolve().parent / "configs"


def load_config(name_or_path: str | None, overrides: dict, env: str | None = None) -> dict:
    """A YAML preset (a name in ``configs/`` or a file) merged with ``key=value`` overrides.

    Dotted keys (``env_kwargs.max_steps=200``) set nested values.
    """
    import yaml

    data: dict = {}
    if name_or_path:
        path = Path(name_or_path)
        if not path.is_file():
            path = CONFIGS / f"{name_or_path}.yaml"
        if not path.is_file():
            known = sorted(p.stem for p in CONFIGS.glob("*.yaml"))
            raise SystemExit(f"error: config '{name_or_path}' is neither a file nor a preset "
                             f"({', '.join(known)})")
        data = yaml.safe_load(path.read_text()) or {}
    if env:
        data["env"] = env if "/" in env else f"microdreamer/{env}"
    for key, value in overrides.items():
        node = data
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return data


def _progress(trainer, record: dict, rate: float) -> None:
    cfg = trainer.cfg
    left = max(cfg.total_steps - trainer.env_steps, 0)
    eta = left / rate if rate > 0 else float("nan")
    success = record.get("train/success_rate", float("nan"))
    ret = record.get("train/return", float("nan"))
    last_eval = trainer.history[-1]["eval/success_rate"] if trainer.history else float("nan")
    print(f"step {trainer.env_steps:>8d}/{cfg.total_steps}  ep {trainer.episodes:>5d}  "
          f"success {success:5.2f} (eval {last_eval:4.2f})  return {ret:7.2f}  "
          f"ratio {trainer.achieved_ratio():6.1f}  {rate:6.1f} steps/s  "
          f"ETA {eta / 60:6.1f} min", flush=True)


def cmd_train(args: argparse.Namespace) -> int:
    """Train an agent (new run, or --resume RUN); write the run folder."""
    import yaml

    from microdreamer.train import TrainConfig, train

    if args.resume:
        if args.env:
            args.overrides.insert(0, args.env)
        run = Path(args.resume)
        config = run / "config.yaml"
        if not config.is_file():
            raise SystemExit(f"error: {config} not found: --resume needs a run folder")
        data = (yaml.safe_load(config.read_text()) or {}).get("train", {})
        data.update(load_config(None, parse_overrides(args.overrides)))
        cfg = TrainConfig.from_dict(data)
    else:
        if args.env and "=" in args.env:  # no env given: the first word is an override
            args.overrides.insert(0, args.env)
            args.env = None
        data = load_config(args.config, parse_overrides(args.overrides), env=args.env)
        if "run_dir" not in data:
            from microdreamer.runs import RunDir

            name = args.name or RunDir.new_name(data.get("env", "run").split("/")[-1].lower())
            data["run_dir"] = str(Path(args.runs) / name)
        try:
            cfg = TrainConfig.from_dict(data)
        except (TypeError, ValueError) as err:
            raise SystemExit(f"error: {err}") from None
    print(f"run folder: {cfg.run_dir}")
    summary = train(cfg, resume=bool(args.resume), progress=_progress)
    summary.pop("history", None)
    (Path(cfg.run_dir) / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    return 0


def _load_run(run: str, spaces: tuple | None = None):
    """Trainer-free loading of a run's agent (best checkpoint, else latest) and config.

    ``spaces`` (observation, action) skips making the run's own env to learn them (a run
    trained on the real bench would open the bench).
    """
    import yaml

    from microdreamer.agent import Agent, AgentConfig
    from microdreamer.runs import CheckpointError, RunDir, load_checkpoint
    from microdreamer.train import TrainConfig, make_env

    rd = RunDir(run)
    if not rd.config_path.is_file():
        raise SystemExit(f"error: {rd.config_path} not found: is {run} a run folder?")
    data = yaml.safe_load(rd.config_path.read_text())
    cfg = TrainConfig.from_dict(data["train"])
    manager = rd.checkpoints()
    path = manager.best() or manager.latest()
    if path is None:
        raise SystemExit(f"error: {rd.checkpoints_dir} holds no checkpoint yet")
    env = make_env(cfg) if spaces is None else None
    obs_space, act_space = spaces or (env.observation_space, env.action_space)
    agent = Agent(obs_space, act_space, AgentConfig(**data["agent"]))
    try:
        agent.load_state_dict(load_checkpoint(path, required=["agent"])["agent"])
    except (ValueError, RuntimeError, KeyError) as err:
        raise CheckpointError(f"{path}: does not fit the run's agent ({err})") from None
    if env is not None:
        env.close()
    return cfg, agent, path


def cmd_eval(args: argparse.Namespace) -> int:
    """Evaluate a run's best checkpoint greedily; print and save the metrics."""
    from microdreamer.train import evaluate

    cfg, agent, path = _load_run(args.run)
    result = evaluate(agent, cfg, args.episodes, seed=args.seed)
    result["checkpoint"] = str(path)
    print(json.dumps(result, indent=2))
    (Path(args.run) / "eval.json").write_text(json.dumps(result, indent=2))
    return 0


def cmd_diagnose(args: argparse.Namespace) -> int:
    """Check a run's world model against its environment; print and save the report."""
    from microdreamer.diagnose import diagnose, summary_lines
    from microdreamer.train import make_env

    cfg, agent, path = _load_run(args.run)
    env = make_env(cfg)
    report = diagnose(agent, env, episodes=args.episodes, states=args.states,
                      horizon=args.horizon, rollouts=args.rollouts, seed=args.seed)
    env.close()
    report["checkpoint"] = str(path)
    (Path(args.run) / "diagnose.json").write_text(json.dumps(report, indent=2))
    print("\n".join(summary_lines(report)))
    print(f"wrote {Path(args.run) / 'diagnose.json'}")
    return 0


def cmd_play(args: argparse.Namespace) -> int:
    """Play one greedy episode of a run's agent and write it as a GIF."""
    from microdreamer.train import evaluate

    cfg, agent, _ = _load_run(args.run)
    result = evaluate(agent, cfg, 1, seed=args.seed, gif_path=Path(args.gif))
    print(f"success {result['eval/success_rate']:.0f}, return {result['eval/return']:.2f}; "
          f"wrote {args.gif}")
    return 0


TRAIN_HELP = """\
Train DreamerV3 on an environment and write runs/<name>/ (config.yaml,
metrics.jsonl, tb/, checkpoints/, replay/, gifs/, plots/).

examples:
  microdreamer train                                   # the default preset (small maze)
  microdreamer train Racetrack-v0 total_steps=100000 train_ratio=128
  microdreamer train Maze-v0 --config quick            # a few-minute smoke run
  microdreamer train FromMask-v0 env_kwargs.path=chip.png
  microdreamer train --resume runs/maze-20261213-101500   # continue after a crash

Keys are TrainConfig fields (see microdreamer/train.py): env, env_kwargs, preset
(tiny|small|medium|large|lab), agent (AgentConfig overrides), num_envs, total_steps,
train_ratio (replayed steps per env step), prefill, eval_every, mode (sync|parallel),
min_ratio, max_ratio, target_success, device, seed_replay, init_checkpoint, ...
"""


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog="microdreamer",
        description="Train and run autonomous ultrasound-driven microrobots (DreamerV3).")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("list-envs", help="list the registered environments")
    p.set_defaults(func=cmd_list_envs)

    p = sub.add_parser("train", help="train an agent", description=TRAIN_HELP,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("env", nargs="?", default=None,
                   help="env id, e.g. Maze-v0 (default: the config's, microdreamer/Maze-v0)")
    p.add_argument("overrides", nargs="*", help="config overrides key=value")
    p.add_argument("--config", default="default",
                   help="YAML preset name (microdreamer/configs: "
                        f"{', '.join(sorted(c.stem for c in CONFIGS.glob('*.yaml')))}) or a path")
    p.add_argument("--name", default=None, help="run name (default: env + time)")
    p.add_argument("--runs", default="runs", help="parent folder of run folders")
    p.add_argument("--resume", default=None, metavar="RUN",
                   help="continue RUN from its last checkpoint and persisted replay")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("eval", help="evaluate a trained run greedily")
    p.add_argument("run")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=123)
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("diagnose", help="check a run's world model against its env",
                       description="Decoder error, reward predictions per reward class and "
                       "imagined vs real returns per action (microdreamer/diagnose.py).")
    p.add_argument("run")
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--states", type=int, default=8)
    p.add_argument("--horizon", type=int, default=6)
    p.add_argument("--rollouts", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_diagnose)

    p = sub.add_parser("play", help="play one episode of a trained run as a GIF")
    p.add_argument("run")
    p.add_argument("--gif", default="play.gif")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_play)

    # Listed for --help; main() hands their arguments to microdreamer.vision.cli.
    sub.add_parser("segment", help="segment a chip photo into a layout (segment --help)")
    sub.add_parser("track", help="track the microrobot in a video (track --help)")

    from microdreamer.bench.cli import add_parser as add_bench_parser

    add_bench_parser(sub)

    p = sub.add_parser("plan", help="run the geodesic planner baseline (privileged state)")
    p.add_argument("env", nargs="?", default=DEFAULT_ENV)
    p.add_argument("overrides", nargs="*", help="env keyword overrides key=value")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/planner")
    p.set_defaults(func=cmd_plan)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``microdreamer`` command."""
    argv = sys.argv[1:] if argv is None else list(argv)
    # The vision commands own their arguments (and --help): hand them over untouched.
    if argv and argv[0] in ("segment", "track"):
        from microdreamer.vision.cli import segment_main, track_main

        return int((segment_main if argv[0] == "segment" else track_main)(argv[1:]) or 0)
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    # key=value overrides may also follow options (train Maze-v0 --name x steps=10).
    if extra:
        if not hasattr(args, "overrides") or any("=" not in e for e in extra):
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
        args.overrides.extend(extra)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
