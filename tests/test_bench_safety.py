"""Safety: limits clamp, and outputs go off on exception, SIGINT, SIGTERM and the watchdog."""

import os
import signal
import threading
import time

import pytest

from microdreamer.bench.safety import LimitError, Limits, SafetyGuard


class Outputs:
    """Counts the all-off calls; thread-safe enough for the watchdog."""

    def __init__(self):
        self.offs = 0
        self.on = True

    def off(self):
        self.offs += 1
        self.on = False


def test_limits_clamp_and_refuse():
    lim = Limits(freq_hz=(2.1e6, 2.9e6), vpp=(0.0, 14.0), n_pzt=8)
    assert lim.clamp(5e6, 20.0) == (2.9e6, 14.0)
    assert lim.clamp(1e6, -3.0) == (2.1e6, 0.0)
    assert lim.clamp(2.5e6, 10.0) == (2.5e6, 10.0)
    with pytest.raises(LimitError, match="not finite"):
        lim.clamp(float("nan"), 10.0)
    with pytest.raises(LimitError, match="PZTs 1..8"):
        lim.check_pzt(9)
    assert lim.check_pzt(None) == 0
    with pytest.raises(ValueError, match="limits.vpp"):
        Limits(vpp=(10.0, 5.0))
    with pytest.raises(ValueError, match="limits.freq_hz"):
        Limits(freq_hz=(0.0, 1.0))


def test_exception_inside_guard_switches_off():
    out = Outputs()
    with pytest.raises(RuntimeError, match="boom"), SafetyGuard(out.off, watchdog_s=None) as g:
        g.armed(True)
        raise RuntimeError("boom")
    assert not out.on
    assert any("boom" in t for t in g.trips)


def test_watchdog_trips_only_while_armed():
    out = Outputs()
    with SafetyGuard(out.off, watchdog_s=0.15) as g:
        time.sleep(0.4)
        assert out.offs == 0, "unarmed: nothing to switch off"
        g.armed(True)
        for _ in range(6):        # commands keep coming: no trip
            time.sleep(0.05)
            g.kick()
        assert out.offs == 0
        time.sleep(0.5)           # silence: the watchdog trips once and disarms
        assert out.offs == 1 and not g.is_armed
        assert "watchdog" in g.trips[-1]


@pytest.mark.skipif(threading.current_thread() is not threading.main_thread(),
                    reason="signal handlers need the main thread")
def test_sigint_switches_off_then_raises_keyboardinterrupt():
    out = Outputs()
    before = signal.getsignal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt), SafetyGuard(out.off, watchdog_s=None) as g:
        g.armed(True)
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(1.0)
    assert out.offs >= 1 and not out.on
    assert "SIGINT" in g.trips[0]
    assert signal.getsignal(signal.SIGINT) is before, "handler restored"


def test_sigterm_switches_off_and_exits():
    out = Outputs()
    old = signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        with pytest.raises(SystemExit) as exc, SafetyGuard(out.off, watchdog_s=None):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1.0)
        assert exc.value.code == 128 + signal.SIGTERM
        assert not out.on
    finally:
        signal.signal(signal.SIGTERM, old)


def test_failing_off_is_recorded_not_raised():
    def broken():
        raise OSError("cable unplugged")

    g = SafetyGuard(broken, watchdog_s=None)
    g.shutdown("test")
    assert "FAILED: cable unplugged" in g.trips[-1]
