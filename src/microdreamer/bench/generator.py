"""Function generators over SCPI/PyVISA: one command table per family, limits enforced here.

The bench drives its piezo transducers (PZTs) from an arbitrary/function generator.
Every family's SCPI lives in one :class:`CommandSet` (templates with ``{ch}`` and
``{value}``), so adding a family is one more entry in :data:`FAMILIES`.
:class:`FunctionGenerator` clamps every command through :class:`~.safety.Limits`, sends
only what changed (the bench sends a command every ~120 ms), checks the instrument's
error queue and turns every failure into an :class:`InstrumentError` whose message says
what to fix. :func:`parse_command` inverts the table, so the digital twin and
:class:`DryRunResource` decode exactly what the driver sent.

Numbers are sent as plain, locale-free decimals without exponent or trailing zeros:
frequency in Hz rounded to 1 mHz (``2500000``, ``2456789.125``), amplitude in Vpp rounded
to 0.1 mV (``10``, ``6.25``). Rounding never leaves the limits.

Output load: neither family's load/impedance setting (AFG ``OUTPut{ch}:IMPedance``, 33500
``OUTPut{ch}:LOAD``) is touched. The Vpp sent is the amplitude the generator displays for
*its* load setting; with the 50 ohm default and a high-impedance PZT the voltage at the
PZT is up to twice that. Set the load on the instrument to match the bench (High Z for a
PZT wired straight to the output) and choose ``limits.vpp`` for that setting.

pyvisa is imported only by :meth:`FunctionGenerator.open`, so this module (dry runs, the
twin) works without it.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import re
import threading
from dataclasses import dataclass
from decimal import ROUND_CEILING, ROUND_FLOOR, ROUND_HALF_EVEN, Decimal
from typing import Any, Protocol

from .safety import Limits

log = logging.getLogger(__name__)

#: SYSTem:ERRor? reads per check before giving up on a queue that never empties.
MAX_ERROR_READS = 16
INSTALL_HINT = "pip install 'microdreamer[bench]'"


class InstrumentError(RuntimeError):
    """A generator failed: no answer, an error in its queue, wrong instrument, no VISA."""


@dataclass(frozen=True, kw_only=True)
class CommandSet:
    """The SCPI of one generator family; ``{ch}`` is the channel, ``{value}`` a number.

    Attributes:
        name: the key in :data:`FAMILIES`.
        idn_pattern: regex (searched, case-insensitive) the ``*IDN?`` reply must match.
        channels: output channels of the family's largest model (1-channel models
            simply reject channel 2).
        setup: templates sent per channel by :meth:`FunctionGenerator.setup` (sine,
            continuous, Vpp). Nothing here may change the load impedance.
        frequency, amplitude: set templates with ``{ch}`` and ``{value}``.
        output_on, output_off, query_frequency, query_amplitude, query_output: ``{ch}``.
        error_query, clear, idn_query: global commands.
        no_error: regex (case-insensitive) matching the error queue's empty reply.
        no_error_reply: that reply verbatim (what :class:`DryRunResource` answers).
        example_idn: a genuine-looking ``*IDN?`` reply (dry runs, tests).
        freq_decimals, vpp_decimals: decimals sent (Hz, Vpp).
    """

    name: str
    idn_pattern: str
    channels: int
    setup: tuple[str, ...]
    frequency: str
    amplitude: str
    output_on: str
    output_off: str
    query_frequency: str
    query_amplitude: str
    query_output: str
    no_error: str
    no_error_reply: str
    example_idn: str
    error_query: str = "SYSTem:ERRor?"
    clear: str = "*CLS"
    idn_query: str = "*IDN?"
    freq_decimals: int = 3
    vpp_decimals: int = 4

    def __post_init__(self) -> None:
        where = f"CommandSet {self.name!r}"
        if int(self.channels) < 1:
            raise ValueError(f"{where}: channels must be >= 1, got {self.channels}")
        for key in ("frequency", "amplitude"):
            t = getattr(self, key)
            if "{ch}" not in t or "{value}" not in t:
                raise ValueError(f"{where}: {key} {t!r} needs both {{ch}} and {{value}}")
        for key in ("output_on", "output_off", "query_frequency", "query_amplitude",
                    "query_output"):
            if "{ch}" not in getattr(self, key):
                raise ValueError(f"{where}: {key} {getattr(self, key)!r} needs {{ch}}")
        for t in self.setup:
            if re.search(r"LOAD|IMP", t, re.IGNORECASE):
                raise ValueError(f"{where}: setup command {t!r} would change the load "
                                 "impedance silently; set the load on the instrument instead")
        for key in ("idn_pattern", "no_error"):
            re.compile(getattr(self, key))
        if not re.search(self.no_error, self.no_error_reply, re.IGNORECASE):
            raise ValueError(f"{where}: no_error_reply {self.no_error_reply!r} does not "
                             f"match no_error {self.no_error!r}")


# Tektronix AFG3000 series (AFG3011/3021/3101/3102/3251/3252; 2 channels on the x2 models).
# Checked against:
# - Tektronix "AFG3000 Series Arbitrary/Function Generators Reference Manual", Syntax and
#   Commands pp. 3-2/3-3 (manualsdump.com/en/manuals/tektronix-afg3000/90691/76-77): command
#   and query structure, mnemonics, header/space/argument form, queries return values only.
# - The command pages themselves were not reachable; every command below is the SCPI long
#   form used identically by two independent public drivers (QCoDeS-style AFG3000 driver:
#   OUTPut{n}:STATe, SOURce{n}:FUNCtion:SHAPe, SOURce{n}:FREQuency:MODE CW|FIXed|SWEep,
#   SOURce{n}:VOLTage:UNIT VPP|VRMS|DBM, SOURce{n}:VOLTage:LEVel:IMMediate:AMPLitude,
#   SOURce{n}:{AM,FM,PM,FSKey,BURSt}:STATe; a Node.js TektronixAFG driver:
#   SOURCE{n}:FREQUENCY:FIXED, SOURCE{n}:FREQUENCY:MODE FIXED, OUTPUT{n}:STATE ON|OFF,
#   SYSTEM:ERROR:NEXT?). The empty-queue reply 0,"No error" is the SCPI-99 form (no sign).
#   Confirm on the instrument with `microdreamer bench check` before a first run.
TEKTRONIX_AFG3000 = CommandSet(
    name="tektronix_afg3000",
    idn_pattern=r"^TEKTRONIX,AFG3",
    channels=2,
    setup=(
        "SOURce{ch}:FUNCtion:SHAPe SINusoid",
        "SOURce{ch}:FREQuency:MODE FIXed",      # no sweep
        "SOURce{ch}:BURSt:STATe OFF",           # continuous run mode
        "SOURce{ch}:AM:STATe OFF",
        "SOURce{ch}:FM:STATe OFF",
        "SOURce{ch}:PM:STATe OFF",
        "SOURce{ch}:FSKey:STATe OFF",
        "SOURce{ch}:VOLTage:UNIT VPP",
    ),
    frequency="SOURce{ch}:FREQuency:FIXed {value}",
    amplitude="SOURce{ch}:VOLTage:LEVel:IMMediate:AMPLitude {value}",
    output_on="OUTPut{ch}:STATe ON",
    output_off="OUTPut{ch}:STATe OFF",
    query_frequency="SOURce{ch}:FREQuency:FIXed?",
    query_amplitude="SOURce{ch}:VOLTage:LEVel:IMMediate:AMPLitude?",
    query_output="OUTPut{ch}:STATe?",
    # Either sign: a no-error reply misread as an error would stop the bench at every command.
    no_error=r'^\s*\+?0\s*,\s*"No error"\s*$',
    no_error_reply='0,"No error"',
    example_idn="TEKTRONIX,AFG3102,C000000,SCPI:99.0 FV:3.1.1",
)

# Keysight/Agilent 33500B series (33509B..33522B; 2 channels on the x2 models).
# Checked against:
# - Agilent "33500 Series Operating and Service Guide", Output Configuration: "SCPI:
#   VOLTage:UNIT {VPP|VRMS|DBM}" and output termination "OUTPut[1|2]:LOAD
#   {<ohms>|INFinity|MIN|MAX}" (default 50 ohm; the setting only rescales the displayed and
#   queried amplitude, units become Vpp at high impedance)
#   (easymanua.ls/agilent-technologies/agilent-33500-series/manual?p=62), and the
#   "[SOURce[1|2]:]" channel prefix of the SCPI reference (manualshive.com, 33500 series
#   manual p. 216, FUNCtion Subsystem).
# - Not reached in the manual, taken from public 33500 drivers that agree with each
#   other (PyMeasure Agilent33500: SOUR{ch}:FREQ, SOUR{ch}:VOLT, SOUR{ch}:VOLT:UNIT,
#   SOUR{ch}:FUNC SIN, SOUR{ch}:BURS:STAT, OUTP{ch} <bool>, OUTP{ch}?; a 33500 USB driver
#   (0x0957:0x2807): SOURce1:FREQuency, SOURce1:VOLTage, OUTPut1 ON/OFF, OUTPut1? -> 0,
#   SOURce1:{BURSt,SWEep,AM,FM,PM,FSKey,SUM}:STATe OFF, SYSTem:ERRor? -> +0,"No error").
#   Not disabled here: BPSK, PWM (pulse only) and list-frequency modes.
KEYSIGHT_33500 = CommandSet(
    name="keysight_33500",
    idn_pattern=r"^(Agilent|Keysight)[^,]*,335",
    channels=2,
    setup=(
        "SOURce{ch}:FUNCtion SINusoid",
        "SOURce{ch}:BURSt:STATe OFF",           # continuous
        "SOURce{ch}:SWEep:STATe OFF",
        "SOURce{ch}:AM:STATe OFF",
        "SOURce{ch}:FM:STATe OFF",
        "SOURce{ch}:PM:STATe OFF",
        "SOURce{ch}:FSKey:STATe OFF",
        "SOURce{ch}:SUM:STATe OFF",
        "SOURce{ch}:VOLTage:UNIT VPP",
    ),
    frequency="SOURce{ch}:FREQuency {value}",
    amplitude="SOURce{ch}:VOLTage {value}",
    output_on="OUTPut{ch} ON",
    output_off="OUTPut{ch} OFF",
    query_frequency="SOURce{ch}:FREQuency?",
    query_amplitude="SOURce{ch}:VOLTage?",
    query_output="OUTPut{ch}?",
    no_error=r'^\s*\+?0\s*,\s*"No error"\s*$',
    no_error_reply='+0,"No error"',
    example_idn="Keysight Technologies,33522B,MY00000000,5.02-1.19-2.00-58-00",
)

FAMILIES: dict[str, CommandSet] = {c.name: c for c in (TEKTRONIX_AFG3000, KEYSIGHT_33500)}


def get_family(family: str | CommandSet) -> CommandSet:
    """The :class:`CommandSet` for a family name (or the set itself); ValueError if unknown."""
    if isinstance(family, CommandSet):
        return family
    try:
        return FAMILIES[family]
    except (KeyError, TypeError):
        raise ValueError(f"unknown generator family {family!r}: known families are "
                         f"{', '.join(sorted(FAMILIES))} (add a CommandSet to "
                         "bench.generator.FAMILIES for another one)") from None


# ---------------------------------------------------------------------- numbers
def _plain(d: Decimal) -> str:
    s = format(d, "f")
    if "." in s:
        s = s.rstrip("0").rstrip(".")
    return "0" if s in ("", "-0") else s


def _dec(x: float) -> Decimal:
    return Decimal(repr(float(x)))


def format_number(value: float, decimals: int, lo: float, hi: float) -> str:
    """``value`` rounded to ``decimals`` as a plain decimal string, never outside [lo, hi].

    Why not ``f"{v:g}"``: the string must be exact (the cache compares strings and the
    twin decodes them) and rounding half a step past a limit must not happen.
    """
    step = Decimal(1).scaleb(-int(decimals))
    d = _dec(value).quantize(step, rounding=ROUND_HALF_EVEN)
    if d > _dec(hi):
        d = _dec(hi).quantize(step, rounding=ROUND_FLOOR)
    elif d < _dec(lo):
        d = _dec(lo).quantize(step, rounding=ROUND_CEILING)
    return _plain(d)


# ---------------------------------------------------------------------- decoding
_NUMBER = r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?"


def _template_regex(template: str) -> re.Pattern[str]:
    parts = re.split(r"(\{ch\}|\{value\})", template)
    out = []
    for p in parts:
        if p == "{ch}":
            out.append(r"(?P<ch>\d+)")
        elif p == "{value}":
            out.append(f"(?P<value>{_NUMBER})")
        else:
            out.append(re.escape(p))
    return re.compile("".join(out))


@functools.lru_cache(maxsize=32)
def _decoder(cs: CommandSet) -> tuple[tuple[str, re.Pattern[str], Any], ...]:
    table: list[tuple[str, str, Any]] = [
        ("frequency", cs.frequency, None), ("amplitude", cs.amplitude, None),
        ("output", cs.output_on, True), ("output", cs.output_off, False),
        ("query_frequency", cs.query_frequency, None),
        ("query_amplitude", cs.query_amplitude, None),
        ("query_output", cs.query_output, None),
        ("error_query", cs.error_query, None), ("clear", cs.clear, None),
        ("idn", cs.idn_query, None),
    ] + [("setup", t, None) for t in cs.setup]
    return tuple((kind, _template_regex(t), v) for kind, t, v in table)


def parse_command(family: str | CommandSet,
                  command: str) -> tuple[str, int | None, float | bool | None]:
    """Decode a command as the driver sends it into ``(kind, channel, value)``.

    ``kind`` is one of frequency, amplitude, output, setup, clear, idn, error_query,
    query_frequency, query_amplitude, query_output; ``value`` is a float (frequency,
    amplitude), a bool (output) or None. Only the driver's own spelling is accepted:
    anything else (or a channel the family does not have) raises ValueError.
    """
    cs = get_family(family)
    text = command.strip()
    for kind, rx, fixed in _decoder(cs):
        m = rx.fullmatch(text)
        if m is None:
            continue
        groups = m.groupdict()
        ch = int(groups["ch"]) if groups.get("ch") is not None else None
        if ch is not None and not 1 <= ch <= cs.channels:
            raise ValueError(f"{cs.name}: {command!r} addresses channel {ch}; the family "
                             f"has channels 1..{cs.channels}")
        if groups.get("value") is not None:
            return kind, ch, float(groups["value"])
        return kind, ch, fixed
    raise ValueError(f"{cs.name}: {command!r} is not a command this driver sends")


# ---------------------------------------------------------------------- resources
class MessageResource(Protocol):
    """What :class:`FunctionGenerator` needs from a resource (pyvisa's or a stand-in)."""

    def write(self, command: str) -> Any: ...
    def query(self, command: str) -> str: ...
    def close(self) -> None: ...


class DryRunResource:
    """Logs the SCPI instead of sending it, and answers queries plausibly.

    Every command (writes and queries alike) is appended to ``log`` and logged at INFO
    as ``SCPI> <command>``. ``*IDN?`` answers ``idn``, the error query the family's
    empty-queue reply, the read-back queries the values last written (0 before).
    """

    def __init__(self, family: str | CommandSet = "tektronix_afg3000", idn: str | None = None,
                 resource_name: str = "dry-run") -> None:
        self.family = get_family(family)
        self.idn = idn if idn is not None else self.family.example_idn
        self.resource_name = resource_name
        self.timeout: int | None = None
        self.log: list[str] = []
        self.closed = False
        self._state: dict[int, dict[str, float]] = {}

    def _record(self, command: str) -> None:
        if self.closed:
            raise RuntimeError(f"{self.resource_name}: resource is closed")
        self.log.append(command)
        log.info("SCPI> %s", command)

    def write(self, command: str) -> int:
        self._record(command)
        try:
            kind, ch, value = parse_command(self.family, command)
        except ValueError:
            return len(command)
        if ch is not None and kind in ("frequency", "amplitude", "output"):
            self._state.setdefault(ch, {})[kind] = float(value)
        return len(command)

    def query(self, command: str) -> str:
        self._record(command)
        kind, ch, _ = parse_command(self.family, command)
        state = self._state.get(ch or 0, {})
        if kind == "idn":
            return self.idn
        if kind == "error_query":
            return self.family.no_error_reply
        if kind == "query_frequency":
            return f"{state.get('frequency', 0.0):.12E}"
        if kind == "query_amplitude":
            return f"{state.get('amplitude', 0.0):.12E}"
        if kind == "query_output":
            return "1" if state.get("output") else "0"
        raise ValueError(f"dry run: {command!r} is not a query")

    def close(self) -> None:
        self.closed = True


def _is_timeout(err: BaseException) -> bool:
    if isinstance(err, TimeoutError):
        return True
    code = getattr(err, "error_code", None)
    if code is None:
        return False
    try:
        from pyvisa import constants
    except ImportError:  # pragma: no cover - a VisaIOError implies pyvisa
        return False
    return code == constants.StatusCode.error_timeout


def _parse_bool(reply: str) -> bool:
    r = reply.strip().upper()
    if r in ("1", "ON"):
        return True
    if r in ("0", "OFF"):
        return False
    return float(r) != 0.0


_ZERO = "0"  # cached "amplitude" of a channel asked for 0 Vpp: off, nothing was sent


# ---------------------------------------------------------------------- the driver
class FunctionGenerator:
    """A function generator driving PZTs, with the bench limits enforced in the driver.

    Args:
        resource: anything with ``write(str)``, ``query(str) -> str``, ``close()``: a
            pyvisa MessageBasedResource, a :class:`DryRunResource`, the twin's resource.
        family: a key of :data:`FAMILIES` or a :class:`CommandSet`.
        limits: every ``set`` is clamped into these.
        channels: the channels this bench uses (1-based).
        check_errors: read ``SYSTem:ERRor?`` after every command that changed something.
        name: for messages (e.g. ``generator`` or ``generators[0]``).

    Thread-safe (one lock): the safety watchdog may call :meth:`off` from its thread.
    """

    def __init__(self, resource: MessageResource, family: str | CommandSet, limits: Limits,
                 channels: tuple[int, ...] = (1,), check_errors: bool = True,
                 name: str = "generator") -> None:
        self.family = get_family(family)
        chs = tuple(channels)
        if not chs:
            raise ValueError(f"{name}: at least one channel is needed")
        for ch in chs:
            n = self.family.channels
            if isinstance(ch, bool) or not isinstance(ch, int) or not 1 <= ch <= n:
                raise ValueError(f"{name}: channel {ch!r} does not exist on a "
                                 f"{self.family.name} (channels 1..{self.family.channels})")
        if len(set(chs)) != len(chs):
            raise ValueError(f"{name}: channels {chs} lists a channel twice")
        self.resource = resource
        self.limits = limits
        self.channels = chs
        self.error_checking = bool(check_errors)
        self.name = name
        self.resource_label = str(getattr(resource, "resource_name", None)
                                  or type(resource).__name__)
        self._lock = threading.RLock()
        self._no_error = re.compile(self.family.no_error, re.IGNORECASE)
        self._sent: dict[int, dict[str, str]] = {}
        self._on: dict[int, bool | None] = {}  # None/missing: unknown
        self._last_command = ""

    def __repr__(self) -> str:
        return (f"FunctionGenerator({self.name!r}, {self.resource_label!r}, "
                f"{self.family.name}, channels={self.channels})")

    def __enter__(self) -> FunctionGenerator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ opening
    @classmethod
    def open(cls, resource_name: str, family: str | CommandSet, limits: Limits,
             channels: tuple[int, ...] = (1,), visa_library: str = "", timeout_ms: int = 2000,
             dry_run: bool = False, check_errors: bool = True,
             name: str = "generator") -> FunctionGenerator:
        """Open ``resource_name`` through PyVISA (or a :class:`DryRunResource`).

        ``visa_library``: "" = pyvisa's default, "@py" = pyvisa-py, "file.yaml@sim" =
        pyvisa-sim. Call :meth:`idn` and :meth:`setup` next.
        """
        cs = get_family(family)
        if dry_run:
            res = DryRunResource(cs, resource_name=f"dry-run {resource_name}".strip())
            return cls(res, cs, limits, channels, check_errors=check_errors, name=name)
        where = f"{name} {resource_name}"
        try:
            import pyvisa
        except ImportError as err:
            raise InstrumentError(f"{where}: pyvisa is not installed ({err}): "
                                  f"{INSTALL_HINT}") from err
        try:
            rm = pyvisa.ResourceManager(visa_library) if visa_library else pyvisa.ResourceManager()
        except Exception as err:
            raise InstrumentError(
                f"{where}: cannot load the VISA library {visa_library or '(default)'!r}: "
                f"{type(err).__name__}: {err}: install a VISA (NI-VISA, Keysight IO Libraries) "
                "or set generator.visa_library to '@py' (pyvisa-py)") from err
        try:
            res = rm.open_resource(resource_name, timeout=int(timeout_ms),
                                   read_termination="\n", write_termination="\n")
        except Exception as err:
            try:
                available = ", ".join(rm.list_resources()) or "(none)"
            except Exception as list_err:  # noqa: BLE001 - only improves the message
                available = f"(could not list: {list_err})"
            raise InstrumentError(
                f"{where}: cannot open the resource: {type(err).__name__}: {err}. "
                f"ResourceManager.list_resources() sees: {available}; set generator.resource "
                "in the bench YAML to one of them") from err
        return cls(res, cs, limits, channels, check_errors=check_errors, name=name)

    # ------------------------------------------------------------------ low level
    def _where(self) -> str:
        return f"{self.name} {self.resource_label}"

    def _invalidate(self) -> None:
        """Forget what was sent: after any error the instrument's state is not known."""
        self._sent.clear()

    def _io(self, command: str, query: bool) -> str:
        self._last_command = command
        log.debug("%s> %s", self.name, command)
        try:
            if query:
                return str(self.resource.query(command))
            self.resource.write(command)
            return ""
        except BaseException as err:
            self._invalidate()
            if isinstance(err, InstrumentError) or not isinstance(err, Exception):
                raise
            if _is_timeout(err):
                if query:  # a late reply must not answer the next query
                    clear = getattr(self.resource, "clear", None)
                    if callable(clear):
                        with contextlib.suppress(Exception):  # best effort
                            clear()
                t = getattr(self.resource, "timeout", None)
                within = f"within {t:g} ms" if isinstance(t, int | float) else "in time"
                raise InstrumentError(
                    f"{self._where()}: no answer to {command!r} {within} "
                    f"({type(err).__name__}: {err}): check the cable, that the generator "
                    "is switched on, and generator.resource in the bench YAML") from err
            raise InstrumentError(
                f"{self._where()}: {command!r} failed: {type(err).__name__}: {err}: check the "
                "connection and generator.resource in the bench YAML") from err

    def _write(self, command: str) -> None:
        self._io(command, query=False)

    def _query(self, command: str) -> str:
        return self._io(command, query=True)

    def _channel(self, channel: int) -> int:
        if isinstance(channel, bool) or not isinstance(channel, int):
            raise ValueError(f"{self._where()}: channel must be an int, got {channel!r}")
        if channel not in self.channels:
            raise ValueError(f"{self._where()}: channel {channel} is not configured "
                             f"(channels {self.channels} of a {self.family.name} with "
                             f"1..{self.family.channels})")
        return channel

    # ------------------------------------------------------------------ API
    def idn(self) -> str:
        """``*IDN?``, checked against the family: a wrong instrument must not be driven."""
        with self._lock:
            reply = self._query(self.family.idn_query).strip()
        if not re.search(self.family.idn_pattern, reply, re.IGNORECASE):
            raise InstrumentError(
                f"{self._where()}: *IDN? answered {reply!r}, which is not a {self.family.name} "
                f"(expected a reply matching {self.family.idn_pattern!r}): set generator.family "
                f"in the bench YAML to this instrument's family ({', '.join(sorted(FAMILIES))}) "
                "or generator.resource to the intended generator")
        return reply

    def setup(self) -> None:
        """Clear the status, every output off, then sine/continuous/Vpp on each channel.

        The outputs go off before anything else is changed, so no waveform change ever
        reaches a driven PZT. Clears the value cache; errors checked at the end.
        """
        with self._lock:
            self._invalidate()
            cs = self.family
            self._write(cs.clear)
            for ch in self.channels:
                self._on[ch] = None
                self._write(cs.output_off.format(ch=ch))
                self._on[ch] = False
            for ch in self.channels:
                for t in cs.setup:
                    self._write(t.format(ch=ch))
            if self.error_checking:
                self.check_errors()

    def set(self, channel: int, freq_hz: float, vpp: float) -> tuple[float, float]:
        """Clamp into the limits, send what changed; returns the (Hz, Vpp) applied.

        0 Vpp means off (as in :class:`~.safety.Limits`): the output is switched off and
        no amplitude is sent (generators reject 0 Vpp); ``output(ch, True)`` then keeps
        it off until a non-zero ``set``. Non-finite values raise LimitError, nothing sent.
        """
        ch = self._channel(channel)
        f, v = self.limits.clamp(freq_hz, vpp)
        cs = self.family
        zero = vpp == 0 or v <= 0
        f_str = format_number(f, cs.freq_decimals, *self.limits.freq_hz)
        v_str = _ZERO if zero else format_number(v, cs.vpp_decimals, *self.limits.vpp)
        with self._lock:
            sent = self._sent.setdefault(ch, {})
            wrote = False
            if sent.get("frequency") != f_str:
                self._write(cs.frequency.format(ch=ch, value=f_str))
                sent["frequency"] = f_str
                wrote = True
            if zero:
                if self._on.get(ch) is not False:
                    self._on[ch] = None
                    self._write(cs.output_off.format(ch=ch))
                    self._on[ch] = False
                    wrote = True
                sent["amplitude"] = _ZERO
            elif sent.get("amplitude") != v_str:
                self._write(cs.amplitude.format(ch=ch, value=v_str))
                sent["amplitude"] = v_str
                wrote = True
            if wrote and self.error_checking:
                self.check_errors()
        return float(f_str), float(v_str)

    def output(self, channel: int, on: bool) -> None:
        """Switch one output on or off (errors checked); "on" only after a ``set``.

        Switching on needs a frequency and amplitude set through the limits since
        :meth:`setup` or the last error, else the instrument could still hold any
        amplitude. A redundant "on" is not sent; "off" always is.
        """
        ch = self._channel(channel)
        cs = self.family
        with self._lock:
            if on:
                amp = self._sent.get(ch, {}).get("amplitude")
                if amp is None:
                    raise InstrumentError(
                        f"{self._where()}: refusing to switch channel {ch} on: no frequency "
                        "and amplitude were set through the limits since setup() or the "
                        f"last error; call set({ch}, freq_hz, vpp) first")
                if amp == _ZERO:
                    log.debug("%s: channel %d stays off (0 Vpp requested)", self.name, ch)
                    return
                if self._on.get(ch) is True:
                    return
            self._on[ch] = None
            self._write((cs.output_on if on else cs.output_off).format(ch=ch))
            if self.error_checking:
                self.check_errors()
            self._on[ch] = bool(on)

    def is_on(self, channel: int) -> bool:
        """Whether the output may be on: True when on *or unknown* (before setup, after
        a failed command), the safe answer for a watchdog."""
        return self._on.get(self._channel(channel)) is not False

    def off(self) -> None:
        """Every configured output off; tries all channels, then raises the first error.

        The safety path: a channel that does not answer must not stop the others from
        being switched off.
        """
        with self._lock:
            failures: list[InstrumentError] = []
            for ch in self.channels:
                self._on[ch] = None
                try:
                    self._write(self.family.output_off.format(ch=ch))
                except InstrumentError as err:
                    log.error("%s: switching channel %d off failed: %s", self.name, ch, err)
                    failures.append(err)
                    continue
                self._on[ch] = False
            if failures:
                raise failures[0]
            if self.error_checking:
                self.check_errors()

    def check_errors(self) -> None:
        """Read the error queue until it is empty; raise with every error read."""
        with self._lock:
            last = self._last_command
            errors: list[str] = []
            for _ in range(MAX_ERROR_READS):
                reply = self._query(self.family.error_query).strip()
                if self._no_error.search(reply):
                    break
                errors.append(reply)
            else:
                errors.append(f"(queue still not empty after {MAX_ERROR_READS} reads)")
            if errors:
                self._invalidate()
                raise InstrumentError(
                    f"{self._where()} reported {'; '.join(errors)} (last command before the "
                    f"check: {last!r}): see the error list in the {self.family.name} "
                    "programming manual; values out of range usually mean limits.vpp/freq_hz "
                    "or the instrument's load setting do not fit the generator")

    def readback(self, channel: int) -> dict[str, float | bool]:
        """Frequency (Hz), Vpp and output state as the instrument reports them."""
        ch = self._channel(channel)
        cs = self.family
        with self._lock:
            replies = {k: self._query(t.format(ch=ch)) for k, t in
                       (("frequency", cs.query_frequency), ("vpp", cs.query_amplitude),
                        ("output", cs.query_output))}
            try:
                out: dict[str, float | bool] = {
                    "frequency": float(replies["frequency"]), "vpp": float(replies["vpp"]),
                    "output": _parse_bool(replies["output"])}
            except ValueError as err:
                raise InstrumentError(f"{self._where()}: unreadable read-back {replies}: "
                                      f"{err}: is generator.family right?") from err
            self._on[ch] = bool(out["output"])
            if self.error_checking:
                self.check_errors()
        return out

    def close(self) -> None:
        """Every output off (best effort: a failure is logged), then close the resource."""
        with self._lock:
            try:
                self.off()
            except InstrumentError as err:
                log.error("%s: outputs off before closing FAILED: %s", self.name, err)
            try:
                self.resource.close()
            except Exception as err:
                raise InstrumentError(f"{self._where()}: closing failed: "
                                      f"{type(err).__name__}: {err}") from err


__all__ = ["CommandSet", "DryRunResource", "FAMILIES", "FunctionGenerator", "InstrumentError",
           "KEYSIGHT_33500", "MAX_ERROR_READS", "TEKTRONIX_AFG3000", "format_number",
           "get_family", "parse_command"]
