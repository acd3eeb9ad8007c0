"""``microdreamer bench check | run | train | sweep``: the bench (or, with ``--twin``, its twin).

* ``bench check CONFIG``: every instrument answers (``*IDN?``, the error queue, the
  relay board), a frame arrives (size, rate), every output reads back off.
* ``bench run RUN --config CONFIG``: a trained run's policy on the bench, greedy, for
  ``--episodes``; an annotated video of every episode and a summary in ``RUN/bench/``.
* ``bench train --config CONFIG [key=value ...]``: fine-tune (or train) on the bench with
  the parallel actor/learner and the adaptive ratio (``configs/bench.yaml``); pass
  ``init_checkpoint=runs/SIM/checkpoints/best.pt`` to start from a simulation run, whose
  agent settings are then taken over.
* ``bench sweep --config CONFIG --minutes M -o sweep.csv --chip-out chip.png``: record a
  calibration sweep (random PZTs, the frequency stepped over the limits' range), one CSV
  row per camera frame in the lab's log format, and the chip mask in the same pixels, for
  ``microdreamer calibrate sweep.csv --chip chip.png -o physics.yaml``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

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
def cmd_check(args: argparse.Namespace) -> int:
    """``bench check``: print the report; exit 1 when something does not answer."""
    from .session import check_bench

    cfg = _load(args)
    try:
        report = check_bench(cfg, args.twin)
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
def cmd_run(args: argparse.Namespace) -> int:
    """``bench run``: a trained policy on the bench; videos and a summary in RUN/bench/."""
    import yaml

    from microdreamer.cli import _load_run

    from .env import BenchEnv, check_policy_spaces, run_policy
    from .session import BENCH_ERRORS

    cfg = _load(args)
    run_cfg = Path(args.run) / "config.yaml"
    if not run_cfg.is_file():
        raise SystemExit(f"error: {run_cfg} not found: is {args.run} a run folder?")
    trained_on_bench = (yaml.safe_load(run_cfg.read_text()) or {}).get(
        "train", {}).get("env") == "microdreamer/Bench-v0"
    out = Path(args.run) / ("bench-twin" if args.twin else "bench")
    env = None
    try:
        env = BenchEnv(cfg, twin=args.twin, video_dir=str(out / "videos"))
        # A run trained on the bench learns its spaces from this env, not by opening its own.
        spaces = (env.observation_space, env.action_space) if trained_on_bench else None
        _, agent, ckpt = _load_run(args.run, spaces=spaces)
        check_policy_spaces(env, agent.obs_space, agent.act_space, cfg.source)
        summary = run_policy(env, agent, args.episodes, seed=args.seed)
    except BENCH_ERRORS as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    finally:
        if env is not None:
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
    if data.get("num_envs", 1) != 1:
        raise SystemExit(f"error: num_envs={data['num_envs']}: a bench is one chip and one "
                         "robot; bench train runs one env (the parallel mode overlaps acting "
                         "and learning instead)")
    data["env"] = "microdreamer/Bench-v0"
    data["env_kwargs"] = {"config": str(config_path.resolve()), "twin": twin,
                          "video_dir": str(Path(data["run_dir"]) / "videos"),
                          **data.get("env_kwargs", {})}
    return data


def cmd_train(args: argparse.Namespace) -> int:
    """``bench train``: train on the bench with the run folder of ``microdreamer train``."""
    from microdreamer.progress import TrainProgress
    from microdreamer.train import TrainConfig, train

    cfg = _load(args)  # validated before anything is created
    overrides = _overrides(args.overrides)
    data = train_config(Path(cfg.source), args.twin, overrides, args.name, args.runs)
    try:
        tcfg = TrainConfig.from_dict(data)
    except (TypeError, ValueError) as err:
        raise SystemExit(f"error: {err}") from None
    print(f"run folder: {tcfg.run_dir} ({'twin' if args.twin else 'bench'}: {cfg.source})")
    with TrainProgress() as progress:
        summary = train(tcfg, progress=progress)
    summary.pop("history", None)
    (Path(tcfg.run_dir) / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    return 0


# ---------------------------------------------------------------------- sweep
def _number_list(text: str, what: str) -> list[float]:
    from microdreamer.cli import CLIError

    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise CLIError(f"{what} {text!r}: give comma-separated numbers, e.g. "
                       f"{'2.1e6,2.5e6,2.9e6' if 'freq' in what else '6,10,14'}") from None
    if not values or not all(math.isfinite(v) for v in values):
        raise CLIError(f"{what} {text!r}: give comma-separated finite numbers")
    return values


def _output_file(path: str, what: str, suffix: str | None = None) -> Path:
    from microdreamer.cli import CLIError

    p = Path(path)
    if p.is_dir():
        raise CLIError(f"{what} '{p}' is a folder: give a file name, e.g. {p / 'sweep.csv'}")
    if not p.parent.is_dir():
        raise CLIError(f"{what} '{p}': the folder '{p.parent}' does not exist (create it "
                       "first)")
    if suffix is not None and p.suffix.lower() != suffix:
        raise CLIError(f"{what} '{p}' must be a {suffix} file (the chip mask for "
                       "`calibrate --chip`)")
    return p


def sweep_plan(args: argparse.Namespace):
    """Check the sweep's arguments and config; (config, policy, csv, chip). Raises
    CLIError (exit 2) before anything is opened or driven."""
    from microdreamer.cli import CLIError

    from .config import BenchConfigError, load_bench_config
    from .sweep import SWEEP_OVERRIDES, SweepPolicy, frequency_levels

    if args.episodes is not None:
        if args.episodes < 1:
            raise CLIError(f"--episodes must be >= 1, got {args.episodes}")
    elif not (math.isfinite(args.minutes) and args.minutes > 0):
        raise CLIError(f"--minutes must be > 0, got {args.minutes:g}")
    if args.freq_every < 0:
        raise CLIError(f"--freq-every must be >= 0 (0: one frequency per episode), got "
                       f"{args.freq_every}")
    if args.freq_levels < 1:
        raise CLIError(f"--freq-levels must be >= 1, got {args.freq_levels}")
    out = _output_file(args.out, "-o")
    chip = _output_file(args.chip_out or str(out.with_name(f"{out.stem}_chip.png")),
                        "--chip-out", ".png")
    if chip.resolve() == out.resolve():
        raise CLIError(f"-o and --chip-out are the same file '{out}'")
    freqs = _number_list(args.freqs, "--freqs") if args.freqs else None
    vpps = _number_list(args.vpp, "--vpp") if args.vpp else None
    overrides = {**_overrides(args.set or []), **SWEEP_OVERRIDES}
    if vpps is not None:
        overrides["env.vpp_rule"] = None   # the given levels, not the amplitude rule
    try:
        cfg = load_bench_config(_config_path(args.config), twin=args.twin,
                                overrides=overrides)
    except BenchConfigError as err:
        raise CLIError(str(err)) from None
    lim = cfg.limits
    f_lo, f_hi = lim.freq_hz
    if freqs is None:
        freqs = frequency_levels(lim.freq_hz, args.freq_levels)
    bad = [f for f in freqs if not f_lo <= f <= f_hi]
    if bad:
        raise CLIError(f"--freqs {bad[0]:g} Hz is outside the bench limits {f_lo / 1e6:g}.."
                       f"{f_hi / 1e6:g} MHz (limits.freq_hz in {cfg.source})")
    vpps = vpps or [cfg.env.drive_vpp]
    bad = [v for v in vpps if not 0 < v <= lim.vpp[1]]
    if bad:
        raise CLIError(f"--vpp {bad[0]:g} is outside (0, {lim.vpp[1]:g}] Vpp (limits.vpp in "
                       f"{cfg.source})")
    policy = SweepPolicy(lim.n_pzt, freqs, vpps, args.freq_every, seed=args.seed)
    return cfg, policy, out, chip


def cmd_sweep(args: argparse.Namespace) -> int:
    """``bench sweep``: a calibration sweep log and the chip mask it was tracked on."""
    from microdreamer.calibration import BENCH_FPS
    from microdreamer.physics import BENCH_UM_PER_PX

    from .env import BenchEnv
    from .session import BENCH_ERRORS
    from .sweep import record_sweep

    cfg, policy, out, chip = sweep_plan(args)   # bad input: exit 2, nothing driven
    goal = f"{args.episodes} episodes" if args.episodes is not None else \
        f"{args.minutes:g} min"
    print(f"sweep ({'twin' if args.twin else 'bench'}: {cfg.source}): {goal}, PZTs "
          f"1..{policy.n_pzt} at random, frequencies "
          f"{', '.join(f'{f / 1e6:.4g}' for f in policy.freqs_hz)} MHz "
          f"({'one per episode' if not policy.freq_every else f'every {policy.freq_every} steps'})"
          f", {'/'.join(f'{v:g}' for v in policy.vpps)} Vpp"
          f"{' (env.vpp_rule applies)' if cfg.env.vpp_rule and not args.vpp else ''}",
          flush=True)
    env = None
    try:
        env = BenchEnv(cfg, twin=args.twin)
        res = record_sweep(env, out, chip, minutes=None if args.episodes else args.minutes,
                           episodes=args.episodes, policy=policy, seed=args.seed,
                           log=lambda m: print(m, flush=True))
        um = env.layout.um_per_px
    except BENCH_ERRORS as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    finally:
        if env is not None:
            env.close()            # outputs off, instruments closed
    print(f"wrote {res.csv} ({res.rows} frames, {res.minutes:.2f} min at {res.fps:g} fps, "
          f"{res.log_episodes} episodes, {res.lost_frames} frames without the robot left out; "
          f"{res.seconds:.0f} s) and the chip mask {res.chip}; outputs off")
    extra = "" if um == BENCH_UM_PER_PX else f" --um-per-px {um:g}"
    extra += "" if res.fps == BENCH_FPS else f" --fps {res.fps:g}"
    print(f"next: microdreamer calibrate {res.csv} --chip {res.chip}{extra} -o physics.yaml")
    return 0


def add_parser(sub) -> None:
    """Add ``bench`` and its subcommands to the ``microdreamer`` parser."""
    p = sub.add_parser("bench", help="the real bench (or --twin): check | run | train | sweep",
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

    q = bsub.add_parser("sweep", help="record a calibration sweep log (for `calibrate`)")
    q.add_argument("--config", required=True, help=f"bench YAML (shipped: {shipped})")
    when = q.add_mutually_exclusive_group()
    when.add_argument("--minutes", type=float, default=5.0,
                      help="log length in minutes at the camera rate (default 5)")
    when.add_argument("--episodes", type=int, default=None,
                      help="or this many episodes (env.max_steps steps each at most)")
    q.add_argument("-o", "--out", default="sweep.csv", help="the CSV log to write")
    q.add_argument("--chip-out", default=None, metavar="CHIP.png",
                   help="the chip mask PNG in the log's pixels (default: next to the CSV, "
                   "NAME_chip.png)")
    q.add_argument("--freqs", default=None, metavar="HZ,HZ,...",
                   help="frequency levels in Hz (default: --freq-levels over limits.freq_hz)")
    q.add_argument("--freq-levels", type=int, default=4,
                   help="levels spanning limits.freq_hz when --freqs is not given (default 4)")
    q.add_argument("--freq-every", type=int, default=8,
                   help="steps per frequency level; 0: one level per episode (default 8)")
    q.add_argument("--vpp", default=None, metavar="V,V,...",
                   help="Vpp levels, one drawn per step (default: env.drive_vpp, with "
                   "env.vpp_rule when set)")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--set", nargs="*", default=[], help="bench YAML overrides key=value")
    common(q)
    q.set_defaults(func=cmd_sweep)
