"""Command line: ``microdreamer COMMAND ...`` (see ``microdreamer --help``).

Exit status: 0 done; 2 bad input (a usage error, a config value, env, preset or file
that cannot work, a missing run folder, an unreadable checkpoint): one ``error: ...``
line on stderr, nothing created or changed; 1 a command that ran and failed (``track``
when the robot was never found, the ``bench`` commands' errors). A traceback means a bug.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path

DEFAULT_ENV = "microdreamer/Maze-v0"


class CLIError(Exception):
    """Bad input to a command: ``main`` prints ``error: <message>`` and returns 2.

    Raised before anything is created or changed (see the README's "Reliability").
    """


def parse_overrides(items: list[str]) -> dict:
    """``key=value`` pairs to a dict; values parsed as YAML (numbers, bools, lists)."""
    import yaml

    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip() or any(not part for part in key.split(".")):
            raise CLIError(f"override '{item}' is not key=value (e.g. max_steps=200, "
                           "env_kwargs.max_steps=200)")
        try:
            out[key.strip()] = yaml.safe_load(value)
        except yaml.YAMLError as err:
            problem = getattr(err, "problem", None) or str(err).splitlines()[0]
            raise CLIError(f"override {item}: the value is not valid YAML ({problem}); quote "
                           "text with brackets, colons or a leading * & !") from None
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
    from microdreamer.envs import MicroRobotEnv
    from microdreamer.runs import write_gif
    from microdreamer.train import ConfigError, TrainConfig, describe_env_failure, resolve_env_id

    args.env = resolve_env_id(args.env)
    kwargs = apply_overrides({}, parse_overrides(args.overrides))
    try:
        env = gym.make(args.env, **kwargs).unwrapped
    except Exception as err:  # the env's own message, in one line
        raise ConfigError(describe_env_failure(TrainConfig(env=args.env, env_kwargs=kwargs), err)
                          ) from None
    if not isinstance(env, MicroRobotEnv):
        env.close()
        raise CLIError(f"plan needs a simulated microdreamer env (its layout and physics); "
                       f"{args.env} is not one")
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


def read_config_file(name_or_path: str) -> dict:
    """The mapping in a YAML preset (a name in ``configs/``) or file; CLIError names the file."""
    import yaml

    path = Path(name_or_path)
    if not path.is_file():
        path = CONFIGS / f"{name_or_path}.yaml"
    if not path.is_file():
        known = sorted(p.stem for p in CONFIGS.glob("*.yaml"))
        raise CLIError(f"config '{name_or_path}' is neither a file nor a preset "
                       f"({', '.join(known)})")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(err, "problem", None) or str(err).splitlines()[0]
        raise CLIError(f"{path}: YAML syntax error{where}: {problem}") from None
    except (OSError, UnicodeDecodeError) as err:
        raise CLIError(f"{path}: cannot be read ({err})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise CLIError(f"{path}: a config holds TrainConfig keys (env: ..., total_steps: ...), "
                       f"not a {type(data).__name__}")
    return data


def _same_env(a: str, b: str) -> bool:
    from microdreamer.train import ConfigError, resolve_env_id

    try:
        return resolve_env_id(a) == resolve_env_id(b)
    except ConfigError:
        return a == b


def apply_overrides(data: dict, overrides: dict) -> dict:
    """Set ``overrides`` in ``data`` (in place); dotted keys (``env_kwargs.max_steps``) set
    nested values and keep the mapping's other keys."""
    for key, value in overrides.items():
        node = data
        *parents, leaf = key.split(".")
        for i, part in enumerate(parents):
            child = node.setdefault(part, {})
            if child is None:
                child = node[part] = {}
            if not isinstance(child, dict):
                where = ".".join(parents[: i + 1])
                raise CLIError(f"override {key}: {where} is {child!r}, not a mapping; set "
                               f"{where}=... instead")
            node = child
        node[leaf] = value
    return data


ENV_SHORTHANDS = ("physics", "randomize")


def load_config(name_or_path: str | None, overrides: dict, env: str | None = None,
                notes: list[str] | None = None) -> dict:
    """A YAML preset (a name in ``configs/`` or a file) merged with ``key=value`` overrides.

    Dotted keys (``env_kwargs.max_steps=200``) set nested values. ``env`` (or an ``env=``
    override) names the environment: any registered Gymnasium id, or a ``microdreamer/``
    one without its namespace (``Maze-v0``). A preset's ``env_kwargs`` belong to the
    preset's own env: when another env is named they are dropped (a note is added to
    ``notes``), so that env runs with its own defaults plus the ``env_kwargs.*``
    overrides given here; for an env outside ``microdreamer/`` the preset's
    ``agent.encoder_keys`` / ``decoder_keys`` (microdreamer observation keys) are dropped
    too. ``physics=`` and ``randomize=`` are short for ``env_kwargs.physics=`` and
    ``env_kwargs.randomize=``.
    """
    from microdreamer.train import resolve_env_id

    data = read_config_file(name_or_path) if name_or_path else {}
    # Shorthands for the env options a user sets most (physics=physics.yaml from
    # `microdreamer calibrate`, randomize=true): they are env_kwargs.
    overrides = {f"env_kwargs.{k}" if k in ENV_SHORTHANDS else k: v
                 for k, v in overrides.items()}
    if "env" in overrides:
        named = overrides.pop("env")
        if env is not None and not _same_env(str(env), str(named)):
            raise CLIError(f"two envs given: {env} and env={named}; name one")
        env = named if env is None else env
    if env is not None:
        new = resolve_env_id(env)
        old = data.get("env")
        if old is not None and not _same_env(str(old), new):
            dropped = data.pop("env_kwargs", None)
            if dropped and notes is not None:
                notes.append(f"note: {new} is not the preset's env ({old}): the preset's "
                             f"env_kwargs {dropped} are not used; {new} runs with its own "
                             "defaults (set env_kwargs.KEY=VALUE to change one)")
            agent = data.get("agent") or {}
            if not new.startswith("microdreamer/"):  # the keys name agent_xy, target_xy...
                keys = {k: agent.pop(k) for k in ("encoder_keys", "decoder_keys") if k in agent}
                if keys and notes is not None:
                    notes.append(f"note: the preset's agent {keys} name microdreamer "
                                 f"observations, not {new}'s: the agent reads all of them")
        data["env"] = new
    return apply_overrides(data, overrides)


def _run_config(args: argparse.Namespace) -> tuple[dict, list[str]]:
    """The TrainConfig mapping of ``train`` (new or resumed run) and notes to print."""
    notes: list[str] = []
    if args.resume:
        run = Path(args.resume)
        if args.env is not None and "=" not in args.env:
            raise CLIError(f"--resume {run} continues that run's env: drop '{args.env}' (or "
                           "start a new run without --resume)")
        if args.config is not None:
            raise CLIError(f"--resume {run} continues that run's config: drop --config "
                           f"{args.config} (give changed keys as key=value)")
        if args.env:
            args.overrides.insert(0, args.env)
        config = run / "config.yaml"
        if not run.is_dir():
            raise CLIError(f"--resume {run}: no such run folder")
        if not config.is_file():
            raise CLIError(f"{config} not found: --resume needs a run folder")
        data = read_config_file(str(config)).get("train")
        if not isinstance(data, dict):
            raise CLIError(f"{config} has no 'train' section: not written by microdreamer "
                           "train?")
        apply_overrides(data, parse_overrides(args.overrides))
        data["run_dir"] = str(run)  # the folder given, wherever the run was started
        return data, notes
    if args.env and "=" in args.env:  # no env given: the first word is an override
        args.overrides.insert(0, args.env)
        args.env = None
    data = load_config(args.config or "default", parse_overrides(args.overrides),
                       env=args.env, notes=notes)
    if "run_dir" not in data:
        from microdreamer.runs import RunDir

        if args.name is not None and args.name.strip() in ("", ".", ".."):
            raise CLIError(f"--name {args.name!r} is not a run name: e.g. --name race")
        name = args.name or RunDir.new_name(str(data.get("env", "run")).split("/")[-1].lower())
        data["run_dir"] = str(Path(args.runs) / name)
    return data, notes


def _discard_failed_start(run: Path) -> None:
    """Remove the run folder of a start that failed before it recorded anything.

    Only a folder this command created is passed here; it goes only if it holds no env
    step (replay chunks or logs), checkpoint, GIF or metric: the config, the machine
    record, the empty subfolders and the replay's lock file.
    """
    import shutil

    if not run.is_dir():
        return
    for p in run.rglob("*"):
        if not p.is_file() or p.name in ("config.yaml", "machine.json", ".lock"):
            continue
        if p.parent == run / "tb" or (p.name == "metrics.jsonl" and p.stat().st_size == 0):
            continue
        return  # something was recorded: keep everything
    shutil.rmtree(run, ignore_errors=True)


def cmd_train(args: argparse.Namespace) -> int:
    """Train an agent (new run, or --resume RUN); write the run folder.

    The whole resolved config is checked (values, env, agent preset, files) before the
    run folder is made; ``--dry-run`` stops there and prints it.
    """
    import yaml

    from microdreamer.train import TrainConfig, check_config, train

    data, notes = _run_config(args)
    cfg = TrainConfig.from_dict(data)
    run = Path(cfg.run_dir)
    if not args.resume:
        if run.exists() and not run.is_dir():
            raise CLIError(f"run folder {run} is a file: pick another --name")
        if (run / "config.yaml").exists():
            raise CLIError(f"run folder {run} already holds a run: continue it with "
                           f"`microdreamer train --resume {run}`, or pick another --name")
    check_config(cfg, resume=bool(args.resume))
    for note in notes:
        print(note)
    if cfg.prefill >= cfg.total_steps and not args.resume:
        print(f"note: prefill={cfg.prefill} >= total_steps={cfg.total_steps}: the run only "
              "collects random steps, no update runs")
    if args.dry_run:
        import dataclasses

        print(yaml.safe_dump({"train": dataclasses.asdict(cfg)}, sort_keys=False), end="")
        print(f"config OK: `microdreamer train` would write {run} (nothing was created)")
        return 0
    created = not run.exists()
    print(f"run folder: {cfg.run_dir}")
    try:
        from microdreamer.progress import TrainProgress

        with TrainProgress() as progress:
            summary = train(cfg, resume=bool(args.resume), progress=progress)
    except FileExistsError as err:
        raise CLIError(str(err)) from None
    except BaseException:
        if created and not args.resume:
            _discard_failed_start(run)
        raise
    summary.pop("history", None)
    (Path(cfg.run_dir) / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    return 0


def _load_run(run: str, spaces: tuple | None = None, which: str = "best"):
    """Trainer-free loading of a run's agent (best checkpoint, else latest; ``which=
    "latest"``: the newest) and config.

    ``spaces`` (observation, action) skips making the run's own env to learn them (a run
    trained on the real bench would open the bench). Creates nothing: a path that is not
    a run folder, a bad config or an unreadable checkpoint is a CLIError.
    """
    from microdreamer.agent import Agent, AgentConfig
    from microdreamer.runs import CheckpointManager, load_checkpoint
    from microdreamer.train import ConfigError, TrainConfig, make_env

    folder = Path(run)
    config = folder / "config.yaml"
    if not folder.is_dir():
        raise CLIError(f"run folder {run} does not exist (`microdreamer train --name NAME` "
                       "writes runs/NAME)")
    if not config.is_file():
        raise CLIError(f"{config} not found: is {run} a run folder?")
    data = read_config_file(str(config))
    if not isinstance(data.get("train"), dict) or not isinstance(data.get("agent"), dict):
        raise CLIError(f"{config} lacks its 'train' and 'agent' sections: not written by "
                       "microdreamer train?")
    try:
        cfg = TrainConfig.from_dict(data["train"])
        agent_cfg = AgentConfig.from_saved(data["agent"])
    except (ConfigError, TypeError, ValueError) as err:
        raise CLIError(f"{config}: {err}") from None
    ckpt_dir = folder / "checkpoints"
    manager = CheckpointManager(ckpt_dir) if ckpt_dir.is_dir() else None
    path = manager and ((manager.best() if which == "best" else None) or manager.latest())
    if path is None:
        raise CLIError(f"{ckpt_dir} holds no checkpoint yet")
    state = load_checkpoint(path, required=["agent"])  # CheckpointError: one clear line
    env = make_env(cfg) if spaces is None else None
    obs_space, act_space = spaces or (env.observation_space, env.action_space)
    agent = Agent(obs_space, act_space, agent_cfg)
    try:
        agent.load_state_dict(state["agent"])
    except (ValueError, RuntimeError, KeyError) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CLIError(f"{path}: does not fit the run's agent ({first}); was the run's "
                       "config.yaml changed?") from None
    finally:
        if env is not None:
            env.close()
    return cfg, agent, path


def cmd_eval(args: argparse.Namespace) -> int:
    """Evaluate a run's best checkpoint greedily; print and save the metrics."""
    from microdreamer.progress import EpisodeProgress
    from microdreamer.train import evaluate

    cfg, agent, path = _load_run(args.run)
    with EpisodeProgress(args.episodes) as bar:
        result = evaluate(agent, cfg, args.episodes, seed=args.seed, on_episode=bar.episode_done)
    result["checkpoint"] = str(path)
    print(json.dumps(result, indent=2))
    (Path(args.run) / "eval.json").write_text(json.dumps(result, indent=2))
    return 0


def cmd_diagnose(args: argparse.Namespace) -> int:
    """Check a run's world model against its environment; print and save the report."""
    from microdreamer.diagnose import diagnose, summary_lines
    from microdreamer.train import make_env

    cfg, agent, path = _load_run(args.run, which=args.checkpoint)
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
    Path(args.gif).parent.mkdir(parents=True, exist_ok=True)
    result = evaluate(agent, cfg, 1, seed=args.seed, gif_path=Path(args.gif))
    print(f"success {result['eval/success_rate']:.0f}, return {result['eval/return']:.2f}; "
          f"wrote {args.gif}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    """Write one self-contained HTML report of runs and benchmark results (microdreamer.report)."""
    from microdreamer.report import ReportError, build_report

    if args.episodes < 0:
        raise CLIError(f"--episodes {args.episodes}: give 0 (no rollouts) or more")
    try:
        out = build_report(args.inputs, args.out, episodes=args.episodes, seed=args.seed,
                           log=print)
    except ReportError as err:
        raise CLIError(str(err)) from None
    print(f"wrote {out}")
    return 0


SWEEP_HELP = """\
Train several configs, each with every seed, as Ray tasks (microdreamer/distributed.py):
each run is a normal `microdreamer train` run in runs/<name>/<config>-seed<N>/;
the summaries go to runs/<name>/sweep.json.

examples:
  microdreamer sweep quick --seeds 0,1,2                 # a local Ray on this machine
  microdreamer sweep a.yaml b.yaml --seeds 0,1 --address auto   # a running Ray cluster
  microdreamer sweep quick total_steps=5000 --seeds 0,1  # key=value applies to every run

Every config is checked before any run starts (bad input: one "error: ..." line, exit
status 2, nothing created). Needs Ray: pip install 'microdreamer[ray]'.
"""


def _seed_list(text: str) -> list[int]:
    seeds = []
    for part in text.split(","):
        try:
            seed = int(part.strip())
        except ValueError:
            raise CLIError(f"--seeds {text}: '{part.strip()}' is not a whole number (e.g. "
                           "--seeds 0,1,2)") from None
        if seed < 0 or seed in seeds:
            raise CLIError(f"--seeds {text}: seeds are distinct whole numbers >= 0 (e.g. "
                           "--seeds 0,1,2)")
        seeds.append(seed)
    return seeds


def cmd_sweep(args: argparse.Namespace) -> int:
    """Run configs x seeds as Ray tasks (distributed.sweep); print and save the summaries."""
    from microdreamer.distributed import SweepError, ray_available, sweep
    from microdreamer.runs import RunDir

    names = [c for c in args.configs if "=" not in c]
    overrides = parse_overrides([c for c in args.configs if "=" in c] + args.overrides)
    if not names:
        raise CLIError("sweep needs at least one CONFIG (a preset name or a YAML file), e.g. "
                       "microdreamer sweep quick --seeds 0,1")
    seeds = _seed_list(args.seeds)
    if not ray_available():
        raise CLIError("sweep needs Ray: pip install 'microdreamer[ray]'")
    parent = Path(args.runs) / (args.name or RunDir.new_name("sweep"))
    if parent.exists():
        raise CLIError(f"sweep folder {parent} exists: pick another --name")
    configs, stems = [], []
    for name in names:
        data = load_config(name, overrides)
        stem = Path(name).stem if Path(name).is_file() else name
        stem = stem if stem not in stems else f"{stem}-{len(stems)}"
        stems.append(stem)
        for seed in seeds:
            configs.append({**data, "seed": seed, "run_dir": str(parent / f"{stem}-seed{seed}")})
    print(f"sweep: {len(configs)} runs in {parent}")
    try:
        summaries, failed = sweep(configs, address=args.address), None
    except SweepError as err:
        summaries, failed = err.summaries, err
    brief = [{k: v for k, v in s.items() if k != "history"} for s in summaries]
    parent.mkdir(parents=True, exist_ok=True)
    (parent / "sweep.json").write_text(json.dumps(brief, indent=2))
    print(json.dumps(brief, indent=2))
    print(f"wrote {parent / 'sweep.json'}")
    if failed is not None:
        print(f"error: {failed}", file=sys.stderr)
        return 1
    return 0


TRAIN_HELP = """\
Train DreamerV3 on an environment and write runs/<name>/ (config.yaml,
metrics.jsonl, tb/, checkpoints/, replay/, gifs/, plots/).

examples:
  microdreamer train                                   # the default preset (small maze)
  microdreamer train Racetrack-v0 total_steps=100000 train_ratio=128
  microdreamer train Maze-v0 --config quick            # a few-minute smoke run
  microdreamer train FromMask-v0 env_kwargs.path=chip.png
  microdreamer train physics=physics.yaml randomize=true   # a calibrated bench session
  microdreamer train Vascular-v0 --dry-run             # check the config, create nothing
  microdreamer train --resume runs/maze-20261213-101500   # continue after a crash

ENV is any registered Gymnasium id (the agent needs Dict observations, as the
microdreamer/* envs return); microdreamer's may omit "microdreamer/". The preset's
env_kwargs belong to the preset's env (the default: a 2x2 Maze-v0): another env runs
with its own defaults plus your env_kwargs.KEY=VALUE overrides.

Keys are TrainConfig fields (see microdreamer/train.py): env, env_kwargs, preset
(size1m|tiny|small|medium|large|lab), agent (AgentConfig overrides), num_envs,
total_steps, train_ratio (replayed steps per env step), prefill, eval_every, mode
(sync|parallel|ray), min_ratio, max_ratio, ray_actors, ray_address, target_success,
max_minutes (stop after this much wall time; the final evaluation still runs), device,
threads, adapt_threads (true: one thread while another process shares the cores),
seed_replay, init_checkpoint, ... physics= and randomize= are short for env_kwargs.physics=
(a preset name, or a physics YAML from `microdreamer calibrate`) and
env_kwargs.randomize=.

The whole config is checked before the run folder is made: a bad value, env, preset or
file is one "error: ..." line, exit status 2, and nothing is created.
"""


def int_at_least(minimum: int) -> Callable[[str], int]:
    """An argparse type: a whole number >= ``minimum``, else a usage error naming it (the
    CLI's and the benchmarks' counts)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected a whole number >= {minimum}, got '{text}'") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(
                f"expected a whole number >= {minimum}, got {value}")
        return value
    return parse


_positive_int = int_at_least(1)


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
    p.add_argument("--config", default=None,
                   help="YAML preset name (microdreamer/configs: "
                        f"{', '.join(sorted(c.stem for c in CONFIGS.glob('*.yaml')))}) or a "
                        "path (default: default)")
    p.add_argument("--name", default=None, help="run name (default: env + time)")
    p.add_argument("--runs", default="runs", help="parent folder of run folders")
    p.add_argument("--resume", default=None, metavar="RUN",
                   help="continue RUN from its last checkpoint and persisted replay")
    p.add_argument("--dry-run", action="store_true",
                   help="check the resolved config (and build the env), print it, create "
                        "nothing")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("eval", help="evaluate a trained run greedily")
    p.add_argument("run")
    p.add_argument("--episodes", type=_positive_int, default=20)
    p.add_argument("--seed", type=int, default=123)
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("diagnose", help="check a run's world model against its env",
                       description="Decoder error, reward predictions per reward class, "
                       "imagined vs real returns per action and the actions the policy "
                       "takes (microdreamer/diagnose.py).")
    p.add_argument("run")
    p.add_argument("--episodes", type=_positive_int, default=3)
    p.add_argument("--states", type=int_at_least(0), default=8)
    p.add_argument("--horizon", type=_positive_int, default=6)
    p.add_argument("--rollouts", type=_positive_int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--checkpoint", choices=("best", "latest"), default="best",
                   help="the best evaluation's checkpoint (default; the untrained one when "
                        "the first evaluation was the best) or the newest")
    p.set_defaults(func=cmd_diagnose)

    p = sub.add_parser("play", help="play one episode of a trained run as a GIF")
    p.add_argument("run")
    p.add_argument("--gif", default="play.gif")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_play)

    p = sub.add_parser("report", help="write one self-contained HTML report of runs and "
                       "benchmark results",
                       description="Learning curves, success tables, benchmark headlines, the "
                       "training-ratio figure, greedy trajectories over the chip and episode "
                       "GIFs, machine and commands, in one HTML file with every image "
                       "embedded (microdreamer.report). Example: microdreamer report "
                       "runs/ benchmarks/results/ -o report.html")
    p.add_argument("inputs", nargs="+", metavar="RUN_OR_RESULT",
                   help="run folders, benchmark result JSONs, PNG figures, or folders "
                        "holding them (searched recursively)")
    p.add_argument("-o", "--out", default="report.html", help="the HTML file (default: "
                   "report.html; its folder must exist)")
    p.add_argument("--episodes", type=int, default=3,
                   help="greedy episodes rolled out per run for the trajectories and GIFs "
                        "(default: 3; 0: none)")
    p.add_argument("--seed", type=int, default=123, help="env seed of the first episode")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("sweep", help="train several configs x seeds as Ray tasks",
                       description=SWEEP_HELP,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("configs", nargs="+", metavar="CONFIG",
                   help="YAML preset names or files; key=value overrides apply to every run")
    p.add_argument("--seeds", default="0", help="comma-separated seeds (default: 0)")
    p.add_argument("--address", default=None,
                   help="Ray cluster address (auto, HOST:6379, ray://HOST:10001; default: "
                        "start a local Ray)")
    p.add_argument("--name", default=None, help="sweep folder name (default: sweep + time)")
    p.add_argument("--runs", default="runs", help="parent folder of the sweep folder")
    p.set_defaults(func=cmd_sweep, overrides=[])

    # Listed for --help; main() hands their arguments to microdreamer.vision.cli.
    sub.add_parser("segment", help="segment a chip photo into a layout (segment --help)")
    sub.add_parser("track", help="track the microrobot in a video (track --help)")
    sub.add_parser("calibrate", help="fit the simulator to bench sweep logs (calibrate --help)")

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
    if argv and argv[0] == "calibrate":
        from microdreamer.calibration import calibrate_main

        return int(calibrate_main(argv[1:]) or 0)
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    # key=value overrides may also follow options (train Maze-v0 --name x steps=10).
    if extra:
        if not hasattr(args, "overrides") or any("=" not in e for e in extra):
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
        args.overrides.extend(extra)
    from microdreamer.runs import CheckpointError
    from microdreamer.train import ConfigError

    try:
        return int(args.func(args) or 0)
    except (CLIError, ConfigError, CheckpointError) as err:
        # Bad input: one line, no traceback, exit status 2 (as argparse's usage errors).
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
