"""The default run's cost on ordinary CPUs: seconds per update by instruction set, thread
policy and competing load, beside the float32 GEMM peak measured in the same process.

Usage: ``python benchmarks/default_run_speed.py [--quick] [--out FILE] [--updates N]``

Each configuration runs in its own process, because the variables it sets act only before
torch loads: ``ATEN_CPU_CAPABILITY`` (PyTorch's own kernels) with ``ONEDNN_MAX_CPU_ISA``
(oneDNN's) to emulate an older CPU, and ``OMP_WAIT_POLICY``. Thread policies: ``adaptive``
(the default: libgomp's spinning barriers and the trainer's ``ThreadGovernor``, which drops
to one thread while the cores are shared), ``fixed`` (``adapt_threads=false``: two threads
always) and ``passive`` (``OMP_WAIT_POLICY=PASSIVE``, two threads that sleep at barriers).
The process measures a 2048^3 float32 GEMM (the peak under that ISA), builds the default
run (``configs/default.yaml``; ``previous``: the same run at the earlier batch 16 x 32 and
ratio 128, the same number of updates per env step), fills 1,200 env steps, times
``--updates`` updates after 3 warm-up ones, and counts one update's matmul/conv FLOPs
(``torch.utils.flop_counter``) for its share of the peak. "busy" runs beside one process
spinning on a core, as when another job shares a 2-core machine.

Headline: ``s_per_update`` (native ISA, adaptive, idle), ``avx2_s_per_update``,
``speedup_vs_previous`` (the previous default's s/update over the new one's, same ISA,
policy and load), ``busy_slowdown_<policy>`` (busy over idle, median of the timed updates),
``predicted_minutes_to_10k`` (10,000 env steps: the measured env-step and update costs at
the default's ratio; the default run reached 90% there in its runs).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

from microdreamer.cli import int_at_least

try:
    from common import (
        emulable_isas,
        gemm_peak_gflops,
        in_fresh_process,
        isa_env,
        parser,
        write_result,
    )
except ImportError:  # run as a module from the project root
    from benchmarks.common import (
        emulable_isas,
        gemm_peak_gflops,
        in_fresh_process,
        isa_env,
        parser,
        write_result,
    )

PREVIOUS = {"batch_length": 32, "train_ratio": 128}
STEPS = 10_000


def child(config: str, policy: str, updates: int) -> dict:
    """Time the default run's update in this process (its env was set by the parent)."""
    import numpy as np
    import torch  # loads OpenMP with the parent's settings, before microdreamer sets its own
    from torch.utils.flop_counter import FlopCounterMode

    from microdreamer.cli import load_config
    from microdreamer.train import Collector, TrainConfig, Trainer

    peak = gemm_peak_gflops()
    overrides = dict(PREVIOUS) if config == "previous" else {}
    overrides["adapt_threads"] = policy == "adaptive"
    data = load_config("default", overrides)
    data["run_dir"] = os.path.join(tempfile.mkdtemp(), "run")
    trainer = Trainer(TrainConfig.from_dict(data))
    collector = Collector(trainer, trainer.policy_fn(trainer.agent))
    while trainer.env_steps < 1200:
        collector.step()
    env_s = trainer.env_seconds / trainer.env_steps_timed
    # FLOPs first, within the trainer's untimed warm-up updates: the counted update is
    # several times slower and, timed, would mislead the thread governor's average
    with FlopCounterMode(display=False) as counter:
        trainer.train_step()
    gflop = counter.get_total_flops() / 1e9
    for _ in range(3):
        trainer.train_step()
    times = []
    for _ in range(updates):
        t0 = time.perf_counter()
        trainer.train_step()
        times.append(time.perf_counter() - t0)
    collector.close()
    trainer.close()
    s = float(np.median(times))
    cfg = trainer.cfg
    n_updates = trainer.updates_due(STEPS - cfg.prefill)
    return {"capability": torch.backends.cpu.get_cpu_capability(),
            "threads_at_end": torch.get_num_threads(), "gemm_peak_gflops": round(peak, 1),
            "s_per_update": round(s, 4), "s_per_update_min": round(min(times), 4),
            "gflop_per_update": round(gflop, 2), "share_of_peak": round(gflop / s / peak, 3),
            "env_step_ms": round(env_s * 1e3, 3),
            "batch": [trainer.batch_size, trainer.batch_length],
            "train_ratio": cfg.train_ratio, "updates_to_10k": n_updates,
            "predicted_minutes_to_10k": round((n_updates * s + STEPS * env_s) / 60, 1)}


def run_one(config: str, isa: str, policy: str, load: str, updates: int) -> dict:
    env: dict[str, str | None] = {**isa_env(isa),
                                  "OMP_WAIT_POLICY": "PASSIVE" if policy == "passive" else None}
    busy = (subprocess.Popen([sys.executable, "-c", "while True: pass"])
            if load == "busy" else None)
    try:
        res = in_fresh_process(__file__, ["--child", f"{config}:{policy}",
                                          "--updates", str(updates)],
                               f"{config} {isa} {policy} {load}", env=env)
    finally:
        if busy is not None:
            busy.kill()
            busy.wait()
    print(f"  {config:>8} {isa:>6} {policy:>8} {load:>4}: {res['s_per_update']:.3f} s/update, "
          f"{res['share_of_peak']:.0%} of {res['gemm_peak_gflops']:.0f} GFLOP/s, "
          f"predicted {res['predicted_minutes_to_10k']} min to 10k steps", flush=True)
    return {"config": config, "isa": isa, "policy": policy, "load": load, **res}


def main(argv: list[str] | None = None) -> None:
    ap = parser("default_run_speed", __doc__.splitlines()[0])
    ap.add_argument("--updates", type=int_at_least(1), default=None,
                    help="timed updates per config")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    updates = args.updates or (2 if args.quick else 12)
    if args.child:
        print("RESULT " + json.dumps(child(*args.child.split(":"), updates)), flush=True)
        return
    started = time.time()
    isas = emulable_isas()
    native = isas[0]
    plan = [("default", native, "adaptive", "idle")]
    if not args.quick:
        plan += [("previous", native, "adaptive", "idle"), ("default", native, "adaptive", "busy")]
        plan += [("default", native, policy, load) for policy in ("fixed", "passive")
                 for load in ("idle", "busy")]
        plan += [("default", isa, "adaptive", load) for isa in isas[1:]
                 for load in ("idle", "busy")]
    rows = [run_one(*p, updates) for p in plan]

    def find(config: str, isa: str, policy: str, load: str) -> dict | None:
        return next((r for r in rows if (r["config"], r["isa"], r["policy"], r["load"])
                     == (config, isa, policy, load)), None)

    base = find("default", native, "adaptive", "idle")
    headline: dict = {"isa": native, "s_per_update": base["s_per_update"],
                      "share_of_peak": base["share_of_peak"],
                      "predicted_minutes_to_10k": base["predicted_minutes_to_10k"]}
    prev = find("previous", native, "adaptive", "idle")
    if prev:
        headline["speedup_vs_previous"] = round(prev["s_per_update"] / base["s_per_update"], 2)
    avx2 = find("default", "avx2", "adaptive", "idle")
    if avx2:
        headline["avx2_s_per_update"] = avx2["s_per_update"]
        headline["avx2_predicted_minutes_to_10k"] = avx2["predicted_minutes_to_10k"]
    for policy in ("adaptive", "fixed", "passive"):
        idle, busy = (find("default", native, policy, load) for load in ("idle", "busy"))
        if idle and busy:
            headline[f"busy_slowdown_{policy}"] = round(busy["s_per_update"]
                                                       / idle["s_per_update"], 2)
    write_result("default_run_speed", args, headline, {"rows": rows}, started)


if __name__ == "__main__":
    main()
