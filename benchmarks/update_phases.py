"""Where a DreamerV3 update's time goes: wall time per phase and the profiler's top ops.

Usage: ``python benchmarks/update_phases.py [--quick] [--out FILE] [--sizes dreamer_v3_S]``

For our agent at sheeprl's XS and S dimensions (``agent_speed.MATCHED``), batch 16 x 64,
float32 and (where native) bf16, each in a fresh process: seconds per full update, then the
update's parts timed one by one as :meth:`Agent._update` runs them (world-model forward,
imagination forward, replay-value forward, the one backward, the optimiser step), the
world-model forward's own parts (encoder, 64-step filter loop, decoder loss; timed as
separate forward passes), the 15 ops with the most self time under ``torch.profiler``, and
the GFLOP of the update's matmuls and convs (``torch.utils.flop_counter``).
A full run writes ``benchmarks/results/update_phases.json`` and ``.png``; ``--quick`` runs
the XS size in float32 with 2 updates (``update_phases_quick.json``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from microdreamer.agent import Agent
from microdreamer.cli import int_at_least

try:
    from agent_speed import MATCHED, image_agent, label, make_batch, matched_config, precisions
    from common import in_fresh_process, out_path, parser, write_result
except ImportError:  # run as a module from the project root
    from benchmarks.agent_speed import (
        MATCHED,
        image_agent,
        label,
        make_batch,
        matched_config,
        precisions,
    )
    from benchmarks.common import in_fresh_process, out_path, parser, write_result

PHASES = ("world_model_fwd", "imagination_fwd", "replay_value_fwd", "backward", "optimizer")
PARTS = ("encoder_fwd", "filter_loop_fwd", "decoder_loss_fwd")


def timed_update(agent: Agent, data: dict) -> dict[str, float]:
    """One update, as Agent._update does it, with a clock between its phases."""
    times: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        times[name] = now - clock
        clock = now

    with agent._autocast():
        losses, deters, stochs, _ = agent.wm.loss(
            data["obs"], data["action"], data["reward"], data["is_first"],
            data["is_terminal"])
        lap("world_model_fwd")
        ac_losses, _, start = agent._imagine(deters.detach().flatten(0, 1),
                                             stochs.detach().flatten(0, 1),
                                             data["is_terminal"].flatten())
        lap("imagination_fwd")
        losses.update(ac_losses)
        losses["repval"] = agent._replay_value(data, start)
        lap("replay_value_fwd")
    total = sum(agent.cfg.loss_scales[k] * v for k, v in losses.items())
    opt = agent.opts["all"]
    opt.zero_grad(set_to_none=True)
    total.backward()
    lap("backward")
    opt.step()
    lap("optimizer")
    return times


def timed_parts(agent: Agent, data: dict) -> dict[str, float]:
    """The world-model forward's parts, each as its own forward pass."""
    wm, rssm, cfg = agent.wm, agent.wm.rssm, agent.cfg
    b, t = data["reward"].shape
    flat = {k: v.flatten(0, 1) for k, v in data["obs"].items()}
    out = {}
    with agent._autocast():
        t0 = time.perf_counter()
        embed = wm.encoder(flat)
        out["encoder_fwd"] = time.perf_counter() - t0
        emb_in = rssm.embed_in(embed).view(b, t, -1)
        act_in = rssm.action_in(data["action"])
        t0 = time.perf_counter()
        deters, stochs, _ = rssm.observe(emb_in, act_in, data["is_first"],
                                         embed.new_zeros(b, cfg.deter),
                                         embed.new_zeros(b, cfg.stoch * cfg.classes))
        out["filter_loop_fwd"] = time.perf_counter() - t0
        feat = wm.feat(deters, stochs).flatten(0, 1)
        t0 = time.perf_counter()
        wm.decoder.loss(feat, flat).mean()
        out["decoder_loss_fwd"] = time.perf_counter() - t0
    return out


def count_gflop(size: str, amp: str | None, batch: dict) -> dict[str, float]:
    """GFLOP of one update's matmuls and convs (torch.utils.flop_counter), by op.

    Counted on an agent without compiled kernels: ops inside compiled graphs do not pass
    the dispatcher the counter listens on.
    """
    from torch.utils.flop_counter import FlopCounterMode

    agent = image_agent(matched_config(size, amp, fused_norm=False))
    counter = FlopCounterMode(display=False)
    with counter:
        agent.train(batch)
    out = {str(k).removeprefix("aten."): v / 1e9
           for k, v in counter.get_flop_counts()["Global"].items()}
    out["total"] = counter.get_total_flops() / 1e9
    return out


def measure(size: str, amp: str | None, updates: int) -> dict:
    """All figures of one configuration (run inside its own process)."""
    agent = image_agent(matched_config(size, amp))
    batch = make_batch(16, 64, np.random.default_rng(0))
    agent.train(batch)  # warm-up: allocator, compiled kernels
    full = []
    for _ in range(updates):
        t0 = time.perf_counter()
        agent.train(batch)
        full.append(time.perf_counter() - t0)
    data = agent._prep(batch)
    phases = [timed_update(agent, data) for _ in range(updates)]
    parts = [timed_parts(agent, data) for _ in range(updates)]
    median = lambda rows, k: float(np.median([r[k] for r in rows]))  # noqa: E731
    from torch.profiler import profile
    with profile() as prof:
        agent.train(batch)
    top = [{"op": e.key, "self_s": e.self_cpu_time_total / 1e6, "calls": e.count}
           for e in sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)[:15]]
    return {"s_per_update": float(np.median(full)), "all_s": full,
            "gflop_per_update": count_gflop(size, amp, batch),
            "phases_s": {k: median(phases, k) for k in PHASES},
            "world_model_parts_s": {k: median(parts, k) for k in PARTS},
            "top_ops_profiled": top, "params": agent.num_params()["total"]}


def plot(results: dict, path: Path) -> None:
    """Stacked bar per configuration: seconds per phase."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [f"{s.split('_')[-1]} {p}" for s, by in results.items() for p in by]
    rows = [r for by in results.values() for r in by.values()]
    fig, ax = plt.subplots(figsize=(7, 0.5 * len(rows) + 1.5))
    left = np.zeros(len(rows))
    for phase in PHASES:
        vals = np.array([r["phases_s"][phase] for r in rows])
        ax.barh(names, vals, left=left, label=phase)
        left += vals
    ax.set_xlabel("seconds per update (batch 16 x 64)")
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title("DreamerV3 update by phase, our agent at sheeprl's dimensions", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    """Measure each size and precision in a fresh process; write JSON and PNG."""
    started = time.time()
    ap = parser("update_phases", __doc__.splitlines()[0])
    ap.add_argument("--sizes", default=",".join(MATCHED), help="comma list of MATCHED sizes")
    ap.add_argument("--threads", type=int_at_least(1), default=2)
    ap.add_argument("--only", default=None, help=argparse.SUPPRESS)  # size:precision:updates
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.only:
        size, prec, updates = args.only.split(":")
        res = measure(size, None if prec == "fp32" else prec, int(updates))
        print("RESULT " + json.dumps(res), flush=True)
        return
    sizes = ["dreamer_v3_XS"] if args.quick else args.sizes.split(",")
    precs = [None] if args.quick else precisions("cpu")
    updates = 2 if args.quick else 5
    results: dict = {}
    for size in sizes:
        for amp in precs:
            print(f"[update_phases] {size} {label(amp)} ...", flush=True)
            res = in_fresh_process(__file__, ["--threads", str(args.threads), "--only",
                                              f"{size}:{label(amp)}:{updates}"],
                                   f"update_phases {size} {label(amp)}")
            results.setdefault(size, {})[label(amp)] = res
            print(f"  {res['s_per_update']:.3f} s/update  " + "  ".join(
                f"{k} {v:.3f}" for k, v in res["phases_s"].items()), flush=True)
    headline = {f"{s} {p}": {"s_per_update": round(r["s_per_update"], 3),
                             "gflop_per_update": round(r["gflop_per_update"]["total"], 1),
                             **{k: round(v, 3) for k, v in r["phases_s"].items()},
                             **{k: round(v, 3) for k, v in r["world_model_parts_s"].items()}}
                for s, by in results.items() for p, r in by.items()}
    plot(results, out_path("update_phases", args).with_suffix(".png"))
    write_result("update_phases", args, headline, results, started)


if __name__ == "__main__":
    main()
