"""PZT switching: exact serial bytes, the order of generator/relay steps, and outputs off
whatever fails (bench.switch)."""

from __future__ import annotations

import math
from collections.abc import Callable

import pytest

serial = pytest.importorskip("serial")

from microdreamer.bench.safety import LimitError, Limits, SafetyGuard  # noqa: E402
from microdreamer.bench.switch import (  # noqa: E402
    ChannelSwitch,
    PZTDriver,
    RelayBoard,
    RelaySwitch,
    SwitchError,
)

BENCH = Limits(freq_hz=(2.1e6, 2.9e6), vpp=(6.0, 14.0), n_pzt=8)


# ---------------------------------------------------------------------- fakes
class FakeGen:
    """Records every call, in order, into a shared event list; clamps like the real one."""

    def __init__(self, events: list[tuple], name: str = "gen", n_channels: int = 2,
                 limits: Limits = BENCH, fail: str | None = None,
                 exc: BaseException | None = None) -> None:
        self.events = events
        self.name = name
        self.limits = limits
        self.on = {ch: False for ch in range(1, n_channels + 1)}
        self.fail = fail  # "set" / "on" / "off": raise on that call
        self.exc = exc or RuntimeError(f"{name} exploded")
        self.closed = False

    def set(self, channel: int, freq_hz: float, vpp: float) -> tuple[float, float]:
        self.events.append((self.name, "set", channel, freq_hz, vpp))
        if self.fail == "set":
            raise self.exc
        return self.limits.clamp(freq_hz, vpp)

    def output(self, channel: int, on: bool) -> None:
        self.events.append((self.name, "output", channel, on))
        if self.fail == ("on" if on else "off"):
            raise self.exc
        self.on[channel] = on

    def off(self) -> None:
        self.events.append((self.name, "off"))
        if self.fail == "off":
            raise self.exc
        self.on = dict.fromkeys(self.on, False)

    def is_on(self, channel: int) -> bool:
        return self.on[channel]

    def close(self) -> None:
        self.events.append((self.name, "close"))
        self.closed = True


class Recorder:
    """Wraps a pyserial object and records each write into the shared event list."""

    def __init__(self, ser, events: list[tuple]) -> None:
        self._ser = ser
        self.events = events

    def write(self, data: bytes) -> int | None:
        self.events.append(("board", data))
        return self._ser.write(data)

    def readline(self) -> bytes:
        return self._ser.readline()

    def reset_input_buffer(self) -> None:
        self._ser.reset_input_buffer()

    def close(self) -> None:
        self._ser.close()

    @property
    def is_open(self) -> bool:
        return self._ser.is_open


class FakeBoardSerial:
    """Python model of pzt_switch.ino (a real board, not an echo), with faults to inject."""

    def __init__(self, events: list[tuple] | None = None, n_relays: int = 8) -> None:
        self.events = events if events is not None else []
        self.n_relays = n_relays
        self.current = 0
        self.is_open = True
        self.reply: Callable[[str], bytes] | None = None  # override the board's answer
        self.gone = False
        self._out: list[bytes] = []

    def write(self, data: bytes) -> int:
        if self.gone:
            raise serial.SerialException("write failed: [Errno 5] Input/output error")
        self.events.append(("board", data))
        for line in data.split(b"\n")[:-1]:
            self._out.append(self._respond(line.decode("ascii")))
        return len(data)

    def _respond(self, cmd: str) -> bytes:
        if self.reply is not None:
            return self.reply(cmd)
        if cmd[:1] == "P" and cmd[1:].isdigit():
            n = int(cmd[1:])
            if n > self.n_relays:
                return f"E relay out of range 0..{self.n_relays}\n".encode()
            self.current = n
            return f"P{n}\n".encode()
        if cmd == "?":
            return f"P{self.current}\n".encode()
        if cmd == "I":
            return f"ID microdreamer-pzt-switch 1 {self.n_relays}\n".encode()
        return b"E bad command\n"

    def readline(self) -> bytes:
        if self.gone:
            raise serial.SerialException("device disconnected")
        return self._out.pop(0) if self._out else b""

    def reset_input_buffer(self) -> None:
        self._out.clear()

    def close(self) -> None:
        self.is_open = False


def assert_never_hot(events: list[tuple]) -> None:
    """Replay the events: no relay change (``P<n>``) while a generator output was on."""
    on: set[tuple[str, int]] = set()
    for ev in events:
        if ev[1] == "output":
            (on.add if ev[3] else on.discard)((ev[0], ev[2]))
        elif ev[1] == "off":
            on = {k for k in on if k[0] != ev[0]}
        elif ev[0] == "board" and ev[1].startswith(b"P"):
            assert not on, f"relay command {ev[1]!r} sent while output {on} was on: {events}"


def loop_switch(events: list[tuple], **kw) -> tuple[RelaySwitch, FakeGen, RelayBoard]:
    ser = serial.serial_for_url("loop://", timeout=0.2)
    board = RelayBoard(Recorder(ser, events), loopback=True, timeout_s=0.2, port="loop://")
    gen = FakeGen(events, **kw)
    return RelaySwitch(gen, board, channel=1, keepalive_s=None), gen, board


def fake_switch(events: list[tuple], **kw) -> tuple[RelaySwitch, FakeGen, FakeBoardSerial]:
    ser = FakeBoardSerial(events)
    board = RelayBoard(ser, timeout_s=0.2, port="fake")
    gen = FakeGen(events, **kw)
    return RelaySwitch(gen, board, channel=1, keepalive_s=None), gen, ser


# ---------------------------------------------------------------------- RelaySwitch
def test_loop_exact_bytes_and_order() -> None:
    events: list[tuple] = []
    sw, gen, board = loop_switch(events)
    assert isinstance(sw, PZTDriver)
    # construction puts the bench in a known state: output off, then all relays open
    assert events == [("gen", "output", 1, False), ("board", b"P0\n")]
    assert sw.set(3, 2.5e6, 10.0) == (3, 2.5e6, 10.0)
    assert sw.set(3, 2.6e6, 10.0) == (3, 2.6e6, 10.0)
    assert sw.set(5, 2.5e6, 8.0) == (5, 2.5e6, 8.0)
    assert sw.active == 5 and sw.applied == (2.5e6, 8.0)
    sw.off()
    assert board.sent == [b"P0\n", b"P3\n", b"P5\n", b"P0\n"]
    assert [e[1] for e in events if e[0] == "board"] == board.sent
    assert events == [
        ("gen", "output", 1, False), ("board", b"P0\n"),
        # new PZT: output off FIRST, relay, values, output on
        ("gen", "output", 1, False), ("board", b"P3\n"), ("gen", "set", 1, 2.5e6, 10.0),
        ("gen", "output", 1, True),
        # same PZT: values only (output already on, no relay traffic)
        ("gen", "set", 1, 2.6e6, 10.0),
        ("gen", "output", 1, False), ("board", b"P5\n"), ("gen", "set", 1, 2.5e6, 8.0),
        ("gen", "output", 1, True),
        ("gen", "output", 1, False), ("board", b"P0\n"),
    ]
    assert_never_hot(events)
    assert sw.active == 0 and sw.applied == (0.0, 0.0) and not gen.is_on(1)
    assert board.selected == 0


def test_open_loop_url_and_close() -> None:
    board = RelayBoard.open("loop://", timeout_s=0.2)
    assert board.loopback and board.selected is None
    board.select(2)
    assert board.selected == 2 and board.ping() == 2
    board.close()
    assert board.sent == [b"P2\n", b"?\n", b"P0\n"] and not board.is_open
    with pytest.raises(SwitchError, match="closed"):
        board.select(1)


def test_same_pzt_output_back_on_and_off_commands() -> None:
    events: list[tuple] = []
    sw, gen, board = loop_switch(events)
    sw.set(2, 2.5e6, 10.0)
    gen.output(1, False)  # someone switched the output off behind the driver's back
    del events[:]
    sw.set(2, 2.5e6, 10.0)
    assert events == [("gen", "set", 1, 2.5e6, 10.0), ("gen", "output", 1, True)]
    for off_cmd in [(0, 2.5e6, 10.0), (None, 2.5e6, 10.0), (2, 2.5e6, 0.0)]:
        sw.set(2, 2.5e6, 10.0)
        assert sw.set(*off_cmd) == (0, 0.0, 0.0)
        assert sw.active == 0 and not gen.is_on(1) and board.selected == 0
    assert_never_hot(events)


def test_clamping_passes_through_and_n_pzt() -> None:
    events: list[tuple] = []
    sw, gen, _ = loop_switch(events)
    assert sw.set(2, 5e6, 20.0) == (2, 2.9e6, 14.0)
    assert sw.set(2, 1e6, 3.0) == (2, 2.1e6, 6.0)
    assert sw.applied == (2.1e6, 6.0)
    assert sw.limits.freq_hz == BENCH.freq_hz and sw.n_pzt == 8
    small = RelaySwitch(FakeGen([]), RelayBoard(FakeBoardSerial(n_relays=4), n_relays=4))
    assert small.n_pzt == 4
    with pytest.raises(LimitError):
        small.set(5, 2.5e6, 10.0)


@pytest.mark.parametrize("cmd", [(9, 2.5e6, 10.0), (-1, 2.5e6, 10.0),
                                 (3, math.nan, 10.0), (3, 2.5e6, math.inf)])
def test_invalid_command_raises_limit_error_with_nothing_sent(cmd) -> None:
    events: list[tuple] = []
    sw, gen, board = loop_switch(events)
    sw.set(2, 2.5e6, 10.0)
    del events[:]
    n_sent = len(board.sent)
    with pytest.raises(LimitError):
        sw.set(*cmd)
    assert events == [] and len(board.sent) == n_sent
    assert sw.active == 2  # an impossible command changes nothing


def test_keepalive_pings_and_accepts_loopback_echo() -> None:
    events: list[tuple] = []
    sw, gen, board = loop_switch(events)
    sw.keepalive_s = 0.0
    sw.set(4, 2.5e6, 10.0)
    del events[:]
    sw.set(4, 2.6e6, 10.0)
    assert events == [("board", b"?\n"), ("gen", "set", 1, 2.6e6, 10.0)]
    sw.ping()
    assert events[-1] == ("board", b"?\n") and sw.active == 4


def test_board_watchdog_trip_is_noticed_and_recovered() -> None:
    events: list[tuple] = []
    sw, gen, ser = fake_switch(events)
    sw.keepalive_s = 0.0
    sw.set(3, 2.5e6, 10.0)
    ser.current = 0  # the board's watchdog opened the relays
    del events[:]
    assert sw.set(3, 2.5e6, 10.0) == (3, 2.5e6, 10.0)
    assert events == [("board", b"?\n"), ("gen", "output", 1, False), ("board", b"P3\n"),
                      ("gen", "set", 1, 2.5e6, 10.0), ("gen", "output", 1, True)]
    ser.current = 0
    with pytest.raises(SwitchError, match="watchdog"):
        sw.ping()
    assert not gen.is_on(1) and sw.active == 0 and ser.current == 0
    assert_never_hot(events)


def test_error_reply_raises_with_text_and_ends_off() -> None:
    events: list[tuple] = []
    sw, gen, ser = fake_switch(events)
    ser.reply = lambda cmd: b"E bad\n"
    with pytest.raises(SwitchError, match=r"rejected 'P3': bad") as info:
        sw.set(3, 2.5e6, 10.0)
    assert "select(3)" in str(info.value)
    assert not gen.is_on(1) and sw.active == 0
    assert ("gen", "set", 1, 2.5e6, 10.0) not in events  # never driven
    assert_never_hot(events)


def test_board_level_errors() -> None:
    ser = FakeBoardSerial()
    board = RelayBoard(ser, timeout_s=0.2, port="fake")
    with pytest.raises(SwitchError, match="out of range"):
        ser.reply = None
        board._command("P9")
    with pytest.raises(SwitchError, match="does not exist"):
        board.select(9)
    ser.reply = lambda cmd: b"P2\n"
    with pytest.raises(SwitchError, match="answered 'P2' to 'P3'"):
        board.select(3)
    assert board.selected is None  # unknown after a wrong ack
    ser.reply = lambda cmd: b"P3"  # no newline: a partial line at the timeout
    with pytest.raises(SwitchError, match="timeout.*partial"):
        board.select(3)


def test_no_reply_names_command_and_timeout() -> None:
    events: list[tuple] = []
    sw, gen, ser = fake_switch(events)
    sw.board.timeout_s = 0.25
    ser.reply = lambda cmd: b""
    with pytest.raises(SwitchError, match=r"no reply to 'P3'.*0\.25 s timeout"):
        sw.set(3, 2.5e6, 10.0)
    assert not gen.is_on(1) and sw.active == 0


def test_port_gone_raises_switch_error_and_generator_ends_off() -> None:
    events: list[tuple] = []
    sw, gen, ser = fake_switch(events)
    sw.set(3, 2.5e6, 10.0)
    assert gen.is_on(1)
    ser.gone = True
    with pytest.raises(SwitchError, match="unplugged") as info:
        sw.set(5, 2.5e6, 10.0)
    assert isinstance(info.value.__cause__, SwitchError)
    assert not gen.is_on(1) and sw.active == 0
    assert events[-1] == ("gen", "output", 1, False)
    # off() still switches the generator off first, then reports the board failure
    gen.on[1] = True
    with pytest.raises(SwitchError, match=r"off\(\): relay board select\(0\) failed"):
        sw.off()
    assert not gen.is_on(1)


@pytest.mark.parametrize("fail", ["set", "on"])
def test_generator_exception_during_set_leaves_everything_off(fail: str) -> None:
    events: list[tuple] = []
    sw, gen, ser = fake_switch(events)
    gen.fail = fail
    with pytest.raises(SwitchError, match="gen exploded.*all outputs switched off") as info:
        sw.set(3, 2.5e6, 10.0)
    assert isinstance(info.value.__cause__, RuntimeError)
    assert not gen.is_on(1) and ser.current == 0 and sw.active == 0
    assert sw.board.selected == 0
    assert events[-2:] == [("gen", "output", 1, False), ("board", b"P0\n")]
    assert_never_hot(events)


def test_generator_output_off_failure_never_switches_relays_hot() -> None:
    events: list[tuple] = []
    sw, gen, ser = fake_switch(events)
    sw.set(3, 2.5e6, 10.0)
    gen.fail = "off"
    with pytest.raises(SwitchError, match="ALSO failed"):
        sw.set(5, 2.5e6, 10.0)
    assert ("board", b"P5\n") not in events  # never routed to a new PZT with output on
    assert ser.current == 0  # but the relays were opened as the last resort of off()


def test_keyboard_interrupt_passes_through_after_off() -> None:
    events: list[tuple] = []
    sw, gen, ser = fake_switch(events, fail="on", exc=KeyboardInterrupt())
    with pytest.raises(KeyboardInterrupt):
        sw.set(3, 2.5e6, 10.0)
    assert ser.current == 0 and sw.active == 0


def test_close_opens_relays_and_closes_everything() -> None:
    events: list[tuple] = []
    sw, gen, ser = fake_switch(events)
    with sw:
        sw.set(3, 2.5e6, 10.0)
    assert ser.current == 0 and not ser.is_open and gen.closed and not gen.is_on(1)


def test_safety_guard_switches_off_on_exception() -> None:
    events: list[tuple] = []
    sw, gen, ser = fake_switch(events)
    with pytest.raises(RuntimeError, match="boom"), SafetyGuard(sw.off, watchdog_s=None) as g:
        sw.set(3, 2.5e6, 10.0)
        assert gen.is_on(1) and ser.current == 3
        raise RuntimeError("boom")
    assert not gen.is_on(1) and ser.current == 0 and sw.active == 0
    assert g.trips[0].startswith("exception: RuntimeError")
    assert_never_hot(events)


# ---------------------------------------------------------------------- RelayBoard
def test_ping_and_identify() -> None:
    loop = RelayBoard(serial.serial_for_url("loop://", timeout=0.2), loopback=True)
    assert loop.ping() is None  # nothing known yet
    loop.select(4)
    assert loop.ping() == 4 and loop.sent == [b"?\n", b"P4\n", b"?\n"]
    assert loop.identify() == "I"

    ser = FakeBoardSerial(n_relays=6)
    board = RelayBoard(ser)
    assert board.identify() == "ID microdreamer-pzt-switch 1 6" and board.n_relays == 6
    ser.current = 5
    assert board.ping() == 5 and board.selected == 5
    ser.reply = lambda cmd: (cmd + "\n").encode()  # an echo on a port not marked loopback
    with pytest.raises(SwitchError, match="loopback"):
        board.ping()
    with pytest.raises(SwitchError, match="not a microdreamer PZT relay board"):
        board.identify()
    ser.reply = lambda cmd: b"ID microdreamer-pzt-switch 2 8\n"
    with pytest.raises(SwitchError, match="protocol 2"):
        board.identify()


def test_open_missing_port_lists_ports_and_config_key() -> None:
    with pytest.raises(SwitchError, match="Available serial ports") as info:
        RelayBoard.open("/dev/ttyDOESNOTEXIST", boot_s=0)
    msg = str(info.value)
    assert "/dev/ttyDOESNOTEXIST" in msg and "switch.port" in msg


# ---------------------------------------------------------------------- ChannelSwitch
def two_generators(events: list[tuple], **kw) -> tuple[ChannelSwitch, FakeGen, FakeGen]:
    a = FakeGen(events, name="A", **kw)
    b = FakeGen(events, name="B")
    sw = ChannelSwitch({1: (a, 1), 2: (a, 2), 3: (b, 1), 4: (b, 2)})
    return sw, a, b


def test_channel_switch_order() -> None:
    events: list[tuple] = []
    sw, a, b = two_generators(events)
    assert isinstance(sw, PZTDriver) and sw.n_pzt == 4 and sw.limits.n_pzt == 4
    assert events == [("A", "off"), ("B", "off")]
    del events[:]
    assert sw.set(1, 2.5e6, 10.0) == (1, 2.5e6, 10.0)
    assert sw.set(1, 5e6, 10.0) == (1, 2.9e6, 10.0)
    assert sw.set(3, 2.5e6, 8.0) == (3, 2.5e6, 8.0)
    assert sw.set(4, 2.5e6, 8.0) == (4, 2.5e6, 8.0)
    sw.off()
    assert events == [
        ("A", "set", 1, 2.5e6, 10.0), ("A", "output", 1, True),
        ("A", "set", 1, 5e6, 10.0),
        ("A", "output", 1, False), ("B", "set", 1, 2.5e6, 8.0), ("B", "output", 1, True),
        ("B", "output", 1, False), ("B", "set", 2, 2.5e6, 8.0), ("B", "output", 2, True),
        ("A", "off"), ("B", "off"),
    ]
    assert sw.active == 0 and not any(a.on.values()) and not any(b.on.values())
    with pytest.raises(LimitError):
        sw.set(5, 2.5e6, 10.0)


def test_channel_switch_failure_ends_all_off() -> None:
    events: list[tuple] = []
    a = FakeGen(events, name="A")
    b = FakeGen(events, name="B", fail="on")
    sw = ChannelSwitch({1: (a, 1), 2: (b, 1)})
    sw.set(1, 2.5e6, 10.0)
    with pytest.raises(SwitchError, match="B channel 1 output on failed"):
        sw.set(2, 2.5e6, 10.0)
    assert events[-2:] == [("A", "off"), ("B", "off")]
    assert sw.active == 0 and not a.on[1] and not b.on[1]


def test_channel_switch_off_best_effort_and_close() -> None:
    events: list[tuple] = []
    a = FakeGen(events, name="A")
    b = FakeGen(events, name="B")
    sw = ChannelSwitch({1: (a, 1), 2: (b, 1)})
    sw.set(2, 2.5e6, 10.0)
    a.fail = "off"
    with pytest.raises(SwitchError, match="A off failed"):
        sw.off()
    assert not b.on[1]  # B was still switched off after A failed
    a.fail = None
    sw.close()
    assert a.closed and b.closed


@pytest.mark.parametrize("mapping, match", [
    ({}, "at least one"),
    ({1: ("A", 1), 2: ("A", 1)}, "entry 2: .*already used by PZT 1"),
    ({1: ("A", 1), 3: ("A", 2)}, r"without gaps.*missing \[2\]"),
    ({0: ("A", 1)}, "entry 0"),
    ({1: ("A", 0)}, "channel 0"),
    ({1: ("A",)}, "expected \\(generator, channel\\)"),
    ({i: ("A", i) for i in range(1, 10)}, "entry 9: the limits allow only PZTs 1..8"),
])
def test_channel_map_validation(mapping: dict, match: str) -> None:
    a = FakeGen([], name="A", n_channels=9)
    resolved = {k: tuple(a if x == "A" else x for x in v) for k, v in mapping.items()}
    with pytest.raises(ValueError, match=match):
        ChannelSwitch(resolved, limits=BENCH)
