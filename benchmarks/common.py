"""Shared benchmark plumbing: arguments, machine description, result JSON.

Convention (DESIGN.md): ``python benchmarks/NAME.py [--quick] [--out FILE]``; ``--quick``
is a smoke run within a minute whose figures are not quoted; a full run writes
``benchmarks/results/NAME.json`` with a top-level ``headline``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

from microdreamer.runs import cpu_isa, machine_info

RESULTS = Path(__file__).resolve().parent / "results"
# The lab's real data (outside the repository, ../shared/data; see its README): each bench
# log CSV is one session, and the vascular chip those logs were tracked on.
LAB_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
LAB_SESSIONS = (LAB_DATA / "bench-logs", LAB_DATA / "bench-logs-validation")
LAB_CHIPS = LAB_DATA / "chips"
LAB_CHIP = LAB_CHIPS / "default_segmentation_vascular_large.png"
# sheeprl (the reference DreamerV3) lives in a venv of its own: its pins (lightning, hydra)
# stay out of ours; agent_speed.py and standard_tasks.py install it there on first use.
SHEEPRL_VENV = Path("/tmp/sheeprl-venv")
PACKAGES = ("microdreamer", "numpy", "scipy", "torch", "gymnasium",
            "opencv-contrib-python-headless", "stable-baselines3", "sheeprl")


def parser(name: str, description: str) -> argparse.ArgumentParser:
    """An argument parser with the convention's ``--quick`` and ``--out``."""
    p = argparse.ArgumentParser(prog=f"benchmarks/{name}.py", description=description)
    p.add_argument("--quick", action="store_true", help="smoke run (< 1 min), not quoted")
    p.add_argument("--out", type=Path, default=None,
                   help=f"result JSON (default benchmarks/results/{name}.json; "
                        f"{name}_quick.json with --quick)")
    return p


def machine() -> dict:
    """This machine, as every result records it (one home: microdreamer.runs)."""
    return machine_info()


def isa() -> list[str]:
    """This CPU's speed-deciding vector extensions (microdreamer.runs.cpu_isa)."""
    return cpu_isa()


def versions() -> dict:
    """Installed versions of the packages that matter to the figures."""
    out = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return out


def out_path(name: str, args: argparse.Namespace) -> Path:
    """Where the result JSON goes for these arguments."""
    if args.out is not None:
        return Path(args.out)
    return RESULTS / (f"{name}_quick.json" if args.quick else f"{name}.json")


def write_result(name: str, args: argparse.Namespace, headline: dict, detail: dict,
                 started: float) -> Path:
    """Write the result JSON (headline, detail, command, machine, versions); return its path."""
    path = out_path(name, args)
    path.parent.mkdir(parents=True, exist_ok=True)
    record = {"benchmark": name, "headline": headline, "quick": bool(args.quick),
              "command": " ".join([Path(sys.argv[0]).as_posix(), *sys.argv[1:]]),
              "wall_s": round(time.time() - started, 1), "machine": machine(),
              "versions": versions(), "detail": detail,
              "date": time.strftime("%Y-%m-%d %H:%M:%S")}
    path.write_text(json.dumps(record, indent=2, default=float))
    print(f"headline: {json.dumps(headline)}")
    print(f"wrote {path}")
    return path


def in_fresh_process(script: str, args: list[str], what: str,
                     env: dict[str, str | None] | None = None, timeout: float = 1800) -> dict:
    """Run ``script`` with ``args`` in a new Python process; return the JSON it prints on a
    ``RESULT `` line (a fresh process per timed configuration keeps earlier models' allocator
    and compile-cache state out of the figures). ``env``: variables to set (or, with the
    value ``None``, to remove) in the child's environment."""
    child = dict(os.environ)
    for key, value in (env or {}).items():
        if value is None:
            child.pop(key, None)
        else:
            child[key] = value
    run = subprocess.run([sys.executable, str(Path(script).resolve()), *args],
                         capture_output=True, text=True, timeout=timeout, env=child)
    for line in run.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    raise RuntimeError(f"{what} failed in its own process:\n{run.stderr[-4000:]}")


# oneDNN's name for each ATEN_CPU_CAPABILITY we emulate (both must be set before torch loads)
ONEDNN_ISA = {"avx2": "AVX2", "avx512": "AVX512_CORE"}


def emulable_isas() -> list[str]:
    """This CPU's own vector ISA first, then the older ones PyTorch can emulate on it."""
    import torch

    native = torch.backends.cpu.get_cpu_capability().lower()
    return ["avx512", "avx2"] if native.startswith("avx512") else ["avx2"]


def isa_env(isa: str) -> dict[str, str]:
    """The environment that makes a fresh process run PyTorch's and oneDNN's ``isa`` kernels."""
    return {"ATEN_CPU_CAPABILITY": isa, "ONEDNN_MAX_CPU_ISA": ONEDNN_ISA[isa]}


def gemm_peak_gflops(n: int = 2048, reps: int = 5) -> float:
    """float32 GEMM GFLOP/s in this process: the peak an update's share is measured against."""
    import torch

    a = torch.randn(n, n)
    torch.mm(a, a)  # warm-up
    t0 = time.perf_counter()
    for _ in range(reps):
        torch.mm(a, a)
    return reps * 2 * n ** 3 / (time.perf_counter() - t0) / 1e9


def sheeprl_python(log: list[str]) -> Path | None:
    """The Python of ``SHEEPRL_VENV`` with sheeprl importable, installing it (with this
    process's torch version) on first use; None if that fails, with pip's output in ``log``."""
    import torch

    py = SHEEPRL_VENV / "bin" / "python"
    if not py.exists():
        subprocess.run([sys.executable, "-m", "venv", str(SHEEPRL_VENV)], check=True,
                       capture_output=True, text=True, timeout=300)
    if subprocess.run([str(py), "-c", "import sheeprl"], capture_output=True).returncode == 0:
        return py
    pip = subprocess.run([str(py), "-m", "pip", "install", "-q",
                          f"torch=={torch.__version__.split('+')[0]}", "sheeprl"],
                         capture_output=True, text=True, timeout=1200)
    log.append(pip.stdout[-2000:] + pip.stderr[-4000:])
    return py if pip.returncode == 0 else None
