"""The bench YAML: camera, instruments, PZT switch, limits, safety, the env and the twin.

One file describes a bench; ``load_bench_config(path)`` reads and validates it before
anything is opened or sent, and every error names the key and the fix::

    camera:    {source: 0, roi: [540, 120, 831, 831], fps: 33, um_per_px: 1.0}
    generators:
      - {family: tektronix_afg3000, resource: "USB0::0x0699::0x0346::C012345::INSTR"}
    switch:    {kind: relay, port: /dev/ttyACM0}            # or kind: channels + channel_map
    limits:    {freq_hz: [2.1e6, 2.9e6], vpp: [0, 14]}
    safety:    {watchdog_s: 2.0, lost_frames: 30}
    env:       {layout: layout.npz, frame_skip: 4, max_steps: 400, drive_vpp: 10}
    twin:      {layout: maze, layout_kwargs: {cells: 2}}    # used with --twin
    dry_run:   false

``switch.kind: channels`` drives one generator channel per PZT: ``channel_map`` maps
each PZT (1..n) to ``[generator index, channel]``, e.g. ``{1: [0, 1], 2: [0, 2], 3: [1, 1]}``.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .safety import Limits

SWITCH_KINDS = ("relay", "channels")
RESET_MODES = ("planner", "operator", "none")
CAMERA_KINDS = ("auto", "opencv", "video", "folder", "mmcore")


class BenchConfigError(ValueError):
    """A bench YAML that cannot be used; the message names the key and the fix."""


@dataclass
class CameraConfig:
    """``camera:``. ``source``: device index, video file, image folder, stream URL or a
    Micro-Manager ``.cfg``; ``roi``: ``[x, y, w, h]`` frame px (the chip region);
    ``um_per_px``: micrometres per frame px (after the ROI); ``options``: passed on to the
    camera class (e.g. ``exposure_ms`` for Micro-Manager)."""

    source: int | str = 0
    kind: str = "auto"
    roi: list | None = None
    fps: float | None = 33.0
    timeout_s: float = 2.0
    um_per_px: float = 1.0
    options: dict = field(default_factory=dict)


@dataclass
class GeneratorConfig:
    """One entry of ``generators:``: a function generator over VISA."""

    family: str = "tektronix_afg3000"
    resource: str = ""
    visa_library: str = ""
    timeout_ms: int = 2000
    channels: list = field(default_factory=lambda: [1])
    check_errors: bool = True


@dataclass
class SwitchConfig:
    """``switch:``. ``relay``: one generator channel switched between the PZTs by the serial
    relay board at ``port``; ``channels``: one generator channel per PZT (``channel_map``)."""

    kind: str = "relay"
    port: str = ""
    baudrate: int = 115200
    timeout_s: float = 1.0
    boot_s: float | None = None
    generator_channel: int = 1
    channel_map: dict = field(default_factory=dict)


@dataclass
class SafetyConfig:
    """``safety:``. ``watchdog_s``: outputs off when no command came for this long while
    one was on; ``lost_frames``: consecutive frames without the robot before the outputs
    go off and the episode ends."""

    watchdog_s: float = 2.0
    lost_frames: int = 30


@dataclass
class VppRule:
    """The lab's amplitude rule: ``Vpp = clip(sqrt(area_px) + offset, vpp_min, vpp_max)``."""

    offset: float = 0.0
    vpp_min: float = 6.0
    vpp_max: float = 14.0


@dataclass
class EnvConfig:
    """``env:``: the episode on the bench (the paper's Algorithm 1).

    ``layout``: a layout file (``.npz`` from ``microdreamer segment``, or a mask PNG), a
    generator name (``maze``, ``vascular``, ...) with ``layout_kwargs``, or ``segment`` to
    segment the first camera frame at start (``segment_points``: channel points). The
    action settings match the simulated envs' keywords, so a policy trained there runs
    here unchanged. ``reset``: how the robot gets back between episodes (``planner``:
    driven to the nearest start; ``operator``: wait until it is detected near a start;
    ``none``: start where it is). ``collision_clearance``: a collision when the tracked
    centre comes closer to a wall than this fraction of the cluster radius.
    """

    layout: str = "segment"
    layout_kwargs: dict = field(default_factory=dict)
    segment_points: list | None = None
    frame_skip: int = 4
    max_steps: int = 400
    action_type: str = "discrete"
    drive_vpp: float = 6.0
    drive_freq_hz: float = 2.5e6
    amplitude_levels: int = 3
    frequency_levels: int = 3
    vpp_rule: dict | None = None
    reward: dict = field(default_factory=dict)
    target_mode: str = "layout"
    target_distance_um: list = field(default_factory=lambda: [60.0, 200.0])
    target_radius_um: float = 20.0
    terminate_on_collision: bool = False
    collision_clearance: float = 0.5
    area_threshold: float = 40.0
    detector: dict = field(default_factory=dict)
    reset: str = "planner"
    reset_steps: int = 150
    reset_timeout_s: float = 120.0
    start_radius_um: float = 30.0
    obs_size: int = 64
    video: bool = True
    video_fps: float = 8.0


@dataclass
class TwinConfig:
    """``twin:``: the simulated bench that ``--twin`` puts behind the same drivers.

    ``layout``/``layout_kwargs``: the chip (default: the env's layout); ``physics``: a
    :class:`~microdreamer.physics.PhysicsConfig` dict, ``bench``, ``lab_sim`` or a physics
    YAML file; ``px_per_mask_px``: camera px per layout px; ``realtime``: pace the camera
    to ``camera.fps`` (else as fast as the loop runs); ``style``: MicroscopeStyle fields.
    """

    layout: str | None = None
    layout_kwargs: dict = field(default_factory=dict)
    physics: Any = "bench"
    px_per_mask_px: float = 3.0
    realtime: bool = False
    seed: int = 0
    style: dict = field(default_factory=dict)
    start: list | None = None


@dataclass
class BenchConfig:
    """The whole bench YAML (see the module docstring)."""

    camera: CameraConfig = field(default_factory=CameraConfig)
    generators: list = field(default_factory=lambda: [GeneratorConfig()])
    switch: SwitchConfig = field(default_factory=SwitchConfig)
    limits: Limits = field(default_factory=Limits)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    twin: TwinConfig = field(default_factory=TwinConfig)
    dry_run: bool = False
    source: str = "<dict>"

    def to_dict(self) -> dict[str, Any]:
        """Plain data (for the run folder)."""
        out = dataclasses.asdict(self)
        out["limits"] = {"freq_hz": list(self.limits.freq_hz), "vpp": list(self.limits.vpp),
                         "n_pzt": self.limits.n_pzt}
        return out


def _section(cls, data: Any, key: str, where: str):
    if data is None:
        return cls()
    if not isinstance(data, dict):
        raise BenchConfigError(f"{where}: '{key}' must be a mapping of {cls.__name__} "
                               f"fields, got {type(data).__name__}")
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise BenchConfigError(f"{where}: unknown key(s) {', '.join(f'{key}.{u}' for u in unknown)}"
                               f"; known: {', '.join(sorted(known))}")
    try:
        return cls(**data)
    except (TypeError, ValueError) as err:
        raise BenchConfigError(f"{where}: '{key}': {err}") from None


def _need(cond: bool, where: str, key: str, msg: str) -> None:
    if not cond:
        raise BenchConfigError(f"{where}: {key}: {msg}")


def _number(value: Any, where: str, key: str, lo: float | None = None,
            strict: bool = False) -> float:
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if ok and lo is not None:
        ok = value > lo if strict else value >= lo
    bound = "" if lo is None else f" {'>' if strict else '>='} {lo:g}"
    _need(ok, where, key, f"must be a number{bound}, got {value!r}")
    return float(value)


_EXP_FLOAT = re.compile(r"^[-+]?\d+(\.\d*)?[eE][-+]?\d+$")


def _floats(value: Any) -> Any:
    """YAML 1.1 reads ``2.5e6`` (no exponent sign, no dot) as a string: make it a number."""
    if isinstance(value, str) and _EXP_FLOAT.match(value):
        return float(value)
    if isinstance(value, dict):
        return {k: _floats(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_floats(v) for v in value]
    return value


def bench_config(data: dict[str, Any], source: str = "<dict>", twin: bool = False) -> BenchConfig:
    """Validate a bench mapping (the parsed YAML); ``twin`` relaxes the instrument keys
    that the twin replaces (resource, port), which a twin rehearsal need not have."""
    w = source
    if not isinstance(data, dict):
        raise BenchConfigError(f"{w}: a bench config is a mapping with sections camera, "
                               f"generators, switch, limits, safety, env, twin")
    data = _floats(dict(data))
    known = {f.name for f in dataclasses.fields(BenchConfig)} - {"source"} | {"generator"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise BenchConfigError(f"{w}: unknown section(s) {unknown}; known: {sorted(known)}")
    if "generator" in data:
        if "generators" in data:
            raise BenchConfigError(f"{w}: give either 'generator' (one) or 'generators' "
                                   "(a list), not both")
        data["generators"] = [data.pop("generator")]
    gens_raw = data.get("generators") or [{}]
    if not isinstance(gens_raw, list):
        raise BenchConfigError(f"{w}: 'generators' must be a list of generator mappings")
    gens = [_section(GeneratorConfig, g, f"generators[{i}]", w) for i, g in enumerate(gens_raw)]
    limits_raw = data.get("limits") or {}
    if not isinstance(limits_raw, dict):
        raise BenchConfigError(f"{w}: 'limits' must be a mapping (freq_hz, vpp, n_pzt)")
    lim_unknown = sorted(set(limits_raw) - {"freq_hz", "vpp", "n_pzt"})
    if lim_unknown:
        raise BenchConfigError(f"{w}: unknown key(s) {['limits.' + k for k in lim_unknown]}; "
                               "known: freq_hz, vpp, n_pzt")
    try:
        lim = {k: tuple(v) if isinstance(v, list | tuple) else v for k, v in limits_raw.items()}
        limits = Limits(**lim)
    except (TypeError, ValueError) as err:
        raise BenchConfigError(f"{w}: {err}") from None
    cfg = BenchConfig(
        camera=_section(CameraConfig, data.get("camera"), "camera", w),
        generators=gens,
        switch=_section(SwitchConfig, data.get("switch"), "switch", w),
        limits=limits,
        safety=_section(SafetyConfig, data.get("safety"), "safety", w),
        env=_section(EnvConfig, data.get("env"), "env", w),
        twin=_section(TwinConfig, data.get("twin"), "twin", w),
        dry_run=bool(data.get("dry_run", False)),
        source=source,
    )
    _validate(cfg, twin)
    return cfg


def _validate(cfg: BenchConfig, twin: bool) -> None:
    from .generator import FAMILIES

    w, cam, sw, env, saf = cfg.source, cfg.camera, cfg.switch, cfg.env, cfg.safety
    _need(cam.kind in CAMERA_KINDS, w, "camera.kind", f"'{cam.kind}' unknown; use one of "
          f"{', '.join(CAMERA_KINDS)}")
    _need(isinstance(cam.source, int | str) and not isinstance(cam.source, bool), w,
          "camera.source", "a device index (0), a video file, an image folder, a stream URL "
          "or a Micro-Manager .cfg")
    if cam.roi is not None:
        _need(isinstance(cam.roi, list | tuple) and len(cam.roi) == 4
              and all(isinstance(v, int) and not isinstance(v, bool) for v in cam.roi)
              and cam.roi[0] >= 0 and cam.roi[1] >= 0 and cam.roi[2] > 0 and cam.roi[3] > 0,
              w, "camera.roi", f"must be [x, y, w, h] in whole frame px with w, h > 0, "
              f"got {cam.roi}")
    if cam.fps is not None:
        _number(cam.fps, w, "camera.fps", 0, strict=True)
    _number(cam.timeout_s, w, "camera.timeout_s", 0, strict=True)
    _number(cam.um_per_px, w, "camera.um_per_px", 0, strict=True)
    _need(len(cfg.generators) >= 1, w, "generators", "at least one generator is needed")
    for i, g in enumerate(cfg.generators):
        key = f"generators[{i}]"
        _need(g.family in FAMILIES, w, f"{key}.family", f"'{g.family}' unknown; supported: "
              f"{', '.join(sorted(FAMILIES))}")
        _need(twin or cfg.dry_run or bool(g.resource), w, f"{key}.resource",
              "the VISA resource of the generator is missing, e.g. "
              "'USB0::0x0699::0x0346::C012345::INSTR' (list them with "
              "`python -m pyvisa info` or pyvisa.ResourceManager().list_resources()); "
              "or rehearse with --twin")
        _number(g.timeout_ms, w, f"{key}.timeout_ms", 0, strict=True)
        n_ch = FAMILIES[g.family].channels
        _need(isinstance(g.channels, list) and len(g.channels) >= 1
              and all(isinstance(c, int) and 1 <= c <= n_ch for c in g.channels), w,
              f"{key}.channels", f"a list of channel numbers 1..{n_ch} for {g.family}, "
              f"got {g.channels}")
    _need(sw.kind in SWITCH_KINDS, w, "switch.kind", f"'{sw.kind}' unknown; use 'relay' "
          "(one generator output switched by the serial relay board) or 'channels' (one "
          "generator channel per PZT)")
    n = cfg.limits.n_pzt
    if sw.kind == "relay":
        _need(twin or cfg.dry_run or bool(sw.port), w, "switch.port",
              "the relay board's serial port is missing, e.g. /dev/ttyACM0 or COM3 (list "
              "them with `python -m serial.tools.list_ports`); or rehearse with --twin")
        _need(sw.generator_channel in cfg.generators[0].channels, w, "switch.generator_channel",
              f"{sw.generator_channel} is not among generators[0].channels "
              f"{cfg.generators[0].channels}")
    else:
        cmap = sw.channel_map
        keys = sorted(cmap) if isinstance(cmap, dict) else cmap
        _need(isinstance(cmap, dict) and sorted(int(k) for k in cmap) == list(range(1, n + 1)),
              w, "switch.channel_map", f"map every PZT 1..{n} (limits.n_pzt) to "
              f"[generator index, channel], got keys {keys}")
        seen = set()
        for pzt, target in cmap.items():
            key = f"switch.channel_map.{pzt}"
            _need(isinstance(target, list | tuple) and len(target) == 2, w, key,
                  f"must be [generator index, channel], got {target}")
            gi, ch = target
            _need(isinstance(gi, int) and 0 <= gi < len(cfg.generators), w, key,
                  f"generator index {gi} outside 0..{len(cfg.generators) - 1}")
            _need(ch in cfg.generators[gi].channels, w, key,
                  f"channel {ch} is not among generators[{gi}].channels "
                  f"{cfg.generators[gi].channels}")
            _need((gi, ch) not in seen, w, key, f"generator {gi} channel {ch} is mapped twice")
            seen.add((gi, ch))
        sw.channel_map = {int(k): tuple(v) for k, v in cmap.items()}
    _number(sw.timeout_s, w, "switch.timeout_s", 0, strict=True)
    if saf.watchdog_s is not None:
        _number(saf.watchdog_s, w, "safety.watchdog_s", 0)
    _need(isinstance(saf.lost_frames, int) and saf.lost_frames >= 1, w, "safety.lost_frames",
          f"must be an integer >= 1, got {saf.lost_frames}")
    for key in ("frame_skip", "max_steps", "obs_size", "reset_steps"):
        v = getattr(env, key)
        _need(isinstance(v, int) and not isinstance(v, bool) and v >= 1, w, f"env.{key}",
              f"must be an integer >= 1, got {v!r}")
    _need(isinstance(env.layout, str) and env.layout != "", w, "env.layout",
          "a layout file (.npz from `microdreamer segment`, or a mask PNG), a generator "
          "name (maze, vascular, racetrack, aneurysm, channel) or 'segment'")
    if env.layout not in ("segment",) and ("." in Path(env.layout).name or "/" in env.layout):
        p = Path(env.layout)
        if not p.is_absolute() and cfg.source not in ("<dict>",):
            p = Path(cfg.source).resolve().parent / p
        _need(p.exists(), w, "env.layout", f"file '{env.layout}' not found (looked at {p}); "
              "make one with `microdreamer segment photo.png -o layout.npz` or use "
              "layout: segment")
        env.layout = str(p)
    _need(env.reset in RESET_MODES, w, "env.reset", f"'{env.reset}' unknown; use one of "
          f"{', '.join(RESET_MODES)}")
    _need(env.target_mode in ("layout", "around"), w, "env.target_mode",
          f"'{env.target_mode}' unknown; use 'layout' or 'around'")
    lo, hi = cfg.limits.vpp
    _number(env.drive_vpp, w, "env.drive_vpp", 0, strict=True)
    _need(env.drive_vpp <= hi, w, "env.drive_vpp", f"{env.drive_vpp} Vpp is above "
          f"limits.vpp max {hi}: lower it or raise the limit if the hardware allows")
    f_lo, f_hi = cfg.limits.freq_hz
    _need(f_lo <= env.drive_freq_hz <= f_hi, w, "env.drive_freq_hz",
          f"{env.drive_freq_hz:g} Hz is outside limits.freq_hz [{f_lo:g}, {f_hi:g}]")
    if env.vpp_rule is not None:
        _section(VppRule, env.vpp_rule, "env.vpp_rule", w)
    for key in ("target_radius_um", "collision_clearance", "area_threshold",
                "reset_timeout_s", "start_radius_um", "video_fps"):
        _number(getattr(env, key), w, f"env.{key}", 0, strict=True)
    _number(cfg.twin.px_per_mask_px, w, "twin.px_per_mask_px", 0, strict=True)


def load_bench_config(path: str | Path, twin: bool = False,
                      overrides: dict[str, Any] | None = None) -> BenchConfig:
    """Read and validate a bench YAML; ``overrides`` are dotted keys (``env.max_steps``)."""
    import yaml

    p = Path(path)
    if not p.is_file():
        raise BenchConfigError(f"bench config '{p}' not found; start from "
                               "src/microdreamer/bench/configs/example.yaml")
    try:
        data = yaml.safe_load(p.read_text())
    except yaml.YAMLError as err:
        raise BenchConfigError(f"{p}: not valid YAML: {err}") from None
    data = data or {}
    for key, value in (overrides or {}).items():
        _set_dotted(data, key, value, str(p))
    return bench_config(data, source=str(p), twin=twin)


def _set_dotted(data: dict, key: str, value: Any, where: str) -> None:
    node = data
    parts = key.split(".")
    for part in parts[:-1]:
        nxt = node.setdefault(part, {})
        if not isinstance(nxt, dict):
            raise BenchConfigError(f"{where}: override '{key}': '{part}' is not a section")
        node = nxt
    node[parts[-1]] = value
