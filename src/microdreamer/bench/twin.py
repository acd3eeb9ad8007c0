"""The digital twin: the simulator behind the bench's own interfaces.

:class:`TwinWorld` holds the physics (:mod:`microdreamer.physics`) of one chip and the
state of the twin instruments. The bench code talks to it exactly as to the real bench:

* :class:`TwinCamera` is a :class:`~microdreamer.bench.camera.Camera`: each ``read()``
  advances the physics by one camera frame under the drive the instruments are putting
  out, and renders a microscope-like frame of it (:mod:`microdreamer.microscope`);
* :class:`TwinGeneratorResource` is a VISA resource: it receives the SCPI strings that
  :class:`~microdreamer.bench.generator.FunctionGenerator` writes, decodes them with the
  same command table (:func:`~microdreamer.bench.generator.parse_command`) and answers
  ``*IDN?``, ``SYSTem:ERRor?`` and the read-back queries;
* :class:`TwinSerial` is a serial port: it receives the relay board's ``P<n>`` lines
  from :class:`~microdreamer.bench.switch.RelayBoard` and acknowledges them as the
  board's sketch does.

So the whole bench path (camera, vision, tracking, SCPI and serial bytes, the env,
replay) runs unchanged on this machine. Time is the camera's: one frame per ``read()``,
paced to the camera rate when ``realtime`` (else as fast as the loop runs).
:class:`Faults` injects what goes wrong on a real bench: the camera stops, the
generator times out or reports an error, the serial port disappears, the robot vanishes.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from microdreamer.layouts import Layout
from microdreamer.microscope import MicroscopeRenderer, MicroscopeStyle
from microdreamer.physics import PhysicsConfig, SwarmPhysics

from .camera import CameraError, Pacer
from .generator import FAMILIES, parse_command


@dataclass
class Faults:
    """Faults to inject (tests and rehearsals); set the fields at any time."""

    camera_stopped: bool = False       # read() delivers nothing: CameraError after timeout
    generator_timeout: bool = False    # every VISA call times out
    scpi_error: str | None = None      # the next SYSTem:ERRor? reports this error
    serial_gone: bool = False          # the port disappeared (SerialException)
    robot_hidden: bool = False         # frames show no robot (tracking lost)


class TwinWorld:
    """The simulated chip and the state of the twin instruments.

    Args:
        layout: the chip.
        physics: the swarm's physics (e.g. the calibrated bench, or a slow day's).
        n_pzt: PZTs wired.
        switch_kind: ``relay`` (generator 0's ``relay_channel`` switched to one PZT by
            the relay board) or ``channels`` (``channel_map``: PZT -> (generator, channel)).
        fps: camera rate (the physics steps one frame per read).
        start: initial swarm position (mask px); default the layout's first start.
        seed: physics noise.
    """

    def __init__(self, layout: Layout, physics: PhysicsConfig | None = None, n_pzt: int = 8,
                 switch_kind: str = "relay", relay_channel: int = 1,
                 channel_map: dict[int, tuple[int, int]] | None = None, fps: float = 33.0,
                 start: np.ndarray | None = None, seed: int = 0) -> None:
        self.layout = layout
        cfg = physics or PhysicsConfig()
        self.physics = SwarmPhysics(layout, cfg.with_updates(fps=fps))
        self.rng = np.random.default_rng(seed)
        start = layout.starts[0] if start is None else np.asarray(start, np.float64)
        self.state = self.physics.reset(float(start[0]), float(start[1]), self.rng)
        self.n_pzt, self.switch_kind = int(n_pzt), switch_kind
        self.relay_channel = int(relay_channel)
        self.channel_map = dict(channel_map or {})
        self.relay = 0
        self.channels: dict[tuple[int, int], dict[str, Any]] = {}
        self.faults = Faults()
        self.frame = 0
        self.lock = threading.Lock()
        self.drive_log: list[tuple[int, int, float, float]] = []  # (frame, pzt, f, vpp)

    # ------------------------------------------------------------------ instruments
    def channel(self, gen: int, ch: int) -> dict[str, Any]:
        """The state of one twin generator channel (created at first use)."""
        return self.channels.setdefault((gen, ch), {"freq": 1.0e6, "vpp": 1.0, "on": False,
                                                    "setup": False})

    def drive(self) -> np.ndarray:
        """The (n_pzt, 2) drive of (frequency, Vpp) the instruments put out now."""
        drive = np.zeros((self.n_pzt, 2))
        drive[:, 0] = self.physics.cfg.freq_ref_hz
        if self.switch_kind == "relay":
            c = self.channels.get((0, self.relay_channel))
            if c and c["on"] and 1 <= self.relay <= self.n_pzt:
                drive[self.relay - 1] = (c["freq"], c["vpp"])
        else:
            for pzt, (gen, ch) in self.channel_map.items():
                c = self.channels.get((gen, ch))
                if c and c["on"] and 1 <= pzt <= self.n_pzt:
                    drive[pzt - 1] = (c["freq"], c["vpp"])
        return drive

    def active_pzt(self) -> int:
        """The driven PZT (0 = none)."""
        d = self.drive()
        i = int(np.argmax(d[:, 1]))
        return i + 1 if d[i, 1] > 0 else 0

    # ------------------------------------------------------------------ time
    def advance(self) -> None:
        """One camera frame of physics under the current drive."""
        with self.lock:
            drive = self.drive()
            self.physics.step(self.state, drive)
            self.frame += 1
            pzt = int(np.argmax(drive[:, 1]))
            if drive[pzt, 1] > 0:
                self.drive_log.append((self.frame, pzt + 1, float(drive[pzt, 0]),
                                       float(drive[pzt, 1])))

    def place(self, xy: np.ndarray, radius_um: float | None = None) -> None:
        """Put the swarm at ``xy`` (mask px), as an operator would, with a fresh radius."""
        with self.lock:
            self.state = self.physics.reset(float(xy[0]), float(xy[1]), self.rng)
            if radius_um is not None:
                self.state.radius_um = float(radius_um)

    def replenish(self) -> None:
        """Restore the swarm's radius (the lab re-forms the cluster between episodes)."""
        with self.lock:
            self.state.radius_um = max(self.state.radius_um, self.physics.cfg.radius_um)


class TwinCamera:
    """A camera whose frames are rendered from the twin's physics (one frame per read).

    Frames are the chip region only (as a camera cropped to its ROI): the layout mask
    scaled by ``px_per_mask_px``, grey uint8.
    """

    def __init__(self, world: TwinWorld, px_per_mask_px: float = 3.0, fps: float = 33.0,
                 realtime: bool = False, timeout_s: float = 2.0,
                 style: MicroscopeStyle | None = None, seed: int = 0) -> None:
        self.world = world
        mh, mw = world.layout.mask.shape
        size = (max(8, int(round(mw * px_per_mask_px))), max(8, int(round(mh * px_per_mask_px))))
        self.renderer = MicroscopeRenderer(world.layout, size, style=style, fill=1.0, seed=seed)
        self.rng = np.random.default_rng(seed + 1)
        self._fps = float(fps)
        self.timeout_s = float(timeout_s)
        self.pacer = Pacer(fps) if realtime else None
        self.frames_read = 0
        self.um_per_px = world.layout.um_per_px / self.renderer.scale

    @property
    def frame_size(self) -> tuple[int, int]:
        return self.renderer.size

    @property
    def fps(self) -> float | None:
        return self._fps

    def read(self) -> tuple[np.ndarray, float]:
        """Advance the physics one frame and render it; ``(frame, monotonic time)``."""
        w = self.world
        if w.faults.camera_stopped:
            time.sleep(min(self.timeout_s, 0.05))
            raise CameraError(f"twin camera: no frame for {self.timeout_s:g} s (delivered "
                              f"{self.frames_read} frames): the camera stopped delivering")
        if self.pacer is not None:
            self.pacer.wait()
        w.advance()
        s = w.state
        robot = None if w.faults.robot_hidden else np.array([s.x, s.y])
        radius_px = s.radius_um / w.layout.um_per_px
        frame, _ = self.renderer.render(robot, radius_px, rng=self.rng)
        self.frames_read += 1
        return frame, time.monotonic()

    def close(self) -> None:
        """Nothing to release."""

    def __enter__(self) -> TwinCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class TwinTimeout(TimeoutError):
    """What a VISA call does when the twin generator does not answer."""


class TwinGeneratorResource:
    """A VISA message resource backed by the twin: decodes the driver's SCPI strings.

    Every string written is recorded in ``log`` (the exact bytes a real instrument would
    receive, without the termination) and applied to the world's channel state.
    """

    def __init__(self, world: TwinWorld, family: str, index: int = 0,
                 idn: str | None = None) -> None:
        if family not in FAMILIES:
            raise ValueError(f"twin generator: family '{family}' unknown; use one of "
                             f"{sorted(FAMILIES)}")
        self.world, self.family, self.index = world, family, index
        self.idn = idn or {"tektronix_afg3000": "TEKTRONIX,AFG3102,TWIN{},SCPI:99.0 FV:3.1.1",
                           "keysight_33500": "Keysight Technologies,33522B,TWIN{},5.02-1.19"
                           }.get(family, "MICRODREAMER,TWIN,{},1.0").format(index)
        self.log: list[str] = []
        self.errors: list[str] = []
        self.timeout = 2000
        self.closed = False

    def _check(self, command: str) -> None:
        if self.closed:
            raise RuntimeError(f"twin generator {self.index}: resource closed")
        if self.world.faults.generator_timeout:
            raise TwinTimeout(f"VI_ERROR_TMO (-1073807339): timeout expired before "
                              f"'{command}' completed")

    def write(self, command: str) -> int:
        """Apply one SCPI command to the twin (an unknown one queues an SCPI error)."""
        self._check(command)
        self.log.append(command)
        try:
            kind, ch, value = parse_command(self.family, command)
        except ValueError:
            self.errors.append('-113,"Undefined header"')
            return len(command)
        with self.world.lock:
            if kind == "clear":
                self.errors.clear()
            elif ch is not None:
                c = self.world.channel(self.index, ch)
                if kind == "frequency":
                    c["freq"] = float(value)
                elif kind == "amplitude":
                    c["vpp"] = float(value)
                elif kind == "output":
                    c["on"] = bool(value)
                elif kind == "setup":
                    c["setup"] = True
        if self.world.faults.scpi_error:
            self.errors.append(self.world.faults.scpi_error)
            self.world.faults.scpi_error = None
        return len(command)

    def query(self, command: str) -> str:
        """Answer ``*IDN?``, the error queue and the read-back queries."""
        self._check(command)
        self.log.append(command)
        fam = FAMILIES[self.family]
        kind, ch, _ = parse_command(self.family, command)
        if kind == "idn":
            return self.idn
        if kind == "error_query":
            if self.errors:
                return self.errors.pop(0)
            return fam.no_error_reply
        c = self.world.channel(self.index, ch or 1)
        if kind == "query_frequency":
            return f"{c['freq']:.6E}"
        if kind == "query_amplitude":
            return f"{c['vpp']:.4E}"
        if kind == "query_output":
            return "1" if c["on"] else "0"
        raise ValueError(f"twin generator: '{command}' is not a query")

    def close(self) -> None:
        """The twin keeps its state; a closed resource refuses further commands."""
        self.closed = True


def _serial_exception(msg: str) -> Exception:
    try:
        import serial

        return serial.SerialException(msg)
    except ImportError:  # pragma: no cover - pyserial is in the bench extra
        return OSError(msg)


class TwinSerial:
    """A serial port wired to the twin relay board: ``P<n>`` lines switch the relay.

    Replies as the sketch (``bench/arduino/pzt_switch``) does: the command echoed as the
    acknowledgement, ``P<n>`` to ``?``, the identity to ``I``, ``E <text>`` on errors.
    """

    def __init__(self, world: TwinWorld, n_relays: int = 8) -> None:
        self.world, self.n_relays = world, int(n_relays)
        self.written: list[bytes] = []
        self._buf = b""
        self._out: list[bytes] = []
        self.is_open = True
        self.port = "twin://relay"

    def _gone(self) -> None:
        if self.world.faults.serial_gone:
            self.is_open = False
            raise _serial_exception("twin serial port: device disconnected "
                                    "(read failed: [Errno 5] Input/output error)")
        if not self.is_open:
            raise _serial_exception("twin serial port: port not open")

    def write(self, data: bytes) -> int:
        """Take bytes; every complete line is executed."""
        self._gone()
        self.written.append(bytes(data))
        self._buf += bytes(data)
        while b"\n" in self._buf:
            line, self._buf = self._buf.split(b"\n", 1)
            self._out.append(self._answer(line.strip()))
        return len(data)

    def _answer(self, line: bytes) -> bytes:
        text = line.decode("ascii", "replace")
        if text == "?":
            return f"P{self.world.relay}\n".encode()
        if text == "I":
            return f"ID microdreamer-pzt-switch 1 {self.n_relays}\n".encode()
        if len(text) >= 2 and text[0] == "P" and text[1:].isdigit():
            n = int(text[1:])
            if n > self.n_relays:
                return f"E relay {n} out of range 0..{self.n_relays}\n".encode()
            with self.world.lock:
                self.world.relay = n
            return f"P{n}\n".encode()
        return f"E bad command {text[:20]}\n".encode()

    def readline(self) -> bytes:
        """The next reply line (b"" when none: a timeout, as pyserial returns)."""
        self._gone()
        return self._out.pop(0) if self._out else b""

    def reset_input_buffer(self) -> None:
        self._out.clear()

    def flush(self) -> None:
        """Writes are immediate."""

    def close(self) -> None:
        self.is_open = False
