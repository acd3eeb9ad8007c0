"""Agent speed: full DreamerV3 updates per second and policy-step latency, per preset.

Usage: ``python benchmarks/agent_speed.py [--quick] [--out FILE] [--presets tiny,small]``

Measures, on a ``{image: 64x64x3 uint8}`` observation with a 4-way discrete action:
updates/s at batch 16 x 64 and at each preset's own batch, and policy latency (1 and 16
envs). Then installs sheeprl from PyPI into a separate venv (``/tmp/sheeprl-venv``) and runs
its DreamerV3 update at the nearest size in the same run, reporting ``speedup_vs_sheeprl``;
if that install or run fails, the reason is recorded instead of a number.
A full run writes ``benchmarks/results/agent_speed.json``; ``--quick`` is a smoke run.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from microdreamer.agent import Agent, AgentConfig

try:
    from common import machine
except ImportError:  # run as a module from the project root
    from benchmarks.common import machine

ROOT = Path(__file__).resolve().parent
SHEEPRL_VENV = Path("/tmp/sheeprl-venv")


def make_batch(b: int, t: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Random replay batch in the agent's convention."""
    first = np.zeros((b, t), bool)
    first[:, 0] = True
    return {"image": rng.integers(0, 256, (b, t, 64, 64, 3), dtype=np.uint8),
            "action": rng.integers(0, 4, (b, t)),
            "reward": rng.normal(size=(b, t)).astype(np.float32),
            "is_first": first, "is_terminal": np.zeros((b, t), bool)}


def time_updates(agent: Agent, b: int, t: int, updates: int, budget_s: float) -> dict:
    """Warm up once, then time up to ``updates`` updates (stopping after ``budget_s``)."""
    rng = np.random.default_rng(0)
    batch = make_batch(b, t, rng)
    agent.train(batch)
    times = []
    start = time.perf_counter()
    while len(times) < updates and (time.perf_counter() - start) < budget_s:
        t0 = time.perf_counter()
        agent.train(batch)
        times.append(time.perf_counter() - t0)
    med = float(np.median(times))
    return {"batch": [b, t], "updates_timed": len(times), "s_per_update": med,
            "updates_per_s": 1.0 / med, "all_s": times}


def time_policy(agent: Agent, n: int, steps: int = 30) -> float:
    """Median seconds per batched policy step over ``n`` envs."""
    obs = {"image": np.random.default_rng(0).integers(0, 256, (n, 64, 64, 3), dtype=np.uint8)}
    state = agent.initial_state(n)
    first = np.zeros(n, bool)
    agent.policy(obs, state, first)
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        _, state = agent.policy(obs, state, first)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def bench_preset(name: str, quick: bool, device: str) -> dict:
    obs_space = gym.spaces.Dict({"image": gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)})
    cfg = AgentConfig.from_preset(name)
    agent = Agent(obs_space, gym.spaces.Discrete(4), cfg, device=device)
    out: dict = {"params": agent.num_params(), "config": cfg.to_dict()}
    if quick:
        out["update_preset_batch"] = time_updates(agent, 4, 16, 2, 10.0)
    else:
        out["update_16x64"] = time_updates(agent, 16, 64, 3, 30.0)
        if [cfg.batch_size, cfg.batch_length] != [16, 64]:
            out["update_preset_batch"] = time_updates(
                agent, cfg.batch_size, cfg.batch_length, 3, 30.0)
        else:
            out["update_preset_batch"] = out["update_16x64"]
    out["policy_latency_s"] = {"envs_1": time_policy(agent, 1), "envs_16": time_policy(agent, 16)}
    return out


# ------------------------------------------------------------------------------ sheeprl
SHEEPRL_SCRIPT = r'''
import json, sys, time, warnings
warnings.filterwarnings("ignore")
import torch
torch.set_num_threads(int(sys.argv[1]))
B, T, N, SIZE = int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
import hydra
from hydra import compose, initialize_config_module
from lightning.fabric import Fabric
import gymnasium as gym
import numpy as np
from sheeprl.algos.dreamer_v3.agent import build_agent
from sheeprl.algos.dreamer_v3.dreamer_v3 import train
from sheeprl.utils.utils import dotdict
with initialize_config_module(version_base="1.3", config_module="sheeprl.configs"):
    cfg = compose(config_name="config", overrides=[
        "exp=dreamer_v3", "env=dummy", f"algo={SIZE}", "algo.cnn_keys.encoder=[rgb]",
        "algo.cnn_keys.decoder=[rgb]", "algo.mlp_keys.encoder=[]", "algo.mlp_keys.decoder=[]",
        f"algo.per_rank_batch_size={B}", f"algo.per_rank_sequence_length={T}",
        "env.screen_size=64", "fabric.accelerator=cpu", "metric.log_level=0"])
from omegaconf import OmegaConf
cfg = dotdict(OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True))
fabric = Fabric(accelerator="cpu", devices=1, precision="32-true")
obs_space = gym.spaces.Dict({"rgb": gym.spaces.Box(0, 255, (3, 64, 64), np.uint8)})
actions_dim = (4,)
wm, actor, critic, target_critic, player = build_agent(
    fabric, actions_dim, False, cfg, obs_space)
def opt(c, m):
    return hydra.utils.instantiate(c, params=m.parameters(), _convert_="all")
wopt, aopt, copt = fabric.setup_optimizers(opt(cfg.algo.world_model.optimizer, wm),
    opt(cfg.algo.actor.optimizer, actor), opt(cfg.algo.critic.optimizer, critic))
from sheeprl.utils.utils import Ratio
from sheeprl.algos.dreamer_v3.utils import Moments
moments = Moments(cfg.algo.actor.moments.decay, cfg.algo.actor.moments.max,
                  cfg.algo.actor.moments.percentile.low, cfg.algo.actor.moments.percentile.high)
count = lambda m: sum(p.numel() for p in m.parameters())
nparams = count(wm) + count(actor) + count(critic)
def batch():
    a = torch.zeros(T, B, 4); a[..., 0] = 1
    return {"rgb": torch.randint(0, 256, (T, B, 3, 64, 64), dtype=torch.uint8).float(),
            "actions": a, "rewards": torch.randn(T, B, 1),
            "terminated": torch.zeros(T, B, 1), "truncated": torch.zeros(T, B, 1),
            "is_first": torch.zeros(T, B, 1)}
times = []
for i in range(N + 1):
    data = batch()
    t0 = time.perf_counter()
    train(fabric, wm, actor, critic, target_critic, wopt, aopt, copt, data, None, cfg,
          is_continuous=False, actions_dim=actions_dim, moments=moments)
    if i:
        times.append(time.perf_counter() - t0)
print("RESULT " + json.dumps({"params": nparams, "times": times,
                              "algo_size": SIZE}))
'''


def sheeprl_bench(b: int, t: int, updates: int, threads: int, size: str) -> dict:
    """Install sheeprl in a separate venv and time its DreamerV3 update; never fakes numbers."""
    py = SHEEPRL_VENV / "bin" / "python"
    log: list[str] = []
    try:
        if not py.exists():
            subprocess.run([sys.executable, "-m", "venv", str(SHEEPRL_VENV)], check=True,
                           capture_output=True, text=True, timeout=300)
        ok = subprocess.run([str(py), "-c", "import sheeprl"], capture_output=True)
        if ok.returncode != 0:
            pip = subprocess.run(
                [str(py), "-m", "pip", "install", "-q",
                 f"torch=={torch.__version__.split('+')[0]}", "sheeprl"],
                capture_output=True, text=True, timeout=1200)
            log.append(pip.stdout[-2000:] + pip.stderr[-4000:])
            if pip.returncode != 0:
                return {"ok": False, "reason": "pip install sheeprl failed", "log": log}
        script = SHEEPRL_VENV / "bench_sheeprl.py"
        script.write_text(SHEEPRL_SCRIPT)
        run = subprocess.run([str(py), str(script), str(threads), str(b), str(t), str(updates),
                              size],
                             capture_output=True, text=True, timeout=1800)
        for line in run.stdout.splitlines():
            if line.startswith("RESULT "):
                res = json.loads(line[7:])
                med = float(np.median(res["times"]))
                return {"ok": True, "batch": [b, t], "s_per_update": med,
                        "updates_per_s": 1.0 / med, **res}
        return {"ok": False, "reason": "sheeprl benchmark script failed",
                "log": log + [run.stdout[-2000:], run.stderr[-6000:]]}
    except (subprocess.SubprocessError, OSError) as err:
        return {"ok": False, "reason": f"{type(err).__name__}: {err}", "log": log}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smoke run (< 1 min)")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--presets", default=None, help="comma list (default: all; quick: tiny)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-sheeprl", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    names = args.presets.split(",") if args.presets else (
        ["tiny"] if args.quick else ["tiny", "small", "medium", "large", "lab"])
    results: dict = {}
    for name in names:
        print(f"[agent_speed] preset {name} ...", flush=True)
        results[name] = bench_preset(name, args.quick, device)
        key = "update_preset_batch" if args.quick else "update_16x64"
        print(f"  params {results[name]['params']['total']:,}  "
              f"{results[name][key]['s_per_update']:.3f} s/update", flush=True)
    sheeprl = {"ok": False, "reason": "skipped (--quick or --no-sheeprl)"}
    if not args.quick and not args.no_sheeprl:
        print("[agent_speed] sheeprl DreamerV3 (separate venv) ...", flush=True)
        sheeprl = {s: sheeprl_bench(16, 64, 3, args.threads, s)
                   for s in ("dreamer_v3_XS", "dreamer_v3_S")}
    headline: dict = {"updates_per_s": {
        n: r.get("update_16x64", r["update_preset_batch"])["updates_per_s"]
        for n, r in results.items()}}
    done = {k: v for k, v in sheeprl.items() if isinstance(v, dict) and v.get("ok")}
    if done:
        # pair each sheeprl size with our preset nearest in parameter count
        pairs = {}
        for size, res in done.items():
            def dist(n: str, r: dict = res) -> float:
                return abs(np.log(results[n]["params"]["total"] / r["params"]))

            near = min(results, key=dist)
            ours = results[near].get("update_16x64", results[near]["update_preset_batch"])
            pairs[size] = {"preset": near, "ours_params": results[near]["params"]["total"],
                           "sheeprl_params": res["params"],
                           "speedup": ours["updates_per_s"] / res["updates_per_s"]}
        headline["speedup_vs_sheeprl"] = min(p["speedup"] for p in pairs.values())
        headline["speedup_vs_sheeprl_pairs"] = pairs
    else:
        headline["speedup_vs_sheeprl"] = None
        headline["sheeprl_unavailable"] = {k: v.get("reason") for k, v in sheeprl.items()
                                           if isinstance(v, dict)} or sheeprl.get("reason")
    versions = {"python": platform.python_version(), "torch": torch.__version__,
                "numpy": np.__version__, "gymnasium": gym.__version__}
    report = {"headline": headline, "presets": results, "sheeprl": sheeprl,
              "command": " ".join([Path(sys.argv[0]).name] + (argv or sys.argv[1:])),
              "machine": machine(), "versions": versions, "device": device,
              "time": time.strftime("%Y-%m-%dT%H:%M:%S")}
    out = args.out or (None if args.quick else ROOT / "results" / "agent_speed.json")
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(report, indent=2))
        print(f"[agent_speed] wrote {out}")
    print(json.dumps(headline, indent=2))


if __name__ == "__main__":
    main()
