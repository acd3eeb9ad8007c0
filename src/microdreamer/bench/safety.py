"""PZT safety: hardware limits that clamp every command, and outputs off whatever happens.

``Limits`` is applied by the instrument drivers themselves (:mod:`.generator`,
:mod:`.switch`), so no caller can send a frequency or an amplitude outside the bench's
configured range. ``SafetyGuard`` switches every output off on normal exit, on an
exception, on Ctrl-C (SIGINT), on SIGTERM, at interpreter exit and, through a watchdog
thread, when no command arrived for ``watchdog_s`` seconds while an output was on.
"""

from __future__ import annotations

import atexit
import logging
import math
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

log = logging.getLogger(__name__)


class LimitError(ValueError):
    """A command that no clamping can make safe (not finite, or a PZT that is not wired)."""


@dataclass(frozen=True)
class Limits:
    """The bench's hardware limits; every command is clamped into them.

    Attributes:
        freq_hz: (min, max) drive frequency, Hz. The paper's bench: 2.1-2.9 MHz.
        vpp: (min, max) amplitude in volts peak-to-peak at the generator output
            (6-14 Vpp on the paper's bench). A command below ``vpp[0]`` is raised to it,
            except 0, which means off.
        n_pzt: PZTs wired (numbered 1..n_pzt; 0 / None = off).
    """

    freq_hz: tuple[float, float] = (2.1e6, 2.9e6)
    vpp: tuple[float, float] = (0.0, 14.0)
    n_pzt: int = 8

    def __post_init__(self) -> None:
        f_lo, f_hi = (float(v) for v in self.freq_hz)
        v_lo, v_hi = (float(v) for v in self.vpp)
        if not (math.isfinite(f_lo) and math.isfinite(f_hi) and 0 < f_lo <= f_hi):
            raise ValueError(f"limits.freq_hz must be [min, max] with 0 < min <= max, "
                             f"got {list(self.freq_hz)}")
        if not (math.isfinite(v_lo) and math.isfinite(v_hi) and 0 <= v_lo <= v_hi and v_hi > 0):
            raise ValueError(f"limits.vpp must be [min, max] with 0 <= min <= max, max > 0, "
                             f"got {list(self.vpp)}")
        if int(self.n_pzt) < 1:
            raise ValueError(f"limits.n_pzt must be >= 1, got {self.n_pzt}")

    def clamp(self, freq_hz: float, vpp: float) -> tuple[float, float]:
        """(frequency, Vpp) clamped into the limits; raises :class:`LimitError` if not finite."""
        if not (math.isfinite(freq_hz) and math.isfinite(vpp)):
            raise LimitError(f"drive command not finite: frequency {freq_hz} Hz, {vpp} Vpp")
        f = min(max(float(freq_hz), self.freq_hz[0]), self.freq_hz[1])
        v = min(max(float(vpp), self.vpp[0]), self.vpp[1])
        return f, v

    def check_pzt(self, pzt: int | None) -> int:
        """The PZT number as an int (0 = off); raises :class:`LimitError` if not wired."""
        p = 0 if pzt is None else int(pzt)
        if not 0 <= p <= self.n_pzt:
            raise LimitError(f"PZT {pzt} is not wired: this bench has PZTs 1..{self.n_pzt} "
                             "(0 or None = off)")
        return p


class SafetyGuard:
    """Calls ``all_off`` on exit, exception, SIGINT, SIGTERM and a watchdog timeout.

    Use as a context manager around everything that drives the bench. ``kick()`` on
    every command (and ``armed(True)`` while an output is on) keeps the watchdog quiet.
    Signal handlers are installed only from the main thread (Python's rule); the
    previous handlers run after the outputs are off, so Ctrl-C still raises
    ``KeyboardInterrupt`` and training stops as it would without a bench.

    Args:
        all_off: switches every output off; must be safe to call repeatedly and from
            another thread.
        watchdog_s: seconds without a command after which a driven output is switched
            off (None or 0: no watchdog).
        on_trip: called with a reason string after each safety shutdown (for logging).
    """

    def __init__(self, all_off: Callable[[], None], watchdog_s: float | None = 2.0,
                 on_trip: Callable[[str], None] | None = None) -> None:
        self._all_off = all_off
        self.watchdog_s = float(watchdog_s) if watchdog_s else 0.0
        self._on_trip = on_trip
        self._lock = threading.RLock()
        self._last_kick = time.monotonic()
        self._armed = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._old_handlers: dict[int, object] = {}
        self._installed = False
        self.trips: list[str] = []

    # ------------------------------------------------------------------ lifecycle
    def install(self) -> SafetyGuard:
        """Start the watchdog, register the exit hook and (main thread) the signals."""
        if self._installed:
            return self
        self._installed = True
        atexit.register(self._atexit)
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old_handlers[sig] = signal.getsignal(sig)
                signal.signal(sig, self._on_signal)
        if self.watchdog_s > 0:
            self._stop.clear()
            self._thread = threading.Thread(target=self._watch, name="microdreamer-watchdog",
                                            daemon=True)
            self._thread.start()
        return self

    def uninstall(self) -> None:
        """Outputs off, stop the watchdog, restore the signal handlers."""
        if not self._installed:
            return
        self.shutdown("closed")
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._thread = None
        if threading.current_thread() is threading.main_thread():
            for sig, old in self._old_handlers.items():
                signal.signal(sig, old)
        self._old_handlers.clear()
        atexit.unregister(self._atexit)
        self._installed = False

    def __enter__(self) -> SafetyGuard:
        return self.install()

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc is not None:
            self.shutdown(f"exception: {exc_type.__name__}: {exc}")
        self.uninstall()

    # ------------------------------------------------------------------ use
    def kick(self) -> None:
        """A command was sent: restart the watchdog's clock."""
        self._last_kick = time.monotonic()

    def armed(self, on: bool) -> None:
        """Tell the watchdog whether an output is on (it only trips while one is)."""
        self._armed = bool(on)
        self.kick()

    @property
    def is_armed(self) -> bool:
        return self._armed

    def shutdown(self, reason: str) -> None:
        """Every output off now; never raises (a failure is logged and recorded)."""
        with self._lock:
            try:
                self._all_off()
            except Exception as err:  # noqa: BLE001 - a shutdown must not raise
                reason = f"{reason}; switching outputs off FAILED: {err}"
                log.error("bench safety: %s", reason)
            self._armed = False
            self.trips.append(reason)
            if self._on_trip is not None:
                try:
                    self._on_trip(reason)
                except Exception:  # noqa: BLE001
                    log.exception("bench safety: on_trip callback failed")

    # ------------------------------------------------------------------ internals
    def _watch(self) -> None:
        period = min(0.05, self.watchdog_s / 4)
        while not self._stop.wait(period):
            if self._armed and time.monotonic() - self._last_kick > self.watchdog_s:
                self.shutdown(f"watchdog: no command for {self.watchdog_s:g} s")

    def _on_signal(self, signum: int, frame) -> None:
        name = signal.Signals(signum).name
        self.shutdown(f"signal {name}")
        old = self._old_handlers.get(signum)
        if callable(old):
            old(signum, frame)
        elif signum == signal.SIGINT:
            raise KeyboardInterrupt
        elif old == signal.SIG_DFL:
            raise SystemExit(128 + signum)

    def _atexit(self) -> None:
        self.shutdown("interpreter exit")
