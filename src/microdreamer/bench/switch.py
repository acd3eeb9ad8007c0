"""Routing one drive signal to one of the bench's PZTs, with outputs off on any failure.

Two ways a lab wires its transducers, one interface (:class:`PZTDriver`):

* :class:`RelaySwitch` - one function-generator channel, switched between the PZTs by an
  Arduino relay board (:class:`RelayBoard`, sketch ``arduino/pzt_switch/pzt_switch.ino``).
  One PZT at a time; "off" means generator output off *and* all relays open.
* :class:`ChannelSwitch` - one generator channel per PZT (e.g. several 2-channel
  Keysight 33500s); "off" means every mapped generator off.

Relay board serial protocol (115200 baud 8N1, ASCII, one command per line, ``"\\n"``
terminated; the host ignores a trailing ``"\\r"``):

=============  =========================================  ===============================
host -> board  meaning                                     board -> host
=============  =========================================  ===============================
``P<n>``       close relay n only, n = 0..n_relays         ``P<n>`` (the same line: ack)
               (0 = all open); break-before-make: all
               open, settle delay, then close n
``?``          which relay is closed now                   ``P<n>``
``I``          identify                                    ``ID microdreamer-pzt-switch 1
                                                           <n_relays>`` (1 = protocol)
anything else  -                                           ``E <text>`` (e.g. ``E bad
                                                           command``, ``E relay out of
                                                           range 0..8``, ``E line too
                                                           long``)
=============  =========================================  ===============================

Because the board acknowledges ``P<n>`` by echoing it, pyserial's ``loop://`` URL behaves
exactly like a correctly working board for ``P<n>``; for ``?`` and ``I`` a loopback
returns the command itself, which :class:`RelayBoard` accepts only when told the port is
a loopback (``loopback=True``; automatic for ``loop://`` URLs). Note that pyserial 3.5's
``spy://`` wraps native ports only (``spy://loop://`` does not open), so tests capture
the bytes with :attr:`RelayBoard.sent` or a wrapper around the serial object.

Board watchdog: the board opens all relays by itself when no valid ``P``/``?`` command
arrived for ``WATCHDOG_MS`` (5 s in the sketch), so a crashed or frozen host cannot leave
a PZT connected. It does so silently (an unsolicited line would break the
command/reply pairing), so the host must renew it: :class:`RelaySwitch` pings the board
(``?``) inside :meth:`RelaySwitch.set` when the last command is older than
``keepalive_s``, and re-selects the PZT (output off first) if the board had timed out.
A caller that holds one PZT on without calling ``set`` for longer than the board's
watchdog should call :meth:`RelaySwitch.ping` periodically.

Errors: everything that goes wrong on the way to the hardware raises :class:`SwitchError`
(the original exception chained as ``__cause__``), after the driver switched every
output off. Two exceptions: a command that cannot be made safe (PZT not wired, a
non-finite value) raises :class:`~microdreamer.bench.safety.LimitError` before anything
is sent, and ``KeyboardInterrupt`` / ``SystemExit`` pass through unchanged (after the
outputs are off).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable, Mapping
from types import ModuleType, TracebackType
from typing import Protocol, Self, runtime_checkable

from microdreamer.bench.safety import Limits

log = logging.getLogger(__name__)

BOARD_ID = "ID microdreamer-pzt-switch"
PROTOCOL_VERSION = 1
LOOPBACK_PREFIXES = ("loop://", "spy://loop://")
INSTALL_HINT = "pip install 'microdreamer[bench]'"


class SwitchError(RuntimeError):
    """The relay board or a generator did not do what was asked; outputs were switched off."""


# ---------------------------------------------------------------------- duck types
class SerialLike(Protocol):
    """What :class:`RelayBoard` needs from a pyserial ``Serial`` (or a test double)."""

    is_open: bool

    def write(self, data: bytes) -> int | None: ...
    def readline(self) -> bytes: ...
    def reset_input_buffer(self) -> None: ...
    def close(self) -> None: ...


class GeneratorLike(Protocol):
    """The function-generator interface the switches drive (``bench.generator``)."""

    name: str

    @property
    def limits(self) -> Limits: ...
    def set(self, channel: int, freq_hz: float, vpp: float) -> tuple[float, float]: ...
    def output(self, channel: int, on: bool) -> None: ...
    def off(self) -> None: ...
    def is_on(self, channel: int) -> bool: ...
    def close(self) -> None: ...


@runtime_checkable
class PZTDriver(Protocol):
    """Drives at most one PZT at a time; what the bench environment talks to.

    ``set`` clamps into ``limits`` (through the generator) and returns the values
    actually applied; PZT 0 / None or 0 Vpp means off. Implementations never leave an
    output on after an exception inside ``set``.
    """

    @property
    def active(self) -> int: ...
    @property
    def limits(self) -> Limits: ...
    @property
    def n_pzt(self) -> int: ...
    def set(self, pzt: int | None, freq_hz: float, vpp: float) -> tuple[int, float, float]: ...
    def off(self) -> None: ...
    def close(self) -> None: ...


def _import_serial() -> ModuleType:
    """pyserial, imported only when a real board is opened (it is an optional extra)."""
    try:
        import serial
        import serial.tools.list_ports  # noqa: F401 - used for the open-failure message
    except ImportError as err:
        raise ImportError(f"the PZT relay board needs pyserial: {INSTALL_HINT}") from err
    return serial


def _available_ports() -> str:
    try:
        from serial.tools import list_ports

        ports = [f"{p.device} ({p.description})" for p in list_ports.comports()]
    except Exception as err:  # noqa: BLE001 - only used to improve an error message
        return f"(could not list serial ports: {err})"
    return ", ".join(ports) if ports else "(none found)"


def _is_loopback(url: str) -> bool:
    return url.strip().lower().startswith(LOOPBACK_PREFIXES)


def _describe(err: BaseException) -> str:
    return f"{type(err).__name__}: {err}"


def _best_effort(steps: list[tuple[str, Callable[[], object]]]) -> list[tuple[str, BaseException]]:
    """Run every step even if earlier ones fail; return the failures in order.

    Used by the off paths: opening the relays is still worth trying when the generator
    did not answer, and the other generators still need switching off when one failed.
    """
    failures: list[tuple[str, BaseException]] = []
    for what, step in steps:
        try:
            step()
        except BaseException as err:  # noqa: BLE001 - re-raised by the caller after all steps
            log.error("bench switch: %s failed: %s", what, _describe(err))
            failures.append((what, err))
    return failures


def _raise_failures(where: str, failures: list[tuple[str, BaseException]]) -> None:
    """Raise the first failure: unchanged if it is an interrupt, else as a SwitchError."""
    if not failures:
        return
    what, first = failures[0]
    if not isinstance(first, Exception):  # KeyboardInterrupt, SystemExit
        raise first
    msg = f"{where}: {what} failed: {_describe(first)}"
    if len(failures) > 1:
        msg += "; also " + "; ".join(f"{w} failed: {_describe(e)}" for w, e in failures[1:])
    raise SwitchError(msg) from first


# ---------------------------------------------------------------------- relay board
class DryRunSerial:
    """A stand-in relay board for the dry-run mode: logs every line the host sends
    (``serial> P3``) at INFO and acknowledges as the sketch does (``P<n>`` echoed), so the
    whole bench path runs and shows its bytes without a board."""

    def __init__(self, n_relays: int = 8) -> None:
        self.n_relays = int(n_relays)
        self.is_open = True
        self.written: list[bytes] = []
        self._replies: list[bytes] = []
        self._relay = 0

    def write(self, data: bytes) -> int:
        self.written.append(bytes(data))
        for line in bytes(data).splitlines():
            text = line.decode("ascii", "replace").strip()
            log.info("serial> %s", text)
            if text == "?":
                self._replies.append(f"P{self._relay}\n".encode())
            elif text == "I":
                self._replies.append(f"{BOARD_ID} {PROTOCOL_VERSION} {self.n_relays}\n".encode())
            else:
                if text[:1] == "P" and text[1:].isdigit():
                    self._relay = int(text[1:])
                self._replies.append(line + b"\n")
        return len(data)

    def readline(self) -> bytes:
        return self._replies.pop(0) if self._replies else b""

    def reset_input_buffer(self) -> None:
        self._replies.clear()

    def close(self) -> None:
        self.is_open = False


class RelayBoard:
    """The Arduino relay board (``pzt_switch.ino``) on a serial port.

    Every command waits for its reply and checks it, so the host always knows which
    relay is closed (``selected``; None until the first command). The input buffer is
    flushed before each command, so a late reply to a timed-out command cannot be
    mistaken for the next one's.

    Args:
        ser: an open serial-like object (pyserial ``Serial``, ``loop://``, a fake).
        n_relays: relays on the board (updated by :meth:`identify`).
        loopback: the port echoes everything (``loop://``): accept ``?``/``I`` echoes.
        timeout_s: only used in messages (the serial object's own read timeout applies).
        port: name of the port, for messages.
    """

    def __init__(self, ser: SerialLike, *, n_relays: int = 8, loopback: bool = False,
                 timeout_s: float = 1.0, port: str = "serial port") -> None:
        if int(n_relays) < 1:
            raise ValueError(f"n_relays must be >= 1, got {n_relays}")
        self._ser = ser
        self.n_relays = int(n_relays)
        self.loopback = bool(loopback)
        self.timeout_s = float(timeout_s)
        self.port = port
        self.sent: list[bytes] = []
        self.last_ok = time.monotonic()  # monotonic time of the last acknowledged command
        self._selected: int | None = None
        self._lock = threading.RLock()

    @classmethod
    def open(cls, url: str, baudrate: int = 115200, timeout_s: float = 1.0,
             boot_s: float | None = None, *, n_relays: int = 8,
             identify: bool = True) -> RelayBoard:
        """Open ``url`` (a device such as ``/dev/ttyACM0``/``COM3`` or a pyserial URL).

        An Arduino resets when its port opens, so this waits ``boot_s`` (default 2 s for
        real ports, 0 for ``loop://``) and flushes the boot noise. With ``identify``, a
        real port must answer ``I`` like our sketch (catches a wrong port early).
        """
        serial = _import_serial()
        loopback = _is_loopback(url)
        try:
            ser = serial.serial_for_url(url, baudrate=baudrate, timeout=timeout_s)
        except (OSError, ValueError) as err:
            raise SwitchError(
                f"could not open the PZT relay board on {url!r}: {err}. Available serial "
                f"ports: {_available_ports()}. Set switch.port in the bench YAML to the "
                "Arduino's port (or 'loop://' for a dry run)."
            ) from err
        board = cls(ser, n_relays=n_relays, loopback=loopback, timeout_s=timeout_s, port=url)
        try:
            wait = (0.0 if loopback else 2.0) if boot_s is None else float(boot_s)
            if wait > 0:
                time.sleep(wait)
            ser.reset_input_buffer()
            if identify and not loopback:
                board.identify()
        except BaseException:
            ser.close()
            raise
        return board

    # ------------------------------------------------------------------ commands
    @property
    def selected(self) -> int | None:
        """The relay the board acknowledged last (0 = all open; None = not known)."""
        return self._selected

    @property
    def is_open(self) -> bool:
        return bool(getattr(self._ser, "is_open", True))

    def select(self, n: int) -> None:
        """Close relay ``n`` only (0 = all open) and wait for the board's ack."""
        n = int(n)
        if not 0 <= n <= self.n_relays:
            raise SwitchError(f"relay {n} does not exist on the board on {self.port} "
                              f"(0..{self.n_relays})")
        cmd = f"P{n}"
        with self._lock:
            self._selected = None  # unknown until acknowledged
            reply = self._command(cmd)
            if reply != cmd:
                raise SwitchError(f"relay board on {self.port} answered {reply!r} to {cmd!r} "
                                  f"(expected {cmd!r}): relay state unknown")
            self._selected = n

    def ping(self) -> int | None:
        """Ask which relay is closed (``?``); also renews the board's watchdog.

        Returns the relay the board reports (on a loopback: the host's own record). A
        report that differs from ``selected`` (the board's watchdog opened the relays) is
        logged and becomes the new ``selected``.
        """
        with self._lock:
            reply = self._command("?")
            if self.loopback and reply == "?":
                return self._selected
            n = self._parse_p(reply, "?")
            if self._selected is not None and n != self._selected:
                log.warning("relay board on %s reports relay %d closed, host had selected %d "
                            "(board watchdog timeout?)", self.port, n, self._selected)
            self._selected = n
            return n

    def identify(self) -> str:
        """The board's ID line (``I``); checks the protocol version and reads n_relays."""
        with self._lock:
            reply = self._command("I")
            if self.loopback and reply == "I":
                return reply
            parts = reply.split()
            if len(parts) != 4 or " ".join(parts[:2]) != BOARD_ID:
                raise SwitchError(f"the device on {self.port} is not a microdreamer PZT relay "
                                  f"board: it answered {reply!r} to 'I' (expected "
                                  f"'{BOARD_ID} {PROTOCOL_VERSION} <n_relays>'); check "
                                  "switch.port in the bench YAML")
            if parts[2] != str(PROTOCOL_VERSION):
                raise SwitchError(f"relay board on {self.port} speaks protocol {parts[2]}, "
                                  f"this host speaks {PROTOCOL_VERSION}: upload the sketch "
                                  "shipped with this microdreamer version")
            try:
                n = int(parts[3])
            except ValueError:
                n = 0
            if n < 1:
                raise SwitchError(f"relay board on {self.port} reports {parts[3]!r} relays")
            self.n_relays = n
            return reply

    def close(self) -> None:
        """All relays open (best effort), then close the port."""
        with self._lock:
            try:
                if self.is_open:
                    self.select(0)
            except Exception as err:  # noqa: BLE001 - closing must still close the port
                log.error("relay board on %s: opening the relays on close failed: %s",
                          self.port, err)
            finally:
                self._ser.close()

    # ------------------------------------------------------------------ internals
    def _parse_p(self, reply: str, cmd: str) -> int:
        body = reply[1:]
        if reply[:1] != "P" or not body.isdigit() or not 0 <= int(body) <= self.n_relays:
            hint = " (an echo: is this a loopback port? pass loopback=True)" \
                if reply == cmd else ""
            raise SwitchError(f"relay board on {self.port} answered {reply!r} to {cmd!r} "
                              f"(expected 'P0'..'P{self.n_relays}'){hint}")
        return int(body)

    def _command(self, cmd: str) -> str:
        """Send one line, return the reply line (stripped); raise on E/timeout/port gone."""
        if not self.is_open:
            raise SwitchError(f"relay board port {self.port} is closed (command {cmd!r})")
        data = (cmd + "\n").encode("ascii")
        try:
            self._ser.reset_input_buffer()
            self.sent.append(data)
            self._ser.write(data)
            raw = self._ser.readline()
        except OSError as err:  # serial.SerialException is an OSError
            raise SwitchError(f"relay board port {self.port} failed during {cmd!r} "
                              f"(unplugged?): {err}") from err
        if not raw.endswith(b"\n"):
            got = f" (partial reply {raw!r})" if raw else ""
            raise SwitchError(f"no reply to {cmd!r} from the relay board on {self.port} within "
                              f"the {self.timeout_s:g} s timeout{got}: is pzt_switch.ino "
                              "uploaded and the baud rate 115200?")
        reply = raw.decode("ascii", "replace").strip()
        if reply.startswith("E"):
            text = reply[1:].strip() or "(no text)"
            raise SwitchError(f"relay board on {self.port} rejected {cmd!r}: {text}")
        self.last_ok = time.monotonic()
        return reply


# ---------------------------------------------------------------------- drivers
class _DriverBase:
    """Context-manager support and the shared state of the two drivers."""

    _limits: Limits
    _active: int
    _applied: tuple[float, float]

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        raise NotImplementedError

    def _off_unlocked(self) -> list[tuple[str, BaseException]]:
        """Switch everything off, best effort; the failures (the lock is held)."""
        raise NotImplementedError

    @property
    def active(self) -> int:
        """The PZT being driven (0 = off)."""
        return self._active

    @property
    def applied(self) -> tuple[float, float]:
        """(frequency Hz, Vpp) applied to the active PZT; (0, 0) when off."""
        return self._applied

    @property
    def limits(self) -> Limits:
        return self._limits

    @property
    def n_pzt(self) -> int:
        return self._limits.n_pzt

    def _validate(self, pzt: int | None, freq_hz: float, vpp: float) -> int:
        """Raise LimitError before anything is sent for a command no clamp can fix."""
        p = self._limits.check_pzt(pzt)
        self._limits.clamp(freq_hz, vpp)
        return p

    def _fail(self, where: str, step: str, err: BaseException) -> None:
        """Everything off after ``step`` raised ``err``; then raise (the caller re-raises)."""
        failures = self._off_unlocked()
        if not isinstance(err, Exception):
            raise err
        msg = f"{where}: {step} failed: {_describe(err)}; "
        if failures:
            msg += f"switching the outputs off ALSO failed: {_describe(failures[0][1])}"
        else:
            msg += "all outputs switched off"
        raise SwitchError(msg) from err


class RelaySwitch(_DriverBase):
    """One generator channel routed to one PZT at a time by a :class:`RelayBoard`.

    Relays are only ever switched with the generator output off (hot switching pits
    relay contacts and sends a transient into the PZTs). Constructing it switches the
    output off and opens all relays, so the bench starts from a known state. The driver
    owns ``gen`` and ``board``: :meth:`close` closes both.

    Args:
        gen: the function generator (``bench.generator.FunctionGenerator`` or alike).
        board: the relay board.
        channel: generator channel wired to the relay board's common input.
        keepalive_s: in ``set`` for the PZT already on, ping the board when its last
            command is older than this, to renew the board's watchdog and to notice that
            it opened the relays (None: never; keep it below the sketch's WATCHDOG_MS).
    """

    def __init__(self, gen: GeneratorLike, board: RelayBoard, channel: int = 1, *,
                 keepalive_s: float | None = 1.0) -> None:
        if isinstance(channel, bool) or int(channel) != channel or channel < 1:
            raise ValueError(f"generator channel must be an int >= 1, got {channel!r}")
        self.gen = gen
        self.board = board
        self.channel = int(channel)
        self.keepalive_s = None if keepalive_s is None else float(keepalive_s)
        gl = gen.limits
        self._limits = dataclasses.replace(gl, n_pzt=min(gl.n_pzt, board.n_relays))
        self._active = 0
        self._applied = (0.0, 0.0)
        self._lock = threading.RLock()
        self.off()

    def __repr__(self) -> str:
        return (f"RelaySwitch({getattr(self.gen, 'name', self.gen)!r} ch{self.channel}, "
                f"board {self.board.port!r}, active={self._active})")

    def set(self, pzt: int | None, freq_hz: float, vpp: float) -> tuple[int, float, float]:
        """Drive ``pzt`` at (freq_hz, vpp), clamped; returns (pzt, freq, vpp) applied.

        PZT 0 / None or vpp == 0: off, returns (0, 0.0, 0.0). A new PZT: output off,
        relay, values, output on - in that order.
        """
        p = self._validate(pzt, freq_hz, vpp)
        if p == 0 or vpp == 0:
            self.off()
            return 0, 0.0, 0.0
        ch = self.channel
        where = f"RelaySwitch.set(PZT {p}, {freq_hz:g} Hz, {vpp:g} Vpp)"
        with self._lock:
            step = "checking the relay board"
            try:
                if p == self._active and self._relay_still(p):
                    step = f"generator set (channel {ch})"
                    f, v = self.gen.set(ch, freq_hz, vpp)
                    if not self.gen.is_on(ch):
                        step = f"generator output on (channel {ch})"
                        self.gen.output(ch, True)
                else:
                    step = f"generator output off (channel {ch}) before switching relays"
                    self.gen.output(ch, False)
                    self._active = 0
                    self._applied = (0.0, 0.0)
                    step = f"relay board select({p})"
                    self.board.select(p)
                    step = f"generator set (channel {ch})"
                    f, v = self.gen.set(ch, freq_hz, vpp)
                    step = f"generator output on (channel {ch})"
                    self.gen.output(ch, True)
            except BaseException as err:
                self._fail(where, step, err)
                raise  # pragma: no cover - _fail always raises
            self._active = p
            self._applied = (float(f), float(v))
            return p, float(f), float(v)

    def ping(self) -> None:
        """Renew the board's watchdog and check it still has the active PZT connected.

        Call this periodically when holding a PZT on without ``set`` calls. If the board
        opened the relays by itself, everything is switched off and SwitchError raised.
        """
        with self._lock:
            try:
                reported = self.board.ping()
            except BaseException as err:
                self._fail("RelaySwitch.ping()", "relay board ping", err)
                raise  # pragma: no cover
            if reported is not None and reported != self._active:
                err = SwitchError(f"relay board reports relay {reported} closed while PZT "
                                  f"{self._active} should be on (board watchdog timeout?)")
                self._fail("RelaySwitch.ping()", "relay board check", err)

    def off(self) -> None:
        """Generator output off first, then all relays open; both tried, first error raised.

        Opening the relays is attempted even when the generator did not answer: a PZT
        driven with nobody in control is worse than a relay opened under 14 Vpp.
        """
        with self._lock:
            _raise_failures("RelaySwitch.off()", self._off_unlocked())

    def close(self) -> None:
        """Off, then close the relay board and the generator (best effort, first error)."""
        with self._lock:
            failures = self._off_unlocked()
            failures += _best_effort([("closing the relay board", self.board.close),
                                      ("closing the generator", self.gen.close)])
            _raise_failures("RelaySwitch.close()", failures)

    def _off_unlocked(self) -> list[tuple[str, BaseException]]:
        ch = self.channel
        failures = _best_effort([
            (f"generator output off (channel {ch})", lambda: self.gen.output(ch, False)),
            ("relay board select(0)", lambda: self.board.select(0)),
        ])
        # Even after a failure: 0 means "not known to drive anything", so the next set()
        # goes through the full output-off / select / set / on sequence.
        self._active = 0
        self._applied = (0.0, 0.0)
        return failures

    def _relay_still(self, p: int) -> bool:
        """Whether relay ``p`` is (still) closed; pings when the keepalive is due."""
        if self.board.selected != p:
            return False
        if self.keepalive_s is None or time.monotonic() - self.board.last_ok < self.keepalive_s:
            return True
        reported = self.board.ping()
        if reported == p:
            return True
        log.warning("relay board opened PZT %d by itself (its watchdog): re-selecting it", p)
        return False


class ChannelSwitch(_DriverBase):
    """One generator channel per PZT (labs with several 2-channel generators).

    The previously active channel goes off before the new one comes on, so at most one
    PZT is ever driven. Constructing it switches every mapped generator off. The driver
    owns the generators: :meth:`close` closes each once.

    Args:
        channels: ``{pzt: (generator, channel)}`` for PZTs 1..n, each (generator,
            channel) used once.
        limits: the bench limits (default: the first generator's); ``n_pzt`` becomes n.
    """

    def __init__(self, channels: Mapping[int, tuple[GeneratorLike, int]],
                 limits: Limits | None = None) -> None:
        if not channels:
            raise ValueError("ChannelSwitch needs at least one {pzt: (generator, channel)} entry")
        seen: dict[tuple[int, int], int] = {}
        table: dict[int, tuple[GeneratorLike, int]] = {}
        for pzt, entry in channels.items():
            if isinstance(pzt, bool) or not isinstance(pzt, int) or pzt < 1:
                raise ValueError(f"channel map entry {pzt!r}: {entry!r}: PZT numbers must be "
                                 "ints 1..n")
            if not (isinstance(entry, tuple) and len(entry) == 2):
                raise ValueError(f"channel map entry {pzt}: {entry!r}: expected "
                                 "(generator, channel)")
            gen, ch = entry
            if isinstance(ch, bool) or not isinstance(ch, int) or ch < 1:
                raise ValueError(f"channel map entry {pzt}: channel {ch!r} must be an int >= 1")
            key = (id(gen), ch)
            if key in seen:
                raise ValueError(f"channel map entry {pzt}: {getattr(gen, 'name', gen)} "
                                 f"channel {ch} is already used by PZT {seen[key]}")
            seen[key] = pzt
            table[pzt] = (gen, ch)
        n = len(table)
        if sorted(table) != list(range(1, n + 1)):
            missing = sorted(set(range(1, max(table) + 1)) - set(table))
            raise ValueError(f"channel map PZT numbers must be 1..{n} without gaps; "
                             f"got {sorted(table)} (missing {missing})")
        base = limits if limits is not None else next(iter(table.values()))[0].limits
        if n > base.n_pzt:
            raise ValueError(f"channel map entry {n}: the limits allow only PZTs "
                             f"1..{base.n_pzt}")
        self.channels = dict(sorted(table.items()))
        self._limits = dataclasses.replace(base, n_pzt=n)
        self._generators: list[GeneratorLike] = []
        for gen, _ in self.channels.values():
            if all(g is not gen for g in self._generators):
                self._generators.append(gen)
        self._active = 0
        self._applied = (0.0, 0.0)
        self._lock = threading.RLock()
        self.off()

    def __repr__(self) -> str:
        return f"ChannelSwitch({len(self.channels)} PZTs, active={self._active})"

    def set(self, pzt: int | None, freq_hz: float, vpp: float) -> tuple[int, float, float]:
        """Drive ``pzt`` at (freq_hz, vpp), clamped; returns (pzt, freq, vpp) applied.

        PZT 0 / None or vpp == 0: off, returns (0, 0.0, 0.0).
        """
        p = self._validate(pzt, freq_hz, vpp)
        if p == 0 or vpp == 0:
            self.off()
            return 0, 0.0, 0.0
        gen, ch = self.channels[p]
        name = getattr(gen, "name", "generator")
        where = f"ChannelSwitch.set(PZT {p}, {freq_hz:g} Hz, {vpp:g} Vpp)"
        with self._lock:
            step = "start"
            try:
                same = p == self._active
                if self._active and not same:
                    old_gen, old_ch = self.channels[self._active]
                    step = (f"{getattr(old_gen, 'name', 'generator')} channel {old_ch} "
                            f"(PZT {self._active}) off")
                    old_gen.output(old_ch, False)
                    self._active = 0
                    self._applied = (0.0, 0.0)
                step = f"{name} channel {ch} set"
                f, v = gen.set(ch, freq_hz, vpp)
                if not same or not gen.is_on(ch):
                    step = f"{name} channel {ch} output on"
                    gen.output(ch, True)
            except BaseException as err:
                self._fail(where, step, err)
                raise  # pragma: no cover
            self._active = p
            self._applied = (float(f), float(v))
            return p, float(f), float(v)

    def off(self) -> None:
        """Every mapped generator off (each one's ``off()``), best effort, first error raised."""
        with self._lock:
            _raise_failures("ChannelSwitch.off()", self._off_unlocked())

    def close(self) -> None:
        """Off, then close every generator (best effort, first error raised)."""
        with self._lock:
            failures = self._off_unlocked()
            failures += _best_effort([(f"closing {getattr(g, 'name', 'generator')}", g.close)
                                      for g in self._generators])
            _raise_failures("ChannelSwitch.close()", failures)

    def _off_unlocked(self) -> list[tuple[str, BaseException]]:
        failures = _best_effort([(f"{getattr(g, 'name', 'generator')} off", g.off)
                                 for g in self._generators])
        self._active = 0
        self._applied = (0.0, 0.0)
        return failures
