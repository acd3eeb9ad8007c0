"""Opening a bench (or its twin) from a :class:`BenchConfig`, and sharing it in a process.

:class:`Bench` owns the opened camera, generators, PZT driver and the safety guard, in
that order of opening and the reverse order of closing; outputs are off before the first
command and after the last. ``Bench.open(cfg, twin=True)`` puts the digital twin behind
the same driver classes: the generators get a :class:`TwinGeneratorResource`, the relay
board a :class:`TwinSerial`, the camera is a :class:`TwinCamera`; the bytes that cross
are the real ones.

A training run makes more than one env (a probe for the spaces, the collector's, the
evaluation's); on a bench they must share the one set of instruments. :func:`acquire`
hands out one :class:`Bench` per config and process, reference-counted.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from microdreamer import layouts as layouts_mod
from microdreamer.layouts import Layout, LayoutError

from .camera import Camera, CameraError, open_camera
from .config import BenchConfig, BenchConfigError
from .generator import FunctionGenerator, InstrumentError
from .safety import LimitError, SafetyGuard
from .switch import (
    ChannelSwitch,
    DryRunSerial,
    PZTDriver,
    RelayBoard,
    RelaySwitch,
    SwitchError,
)

log = logging.getLogger(__name__)


class BenchError(RuntimeError):
    """The bench cannot go on (camera, instrument, switch or tracking); outputs are off."""


def build_layout(spec: str, kwargs: dict[str, Any]) -> Layout:
    """A layout from a generator name or a file (``segment`` is handled by the env)."""
    if spec in layouts_mod.GENERATORS:
        try:
            return layouts_mod.GENERATORS[spec](**kwargs)
        except TypeError as err:
            raise BenchError(f"env.layout_kwargs for '{spec}': {err}") from None
    return layouts_mod.from_mask(spec, **kwargs)


def twin_physics(spec: Any) -> Any:
    """The twin's :class:`PhysicsConfig` from ``bench``, ``lab_sim``, a dict or a YAML file."""
    from microdreamer.physics import PhysicsConfig

    if spec in (None, "bench"):
        return PhysicsConfig()
    if spec == "lab_sim":
        return PhysicsConfig.lab_sim()
    if isinstance(spec, str):
        from microdreamer.calibration import read_physics_file  # `microdreamer calibrate`'s

        try:
            spec = read_physics_file(spec)
        except FileNotFoundError:
            raise BenchError(f"twin.physics: '{spec}' is neither bench, lab_sim nor a file "
                             "(write one with `microdreamer calibrate`)") from None
        except ValueError as err:
            raise BenchError(f"twin.physics: {err}") from None
    if isinstance(spec, dict):
        try:
            return PhysicsConfig().with_updates(**{k: tuple(map(tuple, v)) if k == "gain_um_s"
                                                   else tuple(v) if isinstance(v, list) else v
                                                   for k, v in spec.items()})
        except (TypeError, ValueError) as err:
            raise BenchError(f"twin.physics: {err}") from None
    raise BenchError(f"twin.physics must be bench, lab_sim, a mapping or a file, got {spec!r}")


# What a bench command reports as a one-line error (each message names the fix).
BENCH_ERRORS = (BenchError, BenchConfigError, CameraError, InstrumentError, SwitchError,
                LimitError, LayoutError)


@dataclass
class Bench:
    """The opened instruments of one bench (or of its twin)."""

    config: BenchConfig
    camera: Camera
    generators: list[FunctionGenerator]
    driver: PZTDriver
    guard: SafetyGuard
    world: Any = None                          # the TwinWorld with --twin
    layout: Layout | None = None               # the env's layout, once built
    owner: Any = None                          # the env whose episode runs now
    lock: threading.RLock = field(default_factory=threading.RLock)
    trips: list[str] = field(default_factory=list)

    @property
    def twin(self) -> bool:
        return self.world is not None

    @classmethod
    def open(cls, cfg: BenchConfig, twin: bool = False,
             on_trip: Callable[[str], None] | None = None) -> Bench:
        """Open camera, generators, switch; every output off; the guard installed."""
        world = _make_world(cfg) if twin else None
        opened: list[Any] = []
        try:
            camera = _open_camera(cfg, world)
            opened.append(camera)
            gens = _open_generators(cfg, world)
            opened.extend(gens)
            driver = _open_driver(cfg, gens, world)
            opened.insert(len(opened) - len(gens), driver)
            for g in gens:
                g.idn()
                g.setup()
            driver.off()
        except BaseException:
            for thing in reversed(opened):
                try:
                    thing.close()
                except Exception:  # noqa: BLE001 - closing on the error path
                    log.exception("bench: closing %s after a failed open", thing)
            raise
        bench = cls(cfg, camera, gens, driver, SafetyGuard(lambda: None), world)
        bench.guard = SafetyGuard(bench.all_off, cfg.safety.watchdog_s,
                                  on_trip=on_trip or bench._record_trip).install()
        return bench

    def _record_trip(self, reason: str) -> None:
        self.trips.append(reason)
        (log.info if reason == "closed" else log.warning)("bench safety: outputs off (%s)",
                                                          reason)

    def all_off(self) -> None:
        """Every output off: the driver first, then each generator (belt and braces)."""
        errors: list[BaseException] = []
        for off in [self.driver.off] + [g.off for g in self.generators]:
            try:
                off()
            except Exception as err:  # noqa: BLE001 - try everything, raise the first
                errors.append(err)
        if errors:
            raise errors[0]

    def close(self) -> None:
        """Outputs off, then close the switch (it owns and closes the generators), camera."""
        self.guard.uninstall()
        for thing in [self.driver, self.camera]:
            try:
                thing.close()
            except Exception:  # noqa: BLE001 - close everything
                log.exception("bench: closing %s", thing)


def _make_world(cfg: BenchConfig):
    from .twin import TwinWorld

    tw, env = cfg.twin, cfg.env
    spec = tw.layout or env.layout
    if spec == "segment":
        raise BenchError(f"{cfg.source}: twin.layout is needed when env.layout is 'segment' "
                         "(the twin must know the chip it simulates), e.g. twin: {layout: maze}")
    layout = build_layout(spec, tw.layout_kwargs if tw.layout else env.layout_kwargs)
    physics = twin_physics(tw.physics)
    layout.validate(physics.radius_um / layout.um_per_px)
    cmap = {int(k): tuple(v) for k, v in cfg.switch.channel_map.items()}
    return TwinWorld(layout, physics, n_pzt=cfg.limits.n_pzt, switch_kind=cfg.switch.kind,
                     relay_channel=cfg.switch.generator_channel, channel_map=cmap,
                     fps=cfg.camera.fps or 33.0, start=tw.start, seed=tw.seed)


def _open_camera(cfg: BenchConfig, world) -> Camera:
    c = cfg.camera
    if world is not None:
        from microdreamer.microscope import MicroscopeStyle

        from .twin import TwinCamera

        return TwinCamera(world, cfg.twin.px_per_mask_px, fps=c.fps or 33.0,
                          realtime=cfg.twin.realtime, timeout_s=c.timeout_s,
                          style=MicroscopeStyle(**cfg.twin.style), seed=cfg.twin.seed)
    roi = tuple(c.roi) if c.roi else None
    return open_camera(c.source, kind=c.kind, roi=roi, fps=c.fps, timeout_s=c.timeout_s,
                       **c.options)


def _open_generators(cfg: BenchConfig, world) -> list[FunctionGenerator]:
    gens = []
    try:
        for i, g in enumerate(cfg.generators):
            name = f"generators[{i}] {g.resource or ('(twin)' if world else '(dry run)')}"
            if world is not None:
                from .twin import TwinGeneratorResource

                res = TwinGeneratorResource(world, g.family, index=i)
                gen = FunctionGenerator(res, g.family, cfg.limits, channels=tuple(g.channels),
                                        check_errors=g.check_errors, name=name)
            else:
                gen = FunctionGenerator.open(g.resource, g.family, cfg.limits,
                                             channels=tuple(g.channels),
                                             visa_library=g.visa_library,
                                             timeout_ms=g.timeout_ms, dry_run=cfg.dry_run,
                                             check_errors=g.check_errors, name=name)
            gens.append(gen)
    except BaseException:
        for gen in gens:
            gen.close()
        raise
    return gens


def _open_driver(cfg: BenchConfig, gens: list[FunctionGenerator], world) -> PZTDriver:
    sw = cfg.switch
    if sw.kind == "channels":
        cmap = {int(p): (gens[gi], ch) for p, (gi, ch) in sw.channel_map.items()}
        return ChannelSwitch(cmap, cfg.limits)
    if world is not None:
        from .twin import TwinSerial

        board = RelayBoard(TwinSerial(world, cfg.limits.n_pzt), n_relays=cfg.limits.n_pzt,
                           timeout_s=sw.timeout_s, port="twin://relay")
    elif cfg.dry_run:
        board = RelayBoard(DryRunSerial(cfg.limits.n_pzt), n_relays=cfg.limits.n_pzt,
                           port="dry-run")
    else:
        board = RelayBoard.open(sw.port, baudrate=sw.baudrate, timeout_s=sw.timeout_s,
                                boot_s=sw.boot_s)
    return RelaySwitch(gens[0], board, channel=sw.generator_channel)


def check_bench(cfg: BenchConfig, twin: bool = False, frames: int = 30) -> dict[str, Any]:
    """Open the bench, query everything, read frames, switch off; a report per part."""
    report: dict[str, Any] = {"config": cfg.source, "twin": twin, "ok": False}
    t0 = time.monotonic()
    bench = Bench.open(cfg, twin=twin)
    try:
        report["open_s"] = round(time.monotonic() - t0, 3)
        gens = []
        for i, g in enumerate(bench.generators):
            entry = {"name": g.name, "idn": g.idn(), "channels": {}}
            g.check_errors()
            for ch in cfg.generators[i].channels:
                entry["channels"][ch] = g.readback(ch)
            gens.append(entry)
        report["generators"] = gens
        board = getattr(bench.driver, "board", None)
        if board is not None:
            report["switch"] = {"kind": "relay", "id": board.identify(),
                                "selected": board.selected}
        else:
            report["switch"] = {"kind": "channels", "map": {str(k): list(v) for k, v in
                                                            cfg.switch.channel_map.items()}}
        t1 = time.monotonic()
        frame, _ = bench.camera.read()
        first = time.monotonic() - t1
        for _ in range(frames - 1):
            bench.camera.read()
        dt = time.monotonic() - t1
        report["camera"] = {"frame_size": list(frame.shape[:2][::-1]),
                            "channels": 1 if frame.ndim == 2 else int(frame.shape[2]),
                            "first_frame_s": round(first, 3),
                            "fps_measured": round(frames / max(dt, 1e-9), 1)}
        bench.all_off()
        off = all(not g.readback(ch)["output"] for i, g in enumerate(bench.generators)
                  for ch in cfg.generators[i].channels)
        report["outputs_off"] = off
        report["ok"] = bool(off)
    finally:
        bench.close()
    return report


# ---------------------------------------------------------------------- sharing
_SESSIONS: dict[tuple, list] = {}
_SESSIONS_LOCK = threading.Lock()


def acquire(cfg: BenchConfig, twin: bool) -> Bench:
    """The process's :class:`Bench` for this config (opened at first use)."""
    key = (cfg.source, twin, repr(cfg.to_dict()))
    with _SESSIONS_LOCK:
        entry = _SESSIONS.get(key)
        if entry is None:
            entry = _SESSIONS[key] = [Bench.open(cfg, twin=twin), 0]
        entry[1] += 1
        return entry[0]


def release(bench: Bench) -> None:
    """Drop one reference; the last one closes the bench (outputs off)."""
    with _SESSIONS_LOCK:
        for key, entry in list(_SESSIONS.items()):
            if entry[0] is bench:
                entry[1] -= 1
                if entry[1] <= 0:
                    del _SESSIONS[key]
                    bench.close()
                return
