"""Run-time settings and facts of the agent: allocator behaviour, bf16 support, autocast."""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

import torch

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_tuned = False


def keep_freed_memory(limit_bytes: int = 1 << 30) -> bool:
    """Let glibc reuse freed blocks up to ``limit_bytes`` instead of returning them to the OS.

    By default glibc serves every block over 32 MiB by ``mmap`` and unmaps it on free, so
    each of the update's large activations (a 1024x32x32x32 feature map is 128 MiB) is
    page-faulted in afresh: measured here, a fresh 128 MiB tensor op costs 34 ms against
    10 ms in reused memory, and a tiny-preset update 20-25% more. Process-wide and
    idempotent; returns False where it does not apply (not glibc).
    """
    global _tuned
    if _tuned:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        ok = libc.mallopt(_M_MMAP_THRESHOLD, limit_bytes) == 1
        ok = libc.mallopt(_M_TRIM_THRESHOLD, limit_bytes) == 1 and ok
    except (OSError, AttributeError):
        return False
    _tuned = ok
    return ok


def cpu_bf16_supported() -> bool:
    """Whether this CPU computes bf16 natively (AVX512-BF16 or AMX), so autocast pays off."""
    cpu = getattr(torch, "cpu", None)
    checks = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
    return any(bool(getattr(cpu, name, lambda: False)()) for name in checks)


def autocast_dtype(device_type: str) -> torch.dtype | None:
    """The dtype autocast computes in on ``device_type`` now, or None when it is off."""
    if torch.is_autocast_enabled(device_type):
        return torch.get_autocast_dtype(device_type)
    return None
