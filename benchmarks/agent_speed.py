"""Agent speed: full DreamerV3 updates per second and policy-step latency, per preset.

Usage: ``python benchmarks/agent_speed.py [--quick] [--out FILE] [--presets tiny,small]``

Measures, on a ``{image: 64x64x3 uint8}`` observation with a 4-way discrete action, in
float32 and (where the CPU or GPU computes it natively) bf16 autocast: updates/s at batch
16 x 64 and at each preset's own batch, and policy latency (1 and 16 envs). Then, for
sheeprl's DreamerV3 sizes XS and S, it times our agent built at that size's dimensions
(``MATCHED``) and sheeprl itself, installed from PyPI into a separate venv
(``/tmp/sheeprl-venv``), at the same batch, threads and precision (``32-true`` /
``bf16-mixed``) in the same run, both on the CPU; ``speedup_vs_sheeprl`` is the worst of
those ratios. If the install or run fails, the reason is recorded instead of a number. Every
configuration, ours and sheeprl's, is timed in a fresh process.

By instruction set (section ``isa``): for this CPU's own ISA and each older one PyTorch can
emulate on it (``ATEN_CPU_CAPABILITY`` with ``ONEDNN_MAX_CPU_ISA``, set before torch loads),
our agent at sheeprl's XS dimensions and the default run's update (``configs/default.yaml``,
through ``default_run_speed.py``), each beside a float32 GEMM peak measured in the same
process and the update's share of it (matmul/conv FLOPs counted by
``torch.utils.flop_counter``). The default run is also timed beside a process spinning on
one core (``busy``), with the trainer's thread governor (``adaptive``) and without
(``fixed``): headline ``busy_slowdown_adaptive`` / ``busy_slowdown_fixed``.
A full run writes ``benchmarks/results/agent_speed.json`` and ``.png``; ``--quick`` is a
smoke run (``agent_speed_quick.json``).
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
from microdreamer.agent.runtime import cpu_bf16_supported
from microdreamer.cli import int_at_least

try:
    from common import (
        SHEEPRL_VENV,
        emulable_isas,
        gemm_peak_gflops,
        in_fresh_process,
        isa_env,
        machine,
        sheeprl_python,
    )
    from default_run_speed import run_one as default_run_row
except ImportError:  # run as a module from the project root
    from benchmarks.common import (
        SHEEPRL_VENV,
        emulable_isas,
        gemm_peak_gflops,
        in_fresh_process,
        isa_env,
        machine,
        sheeprl_python,
    )
    from benchmarks.default_run_speed import run_one as default_run_row

ROOT = Path(__file__).resolve().parent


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


#: our agent at the dimensions of sheeprl's DreamerV3 sizes (its configs/algo/dreamer_v3_*.yaml:
#: dense units, MLP layers, CNN channel multiplier with mults 1-2-4-8, recurrent and hidden
#: sizes, 32x32 latents), so each speed ratio compares two implementations of one model
MATCHED = {
    "dreamer_v3_XS": dict(deter=256, hidden=256, units=256, mlp_layers=1, cnn_depth=24,
                          cnn_mults=(1, 2, 4, 8), stoch=32, classes=32, blocks=8),
    "dreamer_v3_S": dict(deter=512, hidden=512, units=512, mlp_layers=2, cnn_depth=32,
                         cnn_mults=(1, 2, 4, 8), stoch=32, classes=32, blocks=8),
}


def matched_config(size: str, amp: str | None, **overrides: object) -> AgentConfig:
    """Our agent's config at the dimensions of sheeprl's ``size``, batch 16 x 64."""
    return AgentConfig.from_preset("tiny", **MATCHED[size], amp=amp, batch_size=16,
                                   batch_length=64, **overrides)


def image_agent(cfg: AgentConfig, device: str = "cpu") -> Agent:
    """The benchmarked task's agent: a 64x64x3 uint8 image, 4 discrete actions."""
    obs_space = gym.spaces.Dict({"image": gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)})
    return Agent(obs_space, gym.spaces.Discrete(4), cfg, device=device)


def update_gflop(agent: Agent, b: int, t: int) -> float:
    """Matmul/conv GFLOPs of one update at batch ``b`` x ``t`` (counted, not timed)."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        agent.train(make_batch(b, t, np.random.default_rng(1)))
    return counter.get_total_flops() / 1e9


def bench_config(cfg: AgentConfig, quick: bool, device: str, latency: bool = True,
                 updates: int = 3, share: bool = False) -> dict:
    """Params, updates at 16 x 64 (and the preset's batch) and policy latency of one config;
    with ``share``, the 16 x 64 update's share of a GEMM peak measured in this process."""
    agent = image_agent(cfg, device)
    out: dict = {"params": agent.num_params(), "amp": cfg.amp, "config": cfg.to_dict()}
    if quick:
        out["update_preset_batch"] = time_updates(agent, 4, 16, 2, 10.0)
        return out
    if share:  # before the timed updates: the counted update runs several times slower
        out["gemm_peak_gflops"] = round(gemm_peak_gflops(), 1)
        out["gflop_per_update"] = round(update_gflop(agent, 16, 64), 2)
    out["update_16x64"] = time_updates(agent, 16, 64, updates, 10.0 * updates)
    if [cfg.batch_size, cfg.batch_length] != [16, 64]:
        out["update_preset_batch"] = time_updates(
            agent, cfg.batch_size, cfg.batch_length, 3, 30.0)
    else:
        out["update_preset_batch"] = out["update_16x64"]
    if share:
        out["share_of_peak"] = round(out["gflop_per_update"] / out["update_16x64"]["s_per_update"]
                                     / out["gemm_peak_gflops"], 3)
    if latency:
        out["policy_latency_s"] = {"envs_1": time_policy(agent, 1),
                                   "envs_16": time_policy(agent, 16)}
    return out


def bench_in_fresh_process(kind: str, name: str, amp: str | None, threads: int,
                           isa: str | None = None) -> dict:
    """:func:`bench_config` of one preset or matched config in a new Python process
    (running the kernels of ``isa`` when given, else this CPU's own).

    Each configuration gets a fresh process, as sheeprl does below: in one long process the
    later configurations ran up to 7% slower (allocator and compile-cache state left by the
    earlier, larger models).
    """
    return in_fresh_process(__file__, ["--threads", str(threads), "--only",
                                       f"{kind}:{name}:{label(amp)}"],
                            f"benchmark of {kind} {name} {label(amp)} {isa or ''}",
                            env=isa_env(isa) if isa else None)


def bench_one(spec: str, device: str) -> dict:
    """The ``--only kind:name:precision`` run: preset or matched (sheeprl dims) config."""
    kind, name, prec = spec.split(":")
    amp = None if prec == "fp32" else prec
    if kind == "preset":
        return bench_config(AgentConfig.from_preset(name, amp=amp), False, device)
    cfg = matched_config(name, amp)
    # on the CPU, where sheeprl is timed; 5 timed updates each side: the ratios are the
    # headline
    return bench_config(cfg, False, "cpu", latency=False, updates=5, share=amp is None)


def precisions(device: str) -> list[str | None]:
    """float32 always; bf16 autocast where the device computes it natively."""
    bf16 = torch.cuda.is_bf16_supported() if device == "cuda" else cpu_bf16_supported()
    return [None, "bf16"] if bf16 else [None]


def label(amp: str | None) -> str:
    """Precision label of a result: fp32 or bf16."""
    return amp or "fp32"


# ------------------------------------------------------------------------------ sheeprl
SHEEPRL_SCRIPT = r'''
import json, sys, time, warnings
warnings.filterwarnings("ignore")
import torch
torch.set_num_threads(int(sys.argv[1]))
B, T, N, SIZE = int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
PRECISION = sys.argv[6]
if PRECISION != "32-true":
    # bf16 probabilities fail torch.distributions' simplex check (sum off by rounding), so
    # sheeprl's DreamerV3 cannot run bf16-mixed on CPU with validation on
    torch.distributions.Distribution.set_default_validate_args(False)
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
fabric = Fabric(accelerator="cpu", devices=1, precision=PRECISION)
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
                              "algo_size": SIZE, "precision": PRECISION}))
'''


def sheeprl_bench(b: int, t: int, updates: int, threads: int, size: str,
                  precision: str = "32-true") -> dict:
    """Install sheeprl in a separate venv and time its DreamerV3 update; never fakes numbers."""
    log: list[str] = []
    try:
        py = sheeprl_python(log)
        if py is None:
            return {"ok": False, "reason": "pip install sheeprl failed", "log": log}
        script = SHEEPRL_VENV / "bench_sheeprl.py"
        script.write_text(SHEEPRL_SCRIPT)
        run = subprocess.run([str(py), str(script), str(threads), str(b), str(t), str(updates),
                              size, precision],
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


SHEEPRL_PRECISION = {None: "32-true", "bf16": "bf16-mixed"}


# ---------------------------------------------------------------------- ISAs, shared cores
def isa_rows(threads: int, default_updates: int = 8) -> tuple[dict, list[dict]]:
    """Per emulable ISA: our agent at sheeprl's XS dims and the default run's update, each
    with the GEMM peak of its own process; then the default run beside a busy core."""
    isas = emulable_isas()
    by_isa: dict = {}
    rows: list[dict] = []
    for isa in isas:
        print(f"[agent_speed] {isa}: ours at dreamer_v3_XS dims, fp32 ...", flush=True)
        xs = bench_in_fresh_process("matched", "dreamer_v3_XS", None, threads, isa)
        row = default_run_row("default", isa, "adaptive", "idle", default_updates)
        rows.append(row)
        by_isa[isa] = {"xs_s_per_update": round(xs["update_16x64"]["s_per_update"], 3),
                       "xs_gemm_peak_gflops": xs["gemm_peak_gflops"],
                       "xs_share_of_peak": xs["share_of_peak"],
                       "default_run_s_per_update": row["s_per_update"],
                       "default_run_gemm_peak_gflops": row["gemm_peak_gflops"],
                       "default_run_share_of_peak": row["share_of_peak"]}
        print(f"  XS {by_isa[isa]['xs_s_per_update']:.2f} s/update, "
              f"{xs['share_of_peak']:.0%} of {xs['gemm_peak_gflops']:.0f} GFLOP/s", flush=True)
    rows += [default_run_row("default", isas[0], policy, load, default_updates)
             for policy, load in (("adaptive", "busy"), ("fixed", "idle"), ("fixed", "busy"))]
    return by_isa, rows


def busy_slowdowns(rows: list[dict]) -> dict:
    """Busy over idle s/update of the default run, per thread policy, on the native ISA."""
    native = rows[0]["isa"]
    out = {}
    for policy in ("adaptive", "fixed"):
        s = {r["load"]: r["s_per_update"] for r in rows
             if (r["isa"], r["policy"]) == (native, policy)}
        if {"idle", "busy"} <= s.keys():
            out[f"busy_slowdown_{policy}"] = round(s["busy"] / s["idle"], 2)
    return out


def plot(report: dict, path: Path) -> None:
    """Updates/s at 16 x 64: our presets and matched configs beside sheeprl, per precision."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = []
    for group in ("presets", "matched"):
        for name, by_prec in report[group].items():
            what = name if group == "presets" else f"at sheeprl {name.split('_')[-1]} dims"
            for prec, res in by_prec.items():
                if "update_16x64" in res:
                    rows.append((f"ours {what} {prec}", res["update_16x64"]["updates_per_s"]))
    for size, by_prec in report["sheeprl"].items():
        for prec, res in by_prec.items():
            if res.get("ok"):
                rows.append((f"sheeprl {size.split('_')[-1]} {prec}", res["updates_per_s"]))
    if not rows:
        return
    fig, ax = plt.subplots(figsize=(7, 0.35 * len(rows) + 1.2))
    ax.barh([r[0] for r in rows][::-1], [r[1] for r in rows][::-1],
            color=["tab:orange" if r[0].startswith("sheeprl") else "tab:blue"
                   for r in rows][::-1])
    ax.set_xlabel("full updates per second (batch 16 x 64)")
    ax.set_title(f"DreamerV3 update speed, {report['machine']['cpu']}, "
                 f"{report['machine']['torch_threads']} threads", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    """Time our presets, our agent at sheeprl's sizes, and sheeprl; write JSON and PNG."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smoke run (< 1 min)")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--presets", default=None, help="comma list (default: all; quick: tiny)")
    ap.add_argument("--threads", type=int_at_least(1), default=2)
    ap.add_argument("--no-sheeprl", action="store_true")
    ap.add_argument("--no-isa", action="store_true",
                    help="skip the per-ISA and busy-core rows")
    ap.add_argument("--only", default=None, metavar="KIND:NAME:PREC",
                    help="time one configuration and print it, e.g. "
                         "matched:dreamer_v3_S:bf16 or preset:tiny:fp32")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    if args.only:
        print("RESULT " + json.dumps(bench_one(args.only, device)), flush=True)
        return
    names = args.presets.split(",") if args.presets else (
        ["tiny"] if args.quick else ["size1m", "tiny", "small", "medium", "large", "lab"])
    precs = [None] if args.quick else precisions(device)
    results: dict = {}
    for name in names:
        for amp in precs:
            print(f"[agent_speed] preset {name} {label(amp)} ...", flush=True)
            res = (bench_config(AgentConfig.from_preset(name, amp=amp), True, device)
                   if args.quick else bench_in_fresh_process("preset", name, amp, args.threads))
            results.setdefault(name, {})[label(amp)] = res
            key = "update_preset_batch" if args.quick else "update_16x64"
            print(f"  params {res['params']['total']:,}  {res[key]['s_per_update']:.3f} s/update",
                  flush=True)
    matched: dict = {}
    sheeprl: dict = {}
    if not args.quick and not args.no_sheeprl:
        for size in MATCHED:
            for amp in precisions("cpu"):  # both sides on the CPU
                print(f"[agent_speed] ours at {size} dims, {label(amp)} ...", flush=True)
                matched.setdefault(size, {})[label(amp)] = bench_in_fresh_process(
                    "matched", size, amp, args.threads)
                print(f"[agent_speed] sheeprl {size} {SHEEPRL_PRECISION[amp]} ...", flush=True)
                sheeprl.setdefault(size, {})[label(amp)] = sheeprl_bench(
                    16, 64, 5, args.threads, size, SHEEPRL_PRECISION[amp])
    by_isa, default_rows = ({}, []) if args.quick or args.no_isa else isa_rows(args.threads)
    headline: dict = {"updates_per_s": {
        f"{n} {p}": r.get("update_16x64", r["update_preset_batch"])["updates_per_s"]
        for n, by_prec in results.items() for p, r in by_prec.items()}}
    pairs = {}
    for size, by_prec in sheeprl.items():
        for prec, res in by_prec.items():
            if not res.get("ok"):
                continue
            ours = matched[size][prec]
            pairs[f"{size} {prec}"] = {
                "ours_params": ours["params"]["total"], "sheeprl_params": res["params"],
                "ours_s_per_update": ours["update_16x64"]["s_per_update"],
                "sheeprl_s_per_update": res["s_per_update"],
                "speedup": ours["update_16x64"]["updates_per_s"] / res["updates_per_s"]}
    if pairs:
        # the headline is the worst same-precision ratio over the matched sizes
        headline["speedup_vs_sheeprl"] = min(p["speedup"] for p in pairs.values())
        headline["speedup_vs_sheeprl_pairs"] = {k: round(v["speedup"], 3)
                                                for k, v in pairs.items()}
    else:
        headline["speedup_vs_sheeprl"] = None
        headline["sheeprl_unavailable"] = ({f"{s} {p}": r.get("reason")
                                            for s, b in sheeprl.items() for p, r in b.items()}
                                           or "skipped (--quick or --no-sheeprl)")
    if by_isa:
        headline["isa"] = by_isa
        headline.update(busy_slowdowns(default_rows))
    versions = {"python": platform.python_version(), "torch": torch.__version__,
                "numpy": np.__version__, "gymnasium": gym.__version__}
    report = {"headline": headline, "presets": results, "matched": matched, "sheeprl": sheeprl,
              "pairs": pairs, "default_run_rows": default_rows,
              "command": " ".join([Path(sys.argv[0]).name] + (argv or sys.argv[1:])),
              "machine": machine(), "versions": versions, "device": device,
              "time": time.strftime("%Y-%m-%dT%H:%M:%S")}
    out = args.out or ROOT / "results" / ("agent_speed_quick.json" if args.quick
                                          else "agent_speed.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    plot(report, out.with_suffix(".png"))
    print(f"[agent_speed] wrote {out}")
    print(json.dumps(headline, indent=2))


if __name__ == "__main__":
    main()
