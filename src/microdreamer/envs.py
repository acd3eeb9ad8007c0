"""Gymnasium environments of simulated microfluidic chips.

Registered ids (``import microdreamer`` registers them)::

    microdreamer/Maze-v0  Vascular-v0  Racetrack-v0  Aneurysm-v0  FlowChannel-v0  FromMask-v0
    microdreamer/Family-v0  (layouts=[...]: a family of chips, one per episode)

Each is :class:`MicroRobotEnv` with a layout generator and defaults; every option is a
``gymnasium.make`` keyword: ``layout_kwargs`` (generator parameters), ``seed`` via reset,
``reward`` (a :class:`~microdreamer.rewards.RewardConfig` or dict), ``physics`` (a
:class:`~microdreamer.physics.PhysicsConfig` or dict), ``flow_speed_um_s``,
``randomize`` (bool or :class:`~microdreamer.physics.Randomization`), ``action_type``
(``discrete`` | ``levels`` | ``continuous``), ``frame_skip`` and more (see the class).

Observation (the paper's ``S_t = {I, x_a, y_a, x_t, y_t}``): a Dict with ``image``
(64x64x3 uint8, the processed view: walls black, free white, robot blue, target red),
``agent_xy`` and ``target_xy`` (float32, position / mask size, in [0, 1]).
"""

from __future__ import annotations

import math
from dataclasses import asdict, fields
from typing import Any

import cv2
import gymnasium as gym
import numpy as np
from gymnasium import spaces

from . import layouts as layouts_mod
from .actions import ActionMap
from .layouts import Layout, LayoutError
from .physics import FlowField, PhysicsConfig, Randomization, SwarmPhysics
from .render import ProcessedView
from .rewards import RewardConfig, flow_reward, navigation_reward


def _build(cls, value, what: str):
    if value is None:
        return cls()
    if isinstance(value, cls):
        return value
    if isinstance(value, dict):
        known = {f.name for f in fields(cls)}
        unknown = set(value) - known
        if unknown:
            raise ValueError(f"unknown {what} option(s) {sorted(unknown)}; known: {sorted(known)}")
        return cls(**value)
    raise TypeError(f"{what} must be a {cls.__name__} or a dict, got {type(value).__name__}")


class MicroRobotEnv(gym.Env):
    """Steer a microbubble swarm to a target in a simulated chip.

    Args:
        layout: a :class:`Layout`, a generator name (``maze``, ``vascular``, ``racetrack``,
            ``aneurysm``, ``channel``) or a mask path (PNG/NPY/NPZ).
        layout_kwargs: keyword arguments of the generator or of ``from_mask``.
        physics: :class:`PhysicsConfig`, dict of its fields, a preset name: ``bench``
            (the calibrated default) or ``lab_sim`` (the lab's kinematic simulator), or a
            physics YAML file (``.yaml``/``.yml``, e.g. from ``microdreamer calibrate``).
        reward: :class:`RewardConfig` or dict.
        flow_speed_um_s, flow_pulse_amplitude, flow_pulse_hz: flow (needs inlet/outlet).
        randomize: domain randomisation per episode (True for the default spreads).
        action_type: ``discrete`` (0 off, i = PZT i at ``drive_vpp``/``drive_freq_hz``),
            ``levels`` (PZT x amplitude level x frequency level, plus off) or
            ``continuous`` (Box [-1, 1]^(2 n_pzt): frequency and amplitude per PZT).
        frame_skip: camera frames an action is held (4, as the lab found best).
        max_steps: agent steps before truncation.
        target_mode: ``layout`` (pick from the layout's targets) or ``around`` (sample a
            target ``target_distance_um`` from the start through free space, the lab's
            scheme). ``start_mode``: ``layout`` or ``random`` (anywhere reachable).
        target_radius_um: the target counts as reached within this distance.
        terminate_on_collision: end the episode on a collision (Algorithm 1) instead of
            only when the swarm has shrunk below ``physics.radius_min_um`` (Algorithm 2).
        obs_size: side of the processed view (the paper's 64).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 8}

    def __init__(self, layout: Layout | str = "maze", layout_kwargs: dict | None = None,
                 physics: PhysicsConfig | dict | str | None = None,
                 reward: RewardConfig | dict | None = None,
                 flow_speed_um_s: float | None = None,
                 flow_pulse_amplitude: float | None = None,
                 flow_pulse_hz: float | None = None,
                 randomize: bool | Randomization | dict = False,
                 action_type: str = "discrete", drive_vpp: float = 6.0,
                 drive_freq_hz: float = 2.5e6, amplitude_levels: int = 3,
                 frequency_levels: int = 3, frame_skip: int = 4, max_steps: int = 400,
                 target_mode: str = "layout", target_distance_um: tuple = (60.0, 200.0),
                 start_mode: str = "layout", target_radius_um: float = 20.0,
                 terminate_on_collision: bool = False, obs_size: int = 64,
                 render_mode: str | None = "rgb_array") -> None:
        super().__init__()
        if physics == "lab_sim":
            physics = PhysicsConfig.lab_sim()
        elif physics == "bench":
            physics = PhysicsConfig()
        elif isinstance(physics, str) and physics.lower().endswith((".yaml", ".yml")):
            from .calibration import read_physics_file  # `microdreamer calibrate`'s output

            physics = read_physics_file(physics)
        self.physics_cfg = _build(PhysicsConfig, physics, "physics")
        flow_updates = {k: v for k, v in (("flow_speed_um_s", flow_speed_um_s),
                                          ("flow_pulse_amplitude", flow_pulse_amplitude),
                                          ("flow_pulse_hz", flow_pulse_hz)) if v is not None}
        if flow_updates:
            self.physics_cfg = self.physics_cfg.with_updates(**flow_updates)
        self.reward_cfg = _build(RewardConfig, reward, "reward")
        if randomize is True:
            self.randomization = Randomization.default()
        elif randomize is False or randomize is None:
            self.randomization = Randomization()
        else:
            self.randomization = _build(Randomization, randomize, "randomize")
        if target_mode not in ("layout", "around"):
            raise ValueError(f"target_mode '{target_mode}' unknown; use 'layout' or 'around'")
        if start_mode not in ("layout", "random"):
            raise ValueError(f"start_mode '{start_mode}' unknown; use 'layout' or 'random'")
        if frame_skip < 1 or max_steps < 1:
            raise ValueError(f"frame_skip ({frame_skip}) and max_steps ({max_steps}) must be >= 1")
        pc = self.physics_cfg
        self.actions = ActionMap(action_type, pc.n_pzt, drive_vpp, drive_freq_hz, pc.vpp_range,
                                 pc.freq_range_hz, amplitude_levels, frequency_levels,
                                 pc.exclusive)
        self.layout_kwargs = dict(layout_kwargs or {})
        self.layout = self._make_layout(layout, self.layout_kwargs)
        self.radius_px = self.physics_cfg.radius_um / self.layout.um_per_px
        self.layout.validate(self.radius_px)
        flow_on = self.physics_cfg.flow_speed_um_s != 0
        self.flow = FlowField(self.layout) if flow_on else None
        self.physics = SwarmPhysics(self.layout, self.physics_cfg, self.flow)
        self.view = ProcessedView(self.layout.mask, obs_size)
        self.action_type = action_type
        self.drive_vpp, self.drive_freq_hz = float(drive_vpp), float(drive_freq_hz)
        self.frame_skip, self.max_steps = int(frame_skip), int(max_steps)
        self.target_mode, self.start_mode = target_mode, start_mode
        self.target_distance_um = tuple(target_distance_um)
        self.target_radius_px = target_radius_um / self.layout.um_per_px
        self.terminate_on_collision = terminate_on_collision
        self.render_mode = render_mode
        h, w = self.layout.shape
        self._size = np.array([w, h], dtype=np.float64)
        self._diag = math.hypot(w, h)
        self.observation_space = spaces.Dict({
            "image": spaces.Box(0, 255, (obs_size, obs_size, 3), np.uint8),
            "agent_xy": spaces.Box(0.0, 1.0, (2,), np.float32),
            "target_xy": spaces.Box(0.0, 1.0, (2,), np.float32),
        })
        self.action_space = self.actions.space
        self._image = np.zeros((obs_size, obs_size, 3), np.uint8)
        self.state = None
        self.target = np.zeros(2)
        self._trail: list[tuple[float, float]] = []

    # ------------------------------------------------------------------ set-up
    @staticmethod
    def _make_layout(layout: Layout | str, kwargs: dict) -> Layout:
        if isinstance(layout, Layout):
            return layout
        if isinstance(layout, str) and layout in layouts_mod.GENERATORS:
            try:
                return layouts_mod.GENERATORS[layout](**kwargs)
            except TypeError as err:
                raise ValueError(f"bad layout_kwargs for '{layout}': {err}") from None
        if isinstance(layout, str):
            return layouts_mod.from_mask(layout, **kwargs)
        raise LayoutError(f"layout must be a Layout, a generator name "
                          f"({sorted(layouts_mod.GENERATORS)}) or a mask path, got {layout!r}")

    def action_to_drive(self, action: Any) -> np.ndarray:
        """The (n_pzt, 2) drive of (frequency Hz, Vpp) that an action commands."""
        return self.actions.to_drive(action)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode; ``options`` may fix ``start`` and ``target`` (x, y) in px."""
        super().reset(seed=seed)
        rng = self.np_random
        cfg = self.randomization.sample(self.physics_cfg, rng)
        self.physics.set_config(cfg)
        self.radius_px = cfg.radius_um / self.layout.um_per_px
        options = options or {}
        start = options.get("start")
        start = self._sample_start(rng) if start is None else np.asarray(start, np.float64)
        target = options.get("target")
        target = self._sample_target(start, rng) if target is None else np.asarray(target,
                                                                                  np.float64)
        self.target = target
        self._target_xy = np.clip(target / self._size, 0, 1).astype(np.float32)
        self.state = self.physics.reset(start[0], start[1], rng)
        # The geodesic field is computed for the episode's initial swarm radius (cached
        # per target), not re-solved as the swarm shrinks; continued into the walls and
        # gaps that radius does not fit, where the swarm can still be.
        self._field = (self.layout.distance_field(target, self.radius_px, continued=True)
                       if self.reward_cfg.distance == "geodesic" else None)
        self.steps = 0
        self._dist = self._distance()
        self._trail = [(self.state.x, self.state.y)]
        return self._obs(), self._info(False)

    def reseed_noise(self, seed: int) -> None:
        """Draw the swarm's random motion afresh from ``seed`` from the next step on; the
        episode (layout, target, swarm) stays. A deep copy of the env repeats the original's
        noise otherwise: ``diagnose`` reseeds its copies to average real outcomes over it."""
        self.physics.reseed(np.random.default_rng(seed))

    def _reachable(self) -> np.ndarray:
        labels, _ = self.layout.component_of(self.physics_cfg.radius_um / self.layout.um_per_px)
        return labels

    def _sample_start(self, rng: np.random.Generator) -> np.ndarray:
        if self.start_mode == "layout":
            return self.layout.starts[rng.integers(len(self.layout.starts))].astype(np.float64)
        labels = self._reachable()
        t = self.layout.targets
        ok = labels[np.round(t[:, 1]).astype(int), np.round(t[:, 0]).astype(int)]
        ys, xs = np.nonzero(labels == ok[0]) if len(ok) else np.nonzero(labels)
        i = rng.integers(len(xs))
        return np.array([xs[i], ys[i]], dtype=np.float64)

    def _sample_target(self, start: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if self.target_mode == "layout":
            targets = self.layout.targets
            far = np.hypot(*(targets - start).T) > 2 * self.target_radius_px
            pool = targets[far] if far.any() else targets
            return pool[rng.integers(len(pool))].astype(np.float64)
        labels = self._reachable()
        sx, sy = int(round(start[0])), int(round(start[1]))
        ys, xs = np.nonzero(labels == labels[sy, sx])
        dist_um = np.hypot(xs - start[0], ys - start[1]) * self.layout.um_per_px
        lo, hi = self.target_distance_um
        ok = (dist_um >= lo) & (dist_um <= hi)
        if not ok.any():
            ok = dist_um >= dist_um.max() * 0.5
        i = rng.choice(np.flatnonzero(ok))
        return np.array([xs[i], ys[i]], dtype=np.float64)

    def _distance(self) -> float:
        """Normalised distance to the target (geodesic or Euclidean)."""
        s = self.state
        d = math.hypot(s.x - self.target[0], s.y - self.target[1])
        if self._field is not None:
            h, w = self._field.shape
            g = float(self._field[min(max(int(s.y + 0.5), 0), h - 1),
                                  min(max(int(s.x + 0.5), 0), w - 1)])
            # inf only where no pixel is reachable at all (a layout the swarm cannot use)
            d = g if math.isfinite(g) else d
        return d / self._diag

    def step(self, action):
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        drive = self.action_to_drive(action)
        s = self.state
        collided = pushing = False
        for _ in range(self.frame_skip):
            self.physics.step(s, drive)
            collided |= s.collided
        if s.on_wall:
            # Pushing into the wall: the commanded drift points against the wall normal.
            vx, vy = self.physics.drive_velocity_px(drive, s.radius_um)
            pushing = vx * s.wall_normal[0] + vy * s.wall_normal[1] < 0
        self.steps += 1
        self._trail.append((s.x, s.y))
        self.radius_px = s.radius_um / self.layout.um_per_px
        reached = math.hypot(s.x - self.target[0], s.y - self.target[1]) <= self.target_radius_px
        too_small = s.radius_um < self.physics.cfg.radius_min_um
        d_prev, d = self._dist, self._distance()
        self._dist = d
        rc = self.reward_cfg
        if self.flow is not None and rc.flow:
            reward = rc.alpha if reached else flow_reward(
                d, s.on_wall, pushing, self._central(), rc.mu, rc.kappa, rc.lam,
                rc.flow_gain, rc.eps) - (rc.beta if collided else 0.0)
        else:
            reward = navigation_reward(rc, d, d_prev, reached, collided)
        terminated = bool(reached or too_small or (collided and self.terminate_on_collision))
        truncated = bool(self.steps >= self.max_steps and not terminated)
        info = self._info(reached)
        info.update(collided=collided, on_wall=s.on_wall, radius_um=s.radius_um)
        return self._obs(), float(reward), terminated, truncated, info

    def _central(self) -> bool:
        """True when the swarm is within ``centre_fraction`` of the channel centre."""
        s = self.state
        clear = self.layout.clearance
        iy = min(max(int(round(s.y)), 0), clear.shape[0] - 1)
        ix = min(max(int(round(s.x)), 0), clear.shape[1] - 1)
        half = self.layout.half_width[iy, ix]
        return clear[iy, ix] >= (1 - self.reward_cfg.centre_fraction) * half

    def _obs(self) -> dict[str, np.ndarray]:
        s = self.state
        w, h = self._size
        self.view.render((s.x, s.y), self.radius_px, self.target, self.target_radius_px,
                         out=self._image)
        agent = np.array([min(max(s.x / w, 0.0), 1.0), min(max(s.y / h, 0.0), 1.0)],
                         dtype=np.float32)
        return {"image": self._image.copy(), "agent_xy": agent,
                "target_xy": self._target_xy.copy()}

    def _info(self, reached: bool) -> dict[str, Any]:
        return {"is_success": bool(reached), "distance": self._dist, "steps": self.steps}

    def render(self, upscale: int = 4) -> np.ndarray:
        """The processed view upscaled ``upscale`` times, with the episode's path drawn (green)."""
        img = self._image if self.state is not None else self.view.background
        big = np.ascontiguousarray(np.repeat(np.repeat(img, upscale, axis=0), upscale, axis=1))
        if self.state is not None and len(self._trail) > 1:
            view = self.view.transform.apply(np.asarray(self._trail, dtype=np.float64))
            pts = np.round(view * upscale - 0.5).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(big, [pts], False, (0, 160, 0), 1, cv2.LINE_AA)
        return big

    def config(self) -> dict[str, Any]:
        """The resolved physics and reward configuration, for run records."""
        return {"physics": asdict(self.physics_cfg), "reward": asdict(self.reward_cfg),
                "layout": self.layout.name, "action_type": self.action_type,
                "frame_skip": self.frame_skip, "max_steps": self.max_steps}


def make_from_mask(path: str | None = None, **kwargs) -> MicroRobotEnv:
    """Entry point of ``microdreamer/FromMask-v0``: ``gymnasium.make(..., path=PNG)``."""
    if path is None:
        raise ValueError("microdreamer/FromMask-v0 needs path=: a PNG/NPY/NPZ mask, free "
                         "space white, e.g. gymnasium.make('microdreamer/FromMask-v0', "
                         "path='chip.png', layout_kwargs={'um_per_px': 1.0})")
    return MicroRobotEnv(layout=str(path), **kwargs)


def layout_label(env: MicroRobotEnv) -> str:
    """The name of ``env``'s chip: its layout's name, with the generator's seed where it has
    one (``maze3x2-seed11``); ``Family-v0``'s labels and ``info["layout"]``."""
    seed = env.layout_kwargs.get("seed")
    return env.layout.name + (f"-seed{seed}" if seed is not None else "")


class LayoutFamilyEnv(gym.Env):
    """One env over a family of chips: each episode runs on one layout of the family.

    The generalised model of the paper is trained on many channels at once. This env
    holds one :class:`MicroRobotEnv` per layout (built once: their geodesic fields and
    views are cached) and picks one per :meth:`reset`, uniformly with the reset's RNG
    (``options={"layout": i}`` fixes it). Every member shares the observation and action
    spaces (the 64x64 view and positions normalised by the layout's size make chips of
    different sizes look alike), so one agent can act on all of them. ``info["layout"]``
    names the episode's layout and ``info["layout_index"]`` its position in the family.

    Attributes that the planner and the evaluation read (``layout``, ``state``,
    ``target``, ``physics`` ...) are those of the current episode's env, :attr:`current`.

    Args:
        layouts: the family, each member a generator name (``"maze"``), a mask path, or a
            dict of :class:`MicroRobotEnv` keywords for that member (``{"layout": "maze",
            "layout_kwargs": {"cells": 3, "seed": 7}}``); at least one.
        **shared: :class:`MicroRobotEnv` keywords for every member (a member's own dict
            overrides them), e.g. ``max_steps``, ``randomize``, ``physics``.
    """

    metadata = MicroRobotEnv.metadata

    def __init__(self, layouts: list | tuple | None = None, **shared: Any) -> None:
        super().__init__()
        if isinstance(layouts, str | dict) or not layouts:
            raise ValueError("layouts must be a non-empty list of members (a generator name, "
                             "a mask path or a dict of env keywords), e.g. layouts=[{'layout':"
                             " 'maze', 'layout_kwargs': {'seed': 1}}, 'chip.png']")
        self.members: list[MicroRobotEnv] = []
        for i, spec in enumerate(layouts):
            kwargs = dict(shared)
            if isinstance(spec, dict):
                kwargs.update(spec)
            elif isinstance(spec, str | Layout):
                kwargs["layout"] = spec
            else:
                raise ValueError(f"layouts[{i}] is {spec!r}: give a generator name, a mask "
                                 "path or a dict of env keywords")
            try:
                self.members.append(MicroRobotEnv(**kwargs))
            except (TypeError, ValueError) as err:
                raise type(err)(f"layouts[{i}] ({spec!r}): {err}") from None
        first = self.members[0]
        for i, env in enumerate(self.members[1:], 1):
            if env.observation_space != first.observation_space or \
                    env.action_space != first.action_space:
                raise ValueError(f"layouts[{i}] has other spaces than layouts[0] (obs "
                                 f"{env.observation_space} vs {first.observation_space}, "
                                 f"actions {env.action_space} vs {first.action_space}): give "
                                 "every member the same action_type, n_pzt and obs_size")
        self.observation_space = first.observation_space
        self.action_space = first.action_space
        self.render_mode = first.render_mode
        #: one name per member (:func:`layout_label`)
        self.labels = [layout_label(env) for env in self.members]
        self.index = 0

    @property
    def current(self) -> MicroRobotEnv:
        """The env of the current (or, before the first reset, the first) episode."""
        return self.members[self.index]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        index = options.pop("layout", None)
        if index is None:
            index = int(self.np_random.integers(len(self.members)))
        elif not 0 <= int(index) < len(self.members):
            raise ValueError(f"options['layout']={index}: the family has layouts "
                             f"0..{len(self.members) - 1}")
        self.index = int(index)
        # The member's RNG follows the family's, so a seeded reset replays the episode.
        obs, info = self.current.reset(seed=int(self.np_random.integers(2**31)),
                                       options=options)
        return obs, self._tag(info)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.current.step(action)
        return obs, reward, terminated, truncated, self._tag(info)

    def _tag(self, info: dict) -> dict:
        info.update(layout=self.labels[self.index], layout_index=self.index)
        return info

    def render(self, *args, **kwargs) -> np.ndarray:
        return self.current.render(*args, **kwargs)

    def config(self) -> dict[str, Any]:
        """Every member's configuration, for run records."""
        return {"family": [env.config() for env in self.members]}

    def __getattr__(self, name: str) -> Any:
        # Only reached for names the family itself does not have: the current member's.
        if name.startswith("_") or name in ("members", "index", "labels"):
            raise AttributeError(name)
        return getattr(self.current, name)


def simulated(env: gym.Env) -> MicroRobotEnv | None:
    """The simulated chip behind ``env`` for the current episode (wrappers and a family
    unwrapped), or None for other envs (the bench, standard Gymnasium tasks)."""
    base = env.unwrapped
    if isinstance(base, LayoutFamilyEnv):
        return base.current
    return base if isinstance(base, MicroRobotEnv) else None
