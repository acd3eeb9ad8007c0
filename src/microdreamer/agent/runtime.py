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


class ThreadGovernor:
    """One intra-op thread while another process shares the cores; all of them otherwise.

    Why: OpenMP threads meet at a barrier after every parallel op, and libgomp's threads
    spin there before they sleep. When another process holds one of two cores, each meeting
    waits for a descheduled thread: on 2 cores beside one busy process a default-run update
    took several seconds against ~0.6 s idle, and ~0.9 s on one thread, which waits for
    nobody (``benchmarks/default_run_speed.py``). Passive waiting avoids the collapse too but
    made idle updates ~30% slower. So the governor watches the update times (``observe``):

    * at all threads, ``strikes`` updates in a row slower than ``slow_factor`` x the running
      average mean the cores became shared: drop to one thread at once;
    * every ``probe_every`` updates (the first time after ``first_probe``), one update runs
      at the other thread count, which is kept if that update beat the running average by
      ``keep_margin`` (a run that starts on shared cores, or whose cores became free
      again: several times faster). The margin keeps an idle run from settling on one
      thread because its young average still held the first, slower updates (a 2-core
      AVX2 EPYC: one thread 0.41 s, two 0.32 s, and a probe at update 5 won by noise).
    """

    def __init__(self, threads: int, slow_factor: float = 2.0, strikes: int = 2,
                 probe_every: int = 50, first_probe: int = 5, keep_margin: float = 0.9
                 ) -> None:
        self.full = max(1, int(threads))
        self.slow_factor, self.strikes, self.probe_every = slow_factor, strikes, probe_every
        self.keep_margin = keep_margin
        self.threads = self.full
        self.avg: float | None = None  # running average update time at self.threads
        self.switches = 0  # how often the thread count changed
        self._slow = 0
        self._since_probe = probe_every - first_probe
        self._probe_from: tuple[int, float | None] | None = None

    def _set(self, n: int) -> None:
        if n != self.threads:
            torch.set_num_threads(n)
            self.threads = n
            self.switches += 1

    def observe(self, seconds: float) -> None:
        """Feed one update's wall time; may change ``torch``'s intra-op thread count."""
        if self.full == 1:
            return
        if self._probe_from is not None:  # this update was a probe
            back, avg = self._probe_from
            self._probe_from = None
            if avg is not None and seconds >= self.keep_margin * avg:
                self._set(back)
            else:
                self.avg = seconds
            return
        if self.avg is None:
            self.avg = seconds
        elif self.threads == self.full and seconds > self.slow_factor * self.avg:
            self._slow += 1
            if self._slow >= self.strikes:  # the cores became shared
                self._slow, self.avg, self._since_probe = 0, None, 0
                self._set(1)
                return
        else:
            self._slow = 0
            self.avg = 0.8 * self.avg + 0.2 * seconds
        self._since_probe += 1
        if self._since_probe >= self.probe_every:
            self._since_probe = 0
            self._probe_from = (self.threads, self.avg)
            self._set(1 if self.threads == self.full else self.full)
