"""Command line: ``microdreamer COMMAND ...`` (see ``microdreamer --help``)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

DEFAULT_ENV = "microdreamer/Maze-v0"


def _parse_overrides(items: list[str]) -> dict:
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

    env = gym.make(args.env, **_parse_overrides(args.overrides)).unwrapped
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


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog="microdreamer",
        description="Train and run autonomous ultrasound-driven microrobots (DreamerV3).")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("list-envs", help="list the registered environments")
    p.set_defaults(func=cmd_list_envs)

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
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
